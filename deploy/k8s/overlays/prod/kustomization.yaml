# Production: pinned images from the release registry, wider scaling, RWX storage class, Identify
# callers limited to namespaces labelled roboeye.io/identify-client=true.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: roboeye
resources:
  - namespace.yaml
  - ../../base
images:
  - name: roboeye/embed-gate
    newName: registry.prod.internal/roboeye/embed-gate
    newTag: 0.1.0
  - name: roboeye/reranker
    newName: registry.prod.internal/roboeye/reranker
    newTag: 0.1.0
patches:
  - path: scaling.yaml
  - path: identify-clients.yaml
  - target:
      kind: PersistentVolumeClaim
    patch: |-
      - op: add
        path: /spec/storageClassName
        value: shared-rwx
