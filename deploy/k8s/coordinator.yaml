# The coordinator: one replica (it holds the CMA-ES state), a persistent volume for the bundle,
# checkpoints and history, and a Service for workers (gRPC 50051) and for the operator's page,
# its JSON and Prometheus's metrics (http 9100; the page and JSON need the token).
# A restarted pod resumes from its checkpoint (--resume when the file is there), and the
# workers reconnect by themselves. Readiness and liveness use the standard grpc.health.v1
# service (exempt from the token), which reports NOT_SERVING once the run has ended.
apiVersion: v1
kind: Service
metadata:
  name: coordinator
  labels: { app.kubernetes.io/name: coordinator, app.kubernetes.io/part-of: driving }
spec:
  selector: { app.kubernetes.io/name: coordinator }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc }
    - { name: http, port: 9100, targetPort: http }
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: coordinator-run
data:
  # The run's settings (a fresh run only: a resumed run takes them from its checkpoint).
  # The fitness as typed data: worker::fitness::DrivingConfig in JSON behind "driving:".
  OBJECTIVE: 'driving:{"town":"Town01","weathers":[1,3,6,8],"task":"Straight","sample_z":false,"reward":{"distance":1000.0,"speed":0.05,"offroad":2.0,"otherlane":2.0,"collision":0.0},"weight_decay":0.0}'
  POPULATION: "64"
  GENERATIONS: "300"
  EPISODES: "8"
  SELECTION: "paper"
  LEASE_SECONDS: "600"
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: coordinator
  labels: { app.kubernetes.io/name: coordinator, app.kubernetes.io/part-of: driving }
spec:
  serviceName: coordinator
  replicas: 1
  selector:
    matchLabels: { app.kubernetes.io/name: coordinator }
  template:
    metadata:
      labels: { app.kubernetes.io/name: coordinator, app.kubernetes.io/part-of: driving }
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      initContainers:
        # Puts a bundle on the volume when it has none: here an untrained one (a smoke run).
        # For a real run copy a trained bundle to /data/bundle first (kubectl cp, or an
        # initContainer of your own) and this step leaves it alone.
        - name: bundle
          image: driving-worker
          command: ["sh", "-c"]
          args:
            - test -f /data/bundle/manifest.json || model init-bundle --out /data/bundle
          volumeMounts: [ { name: data, mountPath: /data } ]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
          resources:
            requests: { cpu: 100m, memory: 256Mi }
            limits: { memory: 1Gi }
      containers:
        - name: coordinator
          image: driving-coordinator
          command: ["sh", "-c"]
          # The dimension is the bundle's controller size (model inspect), read at start.
          args:
            - |
              set -e
              mkdir -p /data/evolution
              common="--listen 0.0.0.0:50051 --http-listen 0.0.0.0:9100 --bundle /data/bundle \
                --checkpoint /data/evolution/checkpoint --history /data/evolution/history.jsonl \
                --plot /data/evolution/fitness.png --lease-seconds $LEASE_SECONDS"
              if [ -f /data/evolution/checkpoint ]; then
                exec coordinator serve $common --resume
              fi
              dim=$(sed -n 's/.*"controller_params": *\([0-9]*\).*/\1/p' /data/bundle/manifest.json | head -1)
              exec coordinator serve $common --objective "$OBJECTIVE" --dimension "$dim" \
                --population "$POPULATION" --max-generations "$GENERATIONS" --episodes "$EPISODES" \
                --selection "$SELECTION" --maximize
          envFrom:
            - configMapRef: { name: coordinator-run }
            - secretRef: { name: coordinator-token }
          ports:
            - { name: grpc, containerPort: 50051 }
            - { name: http, containerPort: 9100 }
          readinessProbe:
            grpc: { port: 50051 }
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc: { port: 50051 }
            initialDelaySeconds: 10
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests: { cpu: "1", memory: 512Mi }
            limits: { memory: 2Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
          volumeMounts: [ { name: data, mountPath: /data } ]
      terminationGracePeriodSeconds: 30
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: { storage: 2Gi }
