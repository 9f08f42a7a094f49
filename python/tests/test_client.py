"""``delayrl.Client`` against real learners (``delayrl-learner serve`` on 127.0.0.1)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from _serve import Served, run_actor, serve, write_config
from _stream import scripted_stream

import delayrl
from delayrl import Client, DelayrlError, Packet, RpcError

BinPath = Callable[[str], Path]


@pytest.fixture(scope="module")
def idle(bin_path: BinPath, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """A learner with no actors: it serves its initial policy (version 1) and never
    trains."""
    d = tmp_path_factory.mktemp("idle")
    config = write_config(d / "run.toml")
    with serve(bin_path("delayrl-learner"), d, config, f"py-idle-{os.getpid()}") as s:
        yield s


@pytest.fixture
def client(idle: Served) -> Iterator[Client]:
    with Client(idle.address, timeout=10) as c:
        yield c


def test_get_policy_describes_the_configured_run(idle: Served, client: Client) -> None:
    snap = client.get_policy()
    assert (snap.run_id, snap.version, snap.env_steps) == (idle.run_id, 1, 0)
    assert snap.warmup and not snap.run_finished
    spec = snap.spec
    assert (spec.method, spec.algo, spec.activation) == ("augmented-mlp", "sac", "relu")
    assert (spec.obs_dim, spec.action_dim, spec.history, spec.window) == (4, 1, 2, 0)
    assert spec.hidden == (32, 32)
    assert (spec.action_low, spec.action_high) == ((-3.0,), (3.0,))
    assert (spec.start, spec.max_delay, spec.exploration_noise) == ("repeat-first", 2, 0.1)
    assert spec.env == {
        "id": "InvertedPendulum-v4",
        "delay": {"kind": "fixed", "max": 2},
        "action_delay": 0,
        "obs_noise": 0.0,
        "noisy_action": 0.0,
        "sticky_action": 0.0,
        "start": "repeat-first",
    }
    # The SAC head on (õ_t, the last 2 actions): 6 → 32 → 32 → mean and log-std.
    shapes = {name: t.shape for name, t in snap.tensors.items()}
    assert shapes == {
        "actor/head/l0/weight": (32, 6),
        "actor/head/l0/bias": (32,),
        "actor/head/l1/weight": (32, 32),
        "actor/head/l1/bias": (32,),
        "actor/head/l2/weight": (2, 32),
        "actor/head/l2/bias": (2,),
    }
    assert all(t.dtype == np.float32 for t in snap.tensors.values())
    assert snap.raw.version == 1
    # The same version by number; one the learner never published is NOT_FOUND.
    again = client.get_policy(version=1)
    assert again.version == 1
    assert all(np.array_equal(again.tensors[k], v) for k, v in snap.tensors.items())
    with pytest.raises(RpcError) as e:
        client.get_policy(version=99)
    assert e.value.code == "NOT_FOUND" and e.value.call == "GetPolicy"


#: How long :func:`settled_status` waits for the learner's status to catch up.
SETTLE_TIMEOUT_S = 60.0


def settled_status(client: Client, version: int) -> delayrl.Status:
    """The learner's status once it reports policy ``version``: it refreshes its status
    board every 250 ms (the first time 250 ms after it starts listening), so a status
    read right after a publication may be one refresh behind. Fails, naming what the
    status still says, if it does not catch up within ``SETTLE_TIMEOUT_S`` (a loaded
    machine can delay a refresh, never this long)."""
    deadline = time.monotonic() + SETTLE_TIMEOUT_S
    while (st := client.status()).policy_version != version:
        if time.monotonic() >= deadline:
            raise AssertionError(
                f"the learner's status still reports policy version {st.policy_version}, "
                f"not {version}, {SETTLE_TIMEOUT_S:.0f} s on: {st}"
            )
        time.sleep(0.05)
    return st


def test_status_reports_the_idle_learner(idle: Served, client: Client) -> None:
    st = settled_status(client, 1)
    assert (st.run_id, st.env_steps, st.updates, st.policy_version) == (idle.run_id, 0, 0, 1)
    assert st.connected_actors == 0
    for name in ("records", "duplicates", "gaps", "malformed", "stale", "rejected_batches"):
        assert st.counters[name] == 0, name


def test_an_act_session_answers_each_step_with_the_servers_delay(client: Client) -> None:
    steps = scripted_stream(obs_dim=4, max_delay=2, kind="unfixed", episodes=(25, 25), seed=3)
    answers: list[np.ndarray] = []
    with client.act_session() as session:
        assert session.step is None
        for s in steps:
            action = session.act(s.packets, episode_start=s.episode_start, first_obs=s.first_obs)
            assert action.shape == (1,) and action.dtype == np.float64
            assert -3.0 <= action[0] <= 3.0
            assert session.last_delay == s.delay, f"step {s.t}"
            assert session.last_version == 1
            assert session.step == s.t + 1
            answers.append(action)
    assert session.closed
    with pytest.raises(DelayrlError, match="closed"):
        session.act([])
    # The actions depend on what arrived: not one constant.
    assert len({float(a[0]) for a in answers}) > 10


def test_an_episode_start_forgets_the_last_episode(client: Client) -> None:
    steps = scripted_stream(obs_dim=4, max_delay=2, kind="fixed", episodes=(12,), seed=5)
    with client.act_session(policy_version=1) as session:
        runs = [
            [
                session.act(s.packets, episode_start=s.episode_start, first_obs=s.first_obs)
                for s in steps
            ]
            for _ in range(2)
        ]
    assert np.array_equal(np.array(runs[0]), np.array(runs[1]))


def test_act_session_arguments_are_checked_before_sending(client: Client) -> None:
    with client.act_session() as session:
        with pytest.raises(ValueError, match="episode_start"):
            session.act([])
        with pytest.raises(ValueError, match="first_obs"):
            session.act([], episode_start=True, first_obs=[0.0, float("nan"), 0.0, 0.0])
        session.act([Packet(0, np.zeros(4))], episode_start=True)
        with pytest.raises(ValueError, match=r"first_obs: only read with episode_start"):
            session.act([], first_obs=np.zeros(4))
        with pytest.raises(ValueError, match=r"packets\[0\]\.origin_step: 5 is after step 1"):
            session.act([Packet(5, np.zeros(4))])
        with pytest.raises(ValueError, match=r"packets\[1\]\.obs\[2\] = inf is not a finite f32"):
            session.act([Packet(1, np.zeros(4)), Packet(1, np.array([0.0, 0.0, np.inf, 0.0]))])
        with pytest.raises(ValueError, match=r"packets\[0\]: expected a delayrl.Packet"):
            session.act([(1, np.zeros(4))])  # type: ignore[list-item]
        with pytest.raises(ValueError, match="packets: expected a list"):
            session.act(Packet(1, np.zeros(4)))  # type: ignore[arg-type]
        # Nothing was sent: the session goes on at step 1.
        assert session.step == 1
        session.act([Packet(1, np.ones(4))])
        # A width only the learner knows: refused there, which ends the stream.
        with pytest.raises(RpcError) as e:
            session.act([Packet(2, np.zeros(3))])
        assert e.value.code == "INVALID_ARGUMENT" and "width 3" in e.value.details
        assert session.closed


def test_client_arguments_are_checked(idle: Served) -> None:
    for bad in (
        "http://127.0.0.1:1",
        "grpc://127.0.0.1",
        "grpc://:50051",
        "grpcs://host:port",
        "",
        "127.0.0.1:1",
    ):
        with pytest.raises(ValueError, match="address"):
            Client(bad)
    with pytest.raises(ValueError, match="address: 'shm://run'.*speaks gRPC"):
        Client("shm://run")
    with pytest.raises(ValueError, match="token: a bearer token is sent only over TLS"):
        Client("grpc://192.0.2.1:50051", token="secret")
    with pytest.raises(ValueError, match="token: the token must be printable ASCII"):
        Client(idle.address, token="bad\ntoken")
    with pytest.raises(ValueError, match="tls_ca: TLS files are for grpcs://"):
        Client(idle.address, tls_ca="ca.pem")
    with pytest.raises(ValueError, match="tls_ca: cannot read"):
        Client("grpcs://localhost:1", tls_ca="/nonexistent/ca.pem")
    for timeout in (0, -1.0, float("inf"), "30"):
        with pytest.raises(ValueError, match="timeout"):
            Client(idle.address, timeout=timeout)  # type: ignore[arg-type]
    with Client(idle.address) as c:
        with pytest.raises(ValueError, match="version"):
            c.get_policy(version=-1)
        with pytest.raises(ValueError, match="after_version"):
            c.watch_policy(after_version=1.5)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="policy_version"):
            c.act_session(policy_version=-2)
        with pytest.raises(ValueError, match="deterministic"):
            c.act_session(deterministic=1)  # type: ignore[arg-type]


def test_a_learner_that_is_not_there_is_a_clear_error() -> None:
    # Port 1 on loopback: nothing listens (connection refused at once).
    with Client("grpc://127.0.0.1:1", timeout=5) as c:
        with pytest.raises(RpcError) as e:
            c.status()
        assert e.value.code == "UNAVAILABLE" and e.value.call == "Status"
        assert "Status at grpc://127.0.0.1:1: UNAVAILABLE" in str(e.value)
        with pytest.raises(RpcError, match="UNAVAILABLE"), c.act_session() as session:
            session.act([], episode_start=True)
        with pytest.raises(RpcError, match="WatchPolicy at grpc://127.0.0.1:1: UNAVAILABLE"):
            next(c.watch_policy())


def test_watch_policy_streams_increasing_versions_to_the_end(
    bin_path: BinPath, tmp_path: Path
) -> None:
    config = write_config(tmp_path / "run.toml", total_steps=600, warmup_steps=200)
    with (
        serve(
            bin_path("delayrl-learner"),
            tmp_path,
            config,
            f"py-watch-{os.getpid()}",
            ["--keep-serving"],
        ) as learner,
        Client(learner.address, timeout=10) as client,
    ):
        with client.watch_policy(timeout=60) as watch:
            first = next(watch)
            assert (first.version, first.warmup) == (1, True)
            report = json.loads(run_actor(bin_path("delayrl-actor"), learner.address, tmp_path))
            assert report["run_finished"], report
            seen = [first]
            while not seen[-1].run_finished:
                seen.append(next(watch))
        versions = [s.version for s in seen]
        assert versions == sorted(set(versions)), versions
        assert len(versions) >= 3, versions
        last = seen[-1]
        assert not last.warmup and last.env_steps >= 600
        # Snapshots are self-describing: every one carries the same spec.
        assert all(s.spec == first.spec for s in seen)
        st = settled_status(client, last.version)
        assert st.policy_version == last.version and st.env_steps >= 600 and st.updates > 0
        assert st.counters["records"] > 0
        # Nothing newer comes: the watch says so when asked to wait only so long.
        with client.watch_policy(after_version=last.version, timeout=0.5) as quiet:
            with pytest.raises(RpcError) as e:
                next(quiet)
            assert e.value.code == "DEADLINE_EXCEEDED"
        # A finished run still acts (--keep-serving), with its final policy.
        with client.act_session() as session:
            session.act([Packet(0, np.zeros(4))], episode_start=True)
            assert session.last_version == last.version


def test_a_bearer_token_is_required_and_sent(bin_path: BinPath, tmp_path: Path) -> None:
    token_file = tmp_path / "token"
    token_file.write_text("s3cret-token\n", encoding="utf-8")
    config = write_config(tmp_path / "run.toml")
    with serve(
        bin_path("delayrl-learner"),
        tmp_path,
        config,
        f"py-token-{os.getpid()}",
        ["--token-file", str(token_file)],
    ) as learner:
        for token in (None, "guess"):
            with Client(learner.address, token=token, timeout=10) as c:
                with pytest.raises(RpcError) as e:
                    c.get_policy()
                assert e.value.code == "UNAUTHENTICATED", e.value
                with pytest.raises(RpcError, match="UNAUTHENTICATED"):
                    next(c.watch_policy())
                with pytest.raises(RpcError, match="UNAUTHENTICATED"), c.act_session() as session:
                    session.act([], episode_start=True)
        with Client(learner.address, token="s3cret-token", timeout=10) as c:
            assert c.status().run_id == learner.run_id
            assert next(c.watch_policy(timeout=10)).version == 1
            with c.act_session() as session:
                assert session.act([], episode_start=True).shape == (1,)


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _make_pki(d: Path, name: str) -> tuple[Path, Path, Path, Path, Path]:
    """A CA and two certificates it signed: a server's for 127.0.0.1 and localhost,
    and a client's. Returns (ca, server cert, server key, client cert, client key)."""
    d.mkdir()
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    _openssl(
        "req",
        "-x509",
        *ec,
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        f"/CN={name} test CA",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
        cwd=d,
    )
    for who, ext in (
        ("server", "subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n"),
        ("client", "subjectAltName=DNS:client\nextendedKeyUsage=clientAuth\n"),
    ):
        (d / f"{who}.ext").write_text(f"basicConstraints=CA:FALSE\n{ext}", encoding="utf-8")
        _openssl(
            "req", *ec, "-keyout", f"{who}.key", "-out", f"{who}.csr", "-subj", f"/CN={who}", cwd=d
        )
        _openssl(
            "x509",
            "-req",
            "-in",
            f"{who}.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            f"{who}.pem",
            "-days",
            "2",
            "-extfile",
            f"{who}.ext",
            cwd=d,
        )
    return d / "ca.pem", d / "server.pem", d / "server.key", d / "client.pem", d / "client.key"


@pytest.mark.skipif(
    shutil.which("openssl") is None, reason="needs the openssl command for test certificates"
)
def test_grpcs_with_mutual_tls(bin_path: BinPath, tmp_path: Path) -> None:
    ca, cert, key, client_cert, client_key = _make_pki(tmp_path / "pki", "run")
    stranger_ca, _, _, stranger_cert, stranger_key = _make_pki(tmp_path / "pki2", "stranger")
    config = write_config(tmp_path / "run.toml")
    tls = ["--tls-cert", str(cert), "--tls-key", str(key), "--tls-client-ca", str(ca)]
    with serve(
        bin_path("delayrl-learner"), tmp_path, config, f"py-tls-{os.getpid()}", tls
    ) as learner:
        assert learner.address.startswith("grpcs://127.0.0.1:")
        with Client(
            learner.address, tls_ca=ca, tls_cert=client_cert, tls_key=client_key, timeout=10
        ) as c:
            assert c.get_policy().run_id == learner.run_id
        # Without a client certificate, with another CA's, or trusting another CA: no.
        for kwargs in (
            {"tls_ca": ca},
            {"tls_ca": ca, "tls_cert": stranger_cert, "tls_key": stranger_key},
            {"tls_ca": stranger_ca, "tls_cert": client_cert, "tls_key": client_key},
        ):
            with Client(learner.address, timeout=10, **kwargs) as c:  # type: ignore[arg-type]
                with pytest.raises(RpcError) as e:
                    c.status()
                assert e.value.code == "UNAVAILABLE", (kwargs, e.value)
        # Plain HTTP/2 to the TLS port gets nowhere either.
        with Client(learner.address.replace("grpcs://", "grpc://"), timeout=10) as c:
            with pytest.raises(RpcError):
                c.status()
    with pytest.raises(ValueError, match="tls_cert, tls_key: a client certificate needs both"):
        Client("grpcs://localhost:1", tls_cert=client_cert)
    with pytest.raises(ValueError, match="tls_ca: .* holds no PEM certificate"):
        Client("grpcs://localhost:1", tls_ca=tmp_path / "run.toml")


def test_the_package_is_typed_and_exports_its_api() -> None:
    assert (Path(delayrl.__file__).parent / "py.typed").is_file()
    for name in (
        "Client",
        "ActSession",
        "PolicyWatch",
        "Status",
        "Policy",
        "PolicySnapshot",
        "PolicySpec",
        "Packet",
        "DelayrlError",
        "RpcError",
        "UnsupportedPolicyError",
    ):
        assert name in delayrl.__all__ and hasattr(delayrl, name), name
    assert issubclass(RpcError, DelayrlError)
