# Who may reach the learner. Once a NetworkPolicy selects its pods, everything not
# admitted here is dropped (on a CNI that enforces NetworkPolicy: Calico, Cilium, ...;
# on one that does not, this is documentation and the token and TLS still guard gRPC).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: delayrl-learner
  labels:
    app.kubernetes.io/name: delayrl
    app.kubernetes.io/component: learner
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: delayrl
      delayrl.dev/role: learner
  policyTypes: [Ingress]
  ingress:
    # gRPC: the actors, and pods of this namespace that are labelled as clients
    # (`delayrl.dev/client: "true"`, e.g. an evaluation job). Clients outside the
    # cluster come through `kubectl port-forward`, which enters the pod's network
    # namespace through the kubelet and is not subject to NetworkPolicy, or through a
    # LoadBalancer (add its source ranges here: see overlays/cpu/kustomization.yaml).
    - ports:
        - port: 50051
          protocol: TCP
      from:
        - podSelector:
            matchLabels:
              delayrl.dev/role: actor
        - podSelector:
            matchLabels:
              delayrl.dev/client: "true"
    # Metrics: Prometheus in the namespace `monitoring` (the label
    # kubernetes.io/metadata.name is set on every namespace by the API server). The
    # port serves counters and /healthz only, no policy and no control, but there is
    # no reason to show the run to every pod; change the namespace to your
    # Prometheus's.
    - ports:
        - port: 9100
          protocol: TCP
      from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
    # Health: from anywhere. The kubelet's probes come from the node, which most CNIs
    # always admit to its own pods whatever the policy says; this rule keeps the probes
    # working on those that do not. The port answers SERVING / NOT_SERVING and nothing
    # else.
    - ports:
        - port: 50052
          protocol: TCP
