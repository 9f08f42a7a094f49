"""Types shared by the client, the Gymnasium wrappers and the external actor."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Packet:
    """One observation on its way to the agent (``delayrl.v1.Packet``).

    ``origin_step`` is the env step whose true state ``obs`` carries, ``sensed_at_ns``
    the sensing host's ``CLOCK_MONOTONIC`` when it was produced, and ``reward`` the
    reward of the step ``origin_step - 1 -> origin_step`` (0 for ``origin_step`` 0).
    """

    origin_step: int
    obs: np.ndarray
    reward: float = 0.0
    sensed_at_ns: int = field(default=0)
