# Queue workers (`ocptune worker` without --study): `parallelism` pods at once, each taking
# the studies' work until there is none; a worker that found nothing to do for
# --idle-exit seconds exits 0, and the Job completes when they have all ended.
apiVersion: batch/v1
kind: Job
metadata:
  name: ocptune-worker
  labels: {app: ocptune, component: worker}
spec:
  parallelism: 4
  backoffLimit: 8
  template:
    metadata:
      labels: {app: ocptune, component: worker}
    spec:
      restartPolicy: OnFailure
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: worker
          image: ocptune:0.1.0
          # the storage URL comes from the environment, not argv (visible to `ps`)
          args: ["worker", "--artifacts", "/artifacts", "--idle-exit", "300"]
          env:
            - name: OCPTUNE_STORAGE
              valueFrom: {secretKeyRef: {name: ocptune, key: OCPTUNE_STORAGE}}
            - name: OCPTUNE_ARTIFACTS
              value: /artifacts
          resources:
            requests: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - name: artifacts
              mountPath: /artifacts
      volumes:
        - name: artifacts
          persistentVolumeClaim: {claimName: ocptune-artifacts}
