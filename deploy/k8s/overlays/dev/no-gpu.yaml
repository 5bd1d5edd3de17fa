# The re-ranker on ordinary nodes: no GPU request, no GPU node selector or toleration, smaller.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: roboeye-reranker
spec:
  template:
    spec:
      nodeSelector:
        nvidia.com/gpu.present: null
      tolerations: null
      containers:
        - name: reranker
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
              nvidia.com/gpu: null
            limits:
              cpu: "2"
              memory: 2Gi
              nvidia.com/gpu: null
