# Development: one small replica of each, re-ranker on CPU (no GPU pool needed), re-index suspended (run it by hand:
# kubectl -n roboeye-dev create job --from=cronjob/roboeye-reindex reindex-now).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: roboeye-dev
resources:
  - namespace.yaml
  - ../../base
images:
  - name: roboeye/embed-gate
    newName: registry.dev.internal/roboeye/embed-gate
    newTag: dev
  - name: roboeye/reranker
    # The CPU image serves the weight-free sift_ransac scorer just as well.
    newName: registry.dev.internal/roboeye/embed-gate
    newTag: dev
configMapGenerator:
  - name: roboeye-serving
    behavior: merge
    literals:
      - WATCH_SECONDS=10
patches:
  - path: no-gpu.yaml
  - target:
      kind: HorizontalPodAutoscaler
    patch: |-
      - op: replace
        path: /spec/minReplicas
        value: 1
      - op: replace
        path: /spec/maxReplicas
        value: 2
  - target:
      kind: Deployment
    patch: |-
      - op: replace
        path: /spec/replicas
        value: 1
  - target:
      kind: CronJob
      name: roboeye-reindex
    patch: |-
      - op: add
        path: /spec/suspend
        value: true
  - target:
      kind: PersistentVolumeClaim
    patch: |-
      - op: replace
        path: /spec/resources/requests/storage
        value: 5Gi
