# Only the middleware reaches the policy servers (their gRPC port has no token or TLS).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: ata-policy
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: ata-policy
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: ata
      ports:
        - port: 50052
          protocol: TCP
