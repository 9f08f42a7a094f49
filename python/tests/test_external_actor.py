"""External actors: a Gymnasium env delayrl does not have, trained through
``delayrl-learner serve`` with ``env.id = "external"``, and the learner's checks
refusing a broken actor's records."""

from __future__ import annotations

import csv
import json
import re
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest

import delayrl
from delayrl._proto import pb
from delayrl.actor import _Stream
from delayrl.gym import DelayedObservation

CONFIG = """
[env]
id = "external"

[agent]
method = "augmented-mlp"
algo = "sac"
hidden = [64, 64]
batch_size = 128

[run]
seed = 0
total_steps = {total}
warmup_steps = 1000
eval_every = 2000

[distributed]
actor_batch = 16
publish_every = 20
"""


#: How long a ``serve`` may take to print ``listening on`` (it loads libtorch first).
START_TIMEOUT_S = 60.0


class Learner:
    """A ``delayrl-learner serve`` process on a free loopback port (``extra``: more
    arguments, e.g. ``--resume``)."""

    def __init__(
        self,
        binary: Path,
        run_dir: Path,
        total: int,
        extra: tuple[str, ...] = (),
        listen: str = "127.0.0.1:0",
    ) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        config = run_dir.parent / f"{run_dir.name}.toml"
        config.write_text(CONFIG.format(total=total))
        self.run_dir = run_dir
        self.proc = subprocess.Popen(
            [
                str(binary),
                "serve",
                "--listen",
                listen,
                "--no-shm",
                "--no-progress",
                "--config",
                str(config),
                "--run-dir",
                str(run_dir),
                *extra,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.stderr: list[str] = []
        self._drainer = threading.Thread(target=self._drain, daemon=True)
        self._drainer.start()
        # Its stdout is read on a thread, so a serve that hangs before it listens
        # fails here after START_TIMEOUT_S instead of blocking the test.
        self.address = ""
        listening = threading.Event()
        threading.Thread(target=self._read_stdout, args=(listening,), daemon=True).start()
        if not listening.wait(timeout=START_TIMEOUT_S) or not self.address:
            self.stop()
            raise AssertionError(
                f"serve did not start listening within {START_TIMEOUT_S:.0f} s "
                f"(exit status {self.proc.poll()}): {''.join(self.stderr)}"
            )

    def _read_stdout(self, listening: threading.Event) -> None:
        """Finds the ``listening on`` line, then reads the rest; ``listening`` is set
        on that line, or at the end of stdout without it (serve exited)."""
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            m = re.match(r"listening on (grpc://\S+)", line)
            if m and not self.address:
                self.address = m.group(1)
                listening.set()
        listening.set()

    def _drain(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.stderr.append(line)

    def drained(self, timeout: float) -> None:
        """Waits until the exited serve's stderr is all in ``stderr``."""
        self._drainer.join(timeout)
        assert not self._drainer.is_alive(), "serve's stderr did not end"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def learner(bin_path: Any, tmp_path: Path) -> Iterator[Learner]:
    served = Learner(bin_path("delayrl-learner"), tmp_path / "run", total=3000)
    yield served
    served.stop()


def pendulum(max_delay: int = 2) -> gymnasium.Env[Any, Any]:
    return DelayedObservation(gymnasium.make("Pendulum-v1"), kind="fixed", max=max_delay, seed=0)


def test_a_python_actor_trains_pendulum_under_a_fixed_delay(bin_path: Any, tmp_path: Path) -> None:
    served = Learner(bin_path("delayrl-learner"), tmp_path / "run", total=8000)
    try:
        with delayrl.Client(served.address) as client:
            stats = delayrl.Actor(client, pendulum(), seed=0).run(steps=50_000)
        assert stats.run_finished, "the actor stops when the learner's run is over"
        assert served.proc.wait(timeout=60) == 0, "".join(served.stderr)
    finally:
        served.stop()
    returns = stats.returns
    assert len(returns) >= 25, returns
    # Warm-up episodes act uniformly at random; the last ones act with the policy.
    random, trained = np.mean(returns[:5]), np.mean(returns[-5:])
    assert trained > random + 400, (random, trained, returns)
    assert trained > -700, (random, trained, returns)
    # The run directory records the env the actor described and how it is scored.
    config = (served.run_dir / "config.toml").read_text()
    assert 'id = "external"' in config and 'name = "Pendulum-v1"' in config, config
    note = json.loads((served.run_dir / "external_env.json").read_text())
    assert note["env"]["obs_dim"] == 3 and note["delay"] == "fixed:2"
    assert note["evaluation"].startswith("off")
    with (served.run_dir / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows and all(r["eval_return"] == "NaN" for r in rows), rows
    assert float(rows[-1]["train_return"]) > random + 400, rows[-1]
    assert (served.run_dir / "learning_curve.png").read_bytes().startswith(b"\x89PNG")

    # Resumed, the run knows its env from its config.toml: it serves its policy with
    # no actor to describe the env again.
    resumed = Learner(
        bin_path("delayrl-learner"), served.run_dir, total=8000, extra=("--resume", "--keep-serving")
    )
    try:
        with delayrl.Client(resumed.address) as client:
            snapshot = client.get_policy()
            assert snapshot.spec.obs_dim == 3 and snapshot.spec.max_delay == 2
            # An actor that comes to the finished run learns that it is over, and
            # steps nothing.
            late = delayrl.Actor(client, pendulum(), seed=3).run(steps=100)
            assert late.run_finished and late.steps == 0, late
    finally:
        resumed.stop()

    # Exported (no reference episode: the learner cannot step the env), the policy runs
    # with numpy and acts far better than at random.
    out = tmp_path / "exported"
    done = subprocess.run(
        [str(bin_path("delayrl-learner")), "export", "--run", str(served.run_dir), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "no reference.json" in done.stdout, done.stdout
    assert not (out / "reference.json").exists()
    policy = delayrl.Policy.load(out)
    env = pendulum()
    obs, info = env.reset(seed=1)
    policy.reset(obs)
    total, ended = 0.0, False
    while not ended:
        obs, reward, terminated, truncated, info = env.step(policy.act(obs, info["delay"]))
        total += float(reward)
        ended = terminated or truncated
    assert total > random + 400, (total, random)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Gate(gymnasium.Wrapper[Any, Any, Any, Any]):
    """Steps while open; closed, ``step`` waits for it to open again, so the test stops
    the actor's steps (and so the run's) where it chooses. ``waiting`` is set while a
    step waits; ``steps`` counts the steps taken."""

    def __init__(self, env: gymnasium.Env[Any, Any]) -> None:
        super().__init__(env)
        self.is_open, self.waiting = threading.Event(), threading.Event()
        self.is_open.set()
        self.steps = 0

    def step(self, action: Any) -> Any:
        if not self.is_open.is_set():
            self.waiting.set()
            self.is_open.wait()
            self.waiting.clear()
        self.steps += 1
        return super().step(action)


class CountingClient(delayrl.Client):
    """A client that counts its ``Status`` calls refused as ``UNAVAILABLE``: the actor
    asks for the status first on every (re)connection attempt, so a refused one is an
    attempt that found no learner and, if the actor goes on, a retry."""

    def __init__(self, address: str) -> None:
        super().__init__(address)
        self.unavailable = 0

    def status(self) -> delayrl.Status:
        try:
            return super().status()
        except delayrl.RpcError as e:
            if e.code == "UNAVAILABLE":
                self.unavailable += 1
            raise


def wait_for(what: str, done: Any, limit: float, context: Any) -> None:
    """Polls ``done()`` until true; fails naming ``what`` and ``context()`` after
    ``limit`` seconds."""
    deadline = time.monotonic() + limit
    while not done():
        assert time.monotonic() < deadline, f"{what}: not within {limit:.0f} s; {context()}"
        time.sleep(0.05)


def test_a_python_actor_outlives_a_killed_learner_that_resumes(bin_path: Any, tmp_path: Path) -> None:
    binary, run_dir = bin_path("delayrl-learner"), tmp_path / "run"
    listen = f"127.0.0.1:{free_port()}"
    every = ("--set", "run.checkpoint_every=400")
    total = 2400
    first = Learner(binary, run_dir, total=total, extra=every, listen=listen)
    result: dict[str, Any] = {}
    gate = Gate(pendulum())
    client = CountingClient(first.address)

    def act() -> None:
        try:
            with client:
                result["stats"] = delayrl.Actor(client, gate, seed=0).run(
                    steps=50_000, give_up_after=60.0
                )
        except BaseException as e:  # reported by the test below
            result["error"] = e

    actor = threading.Thread(target=act, daemon=True)
    actor.start()
    second = None
    try:
        wait_for(
            "a checkpoint",
            lambda: (run_dir / "checkpoints" / "latest").exists(),
            120,
            lambda: (result, "".join(first.stderr)),
        )
        # The actor stopped mid-run before the kill, whatever this machine's speed: the
        # learner has at most the steps the actor took, fewer than the run's.
        gate.is_open.clear()
        wait_for(
            "the actor waits at its gate",
            lambda: gate.waiting.is_set() or not actor.is_alive(),
            60,
            lambda: (result, "".join(first.stderr)),
        )
        assert actor.is_alive() and gate.steps < total, (
            f"the run was over before the actor was stopped ({gate.steps} steps, {result}): "
            f"make the run longer; {''.join(first.stderr)}"
        )
        first.proc.send_signal(signal.SIGKILL)
        first.proc.wait(timeout=10)
        first.drained(timeout=10)
        assert not any("run finished" in line for line in first.stderr), "".join(first.stderr)
        # The actor steps on, its calls fail (UNAVAILABLE) and it retries: seen when a
        # reconnection attempt finds no learner, and the actor is still there.
        gate.is_open.set()
        wait_for(
            "the actor retries while the learner is down",
            lambda: client.unavailable >= 1 or not actor.is_alive(),
            60,
            lambda: result,
        )
        assert actor.is_alive() and "error" not in result, result
        # The same run resumed on the same address: the actor finds it by itself.
        second = Learner(binary, run_dir, total=total, extra=("--resume", *every), listen=listen)
        actor.join(timeout=240)
        assert not actor.is_alive(), "the actor did not finish: " + "".join(second.stderr)
        assert "error" not in result, (result, "".join(second.stderr))
        assert second.proc.wait(timeout=60) == 0, "".join(second.stderr)
    finally:
        gate.is_open.set()
        first.stop()
        if second is not None:
            second.stop()
    stats = result["stats"]
    assert stats.run_finished, stats
    assert stats.connections >= 2, stats
    assert stats.steps >= total - 400, stats
    # Everything the actor sent the resumed learner was taken: none refused, no gap.
    log = "".join(second.stderr)
    end = next((line for line in log.splitlines() if "run finished" in line), None)
    assert end is not None, log
    assert "rejected_batches=0" in end and "gaps=0" in end, end


class CrashAt(gymnasium.Wrapper[Any, Any, Any, Any]):
    """An env whose step ``at`` raises, as if the actor's process died there."""

    def __init__(self, env: gymnasium.Env[Any, Any], at: int) -> None:
        super().__init__(env)
        self.at, self.t = at, 0

    def step(self, action: Any) -> Any:
        self.t += 1
        if self.t == self.at:
            raise RuntimeError("the actor died")
        return super().step(action)


def test_a_restarted_actor_of_the_same_id_starts_above_its_old_episodes(learner: Learner) -> None:
    """An actor that died mid-episode leaves it open at the learner; a new ``Actor``
    with its id (the restarted process) numbers its episodes above the old one's, so
    the learner takes none of their steps for duplicates of the open episode's."""
    with delayrl.Client(learner.address) as client:
        crash = CrashAt(gymnasium.make("Pendulum-v1"), at=150)
        crashing = DelayedObservation(crash, kind="fixed", max=2, seed=0)
        with pytest.raises(RuntimeError, match="died"):
            delayrl.Actor(client, crashing, actor_id=31, seed=0, batch=8).run(steps=300)
        two = delayrl.Actor(client, pendulum(), actor_id=31, seed=1, batch=8).run(steps=300)
        assert two.connections == 1 and two.lost_records == 0, two
        # Every step of the new life reaches the replay (duplicates would not).
        deadline = time.monotonic() + 60
        status = client.status()
        while status.env_steps < two.steps:
            assert time.monotonic() < deadline, (status, two, "".join(learner.stderr))
            time.sleep(0.05)
            status = client.status()
        assert status.counters["duplicates"] == 0, status
        assert status.counters["rejected_batches"] == 0, status


def test_an_actor_gives_up_on_a_learner_that_is_not_there() -> None:
    with delayrl.Client(f"grpc://127.0.0.1:{free_port()}", timeout=2.0) as client:
        start = time.monotonic()
        with pytest.raises(delayrl.RpcError) as e:
            delayrl.Actor(client, pendulum()).run(steps=10, give_up_after=1.0)
        assert e.value.code == "UNAVAILABLE", e.value
        # It retried until give_up_after had passed, not just once.
        assert time.monotonic() - start >= 1.0
        with pytest.raises(ValueError, match="give_up_after"):
            delayrl.Actor(client, pendulum()).run(steps=10, give_up_after=-1)


class WidensAt(gymnasium.ObservationWrapper[Any, Any, Any]):
    """A broken env: from step ``at`` on, its observations have one value too many."""

    def __init__(self, env: gymnasium.Env[Any, Any], at: int) -> None:
        super().__init__(env)
        self.at, self.t = at, 0

    def reset(self, **kwargs: Any) -> Any:
        self.t = 0
        return super().reset(**kwargs)

    def step(self, action: Any) -> Any:
        self.t += 1
        return super().step(action)

    def observation(self, observation: Any) -> Any:
        return np.append(observation, 1.0) if self.t >= self.at else observation


class NanAt(WidensAt):
    """A broken env: at step ``at`` its observation is NaN."""

    def observation(self, observation: Any) -> Any:
        return np.full_like(observation, np.nan) if self.t == self.at else observation


def test_the_learner_refuses_a_broken_actors_records_with_a_clear_status(learner: Learner) -> None:
    with delayrl.Client(learner.address) as client:
        # Wrong width: the packet of step 3 has 4 values for the described 3.
        wide = DelayedObservation(WidensAt(gymnasium.make("Pendulum-v1"), at=3), kind="fixed", max=0)
        with pytest.raises(delayrl.RpcError) as e:
            delayrl.Actor(client, wide, actor_id=11, batch=8).run(steps=100)
        assert e.value.code == "INVALID_ARGUMENT", e.value
        assert "packets[0].obs: width 4, this run's env has 3" in e.value.details, e.value

        # NaN in an observation.
        nan = DelayedObservation(NanAt(gymnasium.make("Pendulum-v1"), at=5), kind="fixed", max=0)
        with pytest.raises(delayrl.RpcError) as e:
            delayrl.Actor(client, nan, actor_id=12, batch=8).run(steps=100)
        assert e.value.code == "INVALID_ARGUMENT", e.value
        assert "NaN" in e.value.details or "finite" in e.value.details, e.value

        # Steps out of order within an episode.
        run_id = client.status().run_id
        stream = _Stream(client, run_id, 13)
        try:
            stream.max_in_flight = 1

            def record(step: int) -> Any:
                return pb.StepRecord(
                    key=pb.EpisodeKey(actor_id=13, env_id=0, episode_id=0),
                    step=step,
                    action=[0.0],
                    policy_version=1,
                )

            stream.send([record(0), record(1)])
            stream.send([record(1)])
            with pytest.raises(delayrl.RpcError) as e:
                stream.wait_all()
            assert e.value.code == "INVALID_ARGUMENT", e.value
            assert "step 1 of episode 0 after step 1" in e.value.details, e.value
        finally:
            stream.close()

        # Another env than the run's: refused as a failed precondition, named.
        other = DelayedObservation(gymnasium.make("MountainCarContinuous-v0"), kind="fixed", max=0)
        with pytest.raises(delayrl.RpcError) as e:
            delayrl.Actor(client, other, actor_id=14).run(steps=10)
        assert e.value.code == "FAILED_PRECONDITION", e.value
        assert "Pendulum-v1" in e.value.details and "MountainCarContinuous-v0" in e.value.details

        # The learner counted the refusals and keeps serving.
        status = client.status()
        assert status.counters["rejected_batches"] >= 4, (status, "".join(learner.stderr))
        assert status.run_id == run_id


def test_an_actor_needs_the_delay_wrapper_and_box_spaces(learner: Learner) -> None:
    with delayrl.Client(learner.address) as client:
        with pytest.raises(ValueError, match="DelayedObservation"):
            delayrl.Actor(client, gymnasium.make("Pendulum-v1"))
        with pytest.raises(ValueError, match="action space must be a 1-D Box"):
            delayrl.Actor(client, DelayedObservation(gymnasium.make("CartPole-v1"), max=1))
        with pytest.raises(ValueError, match="steps, episodes"):
            delayrl.Actor(client, pendulum()).run()
