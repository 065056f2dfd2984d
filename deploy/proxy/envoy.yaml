# Session-affine gRPC proxy with Envoy (for users who run it; Debian does not package Envoy, so this
# file is checked by parsing: scripts/check_k8s.py). Same contract as the nginx proxy: resumed streams
# carry x-depth-session-id and hash to the replica holding the session (RING_HASH); new sessions have
# no header and Envoy picks a random replica. STRICT_DNS re-resolves the headless Service, so scaling
# the Deployment needs no proxy restart; a replica that fails its gRPC health check leaves the ring.
static_resources:
  listeners:
    - name: depth_grpc
      address:
        socket_address: {address: 0.0.0.0, port_value: 50051}
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: depth
                codec_type: HTTP2
                stream_idle_timeout: 3600s
                route_config:
                  virtual_hosts:
                    - name: depth
                      domains: ["*"]
                      routes:
                        - match: {prefix: "/"}
                          route:
                            cluster: depth_replicas
                            timeout: 0s  # streams last as long as a drive
                            hash_policy:
                              - header: {header_name: x-depth-session-id}
                            retry_policy:
                              retry_on: connect-failure,refused-stream,unavailable
                              num_retries: 2
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
  clusters:
    - name: depth_replicas
      type: STRICT_DNS
      lb_policy: RING_HASH
      dns_refresh_rate: 5s
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options: {}
      health_checks:
        - timeout: 2s
          interval: 5s
          unhealthy_threshold: 2
          healthy_threshold: 1
          grpc_health_check: {}
      load_assignment:
        cluster_name: depth_replicas
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: {address: depth-server-pods, port_value: 50051}
