//! Where the time of one training step goes: replay sampling, the gradient update
//! (by algorithm), and one batch-1 policy inference. Run with
//! `cargo run --release -p delayrl-learner --example update_profile -- [ENV] [METHOD]`.

use std::time::Instant;

use delayrl_actor::{Policy, PolicyInputs};
use delayrl_common::record::EpisodeKey;
use delayrl_learner::config::TrainConfig;
use delayrl_learner::method::Method;
use delayrl_learner::reconcile::ReconciledStep;
use delayrl_learner::replay::{Replay, ReplayConfig};
use delayrl_learner::train::build_agent;
use rand::{Rng, SeedableRng};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let env = args
        .get(1)
        .cloned()
        .unwrap_or_else(|| "HalfCheetah-v4".into());
    let method = args
        .get(2)
        .cloned()
        .unwrap_or_else(|| "augmented-mlp".into());
    tch::set_num_threads(1);
    let cfg = TrainConfig::default()
        .with_overrides(&[
            format!("env.id={env}"),
            "env.delay.max=4".into(),
            format!("method={method}"),
        ])
        .expect("config");
    let _: Method = cfg.method;
    let mut agent = build_agent(&cfg).expect("agent");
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
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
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
                delay: 4,
                action: (j < 1000).then(|| (0..act).map(|_| rng.random_range(-1.0..1.0)).collect()),
                reward: 0.1,
                terminated: false,
                truncated: j + 1 == 1000,
                policy_version: 0,
            });
        }
    }
    let n = 300;
    let t = Instant::now();
    let batches: Vec<_> = (0..n)
        .map(|_| replay.sample(256, &mut rng).expect("batch"))
        .collect();
    let sample_ms = t.elapsed().as_secs_f64() * 1e3 / n as f64;
    for b in batches.iter().take(20) {
        agent.update(b);
    }
    let t = Instant::now();
    for b in &batches {
        agent.update(b);
    }
    let update_ms = t.elapsed().as_secs_f64() * 1e3 / n as f64;
    let inputs = PolicyInputs {
        num_envs: 1,
        obs: vec![0.0; obs],
        delay: vec![4],
        history: vec![0.0; cfg.history_len() * act],
        window_seen: vec![0.0; cfg.window_len() * obs],
        window_actions: vec![0.0; cfg.window_len() * act],
    };
    let t = Instant::now();
    for _ in 0..1000 {
        agent.act(&inputs, false);
    }
    let act_us = t.elapsed().as_secs_f64() * 1e6 / 1000.0;
    println!(
        "{env} {method} {}: sample {sample_ms:.3} ms, update {update_ms:.3} ms, act (batch 1) {act_us:.1} us",
        cfg.algo
    );
}
