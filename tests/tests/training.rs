//! The one-process training run, for real: learning under delay, reproducibility
//! under a seed, the run directory's contents, resume and evaluation.

use std::path::PathBuf;

use delayrl_learner::config::TrainConfig;
use delayrl_learner::hardware::{DeviceChoice, PrecisionChoice, ThreadsChoice};
use delayrl_learner::tensorboard::read_records;
use delayrl_learner::train::{self, TrainOptions};

fn run_dir(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("training")
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn config(sets: &[&str]) -> TrainConfig {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    TrainConfig::load(None, &sets).expect("valid config")
}

/// The learning test of the learner-core issue: augmented-mlp (SAC) on
/// InvertedPendulum-v4 under a fixed delay of 2 reaches the maximum return, 1000,
/// within 12k env steps for seed 0.
#[test]
fn augmented_mlp_learns_inverted_pendulum_under_delay() {
    let cfg = config(&[
        "env.id=InvertedPendulum-v4",
        "env.delay.kind=fixed",
        "env.delay.max=2",
        "agent.method=augmented-mlp",
        "agent.algo=sac",
        "run.seed=0",
        "run.total_steps=12000",
        "run.warmup_steps=1000",
        "run.eval_every=2000",
        "run.eval_episodes=5",
    ]);
    let dir = run_dir("learn");
    let summary = train::train(&cfg, &dir, &TrainOptions::default()).expect("training runs");
    let best = summary
        .rows
        .iter()
        .map(|r| r.eval_return)
        .fold(f64::MIN, f64::max);
    let curve: Vec<f64> = summary.rows.iter().map(|r| r.eval_return).collect();
    assert!(
        best >= 1000.0,
        "best evaluation return {best}, curve {curve:?}"
    );
    assert!(summary.rows.iter().all(|r| r.record_faults == 0));

    // The run directory holds everything the issue lists.
    for file in [
        "config.toml",
        "metrics.csv",
        "learning_curve.png",
        "checkpoints/latest",
    ] {
        assert!(dir.join(file).is_file(), "{file} missing");
    }
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).expect("csv");
    assert_eq!(csv.lines().count(), 1 + summary.rows.len());
    let events = std::fs::read_dir(&dir)
        .expect("dir")
        .filter_map(|e| e.ok())
        .find(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with("events.out.tfevents")
        })
        .expect("an event file");
    let records =
        read_records(&std::fs::read(events.path()).expect("read")).expect("valid records");
    assert_eq!(
        records.len(),
        1 + 8 * summary.rows.len(),
        "version + 8 scalars per evaluation"
    );
    // config.toml records what `auto` chose (device, precision, threads), so the run
    // is reproducible from it.
    let resolved = TrainConfig::load(Some(&dir.join("config.toml")), &[]).expect("resolved config");
    assert_eq!(resolved, cfg.resolved(0).expect("resolves"));
    assert_ne!(resolved.agent.device, DeviceChoice::Auto);
    assert_ne!(resolved.agent.precision, PrecisionChoice::Auto);
    assert!(matches!(resolved.run.learner_threads, ThreadsChoice::Fixed(n) if n >= 1));
    assert_eq!(
        resolved.resolved(0).expect("resolves"),
        resolved,
        "resolving is idempotent"
    );
    let png = std::fs::read(dir.join("learning_curve.png")).expect("png");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    // Evaluating the checkpoint scores the trained policy.
    let mut agent = train::build_agent(&cfg).expect("agent");
    let state = train::load_checkpoint(&dir, &mut agent).expect("checkpoint");
    assert_eq!(state.env_steps, 12000);
    let (mean, _) = train::evaluate(&mut agent, &cfg, 3, 77).expect("eval");
    assert!(mean > 500.0, "checkpoint evaluation {mean}");
}

#[test]
fn a_seeded_run_is_reproducible_and_resumes() {
    let sets = [
        "env.id=Hopper-v4",
        "env.delay.kind=unfixed",
        "env.delay.max=3",
        "agent.method=delay-aware",
        "run.seed=11",
        "run.total_steps=1200",
        "run.warmup_steps=400",
        "run.eval_every=400",
        "run.eval_episodes=2",
        "agent.batch_size=64",
        "agent.hidden=[64, 64]",
    ];
    let cfg = config(&sets);
    let a = train::train(&cfg, &run_dir("repro-a"), &TrainOptions::default()).expect("run a");
    let b = train::train(&cfg, &run_dir("repro-b"), &TrainOptions::default()).expect("run b");
    let strip = |rows: &[train::MetricsRow]| -> Vec<(u64, String)> {
        rows.iter()
            .map(|r| {
                (
                    r.step,
                    format!(
                        "{} {} {} {} {} {} {}",
                        r.eval_return,
                        r.train_return,
                        r.critic_loss,
                        r.actor_loss,
                        r.alpha,
                        r.q,
                        r.updates
                    ),
                )
            })
            .collect()
    };
    assert_eq!(strip(&a.rows), strip(&b.rows));
    assert_eq!(a.rows.len(), 3);

    // Resume: more steps on top of the checkpoint, counters continue.
    let longer = config(&[&sets[..], &["run.total_steps=1600"]].concat());
    let dir = run_dir("repro-a");
    let _ = std::fs::create_dir_all(&dir);
    let first = train::train(&cfg, &dir, &TrainOptions::default()).expect("first part");
    let resumed = train::train(
        &longer,
        &dir,
        &TrainOptions {
            resume: true,
            ..TrainOptions::default()
        },
    )
    .expect("resume");
    assert_eq!(resumed.rows.first().map(|r| r.step), Some(1600));
    assert!(resumed.rows[0].updates > first.rows.last().expect("rows").updates);
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).expect("csv");
    assert_eq!(
        csv.lines().count(),
        1 + 3 + 1,
        "resume appends to metrics.csv"
    );
}

/// Every method row trains end to end through the same run loop: real actors, the
/// reconciler, the replay's windows and histories, the networks, evaluation and a
/// checkpoint (tiny networks and budget: this checks the wiring, not learning).
#[test]
fn every_method_runs_through_the_training_loop() {
    for method in delayrl_learner::method::Method::ALL {
        for (algo, action_delay) in [("sac", 0), ("td3", 1), ("ddpg", 0)] {
            let cfg = config(&[
                "env.id=Hopper-v4",
                "env.delay.kind=unfixed",
                "env.delay.max=2",
                &format!("env.action_delay={action_delay}"),
                &format!("agent.method={method}"),
                &format!("agent.algo={algo}"),
                "run.total_steps=240",
                "run.warmup_steps=120",
                "run.eval_every=120",
                "run.eval_episodes=1",
                "agent.batch_size=16",
                "agent.hidden=[16, 16]",
            ]);
            let dir = run_dir(&format!("methods/{method}-{algo}"));
            let summary = train::train(&cfg, &dir, &TrainOptions::default())
                .unwrap_or_else(|e| panic!("{method} {algo}: {e}"));
            let last = summary.rows.last().expect("two evaluations");
            assert_eq!(summary.rows.len(), 2, "{method} {algo}");
            assert!(last.updates > 0, "{method} {algo}: no update ran");
            assert!(
                last.critic_loss.is_finite() && last.eval_return.is_finite(),
                "{method} {algo}: {last:?}"
            );
            assert_eq!(last.record_faults, 0);
        }
    }
}

/// `run.checkpoint_every` writes checkpoints on its own schedule (the two newest
/// kept) and one at the end; without it every evaluation writes one.
#[test]
fn checkpoints_follow_checkpoint_every() {
    let sets = [
        "env.id=InvertedPendulum-v4",
        "run.total_steps=1000",
        "run.warmup_steps=200",
        "run.eval_every=1000",
        "run.eval_episodes=1",
        "run.checkpoint_every=300",
        "agent.batch_size=32",
        "agent.hidden=[16, 16]",
    ];
    let dir = run_dir("checkpoint-every");
    train::train(&config(&sets), &dir, &TrainOptions::default()).expect("run");
    let mut kept: Vec<String> = std::fs::read_dir(dir.join("checkpoints"))
        .expect("checkpoints")
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("step-"))
        .collect();
    kept.sort();
    // Written at 300, 600, 900 and 1000 (the end); the two newest are kept.
    assert_eq!(kept, ["step-1000", "step-900"]);
    let latest = std::fs::read_to_string(dir.join("checkpoints/latest")).expect("latest");
    assert_eq!(latest.trim(), "step-1000");
}
