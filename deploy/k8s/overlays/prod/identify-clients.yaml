# Only namespaces labelled roboeye.io/identify-client=true (warehouse control software) may call Identify,
# and only those labelled roboeye.io/exception-station=true may reach Admin (RecordFeedback).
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
    - from:
        - namespaceSelector:
            matchLabels:
              roboeye.io/identify-client: "true"
      ports:
        - port: 50051
          protocol: TCP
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
