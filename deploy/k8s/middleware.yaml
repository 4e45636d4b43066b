# The ata middleware: stateless replicas in front of the policy pool.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ata
  labels:
    app.kubernetes.io/name: ata
spec:
  replicas: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: ata
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ata
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
    spec:
      # > shutdown_grace_s: SIGTERM drains in-flight calls before the pod goes.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: ata
          image: ata:latest
          args: ["serve", "--config", "/etc/ata/ata.toml"]
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9464
          # Ready while the policy pool answers ("" follows the backend); alive while the
          # process serves ("liveness" stays SERVING when the policy is down, so a policy
          # outage does not restart the middleware).
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
              service: liveness
            periodSeconds: 10
            failureThreshold: 3
          volumeMounts:
            - name: config
              mountPath: /etc/ata
              readOnly: true
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
      volumes:
        - name: config
          configMap:
            name: ata-config
---
# For controllers inside the cluster: a virtual IP (one replica per connection).
apiVersion: v1
kind: Service
metadata:
  name: ata
  labels:
    app.kubernetes.io/name: ata
spec:
  selector:
    app.kubernetes.io/name: ata
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9464
      targetPort: metrics
---
# Every ready replica's address, for client-side balancing (gRPC `dns:///ata-headless:50051`
# with the round_robin policy): calls spread per call, not per connection.
apiVersion: v1
kind: Service
metadata:
  name: ata-headless
  labels:
    app.kubernetes.io/name: ata
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: ata
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: ata
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: ata
