# The API (`ocptune serve`): storage URL and token from the Secret `ocptune`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ocptune-api
  labels: {app: ocptune, component: api}
spec:
  replicas: 1
  selector:
    matchLabels: {app: ocptune, component: api}
  template:
    metadata:
      labels: {app: ocptune, component: api}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: api
          image: ocptune:0.1.0
          args: ["serve", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: OCPTUNE_STORAGE
              valueFrom: {secretKeyRef: {name: ocptune, key: OCPTUNE_STORAGE}}
            - name: OCPTUNE_API_TOKEN
              valueFrom: {secretKeyRef: {name: ocptune, key: OCPTUNE_API_TOKEN}}
            - name: OCPTUNE_ARTIFACTS
              value: /artifacts
          volumeMounts:
            - name: artifacts
              mountPath: /artifacts
      volumes:
        - name: artifacts
          persistentVolumeClaim: {claimName: ocptune-artifacts}
---
apiVersion: v1
kind: Service
metadata:
  name: ocptune-api
  labels: {app: ocptune, component: api}
spec:
  selector: {app: ocptune, component: api}
  ports:
    - name: http
      port: 8000
      targetPort: http
