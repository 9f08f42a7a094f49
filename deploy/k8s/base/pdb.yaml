# The learner: no voluntary disruption (a drain, a cluster-autoscaler scale-down, a
# node upgrade) evicts it. A single replica cannot be moved without stopping the run,
# and although a moved learner resumes from its checkpoint (SIGTERM writes one), the
# move costs the checkpoint write, the reload of replay.bin, and, with a zonal
# ReadWriteOnce volume, a pod that may not schedule at all while its zone is being
# drained. So the operator moves it at a time of their choosing: a drain waits, and
# `kubectl delete pod delayrl-learner-0` (not an eviction) lets it go, checkpointed.
# (minAvailable: 1 says the same for one replica; maxUnavailable: 0 also stays right
# whatever the replica count.) A learner that is not Ready (crash-looping, still
# loading) may be evicted, so a broken one never blocks a drain. If drains in your
# cluster must never wait for a person, use maxUnavailable: 1: a resumable learner
# survives an eviction, and only loses time. Managed clusters may force an upgrade
# past a PDB after a while (GKE: one hour).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: delayrl-learner
  labels:
    app.kubernetes.io/name: delayrl
    app.kubernetes.io/component: learner
spec:
  maxUnavailable: 0
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: delayrl
      delayrl.dev/role: learner
---
# The actors: evictions may take at most half of them at once, so a drain slows the
# run down but never stops its data.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: delayrl-actor
  labels:
    app.kubernetes.io/name: delayrl
    app.kubernetes.io/component: actor
spec:
  maxUnavailable: 50%
  selector:
    matchLabels:
      app.kubernetes.io/name: delayrl
      delayrl.dev/role: actor
