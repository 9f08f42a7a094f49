"""``delayrl.Policy`` (numpy) against the learner's own actor, and its file formats."""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _serve import serve, write_config
from _stream import scripted_stream

from delayrl import Client, DelayrlError, Policy, PolicySnapshot, UnsupportedPolicyError
from delayrl import safetensors as st

BinPath = Callable[[str], Path]
TOLERANCE = 1e-5


# --- the numpy policy against the learner's Act sessions -------------------------------


@pytest.mark.parametrize(
    ("method", "algo", "delay", "start", "activation"),
    [
        ("augmented-mlp", "sac", "fixed", "repeat-first", "relu"),
        ("delay-aware", "td3", "unfixed", "repeat-first", "relu"),
        ("vanilla", "ddpg", "fixed", "zeros", "relu"),
        ("reconciled-critic", "sac", "unfixed", "repeat-first", "tanh"),
        ("prediction", "sac", "unfixed", "repeat-first", "relu"),
        ("prediction-detached", "td3", "fixed", "zeros", "tanh"),
        ("encoding", "ddpg", "unfixed", "repeat-first", "relu"),
        ("encoding-detached", "sac", "fixed", "repeat-first", "relu"),
        ("symmetric", "td3", "unfixed", "repeat-first", "tanh"),
    ],
)
def test_the_snapshot_policy_acts_as_the_learner(
    bin_path: BinPath,
    tmp_path: Path,
    method: str,
    algo: str,
    delay: str,
    start: str,
    activation: str,
) -> None:
    config = write_config(
        tmp_path / "run.toml",
        method=method,
        algo=algo,
        delay=delay,
        max_delay=3,
        start=start,
        activation=activation,
    )
    with serve(
        bin_path("delayrl-learner"), tmp_path, config, f"py-parity-{os.getpid()}"
    ) as learner:
        with Client(learner.address, timeout=10) as client:
            snapshot = client.get_policy()
            policy = Policy.from_snapshot(snapshot)
            assert (policy.version, policy.run_id) == (snapshot.version, learner.run_id)
            steps = scripted_stream(obs_dim=4, max_delay=3, kind=delay, episodes=(30, 25), seed=11)
            with client.act_session(deterministic=True, policy_version=snapshot.version) as session:
                for s in steps:
                    want = session.act(
                        s.packets, episode_start=s.episode_start, first_obs=s.first_obs
                    )
                    assert session.last_delay == s.delay, f"step {s.t}"
                    if s.episode_start:
                        policy.reset(s.first_obs)
                    got = policy.act(s.obs, s.delay)
                    assert got.shape == want.shape == (1,)
                    np.testing.assert_allclose(
                        got, want, rtol=0, atol=TOLERANCE, err_msg=f"step {s.t}"
                    )


# --- exported policies ---------------------------------------------------------------


# Every method with an MLP actor, with the algorithm, delay model, start policy and
# activation varied across them.
MLP_RUNS = [
    ("vanilla", "ddpg", "fixed", "zeros", "relu"),
    ("reconciled-critic", "sac", "unfixed", "repeat-first", "tanh"),
    ("augmented-mlp", "sac", "fixed", "repeat-first", "relu"),
    ("prediction", "td3", "unfixed", "repeat-first", "relu"),
    ("prediction-detached", "sac", "fixed", "zeros", "tanh"),
    ("encoding", "ddpg", "unfixed", "repeat-first", "relu"),
    ("encoding-detached", "sac", "fixed", "repeat-first", "relu"),
    ("symmetric", "td3", "unfixed", "repeat-first", "tanh"),
    ("delay-aware", "td3", "unfixed", "repeat-first", "relu"),
]


@pytest.fixture(scope="module")
def trained_runs(bin_path: BinPath, tmp_path_factory: pytest.TempPathFactory) -> Mapping[str, Path]:
    """Run directories of short one-process trainings (with a final checkpoint), by
    method."""
    runs = {}
    for method, algo, delay, start, activation in MLP_RUNS:
        d = tmp_path_factory.mktemp(method)
        config = write_config(
            d / "run.toml",
            method=method,
            algo=algo,
            delay=delay,
            max_delay=2,
            start=start,
            activation=activation,
            total_steps=400,
            warmup_steps=200,
        )
        done = subprocess.run(
            [
                str(bin_path("delayrl-learner")),
                "train",
                "--in-process",
                "--no-progress",
                "--config",
                str(config),
                "--run-dir",
                str(d / "run"),
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, f"{method}: training failed:\n{done.stderr[-3000:]}"
        runs[method] = d / "run"
    return runs


@pytest.mark.parametrize("method", [run[0] for run in MLP_RUNS])
def test_an_exported_policy_reproduces_its_reference_episodes(
    bin_path: BinPath, trained_runs: Mapping[str, Path], tmp_path: Path, method: str
) -> None:
    """The numpy policy of ``delayrl-learner export``'s files acts as the learner's own
    actor did over the reference's episodes (the TorchScript module ``policy.pt`` is
    checked against the same reference in ``learner/src/export.rs``'s tests, through
    libtorch: this project's lean torch wheel cannot be imported in Python)."""
    out = tmp_path / "exported"
    done = subprocess.run(
        [
            str(bin_path("delayrl-learner")),
            "export",
            "--run",
            str(trained_runs[method]),
            "--out",
            str(out),
            "--reference-steps",
            "150",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, f"export failed ({done.returncode}):\n{done.stderr[:3000]}"
    assert {p.name for p in out.iterdir()} == {
        "policy.json",
        "policy.safetensors",
        "policy.pt",
        "reference.json",
    }
    policy = Policy.load(out)
    assert policy.spec.method == method and policy.env_steps == 400
    assert policy.run_id == "run"
    reference = json.loads((out / "reference.json").read_text())
    assert reference["deterministic"] is True
    steps = reference["steps"]
    assert len(steps) == 150
    rows = np.array([s["input"] for s in steps])
    assert np.ptp(rows, axis=0).max() > 1e-3, "the policy's inputs vary"
    for s in steps:
        if s["t"] == 0:
            policy.reset(s["first_obs"])
        where = f"episode {s['episode']} t={s['t']}"
        np.testing.assert_allclose(
            policy.input_row(s["obs"], s["delay"]),
            s["input"],
            rtol=0,
            atol=1e-6,
            err_msg=f"input at {where}",
        )
        np.testing.assert_allclose(
            policy.act(s["obs"], s["delay"]),
            s["action"],
            rtol=0,
            atol=TOLERANCE,
            err_msg=f"action at {where}",
        )


def test_a_sequence_policy_is_refused_with_a_pointer_to_torchscript(
    bin_path: BinPath, tmp_path: Path
) -> None:
    config = write_config(
        tmp_path / "run.toml", method="augmented-rnn", total_steps=300, warmup_steps=200
    )
    learner = str(bin_path("delayrl-learner"))
    train = [learner, "train", "--in-process", "--no-progress", "--config", str(config)]
    done = subprocess.run(
        [*train, "--run-dir", str(tmp_path / "run")], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    out = tmp_path / "exported"
    export = [learner, "export", "--run", str(tmp_path / "run"), "--out", str(out)]
    done = subprocess.run(export, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    meta = json.loads((out / "policy.json").read_text())
    assert meta["network"]["trunk"] == "gru"
    assert [s["name"] for s in meta["input"]["layout"]] == ["window_seen", "window_actions"]
    with pytest.raises(UnsupportedPolicyError, match="policy.pt"):
        Policy.load(out)


# --- a policy folder written here, per docs/policy-export.md ---------------------------


def write_safetensors(
    path: Path, tensors: Mapping[str, np.ndarray], metadata: Mapping[str, str] | None = None
) -> None:
    """A safetensors file (this test's own writer): the header padded to 8 bytes."""
    names = {np.dtype("<f4"): "F32", np.dtype("<f8"): "F64"}
    header: dict[str, Any] = {"__metadata__": dict(metadata)} if metadata else {}
    data = bytearray()
    for name, t in tensors.items():
        raw = np.ascontiguousarray(t).astype(t.dtype.newbyteorder("<")).tobytes()
        header[name] = {
            "dtype": names[t.dtype.newbyteorder("<")],
            "shape": list(t.shape),
            "data_offsets": [len(data), len(data) + len(raw)],
        }
        data += raw
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    path.write_bytes(len(text).to_bytes(8, "little") + text + bytes(data))


def encode_header(header: Any) -> bytes:
    text = json.dumps(header).encode()
    return len(text).to_bytes(8, "little") + text


def mlp_tensors(prefix: str, widths: list[int], rng: np.random.Generator) -> dict[str, np.ndarray]:
    out = {}
    for i, (n_in, n_out) in enumerate(itertools.pairwise(widths)):
        out[f"{prefix}/l{i}/weight"] = rng.normal(0, 1 / math.sqrt(n_in), (n_out, n_in)).astype(
            np.float32
        )
        out[f"{prefix}/l{i}/bias"] = rng.normal(0, 0.1, n_out).astype(np.float32)
    return out


def policy_json(method: str = "delay-aware", algo: str = "sac") -> dict[str, Any]:
    """A ``policy.json`` for a 4-wide observation, 2-wide action, H = 2, T = 2."""
    aug = method != "vanilla"
    layout: list[dict[str, Any]] = [
        {"name": "obs", "offset": 0, "length": 4, "transform": "identity"}
    ]
    if aug:
        layout.append(
            {
                "name": "history",
                "offset": 4,
                "length": 4,
                "transform": "normalise-action",
                "shape": [2, 2],
            }
        )
    if method == "delay-aware":
        layout.append({"name": "delay", "offset": 8, "length": 1, "transform": "divide", "by": 2.0})
    width = sum(s["length"] for s in layout)
    return {
        "format": "delayrl.policy/1",
        "run": "r",
        "env_steps": 12,
        "checkpoint": "step-12",
        "method": method,
        "algo": algo,
        "obs_dim": 4,
        "action_dim": 2,
        "history": 2,
        "window": 0,
        "hidden": [8, 8],
        "activation": "tanh",
        "action_low": [-1.0, 0.0],
        "action_high": [3.0, 1.0],
        "start": "repeat-first",
        "max_delay": 2,
        "exploration_noise": 0.2,
        "env": {"id": "X-v0", "delay": {"kind": "fixed", "max": 2}},
        "input": {"width": width, "layout": layout},
        "network": {
            "trunk": "flat",
            "aux": "none",
            "mlps": {"head": ["actor/head/l0", "actor/head/l1", "actor/head/l2"]},
            "head_output": "sac-mean-log-std" if algo == "sac" else "tanh",
        },
        "action": {"mid": [1.0, 0.5], "half": [2.0, 0.5]},
    }


def write_policy(folder: Path, meta: Mapping[str, Any], tensors: Mapping[str, np.ndarray]) -> Path:
    folder.mkdir(exist_ok=True)
    (folder / "policy.json").write_text(json.dumps(meta), encoding="utf-8")
    write_safetensors(folder / "policy.safetensors", tensors)
    return folder


def head_tensors(width: int, out: int, seed: int = 0) -> dict[str, np.ndarray]:
    return mlp_tensors("actor/head", [width, 8, 8, out], np.random.default_rng(seed))


def reference_act(
    tensors: Mapping[str, np.ndarray], x: np.ndarray, mid: np.ndarray, half: np.ndarray
) -> np.ndarray:
    """The documented forward pass in float64: a tanh MLP head, SAC's tanh(mean)."""
    h = x.astype(np.float64)
    for i in range(3):
        h = (
            tensors[f"actor/head/l{i}/weight"].astype(np.float64) @ h
            + tensors[f"actor/head/l{i}/bias"]
        )
        if i < 2:
            h = np.tanh(h)
    return mid + half * np.tanh(h[: len(mid)])


def test_a_written_policy_folder_acts_as_documented(tmp_path: Path) -> None:
    meta = policy_json()
    tensors = head_tensors(9, 4)
    policy = Policy.load(write_policy(tmp_path / "p", meta, tensors))
    assert (policy.run_id, policy.env_steps, policy.version) == ("r", 12, None)
    assert policy.spec.env == {"id": "X-v0", "delay": {"kind": "fixed", "max": 2}}
    mid, half = np.array([1.0, 0.5]), np.array([2.0, 0.5])
    rng = np.random.default_rng(1)
    first = rng.normal(size=4)
    policy.reset(first)
    history = [np.zeros(2), np.zeros(2)]
    for t in range(8):
        obs = None if t < 2 else rng.normal(size=4)
        delay = 2 if t < 3 else int(rng.integers(0, 3))
        seen = first if obs is None else obs
        x = np.concatenate([seen, ((np.array(history) - mid) / half).ravel(), [delay / 2.0]])
        np.testing.assert_allclose(policy.input_row(obs, delay), x, atol=1e-6)
        want = reference_act(tensors, x, mid, half)
        got = policy.act(obs, delay)
        np.testing.assert_allclose(got, want, atol=1e-5)
        assert np.all(got >= [-1.0, 0.0]) and np.all(got <= [3.0, 1.0])
        history = [history[1], got]


def test_sampled_actions_follow_the_rng_and_stay_in_bounds(tmp_path: Path) -> None:
    for algo in ("sac", "td3"):
        meta = policy_json(algo=algo)
        tensors = head_tensors(9, 4 if algo == "sac" else 2, seed=2)
        policy = Policy.load(write_policy(tmp_path / algo, meta, tensors))

        def episode(seed: int, deterministic: bool = False, p: Policy = policy) -> np.ndarray:
            p.reset(np.zeros(4))
            rng = np.random.default_rng(seed)
            return np.array(
                [
                    p.act(np.full(4, 0.1 * t), 1, deterministic=deterministic, rng=rng)
                    for t in range(20)
                ]
            )

        a, b, c = episode(7), episode(7), episode(8)
        assert np.array_equal(a, b) and not np.array_equal(a, c)
        assert not np.allclose(a, episode(0, deterministic=True))
        assert np.all(a >= [-1.0, 0.0]) and np.all(a <= [3.0, 1.0])
        with pytest.raises(ValueError, match="rng: sampled actions need a numpy.random.Generator"):
            policy.act(None, 1, deterministic=False)


def test_policy_arguments_are_checked(tmp_path: Path) -> None:
    policy = Policy.load(write_policy(tmp_path / "p", policy_json(), head_tensors(9, 4)))
    with pytest.raises(DelayrlError, match="reset"):
        policy.act(None, 2)
    with pytest.raises(ValueError, match=r"first_obs: expected shape \(4,\)"):
        policy.reset(np.zeros(3))
    policy.reset()
    with pytest.raises(ValueError, match=r"obs\[1\] = nan is not a finite f32"):
        policy.act([0.0, np.nan, 0.0, 0.0], 0)
    with pytest.raises(ValueError, match="delay: delay-aware reads"):
        policy.act(None)
    with pytest.raises(ValueError, match=r"delay: 3 is not in 0..=2"):
        policy.act(None, 3)
    with pytest.raises(ValueError, match="delay: expected an integer"):
        policy.act(None, 1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="directory"):
        Policy.load(tmp_path / "absent")
    # A method that does not read δ_t needs none.
    plain = Policy.load(write_policy(tmp_path / "v", policy_json("vanilla"), head_tensors(4, 4)))
    plain.reset()
    assert plain.act(np.zeros(4)).shape == (2,)
    with pytest.raises(ValueError, match=r"delay: -1 is not in 0..=2"):
        plain.act(np.zeros(4), -1)


def mutated(change: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    meta = policy_json()
    change(meta)
    return meta


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            lambda m: m.update(format="delayrl.policy/2"),
            "format 'delayrl.policy/2' is not 'delayrl.policy/1'",
        ),
        (lambda m: m.pop("obs_dim"), "obs_dim is missing"),
        (lambda m: m.update(obs_dim="4"), "obs_dim: '4' is not an integer"),
        (lambda m: m.update(method="magic"), "method: unknown method 'magic'"),
        (lambda m: m.update(algo="ppo"), "algo: unknown algorithm 'ppo'"),
        (lambda m: m.update(hidden=[]), "hidden: \\[\\]"),
        (lambda m: m.update(action_low=[-1.0]), "action_low: 2 finite bounds needed"),
        (
            lambda m: m.update(action_high=[-1.0, 1.0]),
            "every upper bound must exceed its lower bound",
        ),
        (lambda m: m.update(exploration_noise=-1), "exploration_noise"),
        (lambda m: m["network"].update(trunk="conv"), "network.trunk: 'conv'"),
        (
            lambda m: m["network"].update(aux="encoder"),
            "network.aux: 'encoder', but delay-aware has 'none'",
        ),
        (
            lambda m: m["network"].update(head_output="tanh"),
            "network.head_output: 'tanh', but sac has",
        ),
        (lambda m: m["network"]["mlps"]["head"].pop(), "network.mlps.head"),
        (
            lambda m: m["network"]["mlps"].update(predictor=[]),
            "network.mlps: unknown networks \\['predictor'\\]",
        ),
        (lambda m: m["input"].update(width=7), "input.width: 7, but the spec's inputs are 9 wide"),
        (lambda m: m["input"]["layout"].pop(), "input.layout: expected 3 slices"),
        (lambda m: m["input"]["layout"][2].update(by=3.0), "input.layout \\(slice 2 by offset\\)"),
        (
            lambda m: m["input"]["layout"][1].update(transform="identity"),
            "input.layout \\(slice 1 by offset\\)",
        ),
        (
            lambda m: m["action"].update(half=[2.0, 0.0]),
            "action.half: every half-range must be > 0",
        ),
        (lambda m: m["action"].update(mid=[1.0]), "action: mid: expected 2 finite numbers"),
    ],
)
def test_an_inconsistent_policy_json_is_refused(
    tmp_path: Path, change: Callable[[dict[str, Any]], None], message: str
) -> None:
    folder = write_policy(tmp_path / "p", mutated(change), head_tensors(9, 4))
    with pytest.raises(DelayrlError, match=message):
        Policy.load(folder)


def test_sequence_methods_point_to_the_torchscript_module(tmp_path: Path) -> None:
    meta = mutated(lambda m: m.update(method="augmented-rnn", window=2))
    meta["network"]["trunk"] = "gru"
    with pytest.raises(UnsupportedPolicyError, match="sequence method.*policy.pt") as e:
        Policy.load(write_policy(tmp_path / "p", meta, head_tensors(9, 4)))
    assert isinstance(e.value, NotImplementedError) and isinstance(e.value, DelayrlError)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda t: t.pop("actor/head/l1/bias"), "missing \\['actor/head/l1/bias'\\]"),
        (
            lambda t: t.update({"actor/extra/l0/bias": np.zeros(2, np.float32)}),
            "unexpected \\['actor/extra/l0/bias'\\]",
        ),
        (
            lambda t: t.update({"actor/head/l0/weight": np.zeros((8, 8), np.float32)}),
            "'actor/head/l0/weight': shape \\[8, 8\\], the network needs \\[8, 9\\]",
        ),
        (
            lambda t: t["actor/head/l2/bias"].__setitem__(1, np.inf),
            "'actor/head/l2/bias': holds a value that is not finite",
        ),
    ],
)
def test_tensors_that_do_not_fit_the_network_are_refused(
    tmp_path: Path, change: Callable[[dict[str, np.ndarray]], None], message: str
) -> None:
    tensors = head_tensors(9, 4)
    change(tensors)
    with pytest.raises(DelayrlError, match=message):
        Policy.load(write_policy(tmp_path / "p", policy_json(), tensors))
    with pytest.raises(DelayrlError, match="policy.json: cannot read"):
        Policy.load(tmp_path)


def test_f64_tensors_load_as_f32(tmp_path: Path) -> None:
    tensors = head_tensors(9, 4)
    wide = {k: v.astype(np.float64) for k, v in tensors.items()}
    a = Policy.load(write_policy(tmp_path / "a", policy_json(), tensors))
    b = Policy.load(write_policy(tmp_path / "b", policy_json(), wide))
    for p in (a, b):
        p.reset(np.ones(4))
    assert np.array_equal(a.act(np.ones(4), 1), b.act(np.ones(4), 1))


# --- the safetensors reader ----------------------------------------------------------


def test_safetensors_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    tensors: dict[str, np.ndarray] = {
        "a/weight": rng.normal(size=(3, 5)).astype(np.float32),
        "a/bias": rng.normal(size=5).astype(np.float64),
        "scalar": np.array(2.5, dtype=np.float32),
        "empty": np.zeros((0, 3), dtype=np.float32),
        "cube": rng.normal(size=(2, 3, 4)).astype(np.float64),
    }
    path = tmp_path / "t.safetensors"
    write_safetensors(path, tensors, {"format": "pt", "note": "made here"})
    got, metadata = st.load_file_with_metadata(path)
    assert metadata == {"format": "pt", "note": "made here"}
    assert set(got) == set(tensors)
    for name, t in tensors.items():
        assert got[name].dtype == t.dtype and got[name].shape == t.shape, name
        assert np.array_equal(got[name], t), name
    assert not got["a/weight"].flags.writeable
    assert set(st.load_file(path)) == set(tensors)


def f32_entry(begin: int, end: int, shape: list[int] | None = None) -> dict[str, Any]:
    return {
        "dtype": "F32",
        "shape": shape if shape is not None else [(end - begin) // 4],
        "data_offsets": [begin, end],
    }


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\x01\x02", "2 bytes, fewer than the 8"),
        ((1 << 40).to_bytes(8, "little"), "a header of 1099511627776 bytes"),
        ((50).to_bytes(8, "little") + b"{}", "a header of 50 bytes in a file of 10"),
        ((4).to_bytes(8, "little") + b"\xff\xfe{}", "not UTF-8 JSON"),
        ((3).to_bytes(8, "little") + b"{x}", "not UTF-8 JSON"),
        (encode_header([1, 2]), "the header is not a JSON object"),
        ((24).to_bytes(8, "little") + b'{"a": 1, "a": 2}        ', "names 'a' twice"),
        (encode_header({"__metadata__": {"k": 1}}), "__metadata__ is not an object of strings"),
        (
            encode_header({"t": {"dtype": "F32", "shape": [1]}}),
            "expected exactly dtype, shape and data_offsets",
        ),
        (
            encode_header({"t": {"dtype": "F16", "shape": [1], "data_offsets": [0, 2]}}) + b"\0\0",
            "dtype F16 is not supported",
        ),
        (
            encode_header({"t": {"dtype": "Q7", "shape": [1], "data_offsets": [0, 4]}}) + b"\0" * 4,
            "unknown dtype 'Q7'",
        ),
        (
            encode_header({"t": {"dtype": "F32", "shape": [-1], "data_offsets": [0, 4]}})
            + b"\0" * 4,
            "shape \\[-1\\] is not a list of sizes",
        ),
        (
            encode_header({"t": {"dtype": "F32", "shape": [1], "data_offsets": [4, 0]}})
            + b"\0" * 4,
            "data_offsets \\[4, 0\\] is not \\[begin, end\\]",
        ),
        (
            encode_header({"t": f32_entry(0, 8, [3])}) + b"\0" * 8,
            "8 bytes for F32 \\[3\\] \\(needs 12\\)",
        ),
        (encode_header({"t": f32_entry(0, 8)}) + b"\0" * 4, "beyond the 4 bytes of data"),
        (
            encode_header({"a": f32_entry(0, 8), "b": f32_entry(4, 12)}) + b"\0" * 12,
            "overlaps the tensor before it",
        ),
        (
            encode_header({"a": f32_entry(0, 4), "b": f32_entry(8, 12)}) + b"\0" * 12,
            "leaves bytes 4..8 unused",
        ),
        (
            encode_header({"a": f32_entry(0, 4)}) + b"\0" * 8,
            "bytes 4..8 of the data belong to no tensor",
        ),
    ],
)
def test_malformed_safetensors_are_refused(tmp_path: Path, data: bytes, message: str) -> None:
    path = tmp_path / "bad.safetensors"
    path.write_bytes(data)
    with pytest.raises(
        DelayrlError, match=f"bad.safetensors: not a valid safetensors file: .*{message}"
    ):
        st.load_file(path)


def test_an_absent_safetensors_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DelayrlError, match="absent.safetensors: cannot read"):
        st.load_file(tmp_path / "absent.safetensors")


# --- malformed snapshots -------------------------------------------------------------


@pytest.fixture(scope="module")
def served_snapshot(bin_path: BinPath, tmp_path_factory: pytest.TempPathFactory) -> PolicySnapshot:
    d = tmp_path_factory.mktemp("snapshot")
    config = write_config(d / "run.toml", method="encoding", algo="td3")
    with serve(bin_path("delayrl-learner"), d, config, f"py-snap-{os.getpid()}") as learner:
        with Client(learner.address, timeout=10) as client:
            return client.get_policy()


def _copy(raw: Any) -> Any:
    msg = type(raw)()
    msg.CopyFrom(raw)
    return msg


def test_a_snapshot_round_trips_through_its_bytes(served_snapshot: PolicySnapshot) -> None:
    again = PolicySnapshot.from_proto(served_snapshot.raw.SerializeToString())
    assert again.spec == served_snapshot.spec
    assert all(np.array_equal(again.tensors[k], v) for k, v in served_snapshot.tensors.items())
    # The encoder methods carry their (never read) decoder: every tensor is accounted for.
    assert any(k.startswith("actor/decoder/") for k in again.tensors)
    Policy.from_snapshot(again)


def _drop_input(m: Any) -> None:
    m.ClearField("input")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (_drop_input, "input \\(the policy spec\\) is missing"),
        (lambda m: setattr(m.input, "method", "magic"), "input: method: unknown method 'magic'"),
        (lambda m: setattr(m.input, "activation", 0), "input.activation: unknown value 0"),
        (lambda m: setattr(m.input, "start", 9), "input.start: unknown value 9"),
        (lambda m: setattr(m.input, "window", 3), "input: window: encoding needs a window only if"),
        (lambda m: setattr(m.input, "obs_dim", 0), "input: obs_dim: 0 is not in"),
        (lambda m: setattr(m.input.env, "delay_kind", 0), "input.env.delay_kind: unknown value 0"),
        (lambda m: setattr(m.tensors[0], "dtype", 0), "tensors\\[0\\] .*dtype 0 is neither"),
        (
            lambda m: setattr(m.tensors[1], "data", m.tensors[1].data[:-4]),
            "tensors\\[1\\] .*bytes for shape",
        ),
        (lambda m: m.tensors[2].shape.__setitem__(0, -1), "tensors\\[2\\] .*negative dimension"),
        (
            lambda m: setattr(
                m.tensors[0], "data", np.full(len(m.tensors[0].data) // 4, np.nan, "<f4").tobytes()
            ),
            "tensors\\[0\\] .*value 0 is not finite",
        ),
        (
            lambda m: setattr(m.tensors[1], "name", m.tensors[0].name),
            "tensors\\[1\\] .*the name appears twice",
        ),
    ],
)
def test_malformed_snapshots_are_refused(
    served_snapshot: PolicySnapshot, change: Callable[[Any], None], message: str
) -> None:
    msg = _copy(served_snapshot.raw)
    change(msg)
    with pytest.raises(DelayrlError, match=f"policy snapshot.*{message}"):
        PolicySnapshot.from_proto(msg)


def test_a_snapshot_that_does_not_fit_its_network_is_refused(
    served_snapshot: PolicySnapshot,
) -> None:
    msg = _copy(served_snapshot.raw)
    msg.input.hidden.append(16)  # a third hidden layer the tensors do not have
    with pytest.raises(
        DelayrlError, match="policy snapshot \\(version 1\\): the tensors do not fit the network"
    ):
        Policy.from_snapshot(PolicySnapshot.from_proto(msg))
    msg = _copy(served_snapshot.raw)
    msg.input.method, msg.input.window = "augmented-transformer", 3
    with pytest.raises(UnsupportedPolicyError, match="augmented-transformer is a sequence method"):
        Policy.from_snapshot(PolicySnapshot.from_proto(msg))
    with pytest.raises(DelayrlError, match="not a delayrl.v1.PolicySnapshot message"):
        PolicySnapshot.from_proto(b"\xff\xff\xff")


def test_the_policy_needs_no_torch() -> None:
    code = (
        "import sys, numpy as np, delayrl\n"
        "from delayrl import policy, safetensors\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
