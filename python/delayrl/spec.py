"""The policy spec: what a policy is, enough to build its network and its inputs.

The same fields as ``delayrl.v1.InputSpec`` (and the Rust ``PolicySpec``), checked the
same way by :meth:`PolicySpec.check`, which the package's readers (snapshots,
``policy.json``) and :class:`~delayrl.Policy` run: a spec that could not be run is
refused with a :class:`~delayrl.DelayrlError` naming the field.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from .errors import DelayrlError

#: What each method's actor reads: ``"seen"`` (``õ_t``), ``"augmented"``
#: (``õ_t`` and the last ``H`` actions), ``"augmented-delay"`` (also ``δ_t / max(T, 1)``)
#: or ``"window"`` (a sequence model over the last ``W`` steps); and what sits between
#: the input and the head (``"none"``, ``"predictor"``, ``"encoder"``).
METHODS: Mapping[str, tuple[str, str]] = {
    "vanilla": ("seen", "none"),
    "reconciled-critic": ("seen", "none"),
    "augmented-mlp": ("augmented", "none"),
    "augmented-rnn": ("window", "none"),
    "augmented-transformer": ("window", "none"),
    "prediction": ("augmented", "predictor"),
    "prediction-detached": ("augmented", "predictor"),
    "encoding": ("augmented", "encoder"),
    "encoding-detached": ("augmented", "encoder"),
    "symmetric": ("augmented", "none"),
    "rnn-baseline": ("window", "none"),
    "delay-aware": ("augmented-delay", "none"),
}

#: The algorithms: SAC's head outputs a mean and a log-std per action dimension,
#: TD3's and DDPG's the action before its tanh.
ALGOS = ("sac", "td3", "ddpg")
ACTIVATIONS = ("relu", "tanh")
STARTS = ("repeat-first", "zeros")

# Bounds that keep a network buildable on any machine (as the Rust side checks).
MAX_WIDTH = 1 << 16

Activation = Literal["relu", "tanh"]
StartPolicy = Literal["repeat-first", "zeros"]


@dataclass(frozen=True)
class PolicySpec:
    """A policy's typed spec (``delayrl.v1.InputSpec``).

    ``env`` is the environment the policy was trained on, as the run's ``[env]`` table
    (``{"id": …, "delay": {"kind": …, "max": …}, "action_delay": …, …}``), or ``None``
    when the source does not carry it.
    """

    method: str
    algo: str
    obs_dim: int
    action_dim: int
    history: int
    window: int
    hidden: tuple[int, ...]
    activation: Activation
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    start: StartPolicy
    max_delay: int
    exploration_noise: float
    env: Mapping[str, Any] | None = None

    @property
    def sequence(self) -> bool:
        """True for the sequence methods (a GRU or attention trunk over a window),
        which this package does not run (``policy.pt`` does)."""
        return METHODS[self.method][0] == "window"

    def check(self, where: str = "policy spec") -> None:
        """Raises :class:`DelayrlError` naming the first field that cannot be used."""

        def bad(field: str, problem: str) -> DelayrlError:
            return DelayrlError(f"{where}: {field}: {problem}")

        if self.method not in METHODS:
            raise bad("method", f"unknown method {self.method!r} (known: {', '.join(METHODS)})")
        if self.algo not in ALGOS:
            raise bad("algo", f"unknown algorithm {self.algo!r} (known: {', '.join(ALGOS)})")
        if self.activation not in ACTIVATIONS:
            raise bad("activation", f"unknown activation {self.activation!r}")
        if self.start not in STARTS:
            raise bad("start", f"unknown start policy {self.start!r}")
        for field in ("obs_dim", "action_dim"):
            v = getattr(self, field)
            if not _is_int(v) or not 1 <= v <= MAX_WIDTH:
                raise bad(field, f"{v!r} is not in 1..={MAX_WIDTH}")
        for field in ("history", "window", "max_delay"):
            v = getattr(self, field)
            if not _is_int(v) or v < 0 or (field != "max_delay" and v > MAX_WIDTH):
                raise bad(field, f"{v!r} is not a count in 0..={MAX_WIDTH}")
        if self.sequence != (self.window > 0):
            raise bad(
                "window",
                f"{self.method} needs a window only if it is a sequence method (got {self.window})",
            )
        if not self.hidden or any(not _is_int(h) or not 1 <= h <= MAX_WIDTH for h in self.hidden):
            raise bad("hidden", f"{list(self.hidden)}: one or more widths in 1..={MAX_WIDTH}")
        for field in ("action_low", "action_high"):
            b = getattr(self, field)
            if len(b) != self.action_dim or not all(_is_finite(v) for v in b):
                raise bad(field, f"{self.action_dim} finite bounds needed, got {list(b)}")
        if any(lo >= hi for lo, hi in zip(self.action_low, self.action_high, strict=True)):
            raise bad("action_high", "every upper bound must exceed its lower bound")
        if not (_is_finite(self.exploration_noise) and self.exploration_noise >= 0):
            raise bad("exploration_noise", f"{self.exploration_noise!r} is not a finite σ ≥ 0")


def spec_from_mapping(d: Mapping[str, Any], where: str) -> PolicySpec:
    """A spec from a JSON object holding the spec's fields (``policy.json``); every
    field's type is checked and named with ``where`` on failure."""

    def field(name: str) -> Any:
        if name not in d:
            raise DelayrlError(f"{where}: {name} is missing")
        return d[name]

    def integer(name: str) -> int:
        v = field(name)
        if not _is_int(v):
            raise DelayrlError(f"{where}: {name}: {v!r} is not an integer")
        return int(v)

    def text(name: str) -> str:
        v = field(name)
        if not isinstance(v, str):
            raise DelayrlError(f"{where}: {name}: {v!r} is not a string")
        return v

    def numbers(name: str, kind: type) -> tuple[Any, ...]:
        v = field(name)
        ok = _is_int if kind is int else _is_number
        if not isinstance(v, Sequence) or isinstance(v, str) or not all(ok(x) for x in v):
            raise DelayrlError(f"{where}: {name}: {v!r} is not a list of {kind.__name__}s")
        return tuple(kind(x) for x in v)

    noise = field("exploration_noise")
    if not _is_number(noise):
        raise DelayrlError(f"{where}: exploration_noise: {noise!r} is not a number")
    env = d.get("env")
    if env is not None and not isinstance(env, Mapping):
        raise DelayrlError(f"{where}: env: {env!r} is not an object")
    spec = PolicySpec(
        method=text("method"),
        algo=text("algo"),
        obs_dim=integer("obs_dim"),
        action_dim=integer("action_dim"),
        history=integer("history"),
        window=integer("window"),
        hidden=numbers("hidden", int),
        activation=text("activation"),  # type: ignore[arg-type]  # checked by PolicySpec
        action_low=numbers("action_low", float),
        action_high=numbers("action_high", float),
        start=text("start"),  # type: ignore[arg-type]  # checked by PolicySpec
        max_delay=integer("max_delay"),
        exploration_noise=float(noise),
        env=env,
    )
    spec.check(where)
    return spec


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_finite(v: object) -> bool:
    return _is_number(v) and math.isfinite(v)  # type: ignore[arg-type]
