# Only embed-gate may call the re-ranker; only namespaces labelled roboeye.io/identify-client=true may call
# Identify; only the monitoring namespace may scrape /metrics; nothing may reach the re-index job's pods.
# embed-gate's Admin (50053) admits namespaces labelled roboeye.io/exception-station=true only (and
# mutual TLS lets their certificate call RecordFeedback, nothing else); the re-ranker serves no Admin.
# Only embed-gate reaches the feedback database. (kubelet probes come from the node and are not subject
# to these.)
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: roboeye-reranker
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: roboeye-reranker
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: roboeye-embed-gate
      ports:
        - port: 50052
          protocol: TCP
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - port: 9100
          protocol: TCP
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: roboeye-embed-gate
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: roboeye-embed-gate
  policyTypes: [Ingress]
  ingress:
    # Identify callers: labelled namespaces only (label the warehouse control software's namespace).
    - from:
        - namespaceSelector:
            matchLabels:
              roboeye.io/identify-client: "true"
      ports:
        - port: 50051
          protocol: TCP
    # Exception stations recording feedback: labelled namespaces only.
    - from:
        - namespaceSelector:
            matchLabels:
              roboeye.io/exception-station: "true"
      ports:
        - port: 50053
          protocol: TCP
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - port: 9100
          protocol: TCP
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: roboeye-reindex
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: roboeye-reindex
  policyTypes: [Ingress]
  ingress: []
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: roboeye-feedback-db
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: roboeye-feedback-db
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: roboeye-embed-gate
      ports:
        - port: 5432
          protocol: TCP
