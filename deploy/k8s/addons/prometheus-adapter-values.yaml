# Values for the prometheus-community/prometheus-adapter Helm chart: expose roboeye_queue_depth as a
# per-pod custom metric for the re-ranker HPA (deploy/k8s/base/reranker.yaml). Needs the pod and
# namespace labels that prometheus-kubernetes.yml's relabelling adds.
prometheus:
  url: http://prometheus.monitoring.svc
  port: 9090
rules:
  default: false
  custom:
    - seriesQuery: 'roboeye_queue_depth{namespace!="", pod!=""}'
      resources:
        overrides:
          namespace: {resource: namespace}
          pod: {resource: pod}
      name:
        matches: ^roboeye_queue_depth$
        as: roboeye_queue_depth
      metricsQuery: max by (<<.GroupBy>>) (max_over_time(<<.Series>>{<<.LabelMatchers>>}[1m]))
