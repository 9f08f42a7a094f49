"""A gRPC client written against proto/delayrl/v1/delayrl.proto alone.

Usage: grpc_client.py PROTO_ROOT OUT_DIR HOST:PORT
Generates the Python stubs with grpcio-tools, fetches the newest policy with
GetPolicy, runs 20 steps of an Act session, and prints one JSON object.
"""

import json
import os
import sys

from grpc_tools import protoc


def main():
    proto_root, out_dir, addr = sys.argv[1:4]
    os.makedirs(out_dir, exist_ok=True)
    rc = protoc.main([
        "protoc",
        f"-I{proto_root}",
        f"--python_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        os.path.join(proto_root, "delayrl", "v1", "delayrl.proto"),
    ])
    if rc != 0:
        raise SystemExit(f"protoc failed: {rc}")
    sys.path.insert(0, out_dir)
    import grpc
    from delayrl.v1 import delayrl_pb2 as pb
    from delayrl.v1 import delayrl_pb2_grpc as rpc

    channel = grpc.insecure_channel(addr, options=[("grpc.max_receive_message_length", 256 << 20)])
    stub = rpc.LearnerStub(channel)
    snap = stub.GetPolicy(pb.GetPolicyRequest(version=0), timeout=30)
    obs_dim = snap.input.obs_dim

    def requests():
        yield pb.ActRequest(start=pb.ActStart(deterministic=True))
        for t in range(20):
            # A packet every step, arriving two steps late (none in the first two).
            packets = []
            if t >= 2:
                packets.append(pb.Packet(origin_step=t - 2, obs=[0.01 * (t - 2)] * obs_dim))
            elif t == 0:
                packets.append(pb.Packet(origin_step=0, obs=[0.0] * obs_dim))
            yield pb.ActRequest(observation=pb.ActObservation(step=t, packets=packets, episode_start=(t == 0)))

    actions = []
    for resp in stub.Act(requests(), timeout=60):
        actions.append({"step": resp.step, "action": list(resp.action), "delay": resp.delay,
                        "policy_version": resp.policy_version})
    status = stub.Status(pb.StatusRequest(), timeout=10)
    print(json.dumps({
        "version": snap.version,
        "run_id": snap.run_id,
        "tensors": len(snap.tensors),
        "tensor_bytes": sum(len(t.data) for t in snap.tensors),
        "obs_dim": obs_dim,
        "action_low": list(snap.input.action_low),
        "action_high": list(snap.input.action_high),
        "method": snap.input.method,
        "actions": actions,
        "status_run_id": status.run_id,
    }))


if __name__ == "__main__":
    main()
