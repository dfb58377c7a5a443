# herd on Kubernetes: a learner Job with a persistent volume, a Service in front of it, and
# the actors as a Job with `parallelism` actors pointing at the Service. Render and apply an
# overlay, not this base: kubectl apply -k deploy/k8s/overlays/small
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

labels:
  - pairs:
      app.kubernetes.io/name: herd
      app.kubernetes.io/part-of: herd
    includeSelectors: false
    includeTemplates: true

resources:
  - pvc.yaml
  - secret.yaml
  - learner-service.yaml
  - learner-job.yaml
  - actors-job.yaml

# The training config (the CartPole preset; see crates/learner/src/config/ for every key).
# The name gets a content hash, so a changed config rolls out with new pods.
configMapGenerator:
  - name: herd-config
    files:
      - herd.toml

images:
  - name: herd
    newName: herd
    newTag: latest
