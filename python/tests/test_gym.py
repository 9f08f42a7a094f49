"""Unit tests of ``delayrl.gym`` and its generators (no delayrl binary needed).

Numbers marked "from Rust" were printed by ``delayrl-env rollout`` (release build of
this tree); ``test_gym_parity.py`` checks the same agreement live, on whole rollouts.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

from delayrl import Packet
from delayrl import gym as dgym
from delayrl._rng import Pcg64, derive_wrapper_seed


class Echo(gymnasium.Env[np.ndarray, np.ndarray]):
    """Observation: ``10 + t`` before any action, then the last applied action;
    reward: the step count; terminates at step ``horizon``. Shows exactly what each
    wrapper delivered and applied."""

    def __init__(self, horizon: int = 1_000_000) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.action_space = spaces.Box(-10.0, 10.0, (1,), np.float64)
        self.horizon = horizon
        self.t = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.t = 0
        return np.array([10.0]), {"inner": "reset"}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.t += 1
        obs = np.array(action, dtype=np.float64).reshape(1)
        return obs, float(self.t), self.t >= self.horizon, False, {"inner": self.t}


class Counter(Echo):
    """Observation ``10 + t``, whatever the action."""

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        _, reward, terminated, truncated, info = super().step(action)
        return np.array([10.0 + self.t]), reward, terminated, truncated, info


def origins(packets: list[Packet]) -> list[int]:
    return [p.origin_step for p in packets]


# --- the generators -----------------------------------------------------------------


def test_pcg64_matches_rand_pcg_reference_values() -> None:
    # rand_pcg 0.9's own tests (tests/lcg128xsl64.rs, test_lcg128xsl64_construction).
    assert Pcg64.from_seed(bytes(range(1, 33))).next_u64() == 8740028313290271629
    assert Pcg64.seed_from_u64(0).next_u64() == 2354861276966075475
    with pytest.raises(ValueError, match="seed"):
        Pcg64.seed_from_u64(-1)
    with pytest.raises(ValueError, match="32 bytes"):
        Pcg64.from_seed(b"short")


def test_wrapper_seeds_are_splitmix64() -> None:
    # SplitMix64's first output from state 0 is the finaliser of the golden gamma.
    assert derive_wrapper_seed(0, 1) == 0xE220A8397B1DCDAF
    seeds = {derive_wrapper_seed(7, w) for w in (1, 2, 3, 4)}
    assert len(seeds) == 4 and all(0 <= s < 2**64 for s in seeds)
    assert derive_wrapper_seed(2**64 - 1, 4) < 2**64


# δ_0..δ_40 of `delayrl-env rollout --env HalfCheetah-v4 --delay D --wrapper-seed W`, from Rust.
RUST_DELAYS = {
    ("unfixed:3", 0): [3, 3, 3, 3, 2, 1, 0, 0, 0, 0, 0, 0, 0, 1, 2, 2, 3, 3, 2, 2, 3, 3, 3, 3, 3,
                       3, 3, 3, 3, 3, 2, 3, 2, 1, 1, 0, 1, 0, 1, 1, 1],
    ("unfixed:1", 42): [1, 0, 1, 0, 1, 1, 0, 0, 0, 1, 1, 0, 0, 0, 0, 1, 1, 0, 1, 1, 1, 1, 0, 1, 0,
                        0, 0, 1, 1, 0, 0, 0, 1, 1, 1, 1, 1, 0, 0, 1, 0],
    ("unfixed:8", 12345678901234567890): [8, 7, 7, 6, 6, 7, 6, 6, 6, 5, 5, 5, 4, 5, 5, 6, 5, 5, 6,
                                          5, 4, 5, 5, 4, 4, 5, 4, 5, 5, 5, 6, 5, 6, 6, 6, 7, 6, 7,
                                          6, 6, 6],
}  # fmt: skip


@pytest.mark.parametrize(("delay", "seed"), list(RUST_DELAYS))
def test_delay_process_draws_the_rust_delays(delay: str, seed: int) -> None:
    env = dgym.make("Pendulum-v1", delay=delay, wrapper_seed=seed)
    _, info = env.reset(seed=0)
    delays = [info["delay"]]
    for _ in range(40):
        delays.append(env.step(np.zeros(1))[4]["delay"])
    assert delays == RUST_DELAYS[(delay, seed)]


# The obs noise of a HalfCheetah stack from qpos = qvel = 0 (an all-zero observation):
# `rollout --obs-noise 1 --wrapper-seed W --init-state zeros`, `true_obs` at t = 0 (the
# stream's draws 17..33: the rollout's first reset took 0..16), from Rust. Seed 243's
# seventh value comes from the ziggurat's tail.
RUST_NORMALS = {
    7: [0.29307239645188476, -0.11416885392698625, -0.0715697806246807, 0.9579553700388189,
        0.81911116333714, 0.6791800396220755, 0.638069389268902, 0.6230658861149133,
        0.26959216514032147, 0.3669381390541848, -0.8797189748536685, -0.3780413407620414,
        0.2366552610302801, 1.567168573931942, -1.0153460556472582, 0.57768294712466,
        2.6196405720125147],
    243: [0.08300721976365648, -0.4207034480287588, 0.8070353193382764, 0.9641418763348166,
          0.14929909767693078, -0.581139744071727, 3.6765765259922896, 0.5459635687365229,
          -0.5930825914329024, -0.7315988944275837, -0.10034402342894252, 1.5974116964287135,
          0.5093924565028911, 0.4411491948928508, 1.0232875385281555, -0.1562995516644396,
          -1.0400484517906534],
}  # fmt: skip


@pytest.mark.parametrize("seed", list(RUST_NORMALS))
def test_standard_normal_draws_the_rust_values(seed: int) -> None:
    rng = Pcg64.seed_from_u64(derive_wrapper_seed(seed, 1))
    draws = [rng.standard_normal() for _ in range(34)]
    assert draws[17:] == RUST_NORMALS[seed]


def test_standard_normal_is_standard() -> None:
    rng = Pcg64.seed_from_u64(3)
    x = np.array([rng.standard_normal() for _ in range(100_000)])
    assert abs(x.mean()) < 0.015
    assert abs(x.std() - 1.0) < 0.015
    assert abs(np.mean(np.abs(x) > 2.0) - 0.0455) < 0.004


def test_random_range_is_uniform_on_the_closed_range() -> None:
    rng = Pcg64.seed_from_u64(1)
    draws = [rng.random_range_i64(-1, 1) for _ in range(30_000)]
    counts = [draws.count(v) for v in (-1, 0, 1)]
    assert sum(counts) == len(draws)
    assert all(abs(c / len(draws) - 1 / 3) < 0.015 for c in counts)
    assert Pcg64.seed_from_u64(1).random_range_i64(5, 5) == 5
    full = Pcg64.seed_from_u64(2).random_range_i64(-(2**63), 2**63 - 1)
    assert -(2**63) <= full < 2**63
    with pytest.raises(ValueError, match="empty range"):
        rng.random_range_i64(1, 0)


def test_random_bool_is_bernoulli_and_p_one_draws_nothing() -> None:
    rng = Pcg64.seed_from_u64(4)
    rate = sum(rng.random_bool(0.3) for _ in range(20_000)) / 20_000
    assert abs(rate - 0.3) < 0.015
    assert not any(rng.random_bool(0.0) for _ in range(1000))
    a, b = Pcg64.seed_from_u64(9), Pcg64.seed_from_u64(9)
    assert all(a.random_bool(1.0) for _ in range(10))
    assert a.next_u64() == b.next_u64(), "p = 1 consumed draws"
    with pytest.raises(ValueError, match="outside"):
        rng.random_bool(1.5)


# --- DelayedObservation ---------------------------------------------------------------


def test_worked_example_fixed_two_repeat_first() -> None:
    # The table of common/src/delay.rs's module doc.
    env = dgym.DelayedObservation(Counter(horizon=4), kind="fixed", max=2)
    obs, info = env.reset(seed=0)
    assert obs.tolist() == [10.0] and info["delay"] == 2 and info["packets"] == []
    assert info["inner"] == "reset", "the inner env's info is kept"
    expected = [  # (õ_t, packets arriving)
        ([10.0], []),
        ([10.0], [0]),
        ([11.0], [1]),
        ([12.0], [2, 3, 4]),  # terminated: the flush
    ]
    for t, (view, arriving) in enumerate(expected, start=1):
        obs, reward, terminated, truncated, info = env.step(np.zeros(1))
        assert obs.tolist() == view, t
        assert origins(info["packets"]) == arriving, t
        assert info["delay"] == 2 and reward == t and info["inner"] == t
        assert terminated == (t == 4) and not truncated
    final = info["packets"]
    assert [p.obs.tolist() for p in final] == [[12.0], [13.0], [14.0]]
    assert [p.reward for p in final] == [2.0, 3.0, 4.0], "a packet carries its step's reward"
    assert all(p.obs.dtype == np.float64 for p in final)
    stamps = [p.sensed_at_ns for p in final]
    assert stamps == sorted(stamps) and stamps[0] > 0


def test_zeros_start_shows_zeros_until_the_first_packet() -> None:
    env = dgym.DelayedObservation(Counter(), kind="fixed", max=3, start="zeros")
    obs, _ = env.reset()
    views = [obs.tolist()] + [env.step(np.zeros(1))[0].tolist() for _ in range(5)]
    assert views == [[0.0], [0.0], [0.0], [10.0], [11.0], [12.0]]


def test_no_delay_delivers_every_state_at_once() -> None:
    env = dgym.DelayedObservation(Counter(), kind="unfixed", max=0, seed=1)
    obs, info = env.reset()
    assert obs.tolist() == [10.0] and origins(info["packets"]) == [0] and info["delay"] == 0
    for t in range(1, 6):
        obs, _, _, _, info = env.step(np.zeros(1))
        assert obs.tolist() == [10.0 + t] and origins(info["packets"]) == [t]
        assert info["delay"] == 0


def test_unfixed_delay_is_a_bounded_walk_and_packets_arrive_once_in_order() -> None:
    horizon, max_delay = 3000, 5
    env = dgym.DelayedObservation(Counter(horizon), kind="unfixed", max=max_delay, seed=8)
    _, info = env.reset()
    delays, delivered = [info["delay"]], origins(info["packets"])
    newest = -1
    for t in range(1, horizon + 1):
        obs, _, terminated, _, info = env.step(np.zeros(1))
        delay = info["delay"]
        assert 0 <= delay <= max_delay and abs(delay - delays[-1]) <= 1
        delays.append(delay)
        delivered += origins(info["packets"])
        if t >= delay:  # past the start region õ_t = s_{t−δ_t}, which never goes back
            assert obs.tolist() == [10.0 + t - delay]
            assert t - delay >= newest
            newest = t - delay
    assert terminated
    assert delays[0] == max_delay
    assert set(delays) == set(range(max_delay + 1))
    assert delivered == list(range(horizon + 1))


def test_stepping_a_finished_episode_is_refused_until_reset() -> None:
    env = dgym.DelayedObservation(Counter(horizon=2), kind="fixed", max=1)
    with pytest.raises(ResetNeeded, match="reset"):
        env.step(np.zeros(1))
    env.reset()
    env.step(np.zeros(1))
    assert env.step(np.zeros(1))[2]
    with pytest.raises(ResetNeeded, match="reset"):
        env.step(np.zeros(1))
    env.reset()
    assert env.step(np.zeros(1))[4]["delay"] == 1


def test_flush_hands_over_what_is_in_flight_and_ends_the_episode() -> None:
    env = dgym.DelayedObservation(Counter(), kind="fixed", max=3)
    env.reset()
    env.step(np.zeros(1))
    assert env.step(np.zeros(1))[4]["packets"] == []
    assert origins(env.flush()) == [0, 1, 2]
    assert env.flush() == []
    with pytest.raises(ResetNeeded):
        env.step(np.zeros(1))


def test_the_delay_stream_runs_on_across_episodes_and_follows_the_seed() -> None:
    def delays(seed: int, episodes: int) -> list[list[int]]:
        env = dgym.DelayedObservation(Counter(horizon=30), kind="unfixed", max=4, seed=seed)
        runs = []
        for _ in range(episodes):
            run = [env.reset(seed=0)[1]["delay"]]
            run += [env.step(np.zeros(1))[4]["delay"] for _ in range(30)]
            runs.append(run)
        return runs

    first, second = delays(5, 2)
    assert first[0] == second[0] == 4, "δ_0 = T"
    assert first != second, "reset(seed=...) does not reseed the delay process"
    assert delays(5, 2) == [first, second]
    assert delays(6, 1) != [first]


def test_works_on_pendulum() -> None:
    env = dgym.DelayedObservation(gymnasium.make("Pendulum-v1"), kind="unfixed", max=3, seed=2)
    env.action_space.seed(0)
    obs, info = env.reset(seed=4)
    assert env.observation_space.contains(obs), "õ keeps the env's float32 dtype"
    first = obs.copy()
    packets: list[Packet] = info["packets"]
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        assert env.observation_space.contains(obs) and isinstance(reward, float)
        packets += info["packets"]
        if steps < 3:
            assert np.array_equal(obs, first), "repeat-first: s_0 until a packet arrives"
        if terminated or truncated:
            break
    assert truncated and steps == 200
    assert origins(packets) == list(range(201))
    assert all(p.obs.dtype == np.float64 for p in packets)
    assert np.array_equal(packets[0].obs, first.astype(np.float64))


def test_make_stacks_the_rust_order_on_pendulum() -> None:
    env = dgym.make(
        "Pendulum-v1",
        delay="unfixed:2",
        action_delay=2,
        start="zeros",
        obs_noise=0.01,
        noisy_action=0.1,
        sticky_action=0.2,
        wrapper_seed=3,
        max_episode_steps=50,
    )
    layers = []
    layer: gymnasium.Env[Any, Any] = env
    while isinstance(layer, gymnasium.Wrapper):
        layers.append(type(layer).__name__)
        layer = layer.env
    assert layers[:5] == [
        "DelayedObservation",
        "ActionDelay",
        "NoisyAction",
        "StickyAction",
        "ObsNoise",
    ]
    assert "TimeLimit" in layers[5:]
    assert env.start_policy == "zeros" and env.delay_kind == "unfixed" and env.max_delay == 2
    obs, info = env.reset(seed=1)
    assert obs.tolist() == [0.0, 0.0, 0.0]
    ends = [env.step(np.array([1.0]))[3] for _ in range(50)]
    assert ends == [False] * 49 + [True]
    plain = dgym.make("Pendulum-v1")
    assert type(plain.env).__name__ == "TimeLimit", "zero parameters are not stacked"


# check_env warns that it checks a wrapper, and about Pendulum's [-2, 2] actions.
@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_spec_rebuilds_the_stack_and_gymnasium_checks_it() -> None:
    env = dgym.make(
        "Pendulum-v1",
        delay="unfixed:2",
        action_delay=1,
        obs_noise=0.1,
        noisy_action=0.1,
        sticky_action=0.1,
        wrapper_seed=4,
    )
    assert env.spec is not None
    again = gymnasium.make(env.spec)

    def run(stack: gymnasium.Env[Any, Any]) -> list[Any]:
        obs, _ = stack.reset(seed=3)
        out: list[Any] = [obs.tolist()]
        for _ in range(30):
            obs, _, _, _, info = stack.step(np.array([0.5]))
            out.append((obs.tolist(), info["delay"]))
        return out

    assert run(again) == run(env)
    check_env(
        dgym.DelayedObservation(gymnasium.make("Pendulum-v1").unwrapped, "unfixed", 3, seed=1),
        skip_render_check=True,
    )


# --- the other wrappers -------------------------------------------------------------


def test_action_delay_applies_the_action_issued_k_steps_ago() -> None:
    # As common/src/env/wrappers.rs's test.
    env = dgym.ActionDelay(Echo(), steps=2, default_action=[-1.0])
    env.reset()
    applied = [env.step(np.array([float(a)]))[0][0] for a in range(1, 6)]
    assert applied == [-1.0, -1.0, 1.0, 2.0, 3.0]
    env.reset()
    assert env.step(np.array([9.0]))[0].tolist() == [-1.0], "reset refills defaults"
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([math.nan]))
    assert env.step(np.array([7.0]))[0].tolist() == [-1.0]
    assert env.step(np.array([5.0]))[0].tolist() == [9.0], "a refused action is not queued"
    assert env.step(np.array([5.0]))[0].tolist() == [7.0]
    zero = dgym.ActionDelay(Echo(), steps=1)
    zero.reset()
    assert zero.step(np.array([4.0]))[0].tolist() == [0.0], "zeros by default"


def test_action_delay_puts_the_action_back_when_the_env_refuses_it() -> None:
    class Picky(Echo):
        def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
            if action[0] == 3.0:
                raise RuntimeError("refused")
            return super().step(action)

    env = dgym.ActionDelay(Picky(), steps=1)
    env.reset()
    env.step(np.array([3.0]))
    with pytest.raises(RuntimeError):
        env.step(np.array([4.0]))
    with pytest.raises(RuntimeError):
        env.step(np.array([5.0]))


def test_sticky_action_repeats_with_probability_p() -> None:
    env = dgym.StickyAction(Echo(), p=0.3, seed=5)
    env.reset()
    previous = env.step(np.array([0.0]))[0][0]
    sticks = 0
    for i in range(1, 10_000):
        applied = env.step(np.array([float(i)]))[0][0]
        if applied == previous:
            sticks += 1
        else:
            assert applied == float(i)
        previous = applied
    assert abs(sticks / 9_999 - 0.3) < 0.02
    env.reset()
    assert env.step(np.array([-3.0]))[0].tolist() == [-3.0], "no previous action after reset"
    always = dgym.StickyAction(Echo(), p=1.0, seed=5)
    always.reset()
    assert always.step(np.array([2.0]))[0].tolist() == [2.0], "no previous action yet"
    assert always.step(np.array([4.0]))[0].tolist() == [2.0]
    always.reset()
    assert always.step(np.array([6.0]))[0].tolist() == [6.0], "reset forgets it"


def test_noisy_action_scales_to_the_half_range_and_clips() -> None:
    env = dgym.NoisyAction(Echo(), sigma=0.3, seed=9)
    env.reset()
    noise = np.array([env.step(np.array([1.0]))[0][0] - 1.0 for _ in range(10_000)])
    assert abs(noise.mean()) < 0.1
    assert abs(noise.std() - 3.0) < 0.1, "0.3 × half-range 10"
    wide = dgym.NoisyAction(Echo(), sigma=5.0, seed=9)
    wide.reset()
    applied = [wide.step(np.array([9.0]))[0][0] for _ in range(200)]
    assert max(applied) == 10.0 and min(applied) == -10.0


def test_obs_noise_perturbs_observations_only() -> None:
    env = dgym.ObsNoise(Echo(), sigma=0.2, seed=4)
    obs, _ = env.reset()
    assert obs.tolist() != [10.0]
    sq = 0.0
    for t in range(1, 10_001):
        obs, reward, _, _, _ = env.step(np.array([2.0]))
        assert reward == t
        sq += (obs[0] - 2.0) ** 2
    assert abs(math.sqrt(sq / 10_000) - 0.2) < 0.01
    pendulum = dgym.ObsNoise(gymnasium.make("Pendulum-v1"), sigma=0.1, seed=1)
    assert pendulum.observation_space.contains(pendulum.reset(seed=0)[0])


def test_same_seed_same_stream() -> None:
    def run(seed: int) -> list[float]:
        env = dgym.NoisyAction(dgym.StickyAction(Echo(), 0.5, seed=seed), 0.3, seed=seed)
        env.reset()
        return [env.step(np.array([i / 10]))[0][0] for i in range(50)]

    assert run(1) == run(1)
    assert run(1) != run(2)


# --- arguments ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "late"}, "kind"),
        ({"max": -1}, "max"),
        ({"max": 1.5}, "max"),
        ({"max": True}, "max"),
        ({"start": "first"}, "start"),
        ({"seed": -1}, "seed"),
        ({"seed": 2**64}, "seed"),
    ],
)
def test_delayed_observation_refuses_bad_arguments(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dgym.DelayedObservation(Counter(), **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"delay": "fixed"}, "delay"),
        ({"delay": "slow:3"}, "delay"),
        ({"delay": "fixed:-1"}, "delay"),
        ({"delay": "fixed:5000"}, "delay"),
        ({"delay": "unfixed:x"}, "delay"),
        ({"delay": "fixed:1_0"}, "delay"),
        ({"action_delay": -3}, "action_delay"),
        ({"action_delay": 2.5}, "action_delay"),
        ({"start": "first"}, "start"),
        ({"obs_noise": -0.1}, "obs_noise"),
        ({"obs_noise": math.inf}, "obs_noise"),
        ({"noisy_action": math.nan}, "noisy_action"),
        ({"sticky_action": 1.5}, "sticky_action"),
        ({"sticky_action": math.nan}, "sticky_action"),
        ({"wrapper_seed": -1}, "wrapper_seed"),
        ({"default_action": [0.0]}, "default_action"),
        ({"action_delay": 1, "default_action": [0.0, 1.0]}, "default_action"),
        ({"action_delay": 1, "default_action": [math.nan]}, "default_action"),
    ],
)
def test_make_refuses_bad_arguments_by_name(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dgym.make("Pendulum-v1", **kwargs)


def test_wrappers_refuse_bad_arguments_and_actions() -> None:
    with pytest.raises(ValueError, match="sigma"):
        dgym.ObsNoise(Echo(), sigma=-1.0)
    with pytest.raises(ValueError, match="sigma"):
        dgym.NoisyAction(Echo(), sigma=math.nan)
    with pytest.raises(ValueError, match="p"):
        dgym.StickyAction(Echo(), p=2.0)
    with pytest.raises(ValueError, match="steps"):
        dgym.ActionDelay(Echo(), steps=-1)
    with pytest.raises(TypeError, match="Box observation"):
        dgym.DelayedObservation(gymnasium.make("FrozenLake-v1"))
    with pytest.raises(TypeError, match="Box action"):
        dgym.StickyAction(gymnasium.make("CartPole-v1"), p=0.5)
    env = dgym.StickyAction(Echo(), p=0.5, seed=0)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="not an array of numbers"):
        env.step("left")  # type: ignore[arg-type]
