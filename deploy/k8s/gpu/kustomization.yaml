# The cluster of deploy/k8s/base with the learner on one NVIDIA
# GPU (NVIDIA's device plugin must run on the cluster): a GPU limit for its
# pod and `serve --devices=cuda:0`. For several, raise the limit and list
# them: --devices=cuda:0,cuda:1.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
patches:
  - target: {kind: StatefulSet, name: learner}
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --devices=cuda:0
      - op: add
        path: /spec/template/spec/containers/0/resources/limits/nvidia.com~1gpu
        value: 1
