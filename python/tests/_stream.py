"""A scripted stream of packets for ``Act`` sessions and policies, with what an agent
holds at each step (``õ_t``, ``δ_t``) computed independently of the code under test."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from delayrl import Packet


@dataclass
class Step:
    """One step of a scripted episode: the packets that arrive at ``t``, and what the
    agent holds after them: ``obs`` (``õ_t``; ``None`` before the first packet) and
    ``delay`` (``δ_t``, the delay bound before the first packet)."""

    t: int
    packets: list[Packet]
    episode_start: bool
    first_obs: np.ndarray | None
    obs: np.ndarray | None
    delay: int


def scripted_stream(
    obs_dim: int, max_delay: int, kind: str, episodes: tuple[int, ...] = (30, 25), seed: int = 0
) -> list[Step]:
    """Episodes of made-up states whose packets arrive as delayrl's delay model says:
    ``fixed`` (every packet ``max_delay`` steps late) or ``unfixed`` (a ±1 walk of the
    delay on ``[0, max_delay]``, packets in order, several at once after a drop)."""
    rng = np.random.default_rng(seed)
    steps: list[Step] = []
    for length in episodes:
        states = rng.normal(0.0, 0.5, size=(length, obs_dim))
        d = max_delay
        sent = -1  # the newest origin delivered so far
        for t in range(length):
            if kind == "unfixed" and t > 0:
                d = int(np.clip(d + rng.integers(-1, 2), 0, max_delay))
            arriving = list(range(sent + 1, t - d + 1))
            packets = [
                Packet(k, states[k], reward=0.01 * k, sensed_at_ns=1000 * k) for k in arriving
            ]
            sent = max(sent, t - d)
            newest = sent if sent >= 0 else None
            steps.append(
                Step(
                    t=t,
                    packets=packets,
                    episode_start=t == 0,
                    first_obs=states[0] if t == 0 else None,
                    obs=None if newest is None else states[newest],
                    delay=max_delay if newest is None else min(t - newest, max_delay),
                )
            )
    return steps
