# JSON patch (RFC 6902) on the learner StatefulSet: one more argument.
- op: add
  path: /spec/template/spec/containers/0/args/-
  value: --set=agent.device=cuda
