# Re-index: build a new catalog version from the source volume, train its gate, and publish it to the
# publish root both services watch. Steps run in order as (init) containers of one pod:
#   clean   roboeye bundle clean    drop the staged version and unfinished writes a failed run left
#   build   roboeye index build --stage   a new version in /catalog, named by /catalog/STAGED only
#   gate    roboeye gate train --stage    the calibrated version made from it replaces it as STAGED
#   promote roboeye bundle promote  check the pin and every checksum, refuse a gate-less version,
#           switch /catalog/CURRENT atomically, prune old versions
# The services watch CURRENT only, so they never see the gate-less intermediate version. Run one now:
#   kubectl create job --from=cronjob/roboeye-reindex roboeye-reindex-manual
apiVersion: batch/v1
kind: CronJob
metadata:
  name: roboeye-reindex
  labels:
    app.kubernetes.io/name: roboeye-reindex
    app.kubernetes.io/component: reindex
spec:
  schedule: "30 2 * * *"
  timeZone: Etc/UTC
  concurrencyPolicy: Forbid
  startingDeadlineSeconds: 3600
  successfulJobsHistoryLimit: 3
  failedJobsHistoryLimit: 3
  jobTemplate:
    metadata:
      labels:
        app.kubernetes.io/name: roboeye-reindex
        app.kubernetes.io/component: reindex
    spec:
      backoffLimit: 2
      activeDeadlineSeconds: 21600
      ttlSecondsAfterFinished: 604800
      template:
        metadata:
          labels:
            app.kubernetes.io/name: roboeye-reindex
            app.kubernetes.io/component: reindex
        spec:
          restartPolicy: Never
          serviceAccountName: roboeye
          automountServiceAccountToken: false
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            fsGroup: 10001
            seccompProfile:
              type: RuntimeDefault
          initContainers:
            - name: clean
              image: roboeye/embed-gate
              command: [roboeye, bundle, clean]
              args: [/catalog]
              securityContext: &restricted
                allowPrivilegeEscalation: false
                readOnlyRootFilesystem: true
                capabilities:
                  drop: [ALL]
              volumeMounts: &mounts
                - name: catalog
                  mountPath: /catalog
                - name: source
                  mountPath: /source
                  readOnly: true
                - name: models
                  mountPath: /models
                  readOnly: true
                - name: tmp
                  mountPath: /tmp
              resources: &small
                requests:
                  cpu: 100m
                  memory: 128Mi
                limits:
                  memory: 512Mi
            - name: build
              image: roboeye/embed-gate
              command: [roboeye, --log-level=INFO, index, build]
              args:
                - --catalog=$(CATALOG_CSV)
                - --out=/catalog
                - --stage
                - --embedder=$(EMBEDDER)
                - --scorer=$(SCORER)
                - --pool-size=$(POOL_SIZE)
                - --fusion-weight=$(FUSION_WEIGHT)
              envFrom: &reindex-env
                - configMapRef:
                    name: roboeye-reindex
              env: &home
                - name: HOME
                  value: /tmp
              securityContext: *restricted
              volumeMounts: *mounts
              resources: &work
                requests:
                  cpu: "2"
                  memory: 4Gi
                limits:
                  cpu: "4"
                  memory: 8Gi
            - name: gate
              image: roboeye/embed-gate
              command: [roboeye, --log-level=INFO, gate, train]
              args:
                - --bundle=/catalog/STAGED
                - --stage
                - --queries=$(QUERIES_CSV)
                - --max-queries=$(MAX_QUERIES)
              envFrom: *reindex-env
              env: *home
              securityContext: *restricted
              volumeMounts: *mounts
              resources: *work
          containers:
            - name: promote
              image: roboeye/embed-gate
              command: [roboeye, bundle, promote]
              args:
                - /catalog
                - --keep=$(KEEP_VERSIONS)
              envFrom: *reindex-env
              env: *home
              securityContext: *restricted
              volumeMounts: *mounts
              resources: *small
          volumes:
            - name: catalog
              persistentVolumeClaim:
                claimName: roboeye-catalog
            - name: source
              persistentVolumeClaim:
                claimName: roboeye-catalog-source
                readOnly: true
            - name: models
              persistentVolumeClaim:
                claimName: roboeye-models
                readOnly: true
            - name: tmp
              emptyDir:
                sizeLimit: 2Gi
