# delayrl on CPU nodes: the base as it is (image delayrl:0.1.0, learner 2 cores and
# 4 GiB, 2 actors), in the namespace `delayrl`.
#
# The namespace is set here, not in the base, so the base stays reusable; this one is
# fixed so the certificate names in the README's Kubernetes section (delayrl-learner.delayrl.svc)
# and every `kubectl -n delayrl` there hold. For another namespace, make an overlay of
# your own with `bases: [../cpu]` (or `resources:` with kustomize v5) and
# `namespace: yours`, and put that name in the certificate.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: delayrl

# `bases`, not `resources`, for a folder: kustomize v2.0.3 (kubectl 1.20) reads
# folders only there; v5 still does (render.sh drops its deprecation notice).
bases:
  - ../../base

# Clients outside the cluster without `kubectl port-forward`: a LoadBalancer in front
# of the learner's gRPC port. Put the file below beside this one, list it here, and
# add its address (or DNS name) to the certificate's names and the clients' source
# ranges to the NetworkPolicy's gRPC rule (an ipBlock) — the token and TLS are then
# all that guard the learner, so keep loadBalancerSourceRanges tight.
#
# patchesStrategicMerge:
#   - learner-lb.yaml
#
# learner-lb.yaml:
#   apiVersion: v1
#   kind: Service
#   metadata:
#     name: delayrl-learner
#   spec:
#     type: LoadBalancer
#     loadBalancerSourceRanges: [203.0.113.0/24]
