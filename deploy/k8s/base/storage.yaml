# The publish root both services watch (read-only for them, written by the re-index job) and the model
# checkpoints. ReadWriteMany: every pod of both pools mounts them. Set storageClassName in an overlay
# to a class that offers RWX (NFS, CephFS, EFS, Filestore, Azure Files...).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: roboeye-catalog
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 50Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: roboeye-models
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 20Gi
---
# Where the upstream product-data export drops catalog images and CSVs for the re-index job.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: roboeye-catalog-source
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 200Gi
