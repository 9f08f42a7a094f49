# delayrl with the learner on a GPU: the CUDA image delayrl:0.1.0-cuda, one
# nvidia.com/gpu, agent.device = "cuda". The actors stay on CPU nodes with the CPU
# image (they run small policies, one env loop each). Namespace: as overlays/cpu.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: delayrl

# `bases` and `patchesStrategicMerge` / `patchesJson6902`, not `resources` and
# `patches`: kustomize v2.0.3 (kubectl 1.20) knows only these; v5 still reads them
# (render.sh drops its deprecation notices).
bases:
  - ../../base

# The learner's image, GPU limit, resources and (commented) node placement.
patchesStrategicMerge:
  - learner-gpu.yaml

# `--set agent.device=cuda` appended to the learner's arguments: a config override on
# top of the base's run.toml rather than a second copy of it. "cuda" is cuda:0, the
# one GPU the container is given; the learner fails at start-up, naming the device,
# if libtorch sees none.
patchesJson6902:
  - target:
      group: apps
      version: v1
      kind: StatefulSet
      name: delayrl-learner
    path: learner-device.yaml
