# The services call no Kubernetes API: no token is mounted.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: roboeye
automountServiceAccountToken: false
