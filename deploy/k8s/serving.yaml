# depth_server replicas sharing sessions through Redis, behind a session-affine gRPC proxy.
#   kubectl create secret generic depth-secrets --from-file=tokens=./tokens --from-file=snapshot.key=./snapshot.key
#   kubectl apply -f deploy/k8s/serving.yaml -f deploy/k8s/redis.yaml -f deploy/k8s/proxy.yaml
# tokens: one "TOKEN IDENTITY" line per client (depth_server --tokens_file); snapshot.key: at least
# 32 random bytes (head -c 48 /dev/urandom), the same for every replica, so that each verifies the
# session snapshots the others write. Clients connect to the proxy (Service depth-proxy), which
# hashes on x-depth-session-id so a resumed stream reaches the replica holding the session; when a
# replica drains (rollout, scale-down, eviction) it hands its sessions off to Redis and their clients
# resume them on another replica.
apiVersion: v1
kind: ConfigMap
metadata:
  name: depth-server-config
data:
  server.textproto: |
    # proto/depth/v1/server_config.proto
    listen: "0.0.0.0:50051"
    model_dir: "/opt/depth/models"
    default_model: "selfsup-recurrent"
    threads: 2
    max_batch: 8
    max_sessions: 64
    idle_timeout_s: 300
    resume_ttl_s: 60
    drain_deadline_s: 20
    metrics_listen: "0.0.0.0:9090"
    session_store: "redis://depth-redis:6379/depth:session"
    snapshot_key_files: "/run/secrets/depth/snapshot.key"
    # A replica killed without a drain (node loss, OOM) loses at most this many frames of a session's state.
    snapshot_every_frames: 30
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: depth-server
  labels:
    app: depth-server
spec:
  replicas: 2
  selector:
    matchLabels:
      app: depth-server
  template:
    metadata:
      labels:
        app: depth-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
    spec:
      # preStop (5 s for the endpoints to drop this pod) + drain_deadline_s (20) + margin.
      terminationGracePeriodSeconds: 35
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: depth-server
          image: recurrent-depth:latest
          args:
            - --config=/etc/depth/k8s/server.textproto
            - --tokens_file=/run/secrets/depth/tokens
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9090
          # Kubernetes' gRPC probes use grpc.health.v1, which depth_server serves (NOT_SERVING while
          # it drains, so the pod leaves the endpoints at once).
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 3
          lifecycle:
            preStop:
              # SIGTERM follows and starts the drain (hand sessions off to Redis, finish in-flight frames).
              exec:
                command: ["sleep", "5"]
          # Sized from docs/DEPLOYMENT.md's measurements: the RSS of both shipped models with a few
          # sessions, and the CPU time of a frame.
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
          volumeMounts:
            - name: config
              mountPath: /etc/depth/k8s
            - name: secrets
              mountPath: /run/secrets/depth
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: depth-server-config
        - name: secrets
          secret:
            secretName: depth-secrets
            defaultMode: 0400
        - name: tmp
          emptyDir: {}
---
# One DNS record per ready pod: the proxy's upstream list (consistent hashing needs the replicas, not
# a virtual IP).
apiVersion: v1
kind: Service
metadata:
  name: depth-server-pods
spec:
  clusterIP: None
  selector:
    app: depth-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9090
      targetPort: metrics
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: depth-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: depth-server
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      # A scale-down drains a replica and moves its sessions: not more often than every 5 minutes.
      stabilizationWindowSeconds: 300
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: depth-server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app: depth-server
