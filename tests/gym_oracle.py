"""Gymnasium as the oracle for delayrl's MuJoCo tasks.

Run with the project's Python environment (.venv/bin/python, made by
deploy/bootstrap.sh):

  gym_oracle.py rollout --env ID [--seed N] [--init-state FILE] --actions FILE [--steps N]
      The same contract as `delayrl-env rollout`: JSON lines, the reset first,
      then one line per step, stopping after the first terminated/truncated step.
  gym_oracle.py bench --env ID [--steps N]
      Gymnasium's own env steps/s with random actions, as one JSON object.

The environment is `gymnasium.make(ID)` (so its 1000-step TimeLimit applies);
`--init-state` calls `set_state(qpos, qvel)` right after `reset(seed=N)`.
"""

import argparse
import json
import math
import sys
import time
import warnings


def _quiet_gym():
    warnings.filterwarnings("ignore")
    import gymnasium as gym

    return gym


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _read_actions(path):
    actions = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            actions.append([float(v) for v in line.split(",")])
    return actions


def rollout(args):
    import numpy as np

    gym = _quiet_gym()
    env = gym.make(args.env, disable_env_checker=True)
    obs, _ = env.reset(seed=args.seed)
    if args.init_state:
        with open(args.init_state) as f:
            state = json.load(f)
        env.unwrapped.set_state(
            np.asarray(state["qpos"], dtype=np.float64),
            np.asarray(state["qvel"], dtype=np.float64),
        )
        obs = env.unwrapped._get_obs()
    actions = _read_actions(args.actions)
    steps = args.steps if args.steps is not None else len(actions)
    out = sys.stdout
    head = {"t": 0, "obs": [_num(v) for v in obs], "reward": 0.0,
            "terminated": False, "truncated": False}
    out.write(json.dumps(head, separators=(",", ":")) + "\n")
    for t in range(1, steps + 1):
        action = np.asarray(actions[(t - 1) % len(actions)], dtype=np.float64)
        obs, reward, terminated, truncated, info = env.step(action)
        line = {
            "t": t,
            "obs": [_num(v) for v in obs],
            "reward": _num(reward),
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            "info": {k: _num(v) for k, v in info.items()},
        }
        out.write(json.dumps(line, separators=(",", ":")) + "\n")
        if terminated or truncated:
            break


def bench(args):
    import numpy as np

    gym = _quiet_gym()
    env = gym.make(args.env, disable_env_checker=True)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    actions = rng.uniform(low, high, size=(1000, low.shape[0]))
    for i in range(min(1000, args.steps)):  # warm-up
        _, _, te, tr, _ = env.step(actions[i % 1000])
        if te or tr:
            env.reset()
    start = time.perf_counter()
    for i in range(args.steps):
        _, _, te, tr, _ = env.step(actions[i % 1000])
        if te or tr:
            env.reset()
    elapsed = time.perf_counter() - start
    print(json.dumps({"env": args.env, "steps": args.steps,
                      "steps_per_s": args.steps / elapsed}))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("rollout")
    r.add_argument("--env", required=True)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--init-state")
    r.add_argument("--actions", required=True)
    r.add_argument("--steps", type=int)
    b = sub.add_parser("bench")
    b.add_argument("--env", required=True)
    b.add_argument("--steps", type=int, default=20000)
    args = parser.parse_args()
    {"rollout": rollout, "bench": bench}[args.cmd](args)


if __name__ == "__main__":
    main()
