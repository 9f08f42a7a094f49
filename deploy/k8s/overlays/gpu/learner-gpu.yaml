# Strategic-merge patch on the learner StatefulSet: containers merge by name.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: delayrl-learner
spec:
  template:
    spec:
      # Where the GPU nodes are: the NVIDIA device plugin (or GPU operator) advertises
      # nvidia.com/gpu, and the limit below is what schedules the pod onto such a node.
      # Many clusters also taint GPU nodes, or need a runtime class; for example:
      #
      # nodeSelector:
      #   nvidia.com/gpu.present: "true"
      # tolerations:
      #   - key: nvidia.com/gpu
      #     operator: Exists
      #     effect: NoSchedule
      # runtimeClassName: nvidia
      containers:
        - name: learner
          image: delayrl:0.1.0-cuda
          # One GPU (extended resources are requested as much as they are limited).
          # The CPU side feeds it and serves gRPC; CUDA's libraries and context take
          # memory of their own.
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
            limits:
              memory: 8Gi
              nvidia.com/gpu: 1
