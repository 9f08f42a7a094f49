"""Gymnasium wrappers with delayrl's delay model, step for step the Rust model's.

:class:`DelayedObservation` is ``common::delay::Delayed`` for any Gymnasium env with a
``Box`` observation space: every observation becomes a :class:`~delayrl.Packet` and
reaches the agent late, as a :class:`DelayProcess` says. :class:`ActionDelay`,
:class:`NoisyAction`, :class:`StickyAction` and :class:`ObsNoise` are
``common::env::wrappers``. :func:`make` stacks them as ``common::spec::EnvSpec::build``
does, innermost first::

    gymnasium.make(id) (TimeLimit) → ObsNoise → StickyAction → NoisyAction
        → ActionDelay → DelayedObservation

so the observation noise is inside the delay (packets carry noisy states) and the
action wrappers act on the action on its way to the simulator: delayed, then
perturbed, then possibly replaced by the previously applied one.

Seeds. Every wrapper takes the *stack's* wrapper seed (``delayrl-env rollout
--wrapper-seed N``, ``EnvSpec::build(N)``) and derives its own stream from it as the
Rust stack does (``common::seed::derive(N, Stream::Wrapper(w))``: obs noise 1, sticky
action 2, noisy action 3, the delay process 4), so ``DelayedObservation(env, ...,
seed=N)`` draws the delays that a Rust stack with that wrapper and ``--wrapper-seed
N`` draws. ``seed=None`` draws a seed from the operating system. ``reset(seed=...)``
seeds the inner env only, as ``Delayed::reset(Some(seed))`` does: the wrapper streams
run on across episodes. The wrappers record their arguments
(``gymnasium.utils.RecordConstructorArgs``), so ``gymnasium.make(env.spec)`` rebuilds
a stack, seeds included.

What is reproduced exactly. With the same start state, wrapper seed and actions, the
delays, the observations ``õ_t``, the packets and the episode ends are those of the
Rust stack draw for draw, and so are the actions :class:`ActionDelay`,
:class:`StickyAction` and :class:`NoisyAction` apply and the noise :class:`ObsNoise`
adds: all of them use ports of the very generators the Rust wrappers use
(``delayrl._rng``: rand_pcg's ``Pcg64``, rand's ``random_range``/``random_bool``,
rand_distr's ``StandardNormal`` ziggurat). For delayrl's MuJoCo tasks the physics is
the same ``libmujoco`` as Gymnasium's, so whole rollouts agree bit for bit with
``delayrl-env rollout``, with two caveats:

- the start state: delayrl's tasks draw their reset noise from rand's PCG64 and
  Gymnasium's from NumPy's, so the same env seed starts them in different states;
  ``delayrl-env rollout --init-state`` with the ``qpos``/``qvel`` of Gymnasium's
  ``reset(seed=...)`` lines them up (``tests/test_gym_parity.py`` does);
- out-of-range actions: delayrl's tasks clip every action to the actuators' control
  range before applying it and charge the control cost on the clipped action, while
  Gymnasium's charge it on the action as given. Actions inside the action space (a
  squashed policy's) are unaffected; :class:`NoisyAction`, whose noise routinely
  leaves the range, clips for that reason (see there).
"""

from __future__ import annotations

import math
import numbers
import re
import secrets
import time
from collections import deque
from collections.abc import Sequence
from typing import Any, Literal, SupportsFloat, cast

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.utils import RecordConstructorArgs
from numpy.typing import NDArray

from ._rng import Pcg64, check_u64, derive_wrapper_seed
from .types import Packet

__all__ = [
    "MAX_DELAY",
    "ActionDelay",
    "DelayKind",
    "DelayProcess",
    "DelayedObservation",
    "NoisyAction",
    "ObsNoise",
    "StartPolicy",
    "StickyAction",
    "make",
]

DelayKind = Literal["fixed", "unfixed"]
"""``fixed``: ``δ_t = T``; ``unfixed``: a clipped ±1 random walk on ``[0, T]`` from ``T``."""

StartPolicy = Literal["repeat-first", "zeros"]
"""What the agent sees before the first packet arrives: ``s_0``, or a zero vector."""

MAX_DELAY = 1000
"""The largest ``T`` or ``T_a`` :func:`make` accepts (``common::spec::MAX_DELAY``)."""

# The wrapper streams of `common::seed::Stream::Wrapper`.
_OBS_NOISE_STREAM = 1
_STICKY_STREAM = 2
_NOISY_STREAM = 3
_DELAY_STREAM = 4

_KINDS: tuple[DelayKind, ...] = ("fixed", "unfixed")
_STARTS: tuple[StartPolicy, ...] = ("repeat-first", "zeros")

Obs = NDArray[Any]
Act = NDArray[Any]
Info = dict[str, Any]
StepResult = tuple[Obs, SupportsFloat, bool, bool, Info]


def _stack_seed(seed: int | None) -> int:
    """The stack's wrapper seed: ``seed`` checked as a ``u64``, or a fresh one."""
    return secrets.randbits(64) if seed is None else check_u64(seed, "seed")


def _stream(seed: int | None, wrapper: int) -> Pcg64:
    """The generator of wrapper stream ``wrapper`` of a stack seeded ``seed``."""
    return Pcg64.seed_from_u64(derive_wrapper_seed(_stack_seed(seed), wrapper))


def _box(space: gymnasium.Space[Any], what: str, wrapper: str) -> spaces.Box:
    """``space`` if it is a ``Box``; a ``TypeError`` saying which ``wrapper`` needs one."""
    if not isinstance(space, spaces.Box):
        raise TypeError(f"{wrapper} needs a Box {what} space, the env has {space}")
    return space


def _nonnegative(value: float, name: str) -> float:
    """``value`` as a ``float`` if it is finite and ≥ 0; a ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} must be a finite number ≥ 0, got {value!r}")
    return float(value)


def _probability(value: float, name: str) -> float:
    """``value`` as a ``float`` if it is in [0, 1]; a ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number, got {value!r}")
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} is a probability, must be in [0, 1], got {value!r}")
    return float(value)


def _steps(value: int, name: str, limit: int | None = None) -> int:
    """``value`` as an ``int`` if it is an integer in ``[0, limit]`` (no bound when
    ``limit`` is ``None``); a ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer number of steps, got {value!r}")
    if value < 0 or (limit is not None and value > limit):
        bound = f"between 0 and {limit}" if limit is not None else "≥ 0"
        raise ValueError(f"{name} must be {bound} steps, got {value}")
    return int(value)


def _checked_action(space: spaces.Box, action: Any) -> NDArray[np.float64]:
    """``action`` as a fresh ``float64`` array, refused (``ValueError``) when its shape
    is not the space's or a value is not finite: the checks the Rust wrappers make
    before transforming an action, so a bad action never reaches a queue or a
    stream."""
    try:
        values = np.array(action, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"the action {action!r} is not an array of numbers") from e
    if values.shape != space.shape:
        raise ValueError(f"the action has shape {values.shape}, the env takes {space.shape}")
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        index = int(bad[0])
        raise ValueError(f"action value {index} is {values.flat[index]}; actions must be finite")
    return values


def _action_bounds(
    env: gymnasium.Env[Obs, Act], space: spaces.Box
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``space``'s bounds in ``float64``, with one refinement: a Gymnasium MuJoCo env
    holds its actuators' control range in its ``Box`` rounded to ``float32`` (±0.4
    becomes ±0.4000000059604645), while delayrl's tasks scale and clip by the model's
    ``float64`` range, so where the ``Box`` is exactly that range rounded, the range
    itself is returned."""
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    model = getattr(env.unwrapped, "model", None)
    ctrlrange = getattr(model, "actuator_ctrlrange", None)
    if ctrlrange is None:
        return low, high
    ctrl = np.array(ctrlrange, dtype=np.float64)
    if ctrl.shape != (*space.shape, 2):
        return low, high
    rounded = ctrl.astype(space.dtype)
    if np.array_equal(rounded[:, 0], space.low) and np.array_equal(rounded[:, 1], space.high):
        return ctrl[:, 0].copy(), ctrl[:, 1].copy()
    return low, high


class DelayProcess:
    """The delay process of one env (``common::delay::DelayProcess``).

    ``fixed``: ``δ_t = T`` for every ``t``. ``unfixed``: ``δ_0 = T``, then
    ``δ_t = clip(δ_{t−1} + u, 0, T)`` with ``u`` uniform on {−1, 0, +1}, drawn as
    rand's ``random_range(-1..=1)`` from a ``Pcg64`` seeded with ``seed`` (the
    stream's own seed, already derived); nothing is drawn when ``T = 0``.
    """

    def __init__(self, kind: DelayKind, max: int, seed: int) -> None:
        """A process of ``kind`` bounded by ``max`` (``T``) drawing from ``seed``."""
        if kind not in _KINDS:
            raise ValueError(f"kind must be 'fixed' or 'unfixed', got {kind!r}")
        self._kind: DelayKind = kind
        self._max = _steps(max, "max")
        self._current = self._max
        self._rng = Pcg64.seed_from_u64(check_u64(seed, "seed"))

    @property
    def kind(self) -> DelayKind:
        """The delay model."""
        return self._kind

    @property
    def max(self) -> int:
        """``T``."""
        return self._max

    def start(self) -> int:
        """Starts an episode: ``δ_0 = T`` for both kinds."""
        self._current = self._max
        return self._current

    def advance(self) -> int:
        """The delay of the next step."""
        if self._kind == "unfixed" and self._max > 0:
            change = self._rng.random_range_i64(-1, 1)
            self._current = min(max(self._current + change, 0), self._max)
        return self._current


class DelayedObservation(gymnasium.Wrapper[Obs, Act, Obs, Act], RecordConstructorArgs):
    """Delivers every observation of ``env`` late, as ``common::delay::Delayed`` does.

    Each state ``s_t`` the env produces becomes a :class:`~delayrl.Packet`
    ``(origin_step=t, obs=s_t as float64, reward=r_t, sensed_at_ns)``, where ``r_t``
    is the reward of the step that led to it (0 for ``s_0``) and ``sensed_at_ns`` is
    ``time.monotonic_ns()`` (``CLOCK_MONOTONIC``) when it was produced. At step ``t``
    the agent holds every packet with ``origin_step ≤ t − δ_t`` and sees the newest
    one's obs, ``õ_t``; before the first arrives it sees the start policy's
    (``repeat-first``: ``s_0``; ``zeros``: a zero vector). When the episode ends
    (terminated or truncated), every packet still in flight is delivered with the
    final step, so nothing sensed is lost, while that step's ``õ`` and ``δ`` stay
    what the delay process says.

    ``reset`` and ``step`` return ``õ_t`` (in the env's observation dtype) as the
    observation and add to the env's info ``info["delay"]`` (``δ_t``, an ``int``) and
    ``info["packets"]`` (the packets arriving at this step, in ``origin_step``
    order), replacing keys of those names. The reward ``step`` returns is the env's
    for this step, undelayed (as ``delayrl-env rollout`` prints it); the agent's
    delayed view of it is the packets' ``reward``. Stepping a finished episode raises
    :class:`gymnasium.error.ResetNeeded` until ``reset``.

    Worked example, ``kind="fixed", max=2, start="repeat-first"``: ``õ`` is ``s_0``
    at t = 0, 1 and 2 (packet 0 arrives at 2), ``s_1`` at 3 (packet 1 arrives); if
    step 4 terminates, packets 2, 3, 4 arrive with it and ``õ_4 = s_2``.
    """

    def __init__(
        self,
        env: gymnasium.Env[Obs, Act],
        kind: DelayKind = "fixed",
        max: int = 0,
        start: StartPolicy = "repeat-first",
        seed: int | None = None,
    ) -> None:
        """Wraps ``env`` with a ``kind`` delay bounded by ``max`` (``T ≥ 0``), the
        ``start`` policy, and the delay stream of wrapper seed ``seed``."""
        RecordConstructorArgs.__init__(self, kind=kind, max=max, start=start, seed=seed)
        gymnasium.Wrapper.__init__(self, env)
        self._space = _box(env.observation_space, "observation", "DelayedObservation")
        if start not in _STARTS:
            raise ValueError(f"start must be 'repeat-first' or 'zeros', got {start!r}")
        self._process = DelayProcess(
            kind, max, derive_wrapper_seed(_stack_seed(seed), _DELAY_STREAM)
        )
        self._start: StartPolicy = start
        self._t = 0
        self._in_flight: deque[Packet] = deque()
        self._newest: NDArray[np.float64] | None = None
        self._start_obs: NDArray[np.float64] = np.zeros(self._space.shape)
        self._ready = False

    @property
    def delay_kind(self) -> DelayKind:
        """The delay model."""
        return self._process.kind

    @property
    def max_delay(self) -> int:
        """``T``."""
        return self._process.max

    @property
    def start_policy(self) -> StartPolicy:
        """What the agent sees before the first packet arrives."""
        return self._start

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Obs, Info]:
        """Starts an episode: ``õ_0`` (the start policy's unless ``T = 0``), ``δ_0 = T``."""
        obs, info = self.env.reset(seed=seed, options=options)
        true_obs = np.array(obs, dtype=np.float64)
        self._t = 0
        self._in_flight.clear()
        self._newest = None
        self._start_obs = (
            true_obs.copy() if self._start == "repeat-first" else np.zeros_like(true_obs)
        )
        self._ready = True
        delay = self._process.start()
        self._sense(0, true_obs, 0.0)
        packets = self._deliver(delay, flush=False)
        return self._view(), self._info(info, delay, packets)

    def step(self, action: Act) -> StepResult:
        """Steps the env with ``action``: ``(õ_t, r_t, terminated, truncated, info)``."""
        if not self._ready:
            raise ResetNeeded(
                "DelayedObservation: the episode is over, or never started; call reset()"
            )
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        done = bool(terminated or truncated)
        self._sense(self._t, np.array(obs, dtype=np.float64), float(reward))
        delay = self._process.advance()
        packets = self._deliver(delay, flush=done)
        self._ready = not done
        return self._view(), reward, terminated, truncated, self._info(info, delay, packets)

    def flush(self) -> list[Packet]:
        """Hands over every packet still in flight, for a caller that stops stepping
        before the episode ends (``Delayed::flush``; ``delayrl-env rollout`` does it
        on the last step it was asked for). ``õ`` and ``δ`` are unchanged; the
        episode cannot be stepped afterwards: it needs a reset."""
        self._ready = False
        packets = list(self._in_flight)
        self._in_flight.clear()
        return packets

    def _sense(self, origin_step: int, obs: NDArray[np.float64], reward: float) -> None:
        self._in_flight.append(Packet(origin_step, obs, reward, time.monotonic_ns()))

    def _deliver(self, delay: int, flush: bool) -> list[Packet]:
        """Delivers every in-flight packet with ``origin_step ≤ t − delay`` (all of them
        when ``flush``); only those within the delay become the newest held one."""
        horizon = self._t - delay
        packets: list[Packet] = []
        while self._in_flight:
            due = self._in_flight[0].origin_step <= horizon
            if not (due or flush):
                break
            packet = self._in_flight.popleft()
            if due:
                self._newest = packet.obs.copy()
            packets.append(packet)
        return packets

    def _view(self) -> Obs:
        held = self._start_obs if self._newest is None else self._newest
        return held.astype(self._space.dtype)

    @staticmethod
    def _info(info: Info, delay: int, packets: list[Packet]) -> Info:
        return {**info, "delay": delay, "packets": packets}


class ActionDelay(gymnasium.Wrapper[Obs, Act, Obs, Act], RecordConstructorArgs):
    """The env applies the action issued ``steps`` steps ago; ``default_action``
    before that (``common::env::wrappers::ActionDelay``).

    The queue is refilled with ``steps`` default actions at every reset (after the
    env's reset). An action is checked (shape, finiteness) before it is queued; if
    the env refuses the applied one, it goes back to the front of the queue and the
    new one is not queued. ``default_action`` defaults to zeros.
    """

    def __init__(
        self,
        env: gymnasium.Env[Obs, Act],
        steps: int,
        default_action: Sequence[float] | NDArray[Any] | None = None,
    ) -> None:
        """Wraps ``env`` with an action delay of ``steps ≥ 0``."""
        RecordConstructorArgs.__init__(self, steps=steps, default_action=default_action)
        gymnasium.Wrapper.__init__(self, env)
        self._space = _box(env.action_space, "action", "ActionDelay")
        self._delay = _steps(steps, "steps")
        if default_action is None:
            self._default = np.zeros(self._space.shape)
        else:
            try:
                self._default = _checked_action(self._space, default_action)
            except ValueError as e:
                raise ValueError(f"default_action: {e}") from None
        self._queue: deque[NDArray[np.float64]] = deque()
        self._refill()

    def _refill(self) -> None:
        self._queue.clear()
        self._queue.extend(self._default.copy() for _ in range(self._delay))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Obs, Info]:
        """Resets the env, then refills the queue with default actions."""
        out = self.env.reset(seed=seed, options=options)
        self._refill()
        return out

    def step(self, action: Act) -> StepResult:
        """Applies the oldest queued action and queues ``action``."""
        if self._delay == 0:
            return self.env.step(action)
        issued = _checked_action(self._space, action)
        applied = self._queue.popleft()
        try:
            out = self.env.step(cast(Act, applied))
        except BaseException:
            self._queue.appendleft(applied)
            raise
        self._queue.append(issued)
        return out


class NoisyAction(gymnasium.ActionWrapper[Obs, Act, Act], RecordConstructorArgs):
    """Adds ``σ · half_range · N(0, 1)`` to each action dimension
    (``common::env::wrappers::NoisyAction``), then clips to the bounds.

    The bounds are the action space's (for Gymnasium's MuJoCo envs, the model's
    ``float64`` control range, which delayrl's tasks use; their ``Box`` holds it
    rounded to ``float32``), and ``σ`` is relative to each dimension's half-range
    ``(high − low) / 2``. The draws
    are rand_distr's ``StandardNormal`` from the stack's noisy-action stream, one per
    dimension per step in order, so the perturbed actions are the Rust wrapper's bit
    for bit. The clip stands for delayrl's tasks, which clip every action to the
    control range before applying it and charging the control cost; Gymnasium's
    MuJoCo tasks do not, so without it the rewards would differ whenever the noise
    leaves the range. The action is checked (shape, finiteness) before any draw.
    """

    def __init__(self, env: gymnasium.Env[Obs, Act], sigma: float, seed: int | None = None) -> None:
        """Wraps ``env`` (a bounded ``Box`` action space) with noise ``sigma ≥ 0``."""
        RecordConstructorArgs.__init__(self, sigma=sigma, seed=seed)
        gymnasium.ActionWrapper.__init__(self, env)
        self._space = _box(env.action_space, "action", "NoisyAction")
        self._low, self._high = _action_bounds(env, self._space)
        if not (np.all(np.isfinite(self._low)) and np.all(np.isfinite(self._high))):
            raise ValueError("NoisyAction needs a bounded action space")
        self._sigma = _nonnegative(sigma, "sigma")
        self._half_range = [float(h) for h in ((self._high - self._low) / 2.0).flat]
        self._rng = _stream(seed, _NOISY_STREAM)

    def action(self, action: Act) -> Act:
        """The perturbed, clipped action."""
        values = _checked_action(self._space, action)
        flat = values.reshape(-1)
        for i, half in enumerate(self._half_range):
            flat[i] = float(flat[i]) + self._sigma * half * self._rng.standard_normal()
        return np.clip(values, self._low, self._high)


class StickyAction(gymnasium.Wrapper[Obs, Act, Obs, Act], RecordConstructorArgs):
    """With probability ``p``, applies the previously applied action instead of the
    new one (``common::env::wrappers::StickyAction``).

    One ``random_bool(p)`` is drawn every step, sticky or not (none when ``p = 1``,
    as rand's ``Bernoulli`` draws nothing then); the first step of an episode has no
    previous action and applies the new one. The action is checked (shape,
    finiteness) before the draw.
    """

    def __init__(self, env: gymnasium.Env[Obs, Act], p: float, seed: int | None = None) -> None:
        """Wraps ``env`` with stickiness ``p`` in [0, 1]."""
        RecordConstructorArgs.__init__(self, p=p, seed=seed)
        gymnasium.Wrapper.__init__(self, env)
        self._space = _box(env.action_space, "action", "StickyAction")
        self._p = _probability(p, "p")
        self._rng = _stream(seed, _STICKY_STREAM)
        self._previous: NDArray[np.float64] | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Obs, Info]:
        """Forgets the previous action, then resets the env."""
        self._previous = None
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Act) -> StepResult:
        """Applies ``action``, or with probability ``p`` the previous applied one."""
        issued = _checked_action(self._space, action)
        stick = self._rng.random_bool(self._p)
        if stick and self._previous is not None:
            applied = self._previous
        else:
            applied = self._previous = issued
        return self.env.step(cast(Act, applied.copy()))


class ObsNoise(gymnasium.ObservationWrapper[Obs, Act, Obs], RecordConstructorArgs):
    """Adds ``N(0, σ²)`` to every observation, at reset and at every step
    (``common::env::wrappers::ObsNoise``).

    One rand_distr ``StandardNormal`` draw per value, in order, from the stack's
    obs-noise stream: the noise is the Rust wrapper's bit for bit. The sum is
    computed in ``float64`` and returned in the observation space's dtype.
    """

    def __init__(self, env: gymnasium.Env[Obs, Act], sigma: float, seed: int | None = None) -> None:
        """Wraps ``env`` (a ``Box`` observation space) with noise ``sigma ≥ 0``."""
        RecordConstructorArgs.__init__(self, sigma=sigma, seed=seed)
        gymnasium.ObservationWrapper.__init__(self, env)
        self._space = _box(env.observation_space, "observation", "ObsNoise")
        self._sigma = _nonnegative(sigma, "sigma")
        self._rng = _stream(seed, _OBS_NOISE_STREAM)

    def observation(self, observation: Obs) -> Obs:
        """The perturbed observation."""
        values = np.array(observation, dtype=np.float64)
        flat = values.reshape(-1)
        for i in range(flat.size):
            flat[i] = float(flat[i]) + self._sigma * self._rng.standard_normal()
        return values.astype(self._space.dtype)


_DELAY_FORM = re.compile(r"(fixed|unfixed):\s*([+-]?[0-9]+)\s*", re.ASCII)


def _parse_delay(delay: str) -> tuple[DelayKind, int]:
    """``fixed:T`` or ``unfixed:T`` (as ``DelaySpec::from_str``), ``0 ≤ T ≤ MAX_DELAY``."""
    match = _DELAY_FORM.fullmatch(delay) if isinstance(delay, str) else None
    if match is None:
        raise ValueError(f"delay: {delay!r} is not 'fixed:T' or 'unfixed:T'")
    kind = cast(DelayKind, match.group(1))
    return kind, _steps(int(match.group(2)), "delay's T", MAX_DELAY)


def make(
    env_id: str,
    delay: str = "fixed:0",
    action_delay: int = 0,
    start: StartPolicy = "repeat-first",
    obs_noise: float = 0.0,
    noisy_action: float = 0.0,
    sticky_action: float = 0.0,
    wrapper_seed: int = 0,
    default_action: Sequence[float] | NDArray[Any] | None = None,
    **make_kwargs: Any,
) -> DelayedObservation:
    """``gymnasium.make(env_id, **make_kwargs)`` in delayrl's stack, as
    ``EnvSpec::build(wrapper_seed)`` builds it for the same settings (and
    ``delayrl-env rollout --delay ... --wrapper-seed ...`` runs it).

    ``delay`` is ``fixed:T`` or ``unfixed:T``; ``action_delay`` is ``T_a``;
    ``obs_noise`` is σ of the observation noise, ``noisy_action`` σ of the action
    noise relative to the half-range, ``sticky_action`` the probability of repeating
    the previous action; ``default_action`` is what :class:`ActionDelay` applies
    before ``T_a`` actions exist (zeros by default). Wrappers whose parameter is 0
    are not stacked. Bad values raise ``ValueError`` naming the argument.
    """
    kind, max_delay = _parse_delay(delay)
    steps = _steps(action_delay, "action_delay", MAX_DELAY)
    if start not in _STARTS:
        raise ValueError(f"start must be 'repeat-first' or 'zeros', got {start!r}")
    obs_sigma = _nonnegative(obs_noise, "obs_noise")
    action_sigma = _nonnegative(noisy_action, "noisy_action")
    p = _probability(sticky_action, "sticky_action")
    seed = check_u64(wrapper_seed, "wrapper_seed")
    if default_action is not None and steps == 0:
        raise ValueError("default_action is only used with action_delay > 0")

    env: gymnasium.Env[Obs, Act] = gymnasium.make(env_id, **make_kwargs)
    if obs_sigma > 0.0:
        env = ObsNoise(env, obs_sigma, seed=seed)
    if p > 0.0:
        env = StickyAction(env, p, seed=seed)
    if action_sigma > 0.0:
        env = NoisyAction(env, action_sigma, seed=seed)
    if steps > 0:
        env = ActionDelay(env, steps, default_action)
    return DelayedObservation(env, kind, max_delay, start, seed=seed)
