//! `delayrl-learner sweep` and `report` as a user runs them: a tiny grid (2 methods ×
//! 2 seeds on InvertedPendulum-v4) runs, is interrupted, resumes, and is reported
//! into a results file whose hand-written text stays (and, with `--partial`, while a
//! run is missing); the same grid as distributed runs (a learner and its actor
//! processes each) runs and reports too.

#[path = "support/proc.rs"]
mod proc;

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const LEARNER: &str = env!("CARGO_BIN_EXE_delayrl-learner");

const GRID: &str = r#"
seeds = [0, 1]
[set]
"env.id" = "InvertedPendulum-v4"
"env.delay.max" = 2
"run.total_steps" = 2000
"run.warmup_steps" = 200
"run.eval_every" = 500
"run.eval_episodes" = 2
"run.checkpoint_every" = 250
"agent.hidden" = [32, 32]
"agent.batch_size" = 32
[axes]
"agent.method" = ["vanilla", "augmented-mlp"]
"#;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("delayrl-sweep-{name}-{}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

fn sweep(grid: &Path, out: &Path) -> Command {
    let mut cmd = Command::new(LEARNER);
    cmd.args(["sweep", "--parallel", "1", "--grid"])
        .arg(grid)
        .arg("--out")
        .arg(out);
    cmd
}

/// `report OUT ARGS…`.
fn report(out: &Path, args: &[&str]) -> std::process::Output {
    Command::new(LEARNER)
        .arg("report")
        .arg(out)
        .args(args)
        .output()
        .expect("report")
}

/// `report OUT ARGS…` with vanilla at delay 2 the baseline, which must succeed; its
/// `report.md`.
fn reported(out: &Path, args: &[&str]) -> String {
    let mut all = vec!["--baseline", "method=vanilla,delay=2"];
    all.extend_from_slice(args);
    let done = report(out, &all);
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    fs::read_to_string(out.join("report.md")).expect("report.md")
}

/// `report OUT` into section `tiny` of `results`, vanilla at delay 2 the baseline.
fn report_into(out: &Path, results: &Path) {
    let results = results.to_str().expect("a UTF-8 path");
    reported(out, &["--results", results, "--section", "tiny"]);
}

/// `step,eval_return` of every evaluation of a run (not the wall time).
fn eval_returns(run: &Path) -> Vec<String> {
    let text = fs::read_to_string(run.join("metrics.csv")).expect("metrics");
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            format!("{},{}", f[0], f[2])
        })
        .collect()
}

/// Lines of `out` as they come (a channel), and all of it once it closes.
fn read_lines(
    out: impl std::io::Read + Send + 'static,
) -> (
    std::sync::mpsc::Receiver<String>,
    std::thread::JoinHandle<String>,
) {
    use std::io::BufRead;
    let (tx, rx) = std::sync::mpsc::channel();
    let all = std::thread::spawn(move || {
        let mut all = String::new();
        for line in std::io::BufReader::new(out).lines().map_while(Result::ok) {
            all.push_str(&line);
            all.push('\n');
            let _ = tx.send(line);
        }
        all
    });
    (rx, all)
}

/// All of `out` once it closes.
fn read_all(mut out: impl std::io::Read + Send + 'static) -> std::thread::JoinHandle<String> {
    std::thread::spawn(move || {
        let mut text = String::new();
        let _ = out.read_to_string(&mut text);
        text
    })
}

/// The one child process of `parent`.
fn child_of(parent: u32) -> Option<u32> {
    proc::child_of(parent, |_| true)
}

/// The state letter of a process (`R`, `S`, `T` for stopped, …).
fn proc_state(pid: u32) -> Option<char> {
    proc::stat_fields(pid)?.first()?.chars().next()
}

/// Whether a SIGTERM waits on the process (bit 15 of its shared pending set).
fn sigterm_pending(pid: u32) -> bool {
    let status = fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("ShdPnd:"))
        .and_then(|hex| u64::from_str_radix(hex.trim(), 16).ok())
        .is_some_and(|set| set & (1 << (libc::SIGTERM - 1)) != 0)
}

/// Polls `done` until it holds (two minutes at most).
fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(120);
    while !done() {
        assert!(Instant::now() < deadline, "waited in vain for {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// The last evaluated env step in a run's `metrics.csv` (0 before the first).
fn metrics_step(run: &Path) -> u64 {
    fs::read_to_string(run.join("metrics.csv"))
        .unwrap_or_default()
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next()?.parse().ok())
        .last()
        .unwrap_or(0)
}

/// In the sweep's order: every run of seed 0 first.
const RUNS: [&str; 4] = [
    "InvertedPendulum-v4-fixed2-vanilla-seed0",
    "InvertedPendulum-v4-fixed2-augmented-mlp-seed0",
    "InvertedPendulum-v4-fixed2-vanilla-seed1",
    "InvertedPendulum-v4-fixed2-augmented-mlp-seed1",
];

#[test]
fn a_tiny_grid_runs_resumes_after_an_interruption_and_reports() {
    let dir = scratch("grid");
    let grid = dir.join("tiny.toml");
    fs::write(dir.join("base.toml"), "[agent]\nhidden = [32, 32]\n").expect("base");
    fs::write(&grid, format!("base = \"base.toml\"\n{GRID}")).expect("grid");
    let out = dir.join("out");

    // Interrupted while its first run is provably mid-way: once the run has written its
    // first checkpoint (step 250 of 2000) it is frozen, seen not to have finished, and
    // only continued once the sweep has forwarded the SIGTERM, so it stops on its next
    // step on any CPU, however fast.
    let mut child = sweep(&grid, &out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("sweep");
    let (lines, stdout) = read_lines(child.stdout.take().expect("stdout"));
    let stderr = read_all(child.stderr.take().expect("stderr"));
    let first = out.join(RUNS[0]);
    let started = Instant::now();
    while !first.join("checkpoints/latest").exists() {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "no checkpoint of the first run"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let run = child_of(child.id()).expect("the first run's process");
    let frozen = proc::Paused::new(run);
    wait_until("the run to stop", || proc_state(run) == Some('T'));
    let at = metrics_step(&first);
    assert!(
        at < 2000,
        "the first run finished before it was frozen (at {at} steps)"
    );
    // SAFETY: kill(2) on the child this test spawned.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let line = lines
            .recv_timeout(left)
            .expect("the sweep says it stops its runs");
        if line.starts_with("sweep: stopping 1 running runs") {
            break;
        }
    }
    // The sweep sent its SIGTERM (`kill` follows that line): wait until the frozen run
    // holds it, then let it go on.
    wait_until("the SIGTERM pending on the run", || sigterm_pending(run));
    drop(frozen);
    let status = child.wait().expect("sweep exits");
    let text = stdout.join().expect("stdout") + &stderr.join().expect("stderr");
    assert!(!status.success(), "{text}");
    assert!(
        text.contains(&format!("stopped {}", RUNS[0])),
        "the first run was stopped, not finished: {text}"
    );
    assert!(
        text.contains("run the same command again to go on"),
        "{text}"
    );
    assert!(
        fs::read_to_string(out.join(format!("{}.log", RUNS[0])))
            .expect("run log")
            .contains("stopped; checkpoint written"),
        "the first run checkpointed as it stopped"
    );
    let listing: serde_json::Value =
        serde_json::from_str(&fs::read_to_string(out.join("sweep.json")).expect("sweep.json"))
            .expect("json");
    let names: Vec<&str> = listing["runs"]
        .as_array()
        .expect("runs")
        .iter()
        .map(|r| r["name"].as_str().expect("name"))
        .collect();
    assert_eq!(names, RUNS);
    // The listing names the base relative to the sweep's folder, not by this machine's path.
    assert_eq!(listing["base"], "../base.toml", "{listing}");
    // Each run's record holds its overrides and the CPU it ran on.
    let record: serde_json::Value = serde_json::from_str(
        &fs::read_to_string(first.join("sweep-run.json")).expect("sweep-run.json"),
    )
    .expect("json");
    assert_eq!(record["name"], RUNS[0], "{record}");
    let cpu = record["cpu"].as_str().expect("cpu");
    assert!(cpu.contains(" [") && !cpu.starts_with("unknown"), "{cpu}");

    // Again: what finished is skipped, the interrupted run resumes, the rest run.
    let again = sweep(&grid, &out).output().expect("sweep");
    let text = String::from_utf8_lossy(&again.stdout).into_owned()
        + &String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success(), "{text}");
    assert!(text.contains(&format!("resume {}", RUNS[0])), "{text}");
    assert!(text.contains("sweep: all 4 runs done"), "{text}");
    assert!(
        fs::read_to_string(first.join("learner.log"))
            .expect("log")
            .contains("resumed from the latest checkpoint"),
        "the first run went on from its checkpoint"
    );
    // Its provenance: made by one commit on this CPU, resumed once from the step its
    // checkpoint held, finished.
    let prov: serde_json::Value = serde_json::from_str(
        &fs::read_to_string(first.join("provenance.json")).expect("provenance.json"),
    )
    .expect("json");
    for key in [
        "commit",
        "dirty",
        "cpu_model",
        "cpu_flags",
        "libtorch",
        "mujoco",
        "started",
    ] {
        assert!(!prov[key].is_null(), "{key}: {prov}");
    }
    assert!(
        cpu.starts_with(prov["cpu_model"].as_str().expect("model")),
        "{prov}"
    );
    let resumes = prov["resumes"].as_array().expect("resumes");
    assert_eq!(resumes.len(), 1, "{prov}");
    assert!(
        resumes[0]["at_step"]
            .as_u64()
            .is_some_and(|s| (250..2000).contains(&s)),
        "{prov}"
    );
    assert_eq!(resumes[0]["commit"], prov["commit"], "{prov}");
    assert!(prov["finished"].is_string(), "{prov}");
    // A third time there is nothing to do.
    let third = sweep(&grid, &out).output().expect("sweep");
    let text = String::from_utf8_lossy(&third.stdout);
    assert!(text.contains("4 finished before, 0 to run"), "{text}");

    // An uninterrupted sweep of the same grid gives the same evaluations: resuming
    // changed nothing (one-process runs are deterministic under their seed).
    let twin = dir.join("twin");
    let done = sweep(&grid, &twin).output().expect("twin sweep");
    assert!(done.status.success());
    for run in RUNS {
        assert_eq!(
            eval_returns(&out.join(run)),
            eval_returns(&twin.join(run)),
            "{run}"
        );
    }

    // The report, into a results file with hand-written text around it.
    let results = dir.join("results.md");
    fs::write(&results, "# Results\n\nWritten by hand.\n").expect("results");
    report_into(&out, &results);
    let md = fs::read_to_string(&results).expect("results");
    assert!(md.starts_with("# Results\n\nWritten by hand.\n"), "{md}");
    assert!(md.contains("<!-- report:tiny -->") && md.contains("<!-- /report:tiny -->"));
    assert!(
        md.contains("| InvertedPendulum-v4 | fixed 2 | vanilla | 2 |"),
        "{md}"
    );
    assert!(
        md.contains("| 100.0 ±"),
        "the baseline is 100 % of itself: {md}"
    );
    assert!(
        md.contains("(out/InvertedPendulum-v4-fixed2-augmented-mlp-seed1/config.toml)"),
        "links relative to the results file: {md}"
    );
    // Each run's CPU kind is shown: one kind, the one this machine is.
    assert!(
        md.contains(&format!("runs each: {cpu}: 4.")),
        "the CPU kinds line: {md}"
    );
    assert!(
        md.lines()
            .filter(|l| l.starts_with("- InvertedPendulum-v4 · fixed 2 · "))
            .all(|l| l.ends_with(&format!(" · {cpu}"))),
        "{md}"
    );
    // The other method's row says when the baseline's mean curve reached its score:
    // a step within the budget, or `> budget`.
    let row = md
        .lines()
        .find(|l| l.starts_with("| InvertedPendulum-v4 | fixed 2 | augmented-mlp |"))
        .expect("the augmented-mlp row");
    let reached = row
        .trim_end_matches(" |")
        .rsplit(" | ")
        .next()
        .expect("cells");
    assert!(
        reached.parse::<u64>().is_ok_and(|s| s > 0 && s <= 2000) || reached == "> 2000",
        "{row}"
    );
    let csv = fs::read_to_string(out.join("report.csv")).expect("csv");
    assert_eq!(csv.lines().count(), 3, "a header and two groups: {csv}");
    let header = csv.lines().next().expect("a header");
    assert!(
        header.contains(",percent_sem,baseline_steps,runs"),
        "{header}"
    );
    for png in [
        "figures/percent-vs-delay-fixed.png",
        "figures/curves-InvertedPendulum-v4-fixed2.png",
    ] {
        let bytes = fs::read(out.join(png)).expect(png);
        assert!(bytes.starts_with(b"\x89PNG"), "{png}");
    }
    // With the random policy's return: the normalised score (the baseline 100 % of
    // itself, the other method (R − R_random) / (R_b − R_random)) and retention (— here:
    // no method runs without delay), and the normalised Table 1 form.
    let random = dir.join("random.csv");
    fs::write(&random, "env,return_mean\nInvertedPendulum-v4,5.0\n").expect("random");
    let with = reported(&out, &["--random", random.to_str().expect("utf-8")]);
    assert!(
        with.contains("| env | delay | method | seeds | score | % of baseline | normalised | retention | baseline reached it at |"),
        "{with}"
    );
    assert!(
        with.contains("InvertedPendulum-v4 5.0"),
        "R_random named: {with}"
    );
    assert!(with.contains("#### Table 1 form, normalised"), "{with}");
    let base_row = with
        .lines()
        .find(|l| l.starts_with("| InvertedPendulum-v4 | fixed 2 | vanilla |"))
        .expect("the baseline row");
    let cells: Vec<&str> = base_row.split(" | ").collect();
    assert!(
        cells[6].starts_with("100.0 ±") && cells[7] == "—",
        "{base_row}"
    );
    let csv = fs::read_to_string(out.join("report.csv")).expect("csv");
    assert!(
        csv.lines()
            .next()
            .is_some_and(|h| h.ends_with(",runs,normalised,normalised_sem,retention,retention_sem")),
        "{csv}"
    );
    fs::write(&random, "env,return_mean\nHopper-v4,5.0\n").expect("random");
    let e = report(
        &out,
        &[
            "--baseline",
            "method=vanilla,delay=2",
            "--random",
            random.to_str().expect("utf-8"),
        ],
    );
    assert!(!e.status.success());
    assert!(
        String::from_utf8_lossy(&e.stderr).contains("no row for InvertedPendulum-v4"),
        "{}",
        String::from_utf8_lossy(&e.stderr)
    );

    // --at: each setting scored again on its evaluations up to that step, in its own
    // column, and a figure with the step marked.
    let at = reported(&out, &["--at", "1000"]);
    assert!(
        at.contains("| env | delay | method | seeds | score | score at 1000 | % of baseline |"),
        "{at}"
    );
    let score_at_1000 = |run: &str| {
        let upto: Vec<f64> = eval_returns(&out.join(run))
            .iter()
            .filter_map(|l| l.split_once(','))
            .filter(|(s, _)| s.parse::<f64>().expect("a step") <= 1000.0)
            .map(|(_, r)| r.parse::<f64>().expect("a return"))
            .collect();
        // Two evaluations by then (500, 1000): both in the window of 3.
        assert_eq!(upto.len(), 2, "{run}");
        upto.iter().sum::<f64>() / upto.len() as f64
    };
    let want = (score_at_1000(RUNS[0]) + score_at_1000(RUNS[2])) / 2.0;
    let row = at
        .lines()
        .find(|l| l.starts_with("| InvertedPendulum-v4 | fixed 2 | vanilla |"))
        .expect("the baseline row");
    let cell: Vec<&str> = row.split(" | ").collect();
    let shown: f64 = cell[5]
        .split(" ± ")
        .next()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("a score at 1000 in {row}"));
    assert!((shown - want).abs() < 0.06, "{shown} against {want}: {row}");
    assert!(
        at.contains("Score at 1000: each run scored as above"),
        "{at}"
    );

    // Reported again, the section is replaced, not repeated.
    report_into(&out, &results);
    let md2 = fs::read_to_string(&results).expect("results");
    assert_eq!(md2.matches("<!-- report:tiny -->").count(), 1);
    assert_eq!(md, md2, "the same runs give the same report");

    // A sweep still under way: refused as it is, reported with --partial, which
    // says what is missing and reports the rest.
    fs::remove_dir_all(twin.join(RUNS[3])).expect("remove a run");
    let e = report(&twin, &[]);
    let text = String::from_utf8_lossy(&e.stderr);
    assert!(!e.status.success());
    assert!(
        text.contains(&format!("run {} has not started", RUNS[3])) && text.contains("--partial"),
        "{text}"
    );
    let md = reported(&twin, &["--partial"]);
    assert!(md.contains("3 of 4 runs finished"), "{md}");
    assert!(md.contains(&format!("- {}: not started", RUNS[3])), "{md}");
    assert!(
        md.contains("| InvertedPendulum-v4 | fixed 2 | augmented-mlp | 1 |"),
        "the group has one seed left: {md}"
    );
    let row = md
        .lines()
        .find(|l| l.starts_with("| InvertedPendulum-v4 | fixed 2 | augmented-mlp | 1 |"))
        .expect("row");
    assert_eq!(
        row.matches("± n/a").count(),
        2,
        "one seed: neither its score nor its percent has an S.E.M.: {row}"
    );
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn max_runs_starts_that_many_and_a_report_refuses_seeds_of_different_configs() {
    let dir = scratch("max");
    let grid = dir.join("g.toml");
    let small = GRID
        .replace("\"run.total_steps\" = 2000", "\"run.total_steps\" = 400")
        .replace("[\"vanilla\", \"augmented-mlp\"]", "[\"vanilla\"]");
    fs::write(&grid, &small).expect("grid");
    let out = dir.join("out");
    let one = sweep(&grid, &out)
        .args(["--max-runs", "1"])
        .output()
        .expect("sweep");
    let text =
        String::from_utf8_lossy(&one.stdout).into_owned() + &String::from_utf8_lossy(&one.stderr);
    assert!(one.status.success(), "{text}");
    assert!(
        text.contains("sweep: 1/2 done; --max-runs: 1 left for a later command"),
        "{text}"
    );
    let (first, second) = (
        "InvertedPendulum-v4-fixed2-vanilla-seed0",
        "InvertedPendulum-v4-fixed2-vanilla-seed1",
    );
    assert_eq!(metrics_step(&out.join(first)), 400);
    assert!(!out.join(second).exists(), "the second run did not start");
    let rest = sweep(&grid, &out).output().expect("sweep");
    let text = String::from_utf8_lossy(&rest.stdout);
    assert!(rest.status.success(), "{text}");
    assert!(text.contains("1 finished before, 1 to run"), "{text}");
    assert_eq!(metrics_step(&out.join(second)), 400);
    // Seeds of one setting whose configs differ in more than the seed (a run's config
    // changed by hand here): the report refuses to average them, naming the key.
    let config = out.join(second).join("config.toml");
    let text = fs::read_to_string(&config).expect("config");
    assert!(text.contains("gamma = 0.99\n"), "{text}");
    fs::write(&config, text.replace("gamma = 0.99\n", "gamma = 0.98\n")).expect("config");
    let e = report(&out, &["--baseline", "method=vanilla,delay=2"]);
    let err = String::from_utf8_lossy(&e.stderr);
    assert!(!e.status.success());
    assert!(
        err.contains(&format!(
            "runs {first} and {second} are seeds of one setting"
        )) && err.contains("agent.gamma (0.99 vs 0.98)"),
        "{err}"
    );
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_grid_that_changed_under_its_runs_is_refused() {
    let dir = scratch("changed");
    let grid = dir.join("g.toml");
    let small = GRID
        .replace("\"run.total_steps\" = 2000", "\"run.total_steps\" = 400")
        .replace("seeds = [0, 1]", "seeds = [0]")
        .replace("[\"vanilla\", \"augmented-mlp\"]", "[\"vanilla\"]");
    fs::write(&grid, &small).expect("grid");
    let out = dir.join("out");
    assert!(sweep(&grid, &out).output().expect("sweep").status.success());
    fs::write(
        &grid,
        small.replace("\"agent.batch_size\" = 32", "\"agent.batch_size\" = 64"),
    )
    .expect("grid");
    let e = sweep(&grid, &out).output().expect("sweep");
    let text = String::from_utf8_lossy(&e.stderr);
    assert!(!e.status.success());
    assert!(
        text.contains("holds a run of other settings than this grid's"),
        "{text}"
    );
    // A report of an unfinished sweep says which run is missing.
    let missing = dir.join("missing");
    fs::create_dir_all(&missing).expect("dir");
    let e = report(&missing, &[]);
    assert!(!e.status.success());
    assert!(
        String::from_utf8_lossy(&e.stderr).contains("is")
            && String::from_utf8_lossy(&e.stderr).contains("sweep"),
        "{}",
        String::from_utf8_lossy(&e.stderr)
    );
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_distributed_sweep_runs_learner_and_actor_processes_and_reports() {
    let dir = scratch("distributed");
    let grid = dir.join("d.toml");
    let small = GRID
        .replace("\"run.total_steps\" = 2000", "\"run.total_steps\" = 1000")
        .replace("seeds = [0, 1]", "seeds = [0]")
        .replace(
            "\"run.checkpoint_every\" = 250",
            "\"run.checkpoint_every\" = 500\n\"distributed.actor_batch\" = 8\n\"distributed.publish_every\" = 20",
        );
    fs::write(&grid, &small).expect("grid");
    let out = dir.join("out");
    let run = sweep(&grid, &out)
        .arg("--distributed")
        .output()
        .expect("sweep");
    let text =
        String::from_utf8_lossy(&run.stdout).into_owned() + &String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{text}");
    assert!(text.contains("sweep: all 2 runs done"), "{text}");
    for name in [RUNS[0], RUNS[1]] {
        let run_dir = out.join(name);
        // Its last evaluation at the end: a distributed learner evaluates at the first
        // step count past each multiple (batches of 8 arrive), so at ≥ 1000.
        let rows = eval_returns(&run_dir);
        let last: u64 = rows
            .last()
            .and_then(|r| r.split(',').next()?.parse().ok())
            .unwrap_or(0);
        assert!((1000..1000 + 64).contains(&last), "{name}: {rows:?}");
        // A distributed run: its learner served actor processes over the transports.
        let log = fs::read_to_string(out.join(format!("{name}.log"))).expect("log");
        assert!(
            log.contains("serving"),
            "{name} was not a served run: {log}"
        );
        let config = fs::read_to_string(run_dir.join("config.toml")).expect("config");
        assert!(config.contains("in_process = false"), "{config}");
    }
    let md = reported(&out, &[]);
    assert!(
        md.contains("| InvertedPendulum-v4 | fixed 2 | augmented-mlp | 1 |"),
        "{md}"
    );
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn a_dry_run_whose_reader_goes_away_ends_without_a_panic() {
    use std::os::unix::process::ExitStatusExt;
    let dir = scratch("pipe");
    let grid = dir.join("many.toml");
    // More listing than a pipe holds (64 KiB), so a write after the reader left is sure.
    let seeds: Vec<String> = (0..600).map(|s| s.to_string()).collect();
    let many = GRID.replace("seeds = [0, 1]", &format!("seeds = [{}]", seeds.join(", ")));
    fs::write(&grid, many).expect("grid");
    let mut child = sweep(&grid, &dir.join("out"))
        .arg("--dry-run")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("sweep");
    drop(child.stdout.take());
    let out = child.wait_with_output().expect("sweep");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(out.status.signal(), Some(libc::SIGPIPE), "{err}");
    let _ = fs::remove_dir_all(&dir);
}
