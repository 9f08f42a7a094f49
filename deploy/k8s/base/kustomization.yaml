# delayrl on Kubernetes, namespace-agnostic: the overlays (overlays/cpu, overlays/gpu)
# put it in a namespace and pick the hardware. Render one with
# `deploy/k8s/render.sh OVERLAY`; see the README's Kubernetes section.
#
# Written for both kustomize v2.0.3 (the kubectl of Debian's kubernetes-client,
# 1.20) and kustomize v5 (kubectl >= 1.27): no `labels`, `replicas` or `patches`
# fields, and the overlays name this folder under `bases`.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - learner.yaml
  - actors.yaml
  - network-policy.yaml
  - pdb.yaml

# The run config. The generated name carries a hash of run.toml, and kustomize
# rewrites the StatefulSet's reference to it, so a changed file rolls the learner.
# The Secrets delayrl-token and delayrl-tls are not generated: they are yours
# (the README's Kubernetes section says how to make them).
configMapGenerator:
  - name: delayrl-config
    files:
      - run.toml
