# Opt-in: publish the metrics endpoints (Prometheus text) on the host's loopback.
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.metrics.yml up
# FAIRGNE_METRICS_BIND=0.0.0.0 exposes them beyond this host (the gRPC port stays private).
services:
  dual-coordinator:
    ports:
      - "${FAIRGNE_METRICS_BIND:-127.0.0.1}:${FAIRGNE_COORDINATOR_METRICS_PORT:-9100}:9100"
  learner:
    ports:
      - "${FAIRGNE_METRICS_BIND:-127.0.0.1}:${FAIRGNE_LEARNER_METRICS_PORT:-9101}:9101"
