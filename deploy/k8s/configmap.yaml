# The middleware's configuration (mounted at /etc/ata/ata.toml). Every key and its default:
# `ata serve --print-config`.
#
# Replicas share nothing: controllers must call Act in stateless mode (empty episode_id,
# their own `step` index, guidance as per-request overrides), so any replica can answer any
# step and a controller moves to another replica when one goes away.
apiVersion: v1
kind: ConfigMap
metadata:
  name: ata-config
  labels:
    app.kubernetes.io/name: ata
data:
  ata.toml: |
    listen = "0.0.0.0:50051"
    metrics_listen = "0.0.0.0:9464"
    # The policy servers: every address the headless Service `ata-policy` resolves to (one
    # per ready pod) is an endpoint of the pool (client-side balancing, ejection, failover),
    # re-resolved at every health check. Fixed servers: "grpc://host:port" entries.
    backends = ["dns://ata-policy:50052"]
    backend_timeout_ms = 5000
    health_interval_ms = 1000
    max_episodes = 64
    shutdown_grace_s = 25
    log_format = "json"
    log_filter = "info"

    [guidance]
    preset = "none"
    fail_mode = "open"
    probe_budget_ms = 1000

    [pool]
    balance = "least_outstanding"
    eject_after = 1
    retries = 2
