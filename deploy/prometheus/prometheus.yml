# Prometheus for the local stack (deploy/compose.yaml): both services' /metrics by their compose names.
# On Kubernetes use prometheus-kubernetes.yml (pod discovery); the job names are the same, so the
# alert rules and the Grafana dashboard work unchanged on both.
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s
  external_labels:
    system: roboeye

rule_files:
  - rules.yml

scrape_configs:
  - job_name: roboeye-embed-gate
    static_configs:
      - targets: ["embed-gate:9100"]
        labels:
          component: embed-gate
  - job_name: roboeye-reranker
    static_configs:
      - targets: ["reranker:9100"]
        labels:
          component: reranker
  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
