"""External actors: any Gymnasium env, trained by a delayrl learner.

An :class:`Actor` steps a Gymnasium environment wrapped in
:class:`delayrl.gym.DelayedObservation`, chooses actions locally with the learner's
newest policy (numpy, :class:`delayrl.Policy`; uniform random while the learner warms
up) and streams the same ``StepRecord`` s a Rust actor sends over
``PushTransitions``: per step the action, the packets that arrived, the delay the
agent acted under and the policy version; per episode a final record with the packets
still in flight. Its first batch describes the env (``RecordBatch.env``: widths,
action bounds, delay model), which a learner serving an external env
(``env.id = "external"``) trains on; a learner serving a built-in task refuses it.
A lost connection (the learner killed, restarted or out of reach) is retried, as a
Rust actor retries it (:meth:`Actor.run`).
"""

from __future__ import annotations

import os
import queue
import random
import socket
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import grpc
import gymnasium
import numpy as np

from ._proto import pb
from .client import Client, _Responses, _rpc_error
from .errors import DelayrlError, RpcError
from .gym import DelayedObservation
from .policy import Policy
from .snapshot import PolicySnapshot

_DELAY_KIND = {"fixed": pb.DELAY_KIND_FIXED, "unfixed": pb.DELAY_KIND_UNFIXED}
_START = {"repeat-first": pb.START_POLICY_REPEAT_FIRST, "zeros": pb.START_POLICY_ZEROS}


def default_actor_id() -> int:
    """FNV-1a of ``hostname:pid`` folded to 31 bits, as the Rust actor's default."""
    h = 0xCBF29CE484222325
    for byte in f"{socket.gethostname()}:{os.getpid()}".encode():
        h = ((h ^ byte) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return ((h >> 31) ^ h) & 0x7FFFFFFF


@dataclass
class ActorStats:
    """What :meth:`Actor.run` did."""

    #: Env steps taken.
    steps: int = 0
    #: The undiscounted return of every finished episode, in order.
    returns: list[float] = field(default_factory=list)
    #: Batches the learner acknowledged.
    batches: int = 0
    #: The newest policy version acted with.
    policy_version: int = 0
    #: Records the learner acknowledged.
    records: int = 0
    #: Connections that brought a policy (more than one: the actor reconnected).
    connections: int = 0
    #: Records lost with a connection: sent and not acknowledged, or not yet sent.
    lost_records: int = 0
    #: True when the run stopped because the learner finished its run.
    run_finished: bool = False


#: The status codes of a call that failed because the connection did: the learner was
#: killed, restarted, or is out of reach (answered with a reconnection). Every other
#: code is a refusal (a malformed record, a wrong token, another env) and is raised.
LOST_CODES = frozenset({"UNAVAILABLE", "CANCELLED", "DEADLINE_EXCEEDED", "ABORTED"})

#: The first and the longest wait between reconnection attempts (each ±25 % jitter,
#: so actors that lost the learner together do not come back together).
RECONNECT_BACKOFF_S = (0.1, 5.0)


class _Lost(DelayrlError):
    """The learner ended a stream this actor needs: the connection is lost."""


def _is_lost(e: BaseException) -> bool:
    return isinstance(e, _Lost) or (isinstance(e, RpcError) and e.code in LOST_CODES)


def episode_base() -> int:
    """The first episode id of an actor started now: wall-clock milliseconds × 2^20, so
    a restarted actor (same ``actor_id``) numbers its episodes above all of its previous
    life's, as the learner needs (it takes an older id for a duplicate)."""
    return (time.time_ns() // 1_000_000) << 20


def _delayed(env: gymnasium.Env[Any, Any]) -> DelayedObservation:
    layer: Any = env
    while layer is not None:
        if isinstance(layer, DelayedObservation):
            return layer
        layer = getattr(layer, "env", None)
    raise ValueError(
        "env: an external actor needs the env wrapped in delayrl.gym.DelayedObservation "
        "(it makes the packets the learner reconciles; kind='fixed', max=0 for no delay)"
    )


def _box(space: Any, what: str) -> gymnasium.spaces.Box:
    if not isinstance(space, gymnasium.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"env: the {what} space must be a 1-D Box, got {space}")
    return space


class Actor:
    """Steps ``env`` for the learner ``client`` talks to.

    ``env`` must contain a :class:`delayrl.gym.DelayedObservation` (any other
    wrappers around it must pass its ``info["delay"]`` and ``info["packets"]`` on);
    its observation and action spaces are 1-D boxes with finite action bounds.
    ``actor_id`` (default: from the host name and process id) must be unique among
    the run's actors; ``seed`` seeds the env's first reset, the warm-up actions and
    the policy's sampling noise. ``batch`` (decision records per batch) and
    ``max_in_flight`` (batches sent and not yet acknowledged) default to the
    learner's settings from its snapshot.
    """

    def __init__(
        self,
        client: Client,
        env: gymnasium.Env[Any, Any],
        *,
        actor_id: int | None = None,
        seed: int = 0,
        batch: int | None = None,
        max_in_flight: int | None = None,
        name: str | None = None,
        policy_timeout: float = 120.0,
    ) -> None:
        if not isinstance(client, Client):
            raise ValueError(f"client: expected a delayrl.Client, not {type(client).__name__}")
        self._delayed = _delayed(env)
        obs_space = _box(env.observation_space, "observation")
        act_space = _box(env.action_space, "action")
        low = np.asarray(act_space.low, dtype=np.float64)
        high = np.asarray(act_space.high, dtype=np.float64)
        if not (np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()):
            raise ValueError(f"env: the action bounds must be finite with low < high, got {low} .. {high}")
        for arg, value in (("actor_id", actor_id), ("batch", batch), ("max_in_flight", max_in_flight)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{arg}: expected a positive integer, got {value!r}")
        if actor_id is not None and actor_id > 0x7FFFFFFF:
            raise ValueError(f"actor_id: {actor_id} does not fit 31 bits")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
        self.client = client
        self.env = env
        self.actor_id = default_actor_id() if actor_id is None else actor_id
        self.seed = seed
        self._batch = batch
        self._max_in_flight = max_in_flight
        self._policy_timeout = policy_timeout
        self._low, self._high = low, high
        label = name or (env.spec.id if env.spec is not None else type(env.unwrapped).__name__)
        self.description = pb.EnvDescription(
            name=label,
            obs_dim=int(obs_space.shape[0]),
            action_low=low.tolist(),
            action_high=high.tolist(),
            delay_kind=_DELAY_KIND[self._delayed.delay_kind],
            max_delay=self._delayed.max_delay,
            start=_START[self._delayed.start_policy],
        )
        self._rng = np.random.default_rng(seed)
        self._episode = episode_base()
        self._first_reset = True
        self._unsent: list[Any] = []

    def run(
        self, steps: int | None = None, episodes: int | None = None, *, give_up_after: float = 60.0
    ) -> ActorStats:
        """Acts until ``steps`` env steps are taken or ``episodes`` episodes end (the
        episode under way is finished first, so the learner gets whole episodes), or
        until the learner's run is over. Returns what happened; a refused batch
        raises :class:`delayrl.RpcError` with the learner's status.

        A lost connection (a status in :data:`LOST_CODES`, or the learner ending the
        stream) is not an error: the actor reconnects, waiting 0.1 s, then twice as
        long each time up to 5 s (±25 % jitter), abandons the episode under way (the
        learner counts it as incomplete; its records are ``lost_records``) and starts
        a new one with the newest policy, the same run or a resumed one. After
        ``give_up_after`` seconds without a connection (0: at once) it raises the last
        error."""
        for arg, value in (("steps", steps), ("episodes", episodes)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{arg}: expected a positive integer, got {value!r}")
        if steps is None and episodes is None:
            raise ValueError("steps, episodes: give at least one bound")
        if isinstance(give_up_after, bool) or not isinstance(give_up_after, (int, float)) or not (
            0 <= give_up_after < float("inf")
        ):
            raise ValueError(f"give_up_after: expected seconds >= 0, got {give_up_after!r}")
        stats = ActorStats()
        # Jitter only: nothing depends on it, so it does not touch the seeded streams.
        jitter = random.Random(time.time_ns() ^ os.getpid() ^ self.actor_id)
        backoff = RECONNECT_BACKOFF_S[0]
        away_since = time.monotonic()
        while True:
            stream: _Stream | None = None
            connected = False
            try:
                run_id = self.client.status().run_id
                stream = _Stream(self.client, run_id, self.actor_id, stats)
                # The description first: a learner serving an external env takes it
                # (the first one makes the run's env), then publishes its first policy.
                stream.send([], env=self.description)
                stream.wait_all()
                snapshot = self._first_snapshot()
                stats.connections += 1
                connected = True
                backoff = RECONNECT_BACKOFF_S[0]
                if snapshot.run_finished:
                    # A run that is over (e.g. finished while this actor was away).
                    stats.run_finished = True
                    stats.policy_version = snapshot.version
                    return stats
                return self._loop(stream, snapshot, steps, episodes, stats)
            except DelayrlError as e:  # RpcError and _Lost among them
                if not _is_lost(e):
                    raise
                if stream is not None:
                    stats.lost_records += stream.unacked_records + len(self._unsent)
                self._unsent = []
                if connected:
                    # Connected until now: the time away starts here.
                    away_since = time.monotonic()
                if time.monotonic() - away_since >= give_up_after:
                    raise
                time.sleep(backoff * (0.75 + 0.5 * jitter.random()))
                backoff = min(backoff * 2, RECONNECT_BACKOFF_S[1])
            finally:
                if stream is not None:
                    stream.close()

    def _first_snapshot(self) -> PolicySnapshot:
        with self.client.watch_policy(timeout=self._policy_timeout) as watch:
            for snapshot in watch:
                return snapshot
        raise _Lost(f"{self.client.address}: the learner ended WatchPolicy before a snapshot")

    def _loop(
        self,
        stream: _Stream,
        snapshot: PolicySnapshot,
        steps: int | None,
        episodes: int | None,
        stats: ActorStats,
    ) -> ActorStats:
        """Acts over one connection; a lost one raises, and the caller reconnects."""
        # Decision records not yet sent (lost with the connection if it breaks).
        records: list[Any] = []
        self._unsent = records
        spec = snapshot.spec
        if spec.obs_dim != self.description.obs_dim or spec.action_dim != len(self.description.action_low):
            raise DelayrlError(
                f"the learner's policy takes obs {spec.obs_dim} / action {spec.action_dim}; "
                f"this env has {self.description.obs_dim} / {len(self.description.action_low)}"
            )
        settings = snapshot.raw.actors if snapshot.raw.HasField("actors") else None
        batch = self._batch or (settings.batch if settings is not None and settings.batch else 64)
        stream.max_in_flight = self._max_in_flight or (
            settings.max_in_flight if settings is not None and settings.max_in_flight else 8
        )
        policy = Policy.from_snapshot(snapshot)
        stats.policy_version = snapshot.version
        decisions = 0
        while True:
            # A new episode, also after a reconnection (the one under way was lost).
            episode = self._episode
            self._episode += 1
            obs, info = self.env.reset(seed=self.seed if self._first_reset else None)
            self._first_reset = False
            memory = _Memory(self._delayed.max_delay)
            packets = info["packets"]
            memory.receive(packets, 0)
            policy.reset(obs)
            ret, t = 0.0, 0
            while True:
                delay = memory.delay(t)
                if snapshot.warmup:
                    action = self._rng.uniform(self._low, self._high)
                    policy.record(action)
                else:
                    action = policy.act(obs, delay, deterministic=False, rng=self._rng)
                records.append(self._record(episode, t, packets, delay, snapshot.version, action=action))
                decisions += 1
                obs, reward, terminated, truncated, info = self.env.step(action)
                ret += float(reward)
                t += 1
                stats.steps += 1
                packets = info["packets"]
                if terminated or truncated:
                    records.append(
                        self._record(
                            episode,
                            t,
                            packets,
                            int(info["delay"]),
                            snapshot.version,
                            terminated=bool(terminated),
                            truncated=bool(truncated),
                        )
                    )
                    break
                memory.receive(packets, t)
                if decisions >= batch:
                    newest = stream.send(records)
                    records.clear()
                    decisions = 0
                    if newest > snapshot.version:
                        snapshot = self.client.get_policy()
                        policy = self._swap(policy, snapshot)
                        stats.policy_version = snapshot.version
                        if snapshot.run_finished:
                            stats.run_finished = True
                            break
            if stats.run_finished:
                break
            stats.returns.append(ret)
            done = (steps is not None and stats.steps >= steps) or (
                episodes is not None and len(stats.returns) >= episodes
            )
            if done:
                break
        if records and not stats.run_finished:
            stream.send(records)
            records.clear()
        stream.wait_all()
        return stats

    def _swap(self, policy: Policy, snapshot: PolicySnapshot) -> Policy:
        """The new snapshot's policy, keeping the episode's action history."""
        fresh = Policy.from_snapshot(snapshot)
        fresh.take_history(policy)
        return fresh

    def _record(
        self,
        episode: int,
        step: int,
        packets: list[Any],
        delay: int,
        version: int,
        *,
        action: np.ndarray | None = None,
        terminated: bool = False,
        truncated: bool = False,
    ) -> Any:
        r = pb.StepRecord(
            key=pb.EpisodeKey(actor_id=self.actor_id, env_id=0, episode_id=episode),
            step=step,
            delay=delay,
            terminated=terminated,
            truncated=truncated,
            policy_version=version,
        )
        if action is not None:
            r.action.extend(np.asarray(action, dtype=np.float64).tolist())
        for p in packets:
            r.packets.add(
                origin_step=int(p.origin_step),
                sensed_at_ns=int(p.sensed_at_ns),
                obs=np.asarray(p.obs, dtype=np.float64).tolist(),
                reward=float(p.reward),
            )
        return r


class _Memory:
    """The agent's view of its packets' age, as the Rust ``AgentMemory`` keeps it:
    ``δ_t = t − origin`` of the newest packet held, at most ``T``; ``T`` before one."""

    def __init__(self, max_delay: int) -> None:
        self._max = max_delay
        self._origin: int | None = None

    def receive(self, packets: list[Any], t: int) -> None:
        for p in packets:
            if p.origin_step <= t and (self._origin is None or p.origin_step > self._origin):
                self._origin = int(p.origin_step)

    def delay(self, t: int) -> int:
        if self._origin is None:
            return self._max
        return min(t - self._origin, self._max)


class _Stream:
    """One ``PushTransitions`` stream: batches out, acknowledgements in, at most
    ``max_in_flight`` batches unacknowledged."""

    def __init__(
        self, client: Client, run_id: str, actor_id: int, stats: ActorStats | None = None
    ) -> None:
        self._client = client
        # Acknowledged batches and records are counted there too.
        self._stats = stats
        self._run_id = run_id
        self._actor_id = actor_id
        self._requests: queue.Queue[Any] = queue.Queue()
        call = client._stub.PushTransitions(self._outbound(), metadata=client._metadata)
        self._responses = _Responses(call)
        self._seq = 0
        # The records of each batch sent and not yet acknowledged, oldest first.
        self._sizes: deque[int] = deque()
        self.max_in_flight = 1
        self.acked = 0
        self.newest_version = 0

    def _outbound(self) -> Iterator[Any]:
        while (item := self._requests.get()) is not None:
            yield item

    def send(self, records: list[Any], env: Any = None) -> int:
        """Sends a batch (waiting while too many are unacknowledged); returns the
        newest policy version the learner announced."""
        while len(self._sizes) >= self.max_in_flight:
            self._ack()
        batch = pb.RecordBatch(
            run_id=self._run_id, actor_id=self._actor_id, batch_seq=self._seq, records=records
        )
        if env is not None:
            batch.env.CopyFrom(env)
        self._requests.put(batch)
        self._seq += 1
        self._sizes.append(len(records))
        return self.newest_version

    @property
    def unacked_records(self) -> int:
        """Records sent and not yet acknowledged."""
        return sum(self._sizes)

    def wait_all(self) -> None:
        """Waits for every batch sent to be acknowledged."""
        while self._sizes:
            self._ack()

    def _ack(self) -> None:
        item = self._responses.get(self._client.timeout)
        if item is _Responses.TIMEOUT:
            raise RpcError(
                "PushTransitions",
                "DEADLINE_EXCEEDED",
                f"no acknowledgement in {self._client.timeout} s",
                self._client.address,
            )
        if item is _Responses.END:
            raise _Lost(f"PushTransitions at {self._client.address}: the learner ended the stream")
        if isinstance(item, grpc.RpcError):
            raise _rpc_error("PushTransitions", item, self._client.address)
        size = self._sizes.popleft()
        self.acked += 1
        if self._stats is not None:
            self._stats.batches += 1
            self._stats.records += size
        self.newest_version = max(self.newest_version, item.policy_version)

    def close(self) -> None:
        self._requests.put(None)
        self._responses.cancel()
