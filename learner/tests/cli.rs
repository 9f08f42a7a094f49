//! `delayrl-learner` as a real process: bad configuration gives one clear line naming
//! the key; a tiny run writes its directory; `eval` scores it.

use std::path::PathBuf;
use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_delayrl-learner"))
        .args(args)
        .env("RUST_LOG", "error")
        .output()
        .expect("delayrl-learner starts")
}

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("learner-cli")
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.parent().expect("parent")).expect("scratch");
    dir
}

fn assert_one_error(out: &Output, needle: &str) {
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one error line, got: {stderr}");
    assert!(lines[0].starts_with("error: config: "), "{stderr}");
    assert!(
        lines[0].contains(needle),
        "expected '{needle}' in: {stderr}"
    );
    assert!(!stderr.contains("panicked"));
}

#[test]
fn bad_config_names_the_key() {
    let dir = scratch("bad");
    let d = dir.to_str().expect("utf-8");
    assert_one_error(
        &run(&["train", "--run-dir", d, "--set", "methd=vanilla"]),
        "methd: unknown key",
    );
    assert_one_error(
        &run(&["train", "--run-dir", d, "--set", "run.seed=abc"]),
        "--set run.seed=abc",
    );
    assert_one_error(
        &run(&["train", "--run-dir", d, "--set", "env.delay.max=-1"]),
        "delay.max",
    );
    assert_one_error(
        &run(&["train", "--run-dir", d, "--set", "agent.algo=ppo"]),
        "--set agent.algo=ppo",
    );
    assert_one_error(
        &run(&["train", "--run-dir", d, "--set", "env.id=Nope-v1"]),
        "unknown environment 'Nope-v1'",
    );
    let file = dir.with_extension("toml");
    std::fs::write(&file, "[run]\ntotal_steps = 100\ncolour = \"blue\"\n").expect("write");
    assert_one_error(
        &run(&[
            "train",
            "--run-dir",
            d,
            "--config",
            file.to_str().expect("utf-8"),
        ]),
        "unknown field `colour`",
    );
    assert!(!dir.exists(), "nothing is written for a bad config");
}

#[test]
fn a_tiny_run_and_its_evaluation() {
    let dir = scratch("tiny");
    let d = dir.to_str().expect("utf-8");
    // One process: exact step counts (a distributed run ends within one batch of
    // total_steps; learner/tests/distributed.rs covers it).
    let out = run(&[
        "train",
        "--in-process",
        "--run-dir",
        d,
        "--no-progress",
        "--set",
        "env.id=InvertedPendulum-v4",
        "--set",
        "env.delay.max=1",
        "--set",
        "run.total_steps=300",
        "--set",
        "run.warmup_steps=200",
        "--set",
        "run.eval_every=150",
        "--set",
        "run.eval_episodes=2",
        "--set",
        "agent.batch_size=32",
        "--set",
        "agent.hidden=[32, 32]",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains(&format!("run directory: {d}")), "{stdout}");
    let csv = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics");
    assert_eq!(
        csv.lines().count(),
        3,
        "header + evaluations at 150 and 300"
    );
    let out = run(&["eval", "--run", d, "--episodes", "2"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        String::from_utf8_lossy(&out.stdout)
            .contains("checkpoint at 300 env steps, 2 deterministic episodes")
    );
    let missing = run(&["eval", "--run", "/nonexistent/run"]);
    assert_eq!(missing.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&missing.stderr).starts_with("error: "));
}
