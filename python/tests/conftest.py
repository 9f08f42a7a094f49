"""Shared fixtures: where delayrl's binaries are.

``DELAYRL_BIN_DIR`` (set by the Rust test that runs this suite inside
``cargo test --workspace``) names the folder of the binaries under test; without it,
the newest of ``target/debug`` and ``target/release`` that holds the binary is used.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def find_binary(name: str) -> Path:
    """The path of delayrl binary ``name`` (e.g. ``delayrl-env``)."""
    env_dir = os.environ.get("DELAYRL_BIN_DIR")
    if env_dir:
        path = Path(env_dir) / name
        if not path.is_file():
            raise FileNotFoundError(f"{path} does not exist (DELAYRL_BIN_DIR={env_dir})")
        return path
    found = [REPO / "target" / p / name for p in ("debug", "release")]
    found = [p for p in found if p.is_file()]
    if not found:
        raise FileNotFoundError(
            f"no {name} in target/debug or target/release: build it with cargo first"
        )
    return max(found, key=lambda p: p.stat().st_mtime)


@pytest.fixture(scope="session")
def bin_path():
    """``bin_path("delayrl-env")``: the binary's path."""
    return find_binary
