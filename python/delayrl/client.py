"""A client of a delayrl learner's gRPC service (``delayrl.v1.Learner``).

:class:`Client` fetches policy snapshots (``GetPolicy``, ``WatchPolicy``), the
learner's :class:`Status`, and opens :class:`ActSession` s: a remote controller sends
the packets that reached it at each step and gets the learner's action back, the
learner keeping the policy's inputs (``õ_t``, ``δ_t``, the action history) as an actor
would. Addresses, tokens and TLS follow the Rust side's rules (``grpc://HOST:PORT``,
``grpcs://HOST:PORT``; a bearer token goes only over TLS or to loopback).
"""

from __future__ import annotations

import ipaddress
import math
import os
import queue
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from ._proto import pb, rpc
from .errors import DelayrlError, RpcError
from .snapshot import PolicySnapshot
from .types import Packet

#: The largest message either side sends or takes (the Rust side's
#: ``MAX_SNAPSHOT_BYTES``): policy snapshots of big networks.
MAX_MESSAGE_BYTES = 256 << 20
_F32_MAX = float(np.finfo(np.float32).max)
# HTTP/2 pings while a call is open, so a stream to a learner that vanished fails
# instead of waiting forever (the Rust side pings every 10 s too). A lost connection is
# tried again after 0.1 s, then up to every 5 s (gRPC's own default grows to 120 s), so
# a learner that comes back is found as soon as a Rust actor finds it.
_CHANNEL_OPTIONS = [
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    ("grpc.keepalive_time_ms", 10_000),
    ("grpc.keepalive_timeout_ms", 20_000),
    ("grpc.http2.max_pings_without_data", 0),
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", 5_000),
]


@dataclass(frozen=True)
class Status:
    """The learner's state (``delayrl.v1.StatusResponse``): its run, env steps
    inserted, gradient updates, newest policy version, actors that sent records in the
    last 10 s, throughput over the last interval, and its input counters by name
    (``records``, ``duplicates``, ``gaps``, ``malformed``, ``stale``,
    ``rejected_batches``, …)."""

    run_id: str
    env_steps: int
    updates: int
    policy_version: int
    connected_actors: int
    env_steps_per_s: float
    updates_per_s: float
    counters: dict[str, int]
    raw: Any = field(repr=False, compare=False)


def parse_address(address: str) -> tuple[bool, str]:
    """``(tls, "HOST:PORT")`` of ``grpc://HOST:PORT`` or ``grpcs://HOST:PORT``;
    anything else is a ``ValueError`` naming ``address``."""
    if not isinstance(address, str):
        raise ValueError(f"address: expected a string like grpc://HOST:PORT, not {address!r}")
    for scheme, tls in (("grpc://", False), ("grpcs://", True)):
        if address.startswith(scheme):
            rest = address[len(scheme) :]
            host, sep, port = rest.rpartition(":")
            if not sep or not host or not port.isdigit() or int(port) > 65535:
                raise ValueError(
                    f"address: {address!r}: expected {scheme}HOST:PORT with a port number"
                )
            return tls, rest
    if address.startswith("shm://"):
        raise ValueError(
            f"address: {address!r}: shared memory is for actors on the learner's host; "
            "this client speaks gRPC (grpc://HOST:PORT or grpcs://HOST:PORT)"
        )
    raise ValueError(f"address: {address!r}: expected grpc://HOST:PORT or grpcs://HOST:PORT")


def is_loopback(host_port: str) -> bool:
    """True when the host of ``HOST:PORT`` is ``localhost`` or a loopback address."""
    host = host_port.rpartition(":")[0].strip("[]")
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Client:
    """A learner's gRPC client.

    ``address`` is ``grpc://HOST:PORT`` (plain HTTP/2) or ``grpcs://HOST:PORT`` (TLS,
    the server's certificate checked against ``tls_ca``, a PEM file, or the system's
    roots without it; ``tls_cert`` and ``tls_key`` are a client certificate for a
    learner that wants mutual TLS). ``token`` is sent as ``authorization: Bearer
    <token>`` with every call; it goes only over TLS or to a loopback host. Each unary
    call and each answer of a stream is waited for at most ``timeout`` seconds.

    Failed calls raise :class:`RpcError`; the client is a context manager that closes
    its channel.
    """

    def __init__(
        self,
        address: str,
        token: str | None = None,
        tls_ca: str | os.PathLike[str] | None = None,
        timeout: float = 30.0,
        *,
        tls_cert: str | os.PathLike[str] | None = None,
        tls_key: str | os.PathLike[str] | None = None,
    ) -> None:
        tls, host_port = parse_address(address)
        _check_seconds("timeout", timeout)
        if token is not None:
            if not isinstance(token, str) or not token:
                raise ValueError("token: expected a non-empty string")
            if not (token.isascii() and token.isprintable()):
                raise ValueError("token: the token must be printable ASCII")
            if not tls and not is_loopback(host_port):
                raise ValueError(
                    f"token: a bearer token is sent only over TLS (grpcs://) or to a "
                    f"loopback address, not in clear text to {address}"
                )
        if not tls:
            for name, value in (("tls_ca", tls_ca), ("tls_cert", tls_cert), ("tls_key", tls_key)):
                if value is not None:
                    raise ValueError(f"{name}: TLS files are for grpcs:// addresses, not {address}")
        if (tls_cert is None) != (tls_key is None):
            raise ValueError("tls_cert, tls_key: a client certificate needs both")
        self.address = address
        self.timeout = float(timeout)
        self._metadata = (("authorization", f"Bearer {token}"),) if token is not None else ()
        if tls:
            creds = grpc.ssl_channel_credentials(
                root_certificates=_read_pem("tls_ca", tls_ca, "CERTIFICATE"),
                private_key=_read_pem("tls_key", tls_key, "PRIVATE KEY"),
                certificate_chain=_read_pem("tls_cert", tls_cert, "CERTIFICATE"),
            )
            self._channel = grpc.secure_channel(host_port, creds, options=_CHANNEL_OPTIONS)
        else:
            self._channel = grpc.insecure_channel(host_port, options=_CHANNEL_OPTIONS)
        self._stub = rpc.LearnerStub(self._channel)

    def __repr__(self) -> str:
        return f"Client({self.address!r})"

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Closes the channel (and with it every open stream of this client)."""
        self._channel.close()

    def _unary(self, call: str, request: Any) -> Any:
        try:
            return getattr(self._stub, call)(request, timeout=self.timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise _rpc_error(call, e, self.address) from None

    def get_policy(self, version: int = 0) -> PolicySnapshot:
        """The snapshot of policy ``version`` (0: the newest); a version the learner
        no longer holds is ``RpcError`` ``NOT_FOUND``."""
        request = pb.GetPolicyRequest(version=_check_count("version", version))
        msg = self._unary("GetPolicy", request)
        return PolicySnapshot.from_proto(msg)

    def status(self) -> Status:
        """The learner's :class:`Status`."""
        msg = self._unary("Status", pb.StatusRequest())
        counters = {f.name: getattr(msg.counters, f.name) for f in msg.counters.DESCRIPTOR.fields}
        return Status(
            run_id=msg.run_id,
            env_steps=msg.env_steps,
            updates=msg.updates,
            policy_version=msg.policy_version,
            connected_actors=msg.connected_actors,
            env_steps_per_s=msg.env_steps_per_s,
            updates_per_s=msg.updates_per_s,
            counters=counters,
            raw=msg,
        )

    def watch_policy(self, after_version: int = 0, *, timeout: float | None = None) -> PolicyWatch:
        """Snapshots as the learner publishes them, each version once: the newest
        first (0), or only versions newer than ``after_version``. Iterating waits at
        most ``timeout`` seconds for each (``None``: as long as it takes); close the
        watch (or use it as a context manager) to end the stream."""
        request = pb.WatchPolicyRequest(after_version=_check_count("after_version", after_version))
        if timeout is not None:
            _check_seconds("timeout", timeout)
        call = self._stub.WatchPolicy(request, metadata=self._metadata)
        return PolicyWatch(call, self.address, timeout)

    def act_session(self, deterministic: bool = True, policy_version: int = 0) -> ActSession:
        """Opens an ``Act`` stream: deterministic (evaluation) or sampled actions, from
        policy ``policy_version`` throughout (0: always the newest)."""
        if not isinstance(deterministic, bool):
            raise ValueError(f"deterministic: expected True or False, not {deterministic!r}")
        start = pb.ActStart(
            deterministic=deterministic,
            policy_version=_check_count("policy_version", policy_version),
        )
        return ActSession(self._stub, self._metadata, self.address, self.timeout, start)


class _Responses:
    """A streaming call's answers, read on a thread so that each can be awaited with a
    timeout. Holding at most a few unread answers, it stops reading when the consumer
    lags, so HTTP/2 flow control slows the sender down."""

    END = object()
    TIMEOUT = object()

    def __init__(self, call: Any) -> None:
        self._call = call
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=2)
        self._stopped = threading.Event()
        threading.Thread(target=self._read, name="delayrl-stream", daemon=True).start()

    def _read(self) -> None:
        try:
            for msg in self._call:
                if not self._put(msg):
                    return
            self._put(self.END)
        except grpc.RpcError as e:
            self._put(e)

    def _put(self, item: Any) -> bool:
        while not self._stopped.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def get(self, timeout: float | None) -> Any:
        """The next answer, :attr:`END` when the stream ended, :attr:`TIMEOUT` when
        none came in ``timeout`` seconds, or the call's ``grpc.RpcError``."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return self.TIMEOUT

    def cancel(self) -> None:
        """Cancels the call; nothing more is read."""
        self._stopped.set()
        self._call.cancel()


class PolicyWatch(Iterator[PolicySnapshot]):
    """The snapshots of a ``WatchPolicy`` stream, as an iterator; it ends when the
    learner ends the stream or :meth:`close` is called."""

    def __init__(self, call: Any, target: str, timeout: float | None) -> None:
        self._responses = _Responses(call)
        self._target = target
        self._timeout = timeout
        self._closed = False

    def __iter__(self) -> PolicyWatch:
        return self

    def __next__(self) -> PolicySnapshot:
        if self._closed:
            raise StopIteration
        item = self._responses.get(self._timeout)
        if item is _Responses.TIMEOUT:
            self.close()
            raise RpcError(
                "WatchPolicy",
                "DEADLINE_EXCEEDED",
                f"no snapshot in {self._timeout} s",
                self._target,
            )
        if item is _Responses.END:
            self._closed = True
            raise StopIteration
        if isinstance(item, grpc.RpcError):
            self._closed = True
            raise _rpc_error("WatchPolicy", item, self._target)
        return PolicySnapshot.from_proto(item)

    def close(self) -> None:
        """Ends the stream."""
        if not self._closed:
            self._closed = True
            self._responses.cancel()

    def __enter__(self) -> PolicyWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ActSession:
    """One ``Act`` stream: a remote controller's episodes, one :meth:`act` per step.

    The session counts the steps (0 at an episode start, then +1 per :meth:`act`); the
    learner keeps the policy's inputs. After each answer, ``last_delay`` is the
    ``δ_t`` the learner computed and ``last_version`` the policy version that chose the
    action. A failed call ends the session (the learner ends the stream on an error);
    close it when done, or use it as a context manager.
    """

    def __init__(
        self,
        stub: Any,
        metadata: tuple[tuple[str, str], ...],
        target: str,
        timeout: float,
        start: Any,
    ) -> None:
        self._target = target
        self._timeout = timeout
        self._requests: queue.Queue[Any] = queue.Queue()
        self._requests.put(pb.ActRequest(start=start))
        self._responses = _Responses(stub.Act(self._outbound(), metadata=metadata))
        self._step: int | None = None
        self._closed = False
        self.last_delay: int | None = None
        self.last_version: int | None = None

    def _outbound(self) -> Iterator[Any]:
        while (item := self._requests.get()) is not None:
            yield item

    @property
    def step(self) -> int | None:
        """The step the next :meth:`act` answers (``None`` before the first episode)."""
        return self._step

    @property
    def closed(self) -> bool:
        """True once the session is closed or failed."""
        return self._closed

    def act(
        self,
        packets: Iterable[Packet],
        *,
        episode_start: bool = False,
        first_obs: Any = None,
    ) -> np.ndarray:
        """The action (env units, ``float64``) for this step, given the packets that
        arrived at it (possibly none). ``episode_start`` starts a new episode at step
        0 (the session's first call must); ``first_obs`` is then ``s_0``, what the
        policy sees before its first packet under the ``repeat-first`` start policy
        (without it: the earliest packet sent with ``episode_start``, else zeros)."""
        if self._closed:
            raise DelayrlError("Act session: the session is closed")
        if not isinstance(episode_start, bool):
            raise ValueError(f"episode_start: expected True or False, not {episode_start!r}")
        step = 0 if episode_start else self._step
        if step is None:
            raise ValueError("episode_start: the session's first observation must start an episode")
        wire_packets = [
            _packet_to_proto(j, p, step) for j, p in enumerate(_as_list("packets", packets))
        ]
        obs = pb.ActObservation(step=step, packets=wire_packets, episode_start=episode_start)
        if first_obs is not None:
            if not episode_start:
                raise ValueError("first_obs: only read with episode_start=True")
            obs.first_obs.extend(_f32_vector("first_obs", first_obs).tolist())
        self._requests.put(pb.ActRequest(observation=obs))
        item = self._responses.get(self._timeout)
        if item is _Responses.TIMEOUT:
            self.close()
            raise RpcError(
                "Act", "DEADLINE_EXCEEDED", f"no action in {self._timeout} s", self._target
            )
        if item is _Responses.END:
            self.close()
            raise DelayrlError(f"Act session at {self._target}: the learner ended the stream")
        if isinstance(item, grpc.RpcError):
            self.close()
            raise _rpc_error("Act", item, self._target)
        if item.step != step:
            self.close()
            raise DelayrlError(
                f"Act session at {self._target}: answered step {item.step} for step {step}"
            )
        self._step = step + 1
        self.last_delay = item.delay
        self.last_version = item.policy_version
        return np.array(item.action, dtype=np.float64)

    def close(self) -> None:
        """Ends the stream (idempotent)."""
        if not self._closed:
            self._closed = True
            self._requests.put(None)
            self._responses.cancel()

    def __enter__(self) -> ActSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _rpc_error(call: str, e: grpc.RpcError, target: str) -> RpcError:
    code = e.code() if isinstance(e, grpc.Call) else None
    details = e.details() if isinstance(e, grpc.Call) else None
    return RpcError(call, code.name if code is not None else "UNKNOWN", details or str(e), target)


def _read_pem(name: str, path: str | os.PathLike[str] | None, kind: str) -> bytes | None:
    if path is None:
        return None
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ValueError(f"{name}: cannot read {os.fspath(path)!r}: {e.strerror}") from None
    if b"-----BEGIN " not in data or kind.encode() not in data:
        raise ValueError(f"{name}: {os.fspath(path)!r} holds no PEM {kind.lower()}")
    return data


def _check_count(name: str, value: object) -> int:
    """``value`` as an ``int`` for a ``uint64`` field, else a ``ValueError``."""
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, np.integer))
        or not 0 <= value < 1 << 64
    ):
        raise ValueError(f"{name}: expected an integer in 0..2^64, not {value!r}")
    return int(value)


def _check_seconds(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name}: {value!r} is not a number of seconds")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name}: {value!r} is not a positive number of seconds")


def _as_list(name: str, items: Iterable[Any]) -> list[Any]:
    if isinstance(items, (str, bytes, Packet)) or not isinstance(items, Iterable):
        raise ValueError(f"{name}: expected a list of delayrl.Packet, not {type(items).__name__}")
    return list(items)


def _f32_vector(name: str, values: Any) -> np.ndarray:
    """``values`` as a 1-D ``float64`` array of finite ``f32`` numbers (what the
    learner takes), else a ``ValueError`` naming ``name`` and the bad element."""
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a vector of numbers, not {values!r}") from None
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a vector, got shape {a.shape}")
    bad = np.flatnonzero(~(np.abs(a) <= _F32_MAX))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{name}[{i}] = {float(a[i])!r} is not a finite f32")
    return a


def _packet_to_proto(j: int, p: Any, step: int) -> Any:
    if not isinstance(p, Packet):
        raise ValueError(f"packets[{j}]: expected a delayrl.Packet, not {type(p).__name__}")
    origin = _check_count(f"packets[{j}].origin_step", p.origin_step)
    if origin > step:
        raise ValueError(f"packets[{j}].origin_step: {origin} is after step {step}")
    if isinstance(p.reward, bool) or not isinstance(p.reward, (int, float, np.number)):
        raise ValueError(f"packets[{j}].reward: {p.reward!r} is not a number")
    return pb.Packet(
        origin_step=origin,
        sensed_at_ns=_check_count(f"packets[{j}].sensed_at_ns", p.sensed_at_ns),
        obs=_f32_vector(f"packets[{j}].obs", p.obs).tolist(),
        reward=float(p.reward),
    )
