# Cusgail on Kubernetes, the learner on the CPU: `kubectl apply -k
# deploy/k8s/base` (deploy/k8s/gpu: the learner on a GPU), into the
# namespace cusgail, once its ConfigMap cusgail-config (the compose
# cluster's own ps-gail.toml, replay.toml and expert-data.sh) and Secret
# cusgail-token exist — README, "Kubernetes", has the commands. Point the
# images at your registry with `kustomize edit set image
# cusgail=REGISTRY/cusgail:TAG cusgail-learner=REGISTRY/cusgail-learner:TAG`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: cusgail
resources:
  - replay.yaml
  - learner.yaml
  - actor.yaml
images:
  - name: cusgail
    newTag: local
  - name: cusgail-learner
    newTag: local
