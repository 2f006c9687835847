# cpl on Kubernetes: `kubectl apply -k deploy/k8s` (see deploy/README.md).
# Before the first apply, put the actors' token in deploy/k8s/token:
#   od -An -N32 -tx1 /dev/urandom | tr -d ' \n' > deploy/k8s/token
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: cpl
resources:
  - learner.yaml
  - grpc-actors.yaml
configMapGenerator:
  - name: cpl-config
    files:
      - config.toml=cluster.toml
secretGenerator:
  - name: cpl-token
    files:
      - token
# The image deploy/build-images.sh tags; point it at a registry here, e.g.
#   newName: registry.example.com/cpl
#   newTag: "0.1.0"
images:
  - name: cpl
    newTag: local
