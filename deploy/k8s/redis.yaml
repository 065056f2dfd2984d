# The session store: one Redis (Debian's redis-server 7.0 is what the tests run; the official image is
# the same server). Sessions in it are snapshots with a TTL (session_store_ttl_s), not data to keep:
# no persistence. A managed Redis (ElastiCache, Memorystore, Azure Cache) works the same: point
# session_store at it (redis://HOST:PORT/PREFIX) and set session_store_password_file if it needs AUTH.
apiVersion: v1
kind: Service
metadata:
  name: depth-redis
spec:
  selector:
    app: depth-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: depth-redis
spec:
  serviceName: depth-redis
  replicas: 1
  selector:
    matchLabels:
      app: depth-redis
  template:
    metadata:
      labels:
        app: depth-redis
    spec:
      containers:
        - name: redis
          image: docker.io/library/redis:7.0
          args: ["--save", "", "--appendonly", "no", "--maxmemory", "1gb", "--maxmemory-policy", "volatile-ttl"]
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            tcpSocket:
              port: redis
          resources:
            requests:
              cpu: 100m
              memory: 1200Mi
            limits:
              memory: 1500Mi
