"""Policy snapshots (``delayrl.v1.PolicySnapshot``) decoded into typed Python values."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._proto import pb
from .errors import DelayrlError
from .spec import PolicySpec

_DTYPES: dict[int, np.dtype[Any]] = {pb.DTYPE_F32: np.dtype("<f4"), pb.DTYPE_F64: np.dtype("<f8")}
_ACTIVATIONS: dict[int, str] = {pb.ACTIVATION_RELU: "relu", pb.ACTIVATION_TANH: "tanh"}
_STARTS: dict[int, str] = {
    pb.START_POLICY_REPEAT_FIRST: "repeat-first",
    pb.START_POLICY_ZEROS: "zeros",
}
_DELAY_KINDS: dict[int, str] = {pb.DELAY_KIND_FIXED: "fixed", pb.DELAY_KIND_UNFIXED: "unfixed"}
_WHERE = "policy snapshot"


@dataclass(frozen=True)
class PolicySnapshot:
    """A published policy: its run, version and spec, and the actor network's tensors
    by name (``float32`` or ``float64`` arrays, read-only, shaped as on the wire).

    ``env_steps`` is the env steps the learner had inserted when it published it;
    ``warmup`` is true while the learner is still warming up (its actors act at random
    then); ``run_finished`` marks the run's last snapshot; ``raw`` is the protobuf
    message it was decoded from.
    """

    run_id: str
    version: int
    env_steps: int
    warmup: bool
    run_finished: bool
    spec: PolicySpec
    tensors: dict[str, np.ndarray]
    raw: Any = field(repr=False, compare=False)

    @classmethod
    def from_proto(cls, msg: Any) -> PolicySnapshot:
        """Decodes and checks a ``delayrl.v1.PolicySnapshot`` message (or its encoded
        bytes); a malformed one raises :class:`DelayrlError` naming what is wrong."""
        if isinstance(msg, (bytes, bytearray, memoryview)):
            parsed = pb.PolicySnapshot()
            try:
                parsed.ParseFromString(bytes(msg))
            except Exception as e:  # protobuf's DecodeError and friends
                raise DelayrlError(f"{_WHERE}: not a delayrl.v1.PolicySnapshot message: {e}") from e
            msg = parsed
        if not isinstance(msg, pb.PolicySnapshot):
            raise TypeError(
                f"msg: a delayrl.v1.PolicySnapshot or its bytes, not {type(msg).__name__}"
            )
        if not msg.HasField("input"):
            raise DelayrlError(f"{_WHERE}: input (the policy spec) is missing")
        return cls(
            run_id=msg.run_id,
            version=msg.version,
            env_steps=msg.learner_env_steps,
            warmup=msg.warmup,
            run_finished=msg.run_finished,
            spec=spec_from_proto(msg.input),
            tensors=decode_tensors(msg.tensors),
            raw=msg,
        )


def spec_from_proto(s: Any) -> PolicySpec:
    """The typed, checked spec of a ``delayrl.v1.InputSpec``."""

    def enum(name: str, table: dict[int, str]) -> Any:
        v = getattr(s, name)
        if v not in table:
            raise DelayrlError(f"{_WHERE}: input.{name}: unknown value {v}")
        return table[v]

    spec = PolicySpec(
        method=s.method,
        algo=s.algo,
        obs_dim=s.obs_dim,
        action_dim=s.action_dim,
        history=s.history,
        window=s.window,
        hidden=tuple(s.hidden),
        activation=enum("activation", _ACTIVATIONS),
        action_low=tuple(s.action_low),
        action_high=tuple(s.action_high),
        start=enum("start", _STARTS),
        max_delay=s.max_delay,
        exploration_noise=s.exploration_noise,
        env=env_from_proto(s.env) if s.HasField("env") else None,
    )
    spec.check(f"{_WHERE}: input")
    return spec


def env_from_proto(e: Any) -> dict[str, Any]:
    """A ``delayrl.v1.EnvSpec`` as the run's ``[env]`` table."""
    if e.delay_kind not in _DELAY_KINDS:
        raise DelayrlError(f"{_WHERE}: input.env.delay_kind: unknown value {e.delay_kind}")
    if e.start not in _STARTS:
        raise DelayrlError(f"{_WHERE}: input.env.start: unknown value {e.start}")
    env: dict[str, Any] = {
        "id": e.id,
        "delay": {"kind": _DELAY_KINDS[e.delay_kind], "max": e.max_delay},
        "action_delay": e.action_delay,
        "obs_noise": e.obs_noise,
        "noisy_action": e.noisy_action,
        "sticky_action": e.sticky_action,
        "start": _STARTS[e.start],
    }
    if e.default_action:
        env["default_action"] = list(e.default_action)
    return env


def decode_tensors(tensors: Any) -> dict[str, np.ndarray]:
    """The wire tensors by name, checked: a known dtype, a shape the bytes fill, finite
    values, no name twice."""
    out: dict[str, np.ndarray] = {}
    for i, t in enumerate(tensors):
        if t.name in out:
            raise DelayrlError(f"{_WHERE}: tensors[{i}] ({t.name!r}): the name appears twice")
        out[t.name] = _decode_tensor(i, t)
    return out


def _decode_tensor(i: int, t: Any) -> np.ndarray:
    def bad(problem: str) -> DelayrlError:
        return DelayrlError(f"{_WHERE}: tensors[{i}] ({t.name!r}): {problem}")

    if t.dtype not in _DTYPES:
        raise bad(f"dtype {t.dtype} is neither DTYPE_F32 nor DTYPE_F64")
    dtype = _DTYPES[t.dtype]
    shape = tuple(t.shape)
    if any(d < 0 for d in shape):
        raise bad(f"shape {list(shape)} has a negative dimension")
    want = dtype.itemsize * math.prod(shape)
    if len(t.data) != want:
        raise bad(f"{len(t.data)} bytes for shape {list(shape)} (needs {want})")
    values: np.ndarray = np.frombuffer(t.data, dtype=dtype).reshape(shape)
    if not np.isfinite(values).all():
        j = int(np.flatnonzero(~np.isfinite(values.ravel()))[0])
        raise bad(f"value {j} is not finite")
    return values
