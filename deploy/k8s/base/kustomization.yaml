# RoboEye on Kubernetes: render with `kubectl kustomize deploy/k8s/overlays/prod` (or dev).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: roboeye
    includeSelectors: false
    includeTemplates: true
resources:
  - serviceaccount.yaml
  - config.yaml
  - tls.yaml
  - storage.yaml
  - feedback-db.yaml
  - embed-gate.yaml
  - reranker.yaml
  - reindex.yaml
  - networkpolicy.yaml
images:
  - name: roboeye/embed-gate
    newTag: 0.1.0
  - name: roboeye/reranker
    newTag: 0.1.0
