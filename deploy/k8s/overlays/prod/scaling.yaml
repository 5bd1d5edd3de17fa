apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: roboeye-embed-gate
spec:
  minReplicas: 3
  maxReplicas: 30
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: roboeye-reranker
spec:
  minReplicas: 2
  maxReplicas: 8
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: roboeye-embed-gate
spec:
  replicas: 3
  template:
    spec:
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: roboeye-embed-gate
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: roboeye-reranker
spec:
  replicas: 2
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: roboeye-embed-gate
spec:
  minAvailable: 2
