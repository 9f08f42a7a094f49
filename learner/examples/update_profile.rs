//! Where the time of one training step goes, per precision: replay sampling, each part
//! of the gradient update, one batch-1 policy inference; the update's matmul FLOPs and
//! the rate it achieves against the rate of a bare `[256, 256] × [256, 256]` matmul
//! measured in the same run (the physical limit of this arithmetic on this machine).
//!
//! ```text
//! cargo run --release -p delayrl-learner --example update_profile -- \
//!     [--env HalfCheetah-v4] [--method augmented-mlp] [--algo sac] [--delay 4] \
//!     [--batch 256] [--threads 1 (run.learner_threads)] [--device cpu] [--precision f32,bf16] [--updates 300]
//! ```
//!
//! Prints a table per precision and one JSON line per precision (for scripts).

#[path = "support/synthetic.rs"]
mod synthetic;

use std::time::Instant;

use delayrl_actor::{Policy, PolicyInputs};
use delayrl_learner::config::TrainConfig;
use delayrl_learner::replay::Batch;
use delayrl_learner::train::build_agent;
use rand::SeedableRng;
use tch::{Device, Kind, Tensor};

struct Args {
    env: String,
    method: String,
    algo: String,
    delay: u32,
    batch: usize,
    threads: i32,
    device: String,
    precisions: Vec<String>,
    updates: usize,
}

fn args() -> Args {
    let mut a = Args {
        env: "HalfCheetah-v4".into(),
        method: "augmented-mlp".into(),
        algo: "sac".into(),
        delay: 4,
        batch: 256,
        threads: 1,
        device: "cpu".into(),
        precisions: vec!["f32".into(), "bf16".into()],
        updates: 300,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--env" => a.env = value(),
            "--method" => a.method = value(),
            "--algo" => a.algo = value(),
            "--delay" => a.delay = value().parse().expect("--delay N"),
            "--batch" => a.batch = value().parse().expect("--batch N"),
            "--threads" => a.threads = value().parse().expect("--threads N"),
            "--device" => a.device = value(),
            "--precision" => a.precisions = value().split(',').map(str::to_owned).collect(),
            "--updates" => a.updates = value().parse().expect("--updates N"),
            other => panic!("unknown flag {other}"),
        }
    }
    a
}

/// Matmul FLOPs of one update of an MLP actor-critic (every linear layer: forward
/// `2·B·in·out`; backward `2·B·in·out` for the weight gradient and as much again for
/// the input gradient where one is needed).
fn update_flops(
    layers_actor: &[(i64, i64)],
    layers_critic: &[(i64, i64)],
    b: f64,
    critics: f64,
) -> f64 {
    let fwd = |l: &[(i64, i64)]| {
        l.iter()
            .map(|(i, o)| 2.0 * b * (*i * *o) as f64)
            .sum::<f64>()
    };
    let first = |l: &[(i64, i64)]| 2.0 * b * (l[0].0 * l[0].1) as f64;
    let (fa, fc) = (fwd(layers_actor), fwd(layers_critic));
    // target: actor forward + target critics forward
    let target = fa + critics * fc;
    // critic step: forward, weight grads everywhere, input grads but the first layer's
    let critic = critics * (fc + fc + (fc - first(layers_critic)));
    // actor step: actor forward, critics forward, input grads through the critics
    // (all layers: the action is an input), actor weight grads, actor input grads but
    // the first layer's.
    let actor = fa + critics * (fc + fc) + fa + (fa - first(layers_actor));
    target + critic + actor
}

fn time_us<F: FnMut()>(n: usize, mut f: F) -> f64 {
    for _ in 0..n / 10 + 3 {
        f();
    }
    let t = Instant::now();
    for _ in 0..n {
        f();
    }
    t.elapsed().as_secs_f64() * 1e6 / n as f64
}

fn main() {
    let a = args();
    // The bare matmul below: one core's rate.
    tch::set_num_threads(1);
    delayrl_learner::hardware::load_torch_cuda();
    let device: Device = match a.device.as_str() {
        "cpu" => Device::Cpu,
        d => Device::Cuda(
            d.strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .unwrap_or(0),
        ),
    };
    // The physical limit: a bare [256,256]×[256,256] matmul in each precision.
    let mut matmul_gflops = Vec::new();
    for kind in [Kind::Float, Kind::BFloat16] {
        let x = Tensor::randn([256, 256], (kind, device));
        let w = Tensor::randn([256, 256], (kind, device));
        let us = time_us(400, || {
            let _ = x.mm(&w);
            if let Device::Cuda(i) = device {
                tch::Cuda::synchronize(i as i64);
            }
        });
        matmul_gflops.push(2.0 * 256f64.powi(3) / us / 1e3);
    }
    println!(
        "{} {} {} delay {} batch {}, {} thread(s), {device:?}; bare 256×256×256 matmul: f32 {:.0} GFLOP/s, bf16 {:.0} GFLOP/s",
        a.env, a.method, a.algo, a.delay, a.batch, a.threads, matmul_gflops[0], matmul_gflops[1]
    );
    for precision in &a.precisions {
        let cfg = TrainConfig::default()
            .with_overrides(&[
                format!("env.id={}", a.env),
                format!("env.delay.max={}", a.delay),
                format!("agent.method={}", a.method),
                format!("agent.algo={}", a.algo),
                format!("agent.batch_size={}", a.batch),
                format!("agent.device={}", a.device),
                format!("agent.precision={precision}"),
                format!("run.learner_threads={}", a.threads),
            ])
            .expect("config");
        // libtorch's own threads: 1 on the fast path (the learner's threads split the
        // update), else the learner's threads.
        tch::set_num_threads(cfg.torch_threads());
        let mut agent = build_agent(&cfg).expect("agent");
        let probe = cfg.env.build(0).expect("env");
        let (obs, act) = (probe.observation_space().dim(), probe.action_space().dim());
        let replay = synthetic::replay(&cfg, 0);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(0);
        let n = a.updates;
        let mut batch = Batch::default();
        let t = Instant::now();
        for _ in 0..n {
            assert!(replay.sample_into(a.batch, &mut rng, &mut batch));
        }
        let sample_ms = t.elapsed().as_secs_f64() * 1e3 / n as f64;
        let batches: Vec<Batch> = (0..n)
            .map(|_| replay.sample(a.batch, &mut rng).expect("batch"))
            .collect();
        for b in batches.iter().take(20) {
            agent.update(b);
        }
        let t = Instant::now();
        for b in &batches {
            agent.update(b);
        }
        let _ = agent.losses();
        let update_ms = t.elapsed().as_secs_f64() * 1e3 / n as f64;
        agent.set_profiling(true);
        for b in &batches {
            agent.update(b);
        }
        let profile = agent.profile();
        agent.set_profiling(false);
        let inputs = PolicyInputs {
            num_envs: 1,
            obs: vec![0.0; obs],
            delay: vec![a.delay],
            history: vec![0.0; cfg.history_len() * act],
            window_seen: vec![0.0; cfg.window_len() * obs],
            window_actions: vec![0.0; cfg.window_len() * act],
        };
        let act_us = time_us(1000, || {
            agent.act(&inputs, false);
        });
        let hidden = &cfg.agent.hidden;
        let dims = |input: i64, out: i64| {
            let mut d = vec![input];
            d.extend_from_slice(hidden);
            d.push(out);
            d.windows(2).map(|w| (w[0], w[1])).collect::<Vec<_>>()
        };
        let h = cfg.history_len() as i64;
        let actor_in = match a.method.as_str() {
            "vanilla" | "reconciled-critic" => obs as i64,
            "delay-aware" => obs as i64 + h * act as i64 + 1,
            _ => obs as i64 + h * act as i64,
        };
        let critic_in = match a.method.as_str() {
            "vanilla" => obs as i64,
            "symmetric" => obs as i64 + h * act as i64,
            _ => obs as i64,
        } + act as i64;
        let out = if a.algo == "sac" {
            2 * act as i64
        } else {
            act as i64
        };
        let critics = if a.algo == "ddpg" { 1.0 } else { 2.0 };
        let flops = update_flops(
            &dims(actor_in, out),
            &dims(critic_in, 1),
            a.batch as f64,
            critics,
        );
        let rate = flops / (update_ms * 1e-3) / 1e9;
        let limit = if precision == "bf16" {
            matmul_gflops[1]
        } else {
            matmul_gflops[0]
        };
        println!(
            "\nprecision {precision}: update {update_ms:.3} ms ({:.0} updates/s), sampling {sample_ms:.3} ms, act (batch 1) {act_us:.1} µs",
            1e3 / update_ms
        );
        println!(
            "  matmul work {:.3} GFLOP/update → {rate:.0} GFLOP/s achieved = {:.0} % of the bare matmul rate ({limit:.0})",
            flops / 1e9,
            100.0 * rate / limit
        );
        let total: f64 = profile.parts.iter().map(|(_, s)| s).sum();
        for (part, s) in &profile.parts {
            let ms = s * 1e3 / profile.updates as f64;
            println!("  {part:44} {ms:7.3} ms  {:5.1} %", 100.0 * s / total);
        }
        println!(
            "{{\"precision\":\"{precision}\",\"update_ms\":{update_ms:.4},\"sample_ms\":{sample_ms:.4},\"act_us\":{act_us:.2},\"gflop\":{:.4},\"gflops\":{rate:.1},\"matmul_f32_gflops\":{:.1},\"matmul_bf16_gflops\":{:.1}}}",
            flops / 1e9,
            matmul_gflops[0],
            matmul_gflops[1]
        );
    }
}
