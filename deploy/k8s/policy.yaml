# The policy backend (ata.v1.PolicyBackend): one pod per GPU.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ata-policy
  labels:
    app.kubernetes.io/name: ata-policy
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: ata-policy
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ata-policy
    spec:
      terminationGracePeriodSeconds: 15
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: policy
          image: ata-policy:latest
          command: ["python", "-m", "ata_sim.serve", "--weights", "/opt/ata/clients/sim/models/vla.safetensors", "--listen", "0.0.0.0:50052"]
          ports:
            - name: grpc
              containerPort: 50052
          env:
            - name: HF_HUB_OFFLINE
              value: "1"
          readinessProbe:
            grpc:
              port: 50052
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50052
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 8Gi
              # nvidia.com/gpu: 1      # with a CUDA image (deploy/policy.Dockerfile BASE_IMAGE)
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
---
# Headless: the DNS name resolves to every ready pod.
apiVersion: v1
kind: Service
metadata:
  name: ata-policy
  labels:
    app.kubernetes.io/name: ata-policy
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: ata-policy
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
