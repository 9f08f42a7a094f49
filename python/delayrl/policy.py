"""A delayrl policy run with numpy alone: an exported one (``policy.json`` +
``policy.safetensors``, see ``docs/policy-export.md``) or a served snapshot.

:class:`Policy` runs the MLP methods (trunk ``"flat"``: ``vanilla``,
``reconciled-critic``, ``augmented-mlp``, ``prediction(-detached)``,
``encoding(-detached)``, ``symmetric``, ``delay-aware``) in ``float32``, as the Rust
side does, and keeps the last ``H`` actions itself: a caller gives it ``õ_t`` (the
newest observation held) and ``δ_t`` at each step. The sequence methods raise
:class:`~delayrl.errors.UnsupportedPolicyError`; ``policy.pt`` runs them.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import safetensors
from .errors import DelayrlError, UnsupportedPolicyError
from .snapshot import PolicySnapshot
from .spec import METHODS, PolicySpec, spec_from_mapping

#: The ``format`` of the ``policy.json`` this reader takes.
FORMAT = "delayrl.policy/1"
_F32_MAX = float(np.finfo(np.float32).max)


@dataclass(frozen=True)
class Slice:
    """One slice of the input row (``policy.json``'s ``input.layout``): ``obs``
    (identity), ``history`` (``normalise-action``) or ``delay`` (``divide`` by ``by``)."""

    name: str
    offset: int
    length: int
    transform: str
    by: float | None = None


@dataclass(frozen=True)
class Architecture:
    """The actor network of a flat (MLP) method, derived from its spec: the input
    layout, each MLP's layer names (input side first) with their widths, the auxiliary
    network and what the head outputs."""

    layout: tuple[Slice, ...]
    width: int
    aux: str
    mlps: Mapping[str, tuple[str, ...]]
    widths: Mapping[str, tuple[int, ...]]
    head_output: str

    @classmethod
    def of(cls, spec: PolicySpec) -> Architecture:
        """The architecture the Rust ``PolicyNet`` builds for ``spec``."""
        if spec.sequence:
            raise _sequence_error(spec.method, "a GRU or attention trunk")
        reads, aux = METHODS[spec.method]
        layout = [Slice("obs", 0, spec.obs_dim, "identity")]
        if reads in ("augmented", "augmented-delay"):
            layout.append(
                Slice("history", spec.obs_dim, spec.history * spec.action_dim, "normalise-action")
            )
        if reads == "augmented-delay":
            offset = layout[-1].offset + layout[-1].length
            layout.append(Slice("delay", offset, 1, "divide", float(max(spec.max_delay, 1))))
        width = sum(s.length for s in layout)
        hidden = spec.hidden
        out = 2 * spec.action_dim if spec.algo == "sac" else spec.action_dim
        widths: dict[str, tuple[int, ...]] = {}
        if aux == "predictor":
            widths["predictor"] = (width, *hidden, spec.obs_dim)
            head_in = spec.obs_dim
        elif aux == "encoder":
            latent = hidden[-1]
            widths["encoder"] = (width, *hidden, latent)
            widths["decoder"] = (latent, *hidden, spec.obs_dim)
            head_in = latent
        else:
            head_in = width
        widths["head"] = (head_in, *hidden, out)
        mlps = {
            net: tuple(f"actor/{net}/l{i}" for i in range(len(w) - 1)) for net, w in widths.items()
        }
        return cls(
            layout=tuple(layout),
            width=width,
            aux=aux,
            mlps=mlps,
            widths=widths,
            head_output="sac-mean-log-std" if spec.algo == "sac" else "tanh",
        )

    def tensor_shapes(self) -> dict[str, tuple[int, ...]]:
        """Every tensor of the network by name, with its shape."""
        shapes: dict[str, tuple[int, ...]] = {}
        for net, layers in self.mlps.items():
            w = self.widths[net]
            for i, layer in enumerate(layers):
                shapes[f"{layer}/weight"] = (w[i + 1], w[i])
                shapes[f"{layer}/bias"] = (w[i + 1],)
        return shapes


class Policy:
    """The deterministic (or sampled) actor of a delayrl policy, in ``float32``.

    Build one with :meth:`load` (an exported policy's folder) or :meth:`from_snapshot`;
    then per episode :meth:`reset` and per step :meth:`act`. ``run_id``,
    ``env_steps`` and ``version`` (a snapshot's; ``None`` for an exported policy) say
    where the weights come from.
    """

    def __init__(
        self,
        spec: PolicySpec,
        tensors: Mapping[str, np.ndarray],
        *,
        mid: np.ndarray | None = None,
        half: np.ndarray | None = None,
        run_id: str = "",
        env_steps: int = 0,
        version: int | None = None,
        where: str = "policy",
    ) -> None:
        """A policy of ``spec`` with these weights (checked: every tensor the network
        needs, no other, the right shapes, finite values). ``mid`` and ``half``
        (``float32``) scale actions to env units; by default they come from the
        spec's bounds, as the Rust side computes them."""
        spec.check(where)
        self.spec = spec
        self.arch = Architecture.of(spec)
        self.run_id = run_id
        self.env_steps = env_steps
        self.version = version
        low, high = np.asarray(spec.action_low), np.asarray(spec.action_high)
        self._mid = (((low + high) / 2) if mid is None else np.asarray(mid)).astype(np.float32)
        self._half = (((high - low) / 2) if half is None else np.asarray(half)).astype(np.float32)
        for name, v in (("mid", self._mid), ("half", self._half)):
            if v.shape != (spec.action_dim,) or not np.isfinite(v).all():
                raise ValueError(f"{name}: expected {spec.action_dim} finite numbers, got {v}")
        self._act_fn = np.tanh if spec.activation == "tanh" else _relu
        self._nets = _weights(self.arch, tensors, where)
        self._start: np.ndarray | None = None
        self._history = np.zeros((spec.history, spec.action_dim), dtype=np.float32)

    def __repr__(self) -> str:
        s = self.spec
        return f"Policy({s.method}/{s.algo}, obs {s.obs_dim}, action {s.action_dim})"

    @classmethod
    def from_snapshot(cls, snapshot: PolicySnapshot) -> Policy:
        """The policy of a served snapshot (:meth:`delayrl.Client.get_policy`)."""
        if not isinstance(snapshot, PolicySnapshot):
            raise ValueError(
                f"snapshot: expected a delayrl.PolicySnapshot, not {type(snapshot).__name__}"
            )
        return cls(
            snapshot.spec,
            snapshot.tensors,
            run_id=snapshot.run_id,
            env_steps=snapshot.env_steps,
            version=snapshot.version,
            where=f"policy snapshot (version {snapshot.version})",
        )

    @classmethod
    def load(cls, directory: str | os.PathLike[str]) -> Policy:
        """An exported policy: ``policy.json`` and ``policy.safetensors`` in
        ``directory`` (``delayrl-learner export``), read and checked against each other."""
        folder = Path(directory)
        if not folder.is_dir():
            raise ValueError(f"directory: {os.fspath(directory)!r} is not a folder")
        meta_path = folder / "policy.json"
        where = os.fspath(meta_path)
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except OSError as e:
            raise DelayrlError(f"{where}: cannot read: {e.strerror}") from None
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise DelayrlError(f"{where}: not UTF-8 JSON ({e})") from None
        if not isinstance(meta, dict):
            raise DelayrlError(f"{where}: not a JSON object")
        if meta.get("format") != FORMAT:
            raise DelayrlError(f"{where}: format {meta.get('format')!r} is not {FORMAT!r}")
        network = _object(meta, "network", where)
        trunk = network.get("trunk")
        method = str(meta.get("method"))
        if trunk in ("gru", "attention") or METHODS.get(method, ("",))[0] == "window":
            raise _sequence_error(method, f"trunk {trunk!r}")
        if trunk != "flat":
            raise DelayrlError(
                f"{where}: network.trunk: {trunk!r} is not 'flat', 'gru' or 'attention'"
            )
        spec = spec_from_mapping(meta, where)
        arch = Architecture.of(spec)
        _check_declared(meta, arch, spec, where)
        action = _object(meta, "action", where)
        mid = _vector(action, "mid", spec.action_dim, f"{where}: action")
        half = _vector(action, "half", spec.action_dim, f"{where}: action")
        if not (half > 0).all():
            raise DelayrlError(
                f"{where}: action.half: every half-range must be > 0, got {half.tolist()}"
            )
        # An export names the run by its directory (`run`); a snapshot by its id.
        run_id, env_steps = meta.get("run", ""), meta.get("env_steps", 0)
        if not isinstance(run_id, str):
            raise DelayrlError(f"{where}: run: {run_id!r} is not a string")
        if isinstance(env_steps, bool) or not isinstance(env_steps, int) or env_steps < 0:
            raise DelayrlError(f"{where}: env_steps: {env_steps!r} is not a count")
        tensors = safetensors.load_file(folder / "policy.safetensors")
        return cls(
            spec,
            tensors,
            mid=mid,
            half=half,
            run_id=run_id,
            env_steps=env_steps,
            where=os.fspath(folder / "policy.safetensors"),
        )

    def reset(self, first_obs: Any = None) -> None:
        """Starts an episode: no actions taken yet (the history holds zero actions in
        env units), and ``first_obs`` (``s_0``) is the start view under the
        ``repeat-first`` start policy (zeros under ``zeros``, or without it)."""
        if first_obs is not None and self.spec.start == "repeat-first":
            self._start = _obs_vector("first_obs", first_obs, self.spec.obs_dim)
        else:
            if first_obs is not None:
                _obs_vector("first_obs", first_obs, self.spec.obs_dim)
            self._start = np.zeros(self.spec.obs_dim, dtype=np.float32)
        self._history[:] = 0.0

    def input_row(self, obs: Any = None, delay: int | None = None) -> np.ndarray:
        """The ``float32`` row the network reads now for ``õ_t = obs`` (``None``: no
        packet yet, the start view) and ``δ_t = delay`` (read by ``delay-aware``
        only), in the layout's order: ``õ_t``, the normalised history, ``δ_t / by``."""
        if self._start is None:
            raise DelayrlError("Policy: call reset() to start an episode before acting")
        seen = self._start if obs is None else _obs_vector("obs", obs, self.spec.obs_dim)
        if delay is not None:
            self._delay(delay)
        row = np.empty(self.arch.width, dtype=np.float32)
        for s in self.arch.layout:
            part = row[s.offset : s.offset + s.length]
            if s.name == "obs":
                part[:] = seen
            elif s.name == "history":
                part[:] = ((self._history - self._mid) / self._half).ravel()
            else:
                part[0] = np.float32(self._delay(delay)) / np.float32(s.by)
        return row

    def act(
        self,
        obs: Any,
        delay: int | None = None,
        *,
        deterministic: bool = True,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """The action (env units, ``float64``) for ``õ_t = obs`` (``None``: no packet
        yet) and ``δ_t = delay``; it joins the history. Sampled actions
        (``deterministic=False``) draw ``float32`` standard normals from ``rng``: SAC's
        squashed Gaussian, TD3's and DDPG's ``tanh`` plus ``exploration_noise``, clipped."""
        if not isinstance(deterministic, bool):
            raise ValueError(f"deterministic: expected True or False, not {deterministic!r}")
        if not deterministic and not isinstance(rng, np.random.Generator):
            raise ValueError("rng: sampled actions need a numpy.random.Generator")
        x = self.input_row(obs, delay)
        out = self._forward(x)
        n = self.spec.action_dim
        if self.arch.head_output == "sac-mean-log-std":
            mean = out[:n]
            if deterministic:
                a = np.tanh(mean)
            else:
                log_std = np.clip(out[n:], np.float32(-20.0), np.float32(2.0))
                eps = rng.standard_normal(n, dtype=np.float32)  # type: ignore[union-attr]
                a = np.tanh(mean + np.exp(log_std) * eps)
        else:
            a = np.tanh(out)
            if not deterministic:
                eps = rng.standard_normal(n, dtype=np.float32)  # type: ignore[union-attr]
                sigma = np.float32(self.spec.exploration_noise)
                a = np.clip(a + eps * sigma, np.float32(-1.0), np.float32(1.0))
        action: np.ndarray = (self._mid + self._half * a).astype(np.float32)
        if self.spec.history:
            self._history[:-1] = self._history[1:]
            self._history[-1] = action
        return action.astype(np.float64)

    def record(self, action: Any) -> None:
        """Adds an action chosen elsewhere (e.g. a uniform warm-up action) to the
        history, as if :meth:`act` had returned it."""
        a = _obs_vector("action", action, self.spec.action_dim)
        if self.spec.history:
            self._history[:-1] = self._history[1:]
            self._history[-1] = a

    def take_history(self, other: Policy) -> None:
        """Goes on with ``other``'s episode: its start view and action history (a
        newer snapshot of the same policy swapped in mid-episode)."""
        if other.spec.history != self.spec.history or other.spec.action_dim != self.spec.action_dim:
            raise ValueError("other: a policy with another history or action width")
        self._start = None if other._start is None else other._start.copy()
        self._history[:] = other._history

    def _forward(self, x: np.ndarray) -> np.ndarray:
        if self.arch.aux == "predictor":
            x = self._mlp("predictor", x)
        elif self.arch.aux == "encoder":
            x = _relu(self._mlp("encoder", x))
        return self._mlp("head", x)

    def _mlp(self, net: str, x: np.ndarray) -> np.ndarray:
        layers = self._nets[net]
        for i, (w, b) in enumerate(layers):
            x = w @ x + b
            if i < len(layers) - 1:
                x = self._act_fn(x)
        return x

    def _delay(self, delay: int | None) -> int:
        if delay is None:
            raise ValueError(
                f"delay: {self.spec.method} reads δ_t; give the delay of the observation"
            )
        if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)):
            raise ValueError(f"delay: expected an integer, not {delay!r}")
        if not 0 <= delay <= self.spec.max_delay:
            raise ValueError(
                f"delay: {delay} is not in 0..={self.spec.max_delay} (the policy's max_delay)"
            )
        return int(delay)


def _relu(x: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.maximum(x, np.float32(0.0))
    return out


def _sequence_error(method: str, what: str) -> UnsupportedPolicyError:
    return UnsupportedPolicyError(
        f"{method} is a sequence method ({what}); delayrl.Policy runs the MLP methods only: "
        "run the exported policy.pt (TorchScript, torch.jit.load) instead"
    )


def _weights(
    arch: Architecture, tensors: Mapping[str, np.ndarray], where: str
) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """Each MLP's ``(weight, bias)`` layers as ``float32``, after checking that the
    tensors are exactly the network's, shaped as it needs, with finite values."""
    shapes = arch.tensor_shapes()
    missing = sorted(set(shapes) - set(tensors))
    extra = sorted(set(tensors) - set(shapes))
    if missing or extra:
        parts = ([f"missing {missing}"] if missing else []) + (
            [f"unexpected {extra}"] if extra else []
        )
        raise DelayrlError(f"{where}: the tensors do not fit the network: {'; '.join(parts)}")
    for name, shape in shapes.items():
        t = tensors[name]
        if not isinstance(t, np.ndarray) or t.dtype not in (np.float32, np.float64):
            raise DelayrlError(f"{where}: tensor {name!r}: expected a float32 or float64 array")
        if t.shape != shape:
            raise DelayrlError(
                f"{where}: tensor {name!r}: shape {list(t.shape)}, the network needs {list(shape)}"
            )
        if not np.isfinite(t).all():
            raise DelayrlError(f"{where}: tensor {name!r}: holds a value that is not finite")
    f32 = {name: np.ascontiguousarray(tensors[name], dtype=np.float32) for name in shapes}
    return {
        net: [(f32[f"{layer}/weight"], f32[f"{layer}/bias"]) for layer in layers]
        for net, layers in arch.mlps.items()
    }


def _object(d: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    v = d.get(key)
    if not isinstance(v, Mapping):
        raise DelayrlError(f"{where}: {key}: expected an object, got {v!r}")
    return v


def _vector(d: Mapping[str, Any], key: str, n: int, where: str) -> np.ndarray:
    v = d.get(key)
    if not (
        isinstance(v, list)
        and len(v) == n
        and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v
        )
    ):
        raise DelayrlError(f"{where}: {key}: expected {n} finite numbers, got {v!r}")
    return np.asarray(v, dtype=np.float32)


def _check_declared(
    meta: Mapping[str, Any], arch: Architecture, spec: PolicySpec, where: str
) -> None:
    """``policy.json``'s ``input`` and ``network`` must describe the network its spec
    fields build (the file is read, not trusted)."""
    network = _object(meta, "network", where)
    if network.get("aux") != arch.aux:
        raise DelayrlError(
            f"{where}: network.aux: {network.get('aux')!r}, but {spec.method} has {arch.aux!r}"
        )
    if network.get("head_output") != arch.head_output:
        raise DelayrlError(
            f"{where}: network.head_output: {network.get('head_output')!r}, "
            f"but {spec.algo} has {arch.head_output!r}"
        )
    mlps = _object(network, "mlps", where)
    for net, layers in arch.mlps.items():
        declared = mlps.get(net)
        # The decoder is trained, never read by acting: the file may leave it out.
        if declared is None and net == "decoder":
            continue
        if not isinstance(declared, list) or tuple(declared) != layers:
            raise DelayrlError(
                f"{where}: network.mlps.{net}: {declared!r}, expected {list(layers)}"
            )
    unknown = sorted(set(mlps) - set(arch.mlps))
    if unknown:
        raise DelayrlError(f"{where}: network.mlps: unknown networks {unknown} for {spec.method}")
    inputs = _object(meta, "input", where)
    if inputs.get("width") != arch.width:
        raise DelayrlError(
            f"{where}: input.width: {inputs.get('width')!r}, "
            f"but the spec's inputs are {arch.width} wide"
        )
    layout = inputs.get("layout")
    if not isinstance(layout, list) or len(layout) != len(arch.layout):
        raise DelayrlError(
            f"{where}: input.layout: expected {len(arch.layout)} slices "
            f"({', '.join(s.name for s in arch.layout)}), got {layout!r}"
        )
    declared_slices = sorted(
        layout, key=lambda s: s.get("offset", -1) if isinstance(s, dict) else -1
    )
    for i, (got, want) in enumerate(zip(declared_slices, arch.layout, strict=True)):
        expected: dict[str, Any] = {
            "name": want.name,
            "offset": want.offset,
            "length": want.length,
            "transform": want.transform,
        }
        if want.by is not None:
            expected["by"] = want.by
        # A slice of more than one dimension may say its shape: the history's is [H, A].
        if isinstance(got, dict) and "shape" in got and want.name == "history":
            expected["shape"] = [spec.history, spec.action_dim]
        if not isinstance(got, dict) or got != expected:
            raise DelayrlError(
                f"{where}: input.layout (slice {i} by offset): {got!r}, expected {expected!r}"
            )


def _obs_vector(name: str, values: Any, n: int) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a vector of {n} numbers, not {values!r}") from None
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
    bad = np.flatnonzero(~(np.abs(a) <= _F32_MAX))
    if bad.size:
        raise ValueError(f"{name}[{int(bad[0])}] = {float(a[int(bad[0])])!r} is not a finite f32")
    return a.astype(np.float32)
