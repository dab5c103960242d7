# The trials' trajectory files, shared by the API and every worker pod: ReadWriteMany
# (NFS, CephFS, a cloud file store; pick a storageClassName of your cluster that offers it).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: ocptune-artifacts
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 10Gi
