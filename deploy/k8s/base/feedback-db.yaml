# The feedback store every embed-gate replica shares (Admin.RecordFeedback; README, "Learning from
# exceptions"): one PostgreSQL server on a volume of its own. embed-gate creates its tables on first use.
# The password is not in these manifests: create the Secret before applying them (deploy/README.md,
# "Feedback store"):
#   kubectl -n roboeye create secret generic roboeye-feedback-db \
#     --from-literal=password="$PW" \
#     --from-literal=dsn="postgresql://roboeye:$PW@roboeye-feedback-db:5432/roboeye"
# An external PostgreSQL instead: delete this file from the kustomization and put its DSN in the Secret.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: roboeye-feedback-db
  labels:
    app.kubernetes.io/name: roboeye-feedback-db
    app.kubernetes.io/component: feedback-db
spec:
  serviceName: roboeye-feedback-db
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: roboeye-feedback-db
      app.kubernetes.io/component: feedback-db
  template:
    metadata:
      labels:
        app.kubernetes.io/name: roboeye-feedback-db
        app.kubernetes.io/component: feedback-db
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 60  # a fast shutdown checkpoints before the kill
      securityContext:
        runAsNonRoot: true
        runAsUser: 999   # the postgres user of the official image
        runAsGroup: 999
        fsGroup: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: postgres
          image: postgres:15-bookworm
          imagePullPolicy: IfNotPresent
          env:
            - name: POSTGRES_USER
              value: roboeye
            - name: POSTGRES_DB
              value: roboeye
            - name: POSTGRES_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: roboeye-feedback-db
                  key: password
            - name: PGDATA
              value: /var/lib/postgresql/data/pgdata  # below the mount point, which holds lost+found
          ports:
            - name: postgres
              containerPort: 5432
          readinessProbe:
            exec:
              command: [pg_isready, -U, roboeye, -d, roboeye, -h, 127.0.0.1]
            periodSeconds: 5
            timeoutSeconds: 3
          livenessProbe:
            exec:
              command: [pg_isready, -U, roboeye, -d, roboeye, -h, 127.0.0.1]
            initialDelaySeconds: 30
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: data
              mountPath: /var/lib/postgresql/data
            - name: run
              mountPath: /var/run/postgresql  # its socket and lock file
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: run
          emptyDir: {}
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 20Gi  # the views, once each by sha256: about 100 KB a view, 10^5 records
---
apiVersion: v1
kind: Service
metadata:
  name: roboeye-feedback-db
  labels:
    app.kubernetes.io/name: roboeye-feedback-db
    app.kubernetes.io/component: feedback-db
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: roboeye-feedback-db
    app.kubernetes.io/component: feedback-db
  ports:
    - name: postgres
      port: 5432
      targetPort: postgres
