//! `delayrl-learner` as a real process: bad configuration gives one clear line naming
//! the key; a tiny run writes its directory; `eval` scores it.

use std::path::PathBuf;
use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    run_logging(args, "error")
}

fn run_logging(args: &[&str], filter: &str) -> Output {
    Command::new(env!("CARGO_BIN_EXE_delayrl-learner"))
        .args(args)
        .env("RUST_LOG", filter)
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
    assert_one_error(
        &run(&[
            "train",
            "--run-dir",
            d,
            "--set",
            "distributed.actor_in_flight=0",
        ]),
        "distributed.actor_in_flight",
    );
    assert_one_error(
        &run(&[
            "train",
            "--run-dir",
            d,
            "--in-process",
            "--metrics",
            "127.0.0.1:0",
        ]),
        "--metrics",
    );
    assert!(!dir.exists(), "nothing is written for a bad config");
}

#[test]
fn a_tiny_run_and_its_evaluation() {
    let dir = scratch("tiny");
    let d = dir.to_str().expect("utf-8");
    // One process: exact step counts (a distributed run ends within one batch of
    // total_steps; learner/tests/distributed.rs covers it).
    let out = run_logging(
        &[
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
        ],
        "info",
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains(&format!("run directory: {d}")), "{stdout}");
    // The learner's log is in the run directory too, as plain text.
    let log = std::fs::read_to_string(dir.join("learner.log")).expect("learner.log");
    assert!(
        log.contains("evaluation") && log.contains("step=300"),
        "{log}"
    );
    assert!(
        !log.contains('\u{1b}'),
        "no colour codes in the file: {log}"
    );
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

/// A tiny one-process run (`extra`: more arguments), run from `cwd`.
fn tiny(cwd: &std::path::Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--in-process",
        "--no-progress",
        "--set",
        "env.id=InvertedPendulum-v4",
        "--set",
        "env.delay.max=1",
        "--set",
        "run.warmup_steps=100",
        "--set",
        "run.eval_every=100",
        "--set",
        "run.eval_episodes=1",
        "--set",
        "agent.batch_size=16",
        "--set",
        "agent.hidden=[16, 16]",
    ];
    args.extend_from_slice(extra);
    Command::new(env!("CARGO_BIN_EXE_delayrl-learner"))
        .args(&args)
        .current_dir(cwd)
        .env("RUST_LOG", "error")
        .output()
        .expect("delayrl-learner starts")
}

fn checkpoints(dir: &std::path::Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir.join("checkpoints"))
        .expect("checkpoints")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("step-"))
        .collect();
    names.sort();
    names
}

#[test]
fn a_run_directory_holding_a_run_is_refused_unless_resumed_or_overwritten() {
    let cwd = scratch("run-dirs");
    std::fs::create_dir_all(&cwd).expect("cwd");
    let dir = cwd.join("mine");
    let d = dir.to_str().expect("utf-8");
    let ok = |out: &Output| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        )
    };
    ok(&tiny(
        &cwd,
        &["--run-dir", d, "--set", "run.total_steps=400"],
    ));
    assert_eq!(checkpoints(&dir), ["step-300", "step-400"]);
    // Again without --resume: refused, one line, nothing of the first run touched.
    let before = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics");
    let out = tiny(&cwd, &["--run-dir", d, "--set", "run.total_steps=200"]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.trim().starts_with("error: ") && err.contains("already holds a run"),
        "{err}"
    );
    assert!(
        err.contains("--resume") && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics"),
        before
    );
    // --overwrite starts anew: the old run's higher checkpoints are gone, `latest`
    // names one that exists, and eval and --resume work from it.
    ok(&tiny(
        &cwd,
        &[
            "--run-dir",
            d,
            "--overwrite",
            "--set",
            "run.total_steps=200",
        ],
    ));
    assert_eq!(checkpoints(&dir), ["step-100", "step-200"]);
    let latest = std::fs::read_to_string(dir.join("checkpoints/latest")).expect("latest");
    assert_eq!(latest.trim(), "step-200");
    ok(&run(&["eval", "--run", d, "--episodes", "1"]));
    // A finished run continues with a larger budget: its own config, the new budget
    // on top (not the defaults: the env and networks stay the run's).
    let resumed = Command::new(env!("CARGO_BIN_EXE_delayrl-learner"))
        .args([
            "train",
            "--in-process",
            "--no-progress",
            "--run-dir",
            d,
            "--resume",
        ])
        .args(["--set", "run.total_steps=300"])
        .env("RUST_LOG", "error")
        .output()
        .expect("resume");
    ok(&resumed);
    assert_eq!(checkpoints(&dir), ["step-200", "step-300"]);
    let config = std::fs::read_to_string(dir.join("config.toml")).expect("config");
    assert!(
        config.contains("max = 1") && config.contains("hidden = [16, 16]"),
        "{config}"
    );
    assert!(config.contains("total_steps = 300"), "{config}");
    let rows = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics");
    let steps: Vec<&str> = rows
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next())
        .collect();
    assert_eq!(steps, ["100", "200", "300"], "{rows}");
    // The default run directory is made unique instead.
    for _ in 0..2 {
        ok(&tiny(&cwd, &["--set", "run.total_steps=100"]));
    }
    let runs: Vec<String> = {
        let mut r: Vec<String> = std::fs::read_dir(cwd.join("runs"))
            .expect("runs")
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        r.sort();
        r
    };
    assert_eq!(
        runs,
        [
            "InvertedPendulum-v4-fixed-1-augmented-mlp-seed0",
            "InvertedPendulum-v4-fixed-1-augmented-mlp-seed0-2"
        ]
    );
}

#[test]
fn a_second_interrupt_exits_at_once_with_130() {
    use std::io::{BufRead, BufReader};
    let dir = scratch("interrupt");
    let mut child = Command::new(env!("CARGO_BIN_EXE_delayrl-learner"))
        .args(["serve", "--no-shm", "--listen", "127.0.0.1:0", "--run-dir"])
        .arg(&dir)
        .args([
            "--set",
            "env.id=InvertedPendulum-v4",
            "--set",
            "agent.hidden=[8, 8]",
        ])
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("serve starts");
    let mut lines = BufReader::new(child.stderr.take().expect("stderr")).lines();
    let serving = lines
        .by_ref()
        .map_while(Result::ok)
        .any(|l| l.contains("serving"));
    assert!(serving, "serve came up");
    let pid = child.id() as libc::pid_t;
    // SAFETY: signalling our own child.
    unsafe { libc::kill(pid, libc::SIGINT) };
    // The second one once the first has been taken (two that come together may be seen
    // as one).
    let mut rest: Vec<String> = Vec::new();
    for line in lines.by_ref().map_while(Result::ok) {
        let taken = line.contains("stopping (signal; a second one exits at once)");
        rest.push(line);
        if taken {
            break;
        }
    }
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGINT) };
    rest.extend(lines.map_while(Result::ok));
    let status = child.wait().expect("wait");
    assert_eq!(status.code(), Some(130), "{rest:?}");
    assert!(
        rest.iter()
            .any(|l| l.starts_with("error: interrupted again")),
        "{rest:?}"
    );
}

#[test]
fn an_interrupted_one_process_run_keeps_a_checkpoint_to_resume_from() {
    use std::io::{BufRead, BufReader};
    let cwd = scratch("interrupted");
    std::fs::create_dir_all(&cwd).expect("cwd");
    let dir = cwd.join("run");
    let d = dir.to_str().expect("utf-8");
    let mut child = Command::new(env!("CARGO_BIN_EXE_delayrl-learner"))
        .args(["train", "--in-process", "--no-progress", "--run-dir", d])
        .args([
            "--set",
            "env.id=InvertedPendulum-v4",
            "--set",
            "agent.hidden=[16, 16]",
        ])
        .args([
            "--set",
            "run.total_steps=10000000",
            "--set",
            "run.warmup_steps=100",
        ])
        .args(["--set", "agent.batch_size=16"])
        .args([
            "--set",
            "run.eval_every=200",
            "--set",
            "run.eval_episodes=1",
            "--set",
            "run.checkpoint_every=10000000",
        ])
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("train starts");
    let mut lines = BufReader::new(child.stderr.take().expect("stderr")).lines();
    // Interrupted once it has passed the warm-up: its first evaluation (step 200) is
    // logged.
    assert!(
        lines
            .by_ref()
            .map_while(Result::ok)
            .any(|l| l.contains("evaluation") && l.contains("step=200")),
        "the run reached its first evaluation"
    );
    // SAFETY: signalling our own child.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    let status = child.wait().expect("wait");
    assert!(status.success(), "{rest:?}");
    assert!(
        rest.iter()
            .any(|l| l.contains("stopped; checkpoint written")),
        "the checkpoint is the one the SIGINT wrote: {rest:?}"
    );
    let state = std::fs::read_to_string(dir.join("checkpoints/latest"))
        .map(|n| dir.join("checkpoints").join(n.trim()).join("state.json"))
        .and_then(std::fs::read_to_string)
        .unwrap_or_else(|e| panic!("no checkpoint after SIGINT: {e}; {rest:?}"));
    let steps: u64 = state
        .split("\"env_steps\":")
        .nth(1)
        .and_then(|t| t.split(',').next())
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("{state}"));
    assert!(steps > 100, "it ran past the warm-up: {state}");
    let total = format!("run.total_steps={}", steps + 50);
    let resumed = run(&[
        "train",
        "--in-process",
        "--no-progress",
        "--run-dir",
        d,
        "--resume",
        "--set",
        &total,
    ]);
    assert!(
        resumed.status.success(),
        "{}",
        String::from_utf8_lossy(&resumed.stderr)
    );
}

/// `metrics.csv` without the columns that measure time.
fn metrics_without_timing(dir: &std::path::Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics.csv");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !matches!(header[i], "wall_time" | "env_steps_per_s"))
        .collect();
    lines
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| cells[i]).collect::<Vec<_>>().join(",")
        })
        .collect()
}

/// The resume test's run (3k or 6k env steps, a checkpoint with every evaluation).
fn resumable(cwd: &std::path::Path, dir: &str, total: u64, extra: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_delayrl-learner"));
    cmd.args(["train", "--in-process", "--no-progress", "--run-dir", dir])
        .args([
            "--set",
            "env.id=InvertedPendulum-v4",
            "--set",
            "env.delay.max=2",
        ])
        .args(["--set", "env.delay.kind=unfixed"])
        .args([
            "--set",
            "run.warmup_steps=200",
            "--set",
            "run.eval_every=500",
        ])
        .args([
            "--set",
            "run.eval_episodes=1",
            "--set",
            "agent.batch_size=16",
        ])
        .args(["--set", "agent.hidden=[16, 16]", "--set", "run.seed=3"])
        .args(["--set", &format!("run.total_steps={total}")])
        .args(extra)
        .current_dir(cwd)
        .env("RUST_LOG", "error");
    cmd
}

#[test]
fn a_killed_or_finished_run_resumes_bit_for_bit() {
    let cwd = scratch("bit-for-bit");
    std::fs::create_dir_all(&cwd).expect("cwd");
    let ok = |out: Output| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    // The reference: 6k env steps without a stop.
    ok(resumable(&cwd, "straight", 6000, &[])
        .output()
        .expect("run"));
    let want = metrics_without_timing(&cwd.join("straight"));
    assert_eq!(want.len(), 12, "{want:?}");

    // SIGKILLed once it has passed 3k steps, then resumed.
    let mut child = resumable(&cwd, "killed", 6000, &[])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("run");
    let metrics = cwd.join("killed/metrics.csv");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(600);
    loop {
        let rows = std::fs::read_to_string(&metrics).unwrap_or_default();
        if rows.lines().any(|l| l.starts_with("3000,")) {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "no row at 3000");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().expect("SIGKILL");
    let status = child.wait().expect("wait");
    assert!(!status.success(), "it was killed, not finished");
    let done_before = metrics_without_timing(&cwd.join("killed")).len();
    assert!(
        done_before < 12,
        "killed before the end: {done_before} rows"
    );
    ok(resumable(&cwd, "killed", 6000, &["--resume"])
        .output()
        .expect("resume"));
    assert_eq!(
        metrics_without_timing(&cwd.join("killed")),
        want,
        "killed + resumed"
    );

    // Finished at 3k, then continued to 6k with a larger budget.
    ok(resumable(&cwd, "finished", 3000, &[])
        .output()
        .expect("run"));
    let more = ["--resume", "--set", "run.total_steps=6000"];
    ok(resumable(&cwd, "finished", 3000, &more)
        .output()
        .expect("continue"));
    assert_eq!(
        metrics_without_timing(&cwd.join("finished")),
        want,
        "finished + continued"
    );
    let _ = std::fs::remove_dir_all(&cwd);
}
