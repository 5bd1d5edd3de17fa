# The Ray cluster's pods talk to each other (GCS, object transfer, job submission) and to nothing
# else inbound; the base denies all ingress to the CronJob's pods the same way.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: roboeye-reindex-ray
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: roboeye-reindex-ray
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: roboeye-reindex-ray
