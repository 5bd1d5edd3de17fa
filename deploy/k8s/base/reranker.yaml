# The geometric re-ranker on the GPU pool, scaled on its micro-batch queue depth (a custom metric from
# the Prometheus adapter, see deploy/k8s/addons/prometheus-adapter-values.yaml).
# Shutdown as embed-gate: preStop 5 s, then --drain-seconds=5, then --grace-seconds=10;
# terminationGracePeriodSeconds 30 > 5 + 5 + 10.
# Mutual TLS (tls.yaml): the gRPC port serves TLS with the roboeye-reranker certificate, asks every client
# for a certificate of the private CA, and serves Rerank to roboeye-embed-gate only (health and
# reflection to any certificate of the CA). Kubernetes' grpc probes cannot speak TLS, so the probes exec
# services.common.healthcheck inside the pod with the pod's own certificate.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: roboeye-reranker
  annotations:
    # Reloader (github.com/stakater/Reloader) restarts the pods when cert-manager renews the certificate;
    # without Reloader, `kubectl rollout restart` within the 30 days between renewal and expiry.
    secret.reloader.stakater.com/reload: roboeye-reranker-tls
  labels:
    app.kubernetes.io/name: roboeye-reranker
    app.kubernetes.io/component: reranker
spec:
  replicas: 1
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: roboeye-reranker
      app.kubernetes.io/component: reranker
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # GPUs are scarce: replace one pod at a time without asking for an extra GPU.
      maxSurge: 0
      maxUnavailable: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: roboeye-reranker
        app.kubernetes.io/component: reranker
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
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: roboeye-reranker
      containers:
        - name: reranker
          image: roboeye/reranker
          imagePullPolicy: IfNotPresent
          command: [roboeye, serve, rerank]
          args:
            - --bundle=/catalog
            - --host=0.0.0.0
            - --port=50052
            - --metrics-port=9100
            - --watch-seconds=$(WATCH_SECONDS)
            - --max-delay-ms=$(RR_MAX_DELAY_MS)
            - --max-queue=$(RR_MAX_QUEUE)
            - --max-concurrent-rpcs=$(RR_MAX_CONCURRENT_RPCS)
            - --tls-cert=/tls/tls.crt
            - --tls-key=/tls/tls.key
            - --tls-client-ca=/tls/ca.crt
            - --allow-client=roboeye-embed-gate
            - --drain-seconds=5
            - --grace-seconds=10
          envFrom:
            - configMapRef:
                name: roboeye-serving
          env:
            - name: HOME
              value: /tmp
          ports:
            - name: grpc
              containerPort: 50052
            - name: metrics
              containerPort: 9100
          startupProbe:
            exec:
              command: [python, -m, services.common.healthcheck, --port, "50052", --service, "roboeye.v1.Reranker",
                        --tls-ca, /tls/ca.crt, --tls-cert, /tls/tls.crt, --tls-key, /tls/tls.key,
                        --tls-name, roboeye-reranker, --timeout, "2"]
            periodSeconds: 5
            timeoutSeconds: 4
            failureThreshold: 120
          readinessProbe:
            exec:
              command: [python, -m, services.common.healthcheck, --port, "50052", --service, "roboeye.v1.Reranker",
                        --tls-ca, /tls/ca.crt, --tls-cert, /tls/tls.crt, --tls-key, /tls/tls.key,
                        --tls-name, roboeye-reranker, --timeout, "2"]
            periodSeconds: 5
            timeoutSeconds: 4    # the probe's own --timeout 2, plus starting Python
            failureThreshold: 1
          livenessProbe:
            exec:
              command: [python, -m, services.common.healthcheck, --port, "50052", --service, "",
                        --tls-ca, /tls/ca.crt, --tls-cert, /tls/tls.crt, --tls-key, /tls/tls.key,
                        --tls-name, roboeye-reranker, --timeout, "2"]
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: [sleep, "5"]
          resources:
            requests:
              cpu: "2"
              memory: 8Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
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
            secretName: roboeye-reranker-tls
            defaultMode: 288   # 0440: root-owned, group fsGroup 10001 reads
---
# Headless: embed-gate resolves every ready re-ranker pod by DNS (dns:///roboeye-reranker:50052)
# instead of pinning one long-lived HTTP/2 connection to a single ClusterIP backend.
apiVersion: v1
kind: Service
metadata:
  name: roboeye-reranker
  labels:
    app.kubernetes.io/name: roboeye-reranker
    app.kubernetes.io/component: reranker
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: roboeye-reranker
    app.kubernetes.io/component: reranker
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: roboeye-reranker
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: roboeye-reranker
  minReplicas: 1
  maxReplicas: 4
  metrics:
    # Mean queued re-rank requests per pod, served by the Prometheus adapter from roboeye_queue_depth.
    - type: Pods
      pods:
        metric:
          name: roboeye_queue_depth
          selector:
            matchLabels:
              batcher: rerank
        target:
          type: AverageValue
          averageValue: "4"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: roboeye-reranker
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: roboeye-reranker
      app.kubernetes.io/component: reranker
