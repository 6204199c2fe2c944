# fairgne on Kubernetes (kustomize base): the dual coordinator, the learner with two local
# actors in its pod (shared memory), and remote actors over gRPC with mutual TLS.
#   kubectl kustomize deploy/k8s            # render (what tests/tests/k8s.rs checks)
#   kubectl apply -k deploy/k8s             # on a cluster, after filling in secrets.yaml
# Rendered and checked here, never run on a live cluster (none is reachable from here).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: fairgne
labels:
  - pairs:
      app.kubernetes.io/part-of: fairgne
    includeSelectors: false
resources:
  - namespace.yaml
  - secrets.yaml
  - coordinator.yaml
  - learner.yaml
  - remote-actors.yaml
  - network-policy.yaml
configMapGenerator:
  # The training config every service reads (a copy of deploy/configs/fair-gne-tau-0.85.toml;
  # the test keeps the two equal). Replace it with an overlay's for another run.
  - name: fairgne-config
    files:
      - config.toml=train.toml
images:
  - name: fairgne
    newName: fairgne
    newTag: latest
