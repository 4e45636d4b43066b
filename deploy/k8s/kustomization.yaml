# ata on Kubernetes: `kubectl apply -k deploy/k8s` (images ata:latest and ata-policy:latest
# built from deploy/*.Dockerfile and pushed where the cluster pulls from; set them with
# `kustomize edit set image`).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: ata
resources:
  - configmap.yaml
  - policy.yaml
  - middleware.yaml
  - networkpolicy.yaml
