# The local stack: a demo catalog built into a volume, both services, Prometheus and Grafana.
#   docker compose -f deploy/compose.yaml up --build
# Identify on localhost:50051, Prometheus on http://localhost:9090, Grafana on http://localhost:3000
# (anonymous viewer; admin / admin), dashboard "RoboEye: identification service".
# A local, plaintext stack: no TLS between or in front of the services (the Kubernetes manifests use
# mutual TLS). Only loopback is published (127.0.0.1:50051/9090/3000); the re-ranker is reachable on the
# compose network only, and no Admin listener is started (catalog swaps follow /catalog/CURRENT).
name: roboeye

x-service: &service
  restart: unless-stopped
  read_only: true
  tmpfs: [/tmp]
  security_opt: ["no-new-privileges:true"]
  cap_drop: [ALL]
  stop_grace_period: 30s   # > --drain-seconds + --grace-seconds
  depends_on:
    catalog-init:
      condition: service_completed_successfully

services:
  # One-shot: generate the seeded demo catalog, build and publish its index, train the gate. Replace
  # with your own CSVs by mounting them at /data and dropping `roboeye demo generate`.
  catalog-init:
    build:
      context: ..
      dockerfile: deploy/docker/embed-gate.Dockerfile
    image: roboeye/embed-gate:local
    entrypoint: ["sh", "-c"]
    command:
      - >-
        test -f /catalog/CURRENT && echo "catalog already published: $$(cat /catalog/CURRENT)" && exit 0;
        roboeye demo generate --out /tmp/data --items 40 &&
        roboeye index build --catalog /tmp/data/catalog.csv --out /catalog &&
        roboeye gate train --bundle /catalog --queries /tmp/data/queries_train.csv
    tmpfs: [/tmp]
    volumes:
      - catalog:/catalog

  reranker:
    <<: *service
    build:
      context: ..
      dockerfile: deploy/docker/embed-gate.Dockerfile   # CPU torch: the weight-free scorer needs no GPU
    image: roboeye/embed-gate:local
    entrypoint: ["roboeye", "serve", "rerank"]
    command: ["--bundle", "/catalog", "--host", "0.0.0.0", "--port", "50052", "--metrics-port", "9100",
              "--watch-seconds", "10", "--drain-seconds", "5", "--grace-seconds", "10"]
    healthcheck:
      test: ["CMD", "python", "-m", "services.common.healthcheck", "--port", "50052",
             "--service", "roboeye.v1.Reranker"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 3
    volumes:
      - catalog:/catalog:ro
      - models:/models:ro

  embed-gate:
    <<: *service
    image: roboeye/embed-gate:local
    command: ["--bundle", "/catalog", "--host", "0.0.0.0", "--port", "50051", "--metrics-port", "9100",
              "--reranker", "reranker:50052", "--watch-seconds", "10", "--drain-seconds", "5",
              "--grace-seconds", "10"]
    depends_on:
      catalog-init:
        condition: service_completed_successfully
      reranker:
        condition: service_healthy
    ports:
      - "127.0.0.1:50051:50051"
    volumes:
      - catalog:/catalog:ro
      - models:/models:ro

  prometheus:
    image: prom/prometheus:v2.53.4
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.retention.time=7d",
              "--web.enable-lifecycle"]
    ports:
      - "127.0.0.1:9090:9090"
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/rules.yml:/etc/prometheus/rules.yml:ro
      - prometheus:/prometheus
    restart: unless-stopped

  grafana:
    image: grafana/grafana:11.5.2
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/roboeye.json
    ports:
      - "127.0.0.1:3000:3000"
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    depends_on: [prometheus]
    restart: unless-stopped

volumes:
  catalog:
  models:
  prometheus:
