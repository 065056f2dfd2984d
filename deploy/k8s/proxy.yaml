# The session-affine gRPC proxy in the cluster: nginx (the config deploy/proxy/render_nginx.sh writes for
# 0.0.0.0:50051, /tmp/nginx and depth-server-pods:50051; scripts/check_k8s.py checks it matches).
# nginx resolves depth-server-pods (headless: one address per ready replica) when it starts: after
# the Deployment scales, roll the proxy (kubectl rollout restart deployment/depth-proxy), or run
# Envoy instead (deploy/proxy/envoy.yaml: STRICT_DNS re-resolves, RING_HASH on the same header).
apiVersion: v1
kind: ConfigMap
metadata:
  name: depth-proxy-config
data:
  nginx.conf: |
    # Session-affine gRPC proxy in front of depth_server replicas (nginx 1.22, Debian's nginx-light).
    # Rendered by deploy/proxy/render_nginx.sh LISTEN PREFIX REPLICA... (the failover test does so too).
    #
    # A session's state lives on one replica at a time, so every stream of a session must reach the
    # replica that holds it. The client library sends the session id as the request header
    # x-depth-session-id whenever it resumes; nginx hashes on it (consistent hashing: adding a replica
    # moves few sessions). New sessions carry no header and get a random key, so they spread over the
    # replicas. When the replica a session hashes to is down (connection refused), nginx marks it failed
    # and the next one on the ring gets the stream; that replica loads the session from the shared
    # session store (Redis) and continues it.
    worker_processes 1;
    pid /tmp/nginx/nginx.pid;
    error_log /tmp/nginx/error.log warn;

    events {
      worker_connections 1024;
    }

    http {
      access_log /tmp/nginx/access.log;
      client_body_temp_path /tmp/nginx/client_body;
      proxy_temp_path /tmp/nginx/proxy;
      fastcgi_temp_path /tmp/nginx/fastcgi;
      uwsgi_temp_path /tmp/nginx/uwsgi;
      scgi_temp_path /tmp/nginx/scgi;

      map $http_x_depth_session_id $depth_affinity {
        "" $request_id;
        default $http_x_depth_session_id;
      }

      upstream depth_replicas {
        hash $depth_affinity consistent;
        server depth-server-pods:50051 max_fails=1 fail_timeout=10s;
      }

      server {
        listen 0.0.0.0:50051 http2;
        location / {
          grpc_pass grpc://depth_replicas;
          # A refused connection is retried on the next replica (no request bytes were sent yet).
          grpc_next_upstream error timeout;
          grpc_connect_timeout 2s;
          # Streams live as long as a drive; frames add up to far more than the default 1 MB body.
          grpc_read_timeout 1h;
          grpc_send_timeout 1h;
          client_max_body_size 0;
          client_body_timeout 1h;
          grpc_socket_keepalive on;
        }
      }
    }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: depth-proxy
spec:
  replicas: 2
  selector:
    matchLabels:
      app: depth-proxy
  template:
    metadata:
      labels:
        app: depth-proxy
    spec:
      containers:
        - name: nginx
          image: docker.io/library/nginx:1.22
          args: ["nginx", "-p", "/tmp/nginx", "-e", "/tmp/nginx/error.log", "-c", "/etc/depth-proxy/nginx.conf",
                 "-g", "daemon off;"]
          ports:
            - name: grpc
              containerPort: 50051
          readinessProbe:
            tcpSocket:
              port: grpc
          resources:
            requests:
              cpu: 200m
              memory: 64Mi
          volumeMounts:
            - name: config
              mountPath: /etc/depth-proxy
            - name: run
              mountPath: /tmp/nginx
      volumes:
        - name: config
          configMap:
            name: depth-proxy-config
        - name: run
          emptyDir: {}
---
# What clients connect to.
apiVersion: v1
kind: Service
metadata:
  name: depth-proxy
spec:
  type: LoadBalancer
  selector:
    app: depth-proxy
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
