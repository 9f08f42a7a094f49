"""``delayrl.gym`` against the Rust model, step for step: ``delayrl-env rollout``
and the Python stack on the same Gymnasium task, start state, wrappers and actions
must give identical delays, observations, packets, rewards and episode ends.

How the two runs are lined up:

- The start state. delayrl's tasks draw their reset noise from rand's PCG64, not
  NumPy's, so ``--seed S`` alone does not start where ``reset(seed=S)`` does. The
  rollout is therefore given, as ``--init-state``, the very ``qpos``/``qvel`` that
  Gymnasium's ``reset(seed=S)`` produces; it then resets with ``S`` and again to that
  state (``reset_to``), two resets through the whole stack. The Python side resets
  twice with ``seed=S`` (the second lands on the same state), so every wrapper
  stream has made the same draws when the episode starts (``ObsNoise`` perturbs
  both resets' observations).
- The end. The rollout stops after the first terminated or truncated step, or after
  ``--steps`` steps; then it hands over what is still in flight with the last line
  (``Delayed::flush``), which the Python side does with
  :meth:`DelayedObservation.flush`.

Everything is compared with ``==``: the physics is Gymnasium's own ``libmujoco``,
the wrappers' generators are ports of the Rust ones, and numbers travel as the
shortest decimal that reads back to the same double, so no tolerance is needed. One
exception, in the info only: Ant's and Humanoid's ``distance_from_origin`` is
``np.linalg.norm`` of two numbers, a BLAS ``ddot`` whose rounding depends on the
kernel OpenBLAS picks for the CPU; delayrl computes ``sqrt(fma(y, y, x·x))``, which
some kernels match and others (plain ``x·x + y·y``) miss by one ulp.
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium
import numpy as np
import pytest

from delayrl import Packet
from delayrl import gym as dgym

pytestmark = pytest.mark.filterwarnings("ignore:.*is out of date.*:DeprecationWarning")

End = Literal["terminated", "truncated", "stopped"]
Line = dict[str, Any]


@dataclass(frozen=True)
class Case:
    """One rollout: task, env seed, steps asked for, how it must end, the wrappers."""

    env_id: str
    seed: int
    steps: int
    end: End
    wrappers: dict[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        flags = ",".join(f"{k}={v}" for k, v in self.wrappers.items())
        return f"{self.env_id}-s{self.seed}-n{self.steps}-{flags or 'bare'}"


CASES = [
    Case("InvertedPendulum-v4", 0, 1000, "terminated", {"delay": "fixed:2"}),
    Case(
        "InvertedPendulum-v4",
        1,
        1000,
        "terminated",
        {"delay": "unfixed:4", "start": "zeros", "wrapper_seed": 3},
    ),
    Case("Hopper-v4", 2, 1000, "terminated", {"delay": "fixed:0"}),
    Case(
        "Hopper-v4",
        3,
        1000,
        "terminated",
        {
            "delay": "unfixed:4",
            "start": "zeros",
            "action_delay": 2,
            "sticky_action": 0.3,
            "wrapper_seed": 11,
        },
    ),
    Case(
        "Hopper-v4",
        4,
        1000,
        "terminated",
        {
            "delay": "fixed:3",
            "action_delay": 1,
            "obs_noise": 0.05,
            "noisy_action": 0.3,
            "sticky_action": 0.5,
            "wrapper_seed": 123,
        },
    ),
    Case("HalfCheetah-v4", 5, 150, "stopped", {"delay": "fixed:2"}),
    Case("HalfCheetah-v4", 6, 0, "stopped", {"delay": "unfixed:3", "wrapper_seed": 1}),
    # Past the TimeLimit: truncated at step 1000, as Gymnasium's make(id) truncates.
    Case(
        "HalfCheetah-v4",
        7,
        1005,
        "truncated",
        {
            "delay": "unfixed:4",
            "start": "zeros",
            "action_delay": 3,
            "sticky_action": 0.2,
            "wrapper_seed": 5,
        },
    ),
    # The other tasks, every wrapper; Humanoid's ±0.4 control range is not a float32.
    Case(
        "Humanoid-v4",
        9,
        1000,
        "terminated",
        {"delay": "unfixed:3", "noisy_action": 0.3, "sticky_action": 0.2, "wrapper_seed": 5},
    ),
    Case(
        "Ant-v4",
        10,
        1000,
        "terminated",
        {"delay": "fixed:1", "obs_noise": 0.1, "noisy_action": 0.3, "wrapper_seed": 77},
    ),
    Case(
        "Walker2d-v4",
        11,
        1000,
        "terminated",
        {"delay": "unfixed:2", "start": "zeros", "action_delay": 1, "wrapper_seed": 8},
    ),
    # Heavy noise: ~23 000 normal draws, through every branch of the ziggurat.
    Case(
        "HalfCheetah-v4",
        8,
        1005,
        "truncated",
        {"delay": "unfixed:6", "obs_noise": 1.0, "noisy_action": 0.5, "wrapper_seed": 1000},
    ),
]

# Info terms that may differ by one ulp (see the module doc).
ULP_INFO = {"distance_from_origin"}

# The CLI flag of each `delayrl.gym.make` argument.
FLAGS = {
    "delay": "--delay",
    "action_delay": "--action-delay",
    "start": "--start",
    "obs_noise": "--obs-noise",
    "noisy_action": "--noisy-action",
    "sticky_action": "--sticky-action",
    "wrapper_seed": "--wrapper-seed",
}


def actions_for(case: Case) -> list[list[float]]:
    """97 uniform random actions inside the task's action space (repeated as needed)."""
    space = gymnasium.make(case.env_id).action_space
    assert isinstance(space, gymnasium.spaces.Box)
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    rng = np.random.default_rng(10_000 + case.seed)
    actions: list[list[float]] = rng.uniform(low, high, size=(97, low.size)).tolist()
    return actions


def gymnasium_start(case: Case) -> dict[str, list[float]]:
    """The physics state Gymnasium's ``reset(seed=case.seed)`` starts from."""
    env = gymnasium.make(case.env_id)
    env.reset(seed=case.seed)
    data = env.unwrapped.data  # type: ignore[attr-defined]
    return {"qpos": data.qpos.tolist(), "qvel": data.qvel.tolist()}


def rust_rollout(
    binary: Path, tmp_path: Path, case: Case, actions: list[list[float]]
) -> list[Line]:
    """``delayrl-env rollout``'s JSON lines for ``case``."""
    actions_file = tmp_path / "actions.csv"
    actions_file.write_text("".join(",".join(repr(v) for v in a) + "\n" for a in actions))
    state_file = tmp_path / "start.json"
    state_file.write_text(json.dumps(gymnasium_start(case)))
    command = [
        str(binary),
        "rollout",
        "--env",
        case.env_id,
        "--seed",
        str(case.seed),
        "--init-state",
        str(state_file),
        "--actions",
        str(actions_file),
        "--steps",
        str(case.steps),
    ]
    for name, value in case.wrappers.items():
        command += [FLAGS[name], str(value)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return [json.loads(line) for line in done.stdout.splitlines()]


def python_rollout(case: Case, actions: list[list[float]]) -> list[Line]:
    """The same rollout on ``delayrl.gym.make``, as lines of Python values."""
    env = dgym.make(case.env_id, **case.wrappers)
    env.reset(seed=case.seed)  # the rollout's reset(Some(seed)) ...
    obs, info = env.reset(seed=case.seed)  # ... and its reset_to(the same state)
    packets: list[Packet] = info["packets"]
    if case.steps == 0:
        packets += env.flush()
    lines = [_line(0, obs, 0.0, False, False, info, packets)]
    for t in range(1, case.steps + 1):
        action = np.array(actions[(t - 1) % len(actions)])
        obs, reward, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        packets = info["packets"]
        if t == case.steps and not done:
            packets = packets + env.flush()
        lines.append(_line(t, obs, float(reward), terminated, truncated, info, packets))
        if done:
            break
    return lines


def _line(
    t: int,
    obs: np.ndarray,
    reward: float,
    terminated: bool,
    truncated: bool,
    info: dict[str, Any],
    packets: list[Packet],
) -> Line:
    return {
        "t": t,
        "obs": obs.tolist(),
        "reward": reward,
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "delay": info["delay"],
        "packets": [{"origin_step": p.origin_step, "obs": p.obs.tolist()} for p in packets],
        "info": {k: v for k, v in info.items() if k not in ("delay", "packets")},
    }


def _end(line: Line) -> End:
    if line["terminated"]:
        return "terminated"
    return "truncated" if line["truncated"] else "stopped"


@pytest.mark.parametrize("case", CASES, ids=str)
def test_python_stack_matches_the_rust_rollout(
    case: Case, bin_path: Callable[[str], Path], tmp_path: Path
) -> None:
    actions = actions_for(case)
    rust = rust_rollout(bin_path("delayrl-env"), tmp_path, case, actions)
    python = python_rollout(case, actions)

    assert [r["t"] for r in rust] == [p["t"] for p in python]
    assert _end(rust[-1]) == _end(python[-1]) == case.end
    assert [r["delay"] for r in rust] == [p["delay"] for p in python], "δ sequences"
    for r, p in zip(rust, python):
        where = f"{case} t={r['t']}"
        assert r["obs"] == p["obs"], f"õ_t at {where}"
        assert r["packets"] == p["packets"], f"packets at {where}"
        assert (r["terminated"], r["truncated"]) == (p["terminated"], p["truncated"]), where
        assert r["reward"] == p["reward"], f"reward at {where}"
        for key, value in r.get("info", {}).items():
            if key in ULP_INFO:
                assert abs(p["info"][key] - value) <= np.spacing(abs(value)), where
            else:
                assert p["info"][key] == value, f"info[{key!r}] at {where}"

    # Every state is delivered exactly once, in order, and is the Rust true state.
    delivered = [packet for p in python for packet in p["packets"]]
    assert [d["origin_step"] for d in delivered] == list(range(len(rust)))
    assert [d["obs"] for d in delivered] == [r["true_obs"] for r in rust]
