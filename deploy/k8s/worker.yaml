# Stateless driving workers: each fetches the coordinator's bundle (checked by its SHA-256)
# into an emptyDir and evaluates tasks until the run finishes. Scale with
#   kubectl -n driving scale deployment worker --replicas=16
# A worker killed or evicted mid-task costs nothing: the coordinator re-issues its tasks.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: worker
  labels: { app.kubernetes.io/name: worker, app.kubernetes.io/part-of: driving }
spec:
  replicas: 2
  selector:
    matchLabels: { app.kubernetes.io/name: worker }
  template:
    metadata:
      labels: { app.kubernetes.io/name: worker, app.kubernetes.io/part-of: driving }
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      containers:
        - name: worker
          image: driving-worker
          args: ["run", "--connect", "http://coordinator:50051", "--bundle-cache", "/cache/bundle", "--threads", "1"]
          envFrom:
            - secretRef: { name: coordinator-token }
          resources:
            requests: { cpu: "1", memory: 512Mi }
            limits: { memory: 2Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
          volumeMounts: [ { name: cache, mountPath: /cache } ]
      volumes:
        - name: cache
          emptyDir: { sizeLimit: 1Gi }
      terminationGracePeriodSeconds: 10
