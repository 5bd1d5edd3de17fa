# One distributed re-index: KubeRay starts a Ray cluster (a head that fits the embedder and writes the
# bundle, workers whose actors decode, embed and extract features), submits reindex-ray.sh to it, and
# deletes the cluster when the job ends. Workers read the catalog images, so they mount the source
# volume; only the head writes the publish root.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: roboeye-reindex-ray
  labels:
    app.kubernetes.io/name: roboeye-reindex-ray
    app.kubernetes.io/component: reindex
spec:
  entrypoint: bash /entrypoint/reindex-ray.sh
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  activeDeadlineSeconds: 21600
  submitterPodTemplate:
    metadata:
      labels:
        app.kubernetes.io/name: roboeye-reindex-ray
        app.kubernetes.io/component: reindex
    spec:
      restartPolicy: Never
      serviceAccountName: roboeye
      automountServiceAccountToken: false
      securityContext: &pod-security
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 100
        fsGroup: 100
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: submitter
          image: roboeye/reindex-ray
          securityContext: &restricted
            allowPrivilegeEscalation: false
            capabilities:
              drop: [ALL]
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              memory: 1Gi
  rayClusterSpec:
    rayVersion: "2.40.0"  # the Ray of the image (deploy/docker/reindex-ray.Dockerfile)
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"  # the head drives the job; the actors run on the workers
      template:
        metadata:
          labels:
            app.kubernetes.io/name: roboeye-reindex-ray
            app.kubernetes.io/component: reindex
        spec:
          serviceAccountName: roboeye
          automountServiceAccountToken: false
          securityContext: *pod-security
          containers:
            - name: ray-head
              image: roboeye/reindex-ray
              envFrom:
                - configMapRef:
                    name: roboeye-reindex
              env:
                - name: RAY_ACTORS
                  value: "4"  # workers x their CPUs
              securityContext: *restricted
              ports:
                - containerPort: 6379
                  name: gcs-server
                - containerPort: 8265
                  name: dashboard
              volumeMounts:
                - name: catalog
                  mountPath: /catalog
                - name: source
                  mountPath: /source
                  readOnly: true
                - name: models
                  mountPath: /models
                  readOnly: true
                - name: entrypoint
                  mountPath: /entrypoint
                  readOnly: true
              resources:  # the base CronJob's build container: the embedder is fitted here
                requests:
                  cpu: "2"
                  memory: 4Gi
                limits:
                  cpu: "4"
                  memory: 8Gi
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
            - name: entrypoint
              configMap:
                name: roboeye-reindex-ray-entrypoint
    workerGroupSpecs:
      - groupName: embed
        replicas: 2
        minReplicas: 2
        maxReplicas: 2
        rayStartParams: {}
        template:
          metadata:
            labels:
              app.kubernetes.io/name: roboeye-reindex-ray
              app.kubernetes.io/component: reindex
          spec:
            serviceAccountName: roboeye
            automountServiceAccountToken: false
            securityContext: *pod-security
            containers:
              - name: ray-worker
                image: roboeye/reindex-ray
                securityContext: *restricted
                volumeMounts:
                  - name: source
                    mountPath: /source
                    readOnly: true
                  - name: models
                    mountPath: /models
                    readOnly: true
                resources:
                  requests:
                    cpu: "2"
                    memory: 4Gi
                  limits:
                    cpu: "2"
                    memory: 6Gi
            volumes:
              - name: source
                persistentVolumeClaim:
                  claimName: roboeye-catalog-source
                  readOnly: true
              - name: models
                persistentVolumeClaim:
                  claimName: roboeye-models
                  readOnly: true
