//! Where an actor's time goes, with a policy in the loop: one actor component (M
//! delayed HalfCheetah-v4 envs, fixed delay 4) acting with an `augmented-mlp`
//! [256, 256] policy rebuilt from a snapshot, as `delayrl-actor` does, against the bare
//! task step measured in the same run. Parts: inference (`Policy::act` on M envs),
//! the env step with its records (`Actor::step`), building and encoding the record
//! batches (`wire::batch_to_wire` + protobuf encoding, batch 32). No transport: the
//! process benchmarks (`deploy/experiments/scaling.sh`) add the send.
//!
//! ```text
//! cargo run --release -p delayrl-learner --example actor_profile -- [STEPS]
//! ```

use std::time::{Duration, Instant};

use delayrl_actor::policy::SnapshotPolicy;
use delayrl_actor::{Actor, Policy};
use delayrl_common::env::{self, Env};
use delayrl_common::wire;
use delayrl_learner::config::TrainConfig;
use delayrl_learner::snapshot::{SnapshotMeta, snapshot};
use delayrl_learner::train::build_agent;
use prost::Message;
use rand::SeedableRng;

fn bare_rate(steps: usize) -> f64 {
    let mut e = env::make("HalfCheetah-v4").expect("env");
    let space = e.action_space().clone();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
    let actions: Vec<Vec<f64>> = (0..1000).map(|_| space.sample(&mut rng)).collect();
    e.reset(Some(0)).expect("reset");
    let t = Instant::now();
    for i in 0..steps {
        let s = e.step(&actions[i % actions.len()]).expect("step");
        if s.terminated || s.truncated {
            e.reset(None).expect("reset");
        }
    }
    steps as f64 / t.elapsed().as_secs_f64()
}

fn main() {
    let steps: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().expect("STEPS"))
        .unwrap_or(32_000);
    tch::set_num_threads(1);
    let cfg = TrainConfig::default()
        .with_overrides(&[
            "env.id=HalfCheetah-v4".into(),
            "env.delay.max=4".into(),
            "agent.method=augmented-mlp".into(),
        ])
        .expect("config");
    let learner = build_agent(&cfg).expect("agent");
    let snap = snapshot(
        &learner,
        &cfg,
        SnapshotMeta {
            run_id: "profile",
            version: 2,
            env_steps: 0,
            warmup: false,
        },
    );
    let bare = bare_rate(steps);
    println!("bare task step (HalfCheetah-v4, TimeLimit): {bare:.0} env steps/s");
    for m in [1usize, 4, 16] {
        let mut policy = SnapshotPolicy::from_snapshot(&snap, 1).expect("policy");
        let mut actor =
            Actor::new(1, &cfg.env, m, 7, cfg.history_len(), cfg.window_len()).expect("actor");
        let (mut t_act, mut t_step, mut t_wire) = (Duration::ZERO, Duration::ZERO, Duration::ZERO);
        let mut pending = Vec::new();
        let mut bytes = 0usize;
        let iters = steps / m;
        let start = Instant::now();
        for _ in 0..iters {
            let t = Instant::now();
            let actions = policy.act(&actor.inputs(), false);
            let t1 = Instant::now();
            let out = actor.step(&actions, 2).expect("step");
            let t2 = Instant::now();
            pending.extend(out.records);
            if pending.len() >= 32 {
                let batch = wire::batch_to_wire(&wire::Batch {
                    run_id: "profile".into(),
                    actor_id: 1,
                    batch_seq: 0,
                    records: std::mem::take(&mut pending),
                });
                bytes += batch.encode_to_vec().len();
            }
            let t3 = Instant::now();
            t_act += t1 - t;
            t_step += t2 - t1;
            t_wire += t3 - t2;
        }
        let total = start.elapsed().as_secs_f64();
        let rate = (iters * m) as f64 / total;
        let per = |d: Duration| d.as_secs_f64() * 1e6 / (iters * m) as f64;
        println!(
            "M = {m:2}: {rate:6.0} env steps/s = {:.2}× bare; per env step: act {:.1} µs, env step + records {:.1} µs, batch + encode {:.1} µs ({} B/step)",
            rate / bare,
            per(t_act),
            per(t_step),
            per(t_wire),
            bytes / (iters * m)
        );
    }
}
