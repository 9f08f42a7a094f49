//! The same updates on two devices: two agents with the same seed, fed the same batches,
//! their losses compared update by update (the largest relative difference per loss),
//! and the time per update on each. For GPU hosts (`deploy/experiments/gpu_check.sh`):
//!
//! ```text
//! cargo run --release -p delayrl-learner --example device_compare -- \
//!     [--device cuda:0] [--precision f32] [--updates 100] [--method augmented-mlp] [--algo sac] \
//!     [--max-rel TOL]
//! ```
//!
//! Exits 1 when the device cannot be used, 2 when a loss differs by more than `TOL`
//! (relative; `--max-rel`, default: no limit).

#[path = "support/synthetic.rs"]
mod synthetic;

use std::time::Instant;

use delayrl_learner::agent::Losses;
use delayrl_learner::config::TrainConfig;
use delayrl_learner::replay::Batch;
use delayrl_learner::train::build_agent;
use rand::SeedableRng;

fn main() {
    let mut device = "cuda:0".to_string();
    let mut precision = "f32".to_string();
    let mut updates = 100usize;
    let mut method = "augmented-mlp".to_string();
    let mut algo = "sac".to_string();
    let mut max_rel = f64::INFINITY;
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--device" => device = value(),
            "--precision" => precision = value(),
            "--updates" => updates = value().parse().expect("--updates N"),
            "--method" => method = value(),
            "--algo" => algo = value(),
            "--max-rel" => max_rel = value().parse().expect("--max-rel TOL"),
            other => panic!("unknown flag {other}"),
        }
    }
    tch::set_num_threads(1);
    let cfg = |d: &str| {
        TrainConfig::default()
            .with_overrides(&[
                "env.id=HalfCheetah-v4".into(),
                "env.delay.max=4".into(),
                format!("agent.method={method}"),
                format!("agent.algo={algo}"),
                format!("agent.device={d}"),
                format!("agent.precision={precision}"),
            ])
            .expect("config")
    };
    let (cpu_cfg, dev_cfg) = (cfg("cpu"), cfg(&device));
    let mut cpu = build_agent(&cpu_cfg).expect("CPU agent");
    let mut dev = match build_agent(&dev_cfg) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let replay = synthetic::replay(&cpu_cfg, 0);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    let batches: Vec<Batch> = (0..updates)
        .map(|_| replay.sample(256, &mut rng).expect("batch"))
        .collect();
    let mut worst = [0.0f64; 5];
    let names = ["critic", "actor", "alpha", "q", "aux"];
    let parts = |l: &Losses| [l.critic, l.actor, l.alpha, l.q, l.aux];
    let (mut t_cpu, mut t_dev) = (0.0, 0.0);
    for (i, b) in batches.iter().enumerate() {
        let t = Instant::now();
        cpu.update(b);
        let lc = cpu.losses();
        t_cpu += t.elapsed().as_secs_f64();
        let t = Instant::now();
        dev.update(b);
        let ld = dev.losses();
        t_dev += t.elapsed().as_secs_f64();
        for (k, (x, y)) in parts(&lc).iter().zip(parts(&ld)).enumerate() {
            let rel = (x - y).abs() / x.abs().max(y.abs()).max(1e-6);
            if rel > worst[k] {
                worst[k] = rel;
            }
        }
        if i < 3 || i + 1 == updates {
            println!(
                "update {:3}: cpu {lc:?}\n            {device} {ld:?}",
                i + 1
            );
        }
    }
    println!(
        "{method} {algo} {precision}, {updates} updates: largest relative difference {}",
        names
            .iter()
            .zip(worst)
            .map(|(n, w)| format!("{n} {w:.2e}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!(
        "time per update (losses read back every update): cpu {:.3} ms, {device} {:.3} ms",
        t_cpu * 1e3 / updates as f64,
        t_dev * 1e3 / updates as f64
    );
    let over: Vec<String> = names
        .iter()
        .zip(worst)
        .filter(|(_, w)| *w > max_rel)
        .map(|(n, w)| format!("{n} {w:.2e}"))
        .collect();
    if !over.is_empty() {
        println!("over the tolerance {max_rel:e}: {}", over.join(", "));
        std::process::exit(2);
    }
}
