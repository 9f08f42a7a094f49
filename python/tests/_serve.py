"""Real delayrl processes for the tests: ``delayrl-learner serve`` on a free port of
127.0.0.1, ``delayrl-actor`` feeding it, and the small runs they train.

Every process is started by a context manager (or a fixture built on one) that stops
it whatever happens: SIGTERM, then SIGKILL after a grace period.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

START_TIMEOUT_S = 60.0
STOP_GRACE_S = 10.0


def write_config(
    path: Path,
    *,
    method: str = "augmented-mlp",
    algo: str = "sac",
    delay: str = "fixed",
    max_delay: int = 2,
    start: str = "repeat-first",
    activation: str = "relu",
    total_steps: int = 1_000_000,
    warmup_steps: int = 200,
) -> Path:
    """A small run's config: InvertedPendulum-v4, ``[32, 32]`` networks, a snapshot
    every 10 updates, one evaluation episode at the end."""
    path.write_text(
        f"""[env]
id = "InvertedPendulum-v4"
delay = {{ kind = "{delay}", max = {max_delay} }}
start = "{start}"

[agent]
method = "{method}"
algo = "{algo}"
hidden = [32, 32]
activation = "{activation}"
batch_size = 32

[run]
seed = 0
total_steps = {total_steps}
warmup_steps = {warmup_steps}
eval_every = {total_steps}
eval_episodes = 1

[distributed]
publish_every = 10
actor_batch = 8
""",
        encoding="utf-8",
    )
    return path


def stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM, then SIGKILL if ``proc`` has not exited after the grace period."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


class Served:
    """A running ``delayrl-learner serve``: its ``address`` (``grpc://…`` or
    ``grpcs://…``), ``run_id``, ``run_dir`` and log."""

    def __init__(
        self, proc: subprocess.Popen[bytes], address: str, run_id: str, run_dir: Path, log: Path
    ):
        self.proc = proc
        self.address = address
        self.run_id = run_id
        self.run_dir = run_dir
        self.log_path = log

    def log(self) -> str:
        """The learner's stderr so far (for failure messages)."""
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def wait(self, timeout: float) -> int:
        """Waits for the learner to exit by itself; its exit code."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"serve did not exit in {timeout} s; its log:\n{self.log()}"
            ) from None


@contextmanager
def serve(
    learner: Path,
    workdir: Path,
    config: Path,
    run_id: str,
    extra: Sequence[str] = (),
) -> Iterator[Served]:
    """``delayrl-learner serve`` on ``127.0.0.1:0`` (gRPC only) for the run in
    ``config``, its run directory under ``workdir``; stopped on exit."""
    run_dir = workdir / f"run-{run_id}"
    log = workdir / f"serve-{run_id}.log"
    args = [
        str(learner),
        "serve",
        "--listen",
        "127.0.0.1:0",
        "--no-shm",
        "--run-id",
        run_id,
        "--run-dir",
        str(run_dir),
        "--config",
        str(config),
        "--no-progress",
        *extra,
    ]
    with open(log, "wb") as err:
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=err)
    try:
        lines: queue.Queue[str | None] = queue.Queue()

        def read() -> None:
            assert proc.stdout is not None
            for raw in proc.stdout:
                lines.put(raw.decode("utf-8", errors="replace").rstrip("\n"))
            lines.put(None)

        threading.Thread(target=read, daemon=True).start()
        deadline = time.monotonic() + START_TIMEOUT_S
        address = None
        while address is None:
            try:
                line = lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                line = None
            if line is None:
                raise AssertionError(
                    f"serve did not start listening; its log:\n{log.read_text(errors='replace')}"
                )
            for scheme in ("grpc", "grpcs"):
                prefix = f"listening on {scheme}://"
                if line.startswith(prefix):
                    address = f"{scheme}://{line[len(prefix) :]}"
        yield Served(proc, address, run_id, run_dir, log)
    finally:
        stop(proc)


def run_actor(
    actor: Path, address: str, workdir: Path, actor_id: int = 1, timeout: float = 120.0
) -> str:
    """Runs ``delayrl-actor`` against ``address`` until the run finishes; its report
    (one JSON line). Fails with the actor's log if it does not succeed."""
    log = workdir / f"actor-{actor_id}-{os.getpid()}.log"
    with open(log, "wb") as err:
        proc = subprocess.Popen(
            [
                str(actor),
                "--learner",
                address,
                "--actor-id",
                str(actor_id),
                "--give-up-after",
                "30",
            ],
            stdout=subprocess.PIPE,
            stderr=err,
        )
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        raise AssertionError(
            f"the actor did not finish in {timeout} s; its log:\n{log.read_text()}"
        ) from None
    finally:
        stop(proc)
    if proc.returncode != 0:
        raise AssertionError(f"the actor failed ({proc.returncode}); its log:\n{log.read_text()}")
    return out.decode()
