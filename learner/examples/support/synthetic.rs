//! A replay buffer of random HalfCheetah-sized episodes, for the benchmarks: what the
//! update costs does not depend on what the data means.

use delayrl_common::record::EpisodeKey;
use delayrl_learner::config::TrainConfig;
use delayrl_learner::reconcile::ReconciledStep;
use delayrl_learner::replay::{Replay, ReplayConfig};
use rand::{Rng, SeedableRng};

/// 50 random episodes of 1000 steps for `cfg`'s env widths, history and window.
pub(crate) fn replay(cfg: &TrainConfig, seed: u64) -> Replay {
    let probe = cfg.env.build(0).expect("env");
    let (obs, act) = (probe.observation_space().dim(), probe.action_space().dim());
    let mut replay = Replay::new(ReplayConfig {
        capacity: 100_000,
        obs_dim: obs,
        action_dim: act,
        history: cfg.history_len(),
        action_delay: 0,
        window: cfg.window_len(),
        start: cfg.env.start,
    });
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    for e in 0..50u64 {
        for j in 0..=1000u64 {
            replay.insert(&ReconciledStep {
                key: EpisodeKey {
                    actor_id: 0,
                    env_id: 0,
                    episode_id: e,
                },
                step: j,
                state: (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect(),
                delay: cfg.env.delay.max,
                action: (j < 1000).then(|| (0..act).map(|_| rng.random_range(-1.0..1.0)).collect()),
                reward: rng.random_range(-1.0..1.0),
                terminated: false,
                truncated: j + 1 == 1000,
                policy_version: 0,
            });
        }
    }
    replay
}
