# The distributed re-index on KubeRay (https://ray-project.github.io/kuberay/): apply beside the base,
# in its namespace, on a cluster with the KubeRay operator (v1.1 or later):
#   kubectl apply -n roboeye -k deploy/k8s/addons/kuberay
# It uses the base's ConfigMap roboeye-reindex and its volumes. The RayJob runs
# once; re-apply it (or create it from your scheduler) for each re-index. Keep the base CronJob
# suspended while the RayJob does the nightly run: both publish to the same root.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: roboeye
    includeSelectors: false
    includeTemplates: true
resources:
  - rayjob.yaml
  - networkpolicy.yaml
configMapGenerator:
  - name: roboeye-reindex-ray-entrypoint
    files:
      - reindex-ray.sh
    options:
      disableNameSuffixHash: true  # the RayJob (a custom resource) names it; kustomize cannot rewrite that
images:
  - name: roboeye/reindex-ray
    newTag: 0.1.0
