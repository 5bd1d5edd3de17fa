# Prometheus inside the cluster: discover the RoboEye pods by their labels and scrape the port named
# "metrics". Job names match prometheus.yml so rules.yml and the dashboard are shared.
# (With the Prometheus Operator, the PodMonitor in deploy/k8s/addons/ does the same.)
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s
  external_labels:
    system: roboeye

rule_files:
  - rules.yml

scrape_configs:
  - job_name: roboeye-pods
    kubernetes_sd_configs:
      - role: pod
    relabel_configs:
      # Only pods of this system, only the container port named "metrics".
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_part_of]
        regex: roboeye
        action: keep
      - source_labels: [__meta_kubernetes_pod_container_port_name]
        regex: metrics
        action: keep
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_component]
        regex: (embed-gate|reranker)
        target_label: job
        replacement: roboeye-$1
      - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_component]
        target_label: component
      - source_labels: [__meta_kubernetes_namespace]
        target_label: namespace
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: pod
      - source_labels: [__meta_kubernetes_pod_node_name]
        target_label: node
