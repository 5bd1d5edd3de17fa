# embed-gate: the Identifier service on CPU nodes, scaled on CPU.
# Shutdown: the preStop sleep (5 s) lets endpoint removal reach every client while the pod still
# serves; SIGTERM then starts the service's own --drain-seconds=5 (health NOT_SERVING, still serving),
# then --grace-seconds=10 for calls in flight. terminationGracePeriodSeconds 30 > 5 + 5 + 10.
# It calls the re-ranker over mutual TLS (tls.yaml) with the roboeye-embed-gate certificate, checking the
# re-ranker's roboeye-reranker name. Identify (50051) stays plaintext, open to labelled namespaces only
# (networkpolicy.yaml), so the kubelet's grpc probes keep working on it.
# Admin (50053) is served for exception stations only: mutual TLS with the same certificate, and
# --feedback-allow lets the roboeye-exception-station identity call RecordFeedback and nothing else (no
# --admin-allow: no one may Reload; catalogs come through /catalog/CURRENT). Records go to the shared
# PostgreSQL (feedback-db.yaml), whose DSN comes from the roboeye-feedback-db Secret.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: roboeye-embed-gate
  annotations:
    # Reloader restarts the pods on a renewed client certificate (see reranker.yaml).
    secret.reloader.stakater.com/reload: roboeye-embed-gate-tls
  labels:
    app.kubernetes.io/name: roboeye-embed-gate
    app.kubernetes.io/component: embed-gate
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: roboeye-embed-gate
      app.kubernetes.io/component: embed-gate
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 25%
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: roboeye-embed-gate
        app.kubernetes.io/component: embed-gate
    spec:
      serviceAccountName: roboeye
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      affinity:
        nodeAffinity:
          # Keep CPU work off the GPU pool when other nodes have room.
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              preference:
                matchExpressions:
                  - key: nvidia.com/gpu.present
                    operator: DoesNotExist
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: roboeye-embed-gate
      containers:
        - name: embed-gate
          image: roboeye/embed-gate
          imagePullPolicy: IfNotPresent
          command: [roboeye, serve, embed-gate]
          args:
            - --bundle=/catalog
            - --host=0.0.0.0
            - --port=50051
            - --metrics-port=9100
            # Headless Service: DNS gives every re-ranker pod, gRPC reconnects to a live one.
            - --reranker=dns:///roboeye-reranker:50052
            - --reranker-ca=/tls/ca.crt
            - --reranker-cert=/tls/tls.crt
            - --reranker-key=/tls/tls.key
            - --reranker-name=roboeye-reranker
            - --watch-seconds=$(WATCH_SECONDS)
            - --max-delay-ms=$(EG_MAX_DELAY_MS)
            - --max-queue=$(EG_MAX_QUEUE)
            - --max-concurrent-rpcs=$(EG_MAX_CONCURRENT_RPCS)
            - --deadline-seconds=$(EG_DEADLINE_SECONDS)
            - --drain-seconds=5
            - --grace-seconds=10
            - --admin-host=0.0.0.0
            - --admin-port=50053
            - --admin-tls-cert=/tls/tls.crt
            - --admin-tls-key=/tls/tls.key
            - --admin-client-ca=/tls/ca.crt
            - --feedback-allow=roboeye-exception-station
          envFrom:
            - configMapRef:
                name: roboeye-serving
          env:
            - name: HOME
              value: /tmp
            - name: ROBOEYE_FEEDBACK_STORE  # --feedback-store's default: the DSN stays off the command line
              valueFrom:
                secretKeyRef:
                  name: roboeye-feedback-db
                  key: dsn
            - name: OMP_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
                  divisor: "1"
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9100
            - name: admin
              containerPort: 50053
          startupProbe:
            # Loading and checking a large catalog takes a while: up to 10 minutes before liveness counts.
            grpc:
              port: 50051
              service: roboeye.v1.Identifier
            periodSeconds: 5
            failureThreshold: 120
          readinessProbe:
            grpc:
              port: 50051
              service: roboeye.v1.Identifier
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 1
          livenessProbe:
            # The whole server (""). It is NOT_SERVING during the 5 s drain too: 3 x 10 s outlasts it.
            grpc:
              port: 50051
              service: ""
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: [sleep, "5"]
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: catalog
              mountPath: /catalog
              readOnly: true
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
            - name: tls
              mountPath: /tls
              readOnly: true
      volumes:
        - name: catalog
          persistentVolumeClaim:
            claimName: roboeye-catalog
            readOnly: true
        - name: models
          persistentVolumeClaim:
            claimName: roboeye-models
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
        - name: tls
          secret:
            secretName: roboeye-embed-gate-tls
            defaultMode: 288   # 0440: root-owned, group fsGroup 10001 reads
---
apiVersion: v1
kind: Service
metadata:
  name: roboeye-embed-gate
  labels:
    app.kubernetes.io/name: roboeye-embed-gate
    app.kubernetes.io/component: embed-gate
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: roboeye-embed-gate
    app.kubernetes.io/component: embed-gate
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
    - name: admin  # RecordFeedback, for exception stations (mutual TLS)
      port: 50053
      targetPort: admin
      appProtocol: grpc
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: roboeye-embed-gate
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: roboeye-embed-gate
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: roboeye-embed-gate
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: roboeye-embed-gate
      app.kubernetes.io/component: embed-gate
