//! The `delayrl-env` contract, run as a real process: outputs, and one clear error
//! line (never a panic trace) for every kind of bad input.

use std::fs;
use std::path::PathBuf;
use std::process::{Command, Output};

use delayrl_common::env;
use serde_json::Value;

fn scratch(name: &str, contents: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("cli");
    fs::create_dir_all(&dir).expect("scratch dir");
    let path = dir.join(name);
    fs::write(&path, contents).expect("write scratch file");
    path
}

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_delayrl-env"))
        .args(args)
        .output()
        .expect("delayrl-env starts")
}

fn stdout_lines(out: &Output) -> Vec<Value> {
    assert!(
        out.status.success(),
        "delayrl-env failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone())
        .expect("utf-8")
        .lines()
        .map(|l| serde_json::from_str(l).expect("each line is JSON"))
        .collect()
}

/// Asserts a failure with exactly one `error: …` line that contains `needle`.
fn assert_clean_error(out: &Output, needle: &str) {
    assert_eq!(out.status.code(), Some(1), "exit code");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one error line, got: {stderr}");
    assert!(lines[0].starts_with("error: "), "{stderr}");
    assert!(
        lines[0].contains(needle),
        "expected '{needle}' in: {stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(out.stdout.is_empty(), "nothing on stdout on error");
}

#[test]
fn list_prints_every_task() {
    let out = run(&["list"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).expect("utf-8");
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), env::TASKS.len());
    for (line, task) in lines.iter().zip(env::TASKS) {
        assert_eq!(
            *line,
            format!("{} obs={} act={}", task.id, task.obs_dim, task.action_dim)
        );
    }
    assert!(text.contains("Ant-v4 obs=27 act=8"));
    assert!(text.contains("Humanoid-v4 obs=376 act=17"));
}

#[test]
fn rollout_lines_follow_the_contract() {
    let actions = scratch("cheetah.csv", "0.1,0.2,0.3,-0.1,-0.2,-0.3\n1,1,1,1,1,1\n");
    let out = run(&[
        "rollout",
        "--env",
        "HalfCheetah-v4",
        "--seed",
        "4",
        "--actions",
        actions.to_str().expect("utf-8 path"),
        "--steps",
        "5",
    ]);
    let lines = stdout_lines(&out);
    assert_eq!(lines.len(), 6, "reset line + 5 steps");
    assert_eq!(lines[0]["t"], 0);
    assert_eq!(lines[0]["reward"], 0.0);
    assert!(lines[0].get("info").is_none(), "the reset line has no info");
    for (t, line) in lines.iter().enumerate() {
        assert_eq!(line["t"], t as u64);
        assert_eq!(line["obs"].as_array().expect("obs").len(), 17);
        assert_eq!(line["terminated"], false);
        assert_eq!(line["truncated"], false);
    }
    let info = lines[1]["info"].as_object().expect("info");
    let keys: Vec<&str> = info.keys().map(String::as_str).collect();
    assert_eq!(
        keys,
        ["x_position", "x_velocity", "reward_run", "reward_ctrl"]
    );
    let ctrl = 0.1 * (0.01f64 + 0.04 + 0.09 + 0.01 + 0.04 + 0.09);
    assert!((info["reward_ctrl"].as_f64().expect("number") + ctrl).abs() < 1e-12);

    // The two actions repeat: step 3 applies action 1 again, step 4 action 2.
    let expanded = scratch(
        "cheetah-expanded.csv",
        "0.1,0.2,0.3,-0.1,-0.2,-0.3\n1,1,1,1,1,1\n0.1,0.2,0.3,-0.1,-0.2,-0.3\n1,1,1,1,1,1\n0.1,0.2,0.3,-0.1,-0.2,-0.3\n",
    );
    let out = run(&[
        "rollout",
        "--env",
        "HalfCheetah-v4",
        "--seed",
        "4",
        "--actions",
        expanded.to_str().expect("utf-8 path"),
    ]);
    assert_eq!(
        stdout_lines(&out),
        lines,
        "repeating == writing the actions out"
    );
}

#[test]
fn rollout_stops_at_termination() {
    let actions = scratch("hopper.csv", "1,-1,1\n-1,1,-1\n");
    let out = run(&[
        "rollout",
        "--env",
        "Hopper-v4",
        "--actions",
        actions.to_str().expect("utf-8 path"),
        "--steps",
        "1000",
    ]);
    let lines = stdout_lines(&out);
    let last = lines.last().expect("lines");
    assert_eq!(last["terminated"], true);
    assert!(lines.len() < 1001, "stopped early, at t={}", last["t"]);
    assert!(
        lines[..lines.len() - 1]
            .iter()
            .all(|l| l["terminated"] == false)
    );
}

#[test]
fn init_state_replaces_the_reset_noise() {
    let state = scratch(
        "pendulum-state.json",
        r#"{"qpos": [0.05, -0.01], "qvel": [0.125, 0.5]}"#,
    );
    let actions = scratch("pendulum.csv", "0.0\n");
    let out = run(&[
        "rollout",
        "--env",
        "InvertedPendulum-v4",
        "--init-state",
        state.to_str().expect("utf-8 path"),
        "--actions",
        actions.to_str().expect("utf-8 path"),
    ]);
    let lines = stdout_lines(&out);
    assert_eq!(lines.len(), 2);
    let obs: Vec<f64> = lines[0]["obs"]
        .as_array()
        .expect("obs")
        .iter()
        .map(|v| v.as_f64().expect("number"))
        .collect();
    assert_eq!(
        obs,
        [0.05, -0.01, 0.125, 0.5],
        "obs = qpos ++ qvel, exactly"
    );
}

#[test]
fn bad_input_gives_one_clear_error() {
    let good = scratch("good.csv", "0.0\n");
    let good = good.to_str().expect("utf-8 path");
    let wide = scratch("wide.csv", "0.0,0.5\n");
    let text = scratch("text.csv", "0.0\nabc\n");
    let nan = scratch("nan.csv", "0.0\nNaN\n");
    let empty = scratch("empty.csv", "\n# nothing\n");
    let bad_json = scratch("bad.json", r#"{"qpos": [0.0, 0.0], "qvel": "#);
    let bad_width = scratch("width.json", r#"{"qpos": [0.0], "qvel": [0.0, 0.0]}"#);
    let extra_key = scratch(
        "extra.json",
        r#"{"qpos": [0, 0], "qvel": [0, 0], "act": []}"#,
    );
    let p = |path: &PathBuf| path.to_str().expect("utf-8 path").to_owned();
    let pendulum = |extra: &[&str]| {
        let mut args = vec!["rollout", "--env", "InvertedPendulum-v4"];
        args.extend_from_slice(extra);
        run(&args)
    };

    assert_clean_error(
        &run(&["rollout", "--env", "Pendulum-v9", "--actions", good]),
        "unknown environment 'Pendulum-v9' (known: InvertedPendulum-v4, HalfCheetah-v4",
    );
    assert_clean_error(
        &run(&["bench", "--env", "Nope-v0"]),
        "unknown environment 'Nope-v0'",
    );
    assert_clean_error(
        &pendulum(&["--actions", &p(&wide)]),
        "wide.csv:1: 2 values, InvertedPendulum-v4 takes actions of 1",
    );
    assert_clean_error(
        &pendulum(&["--actions", &p(&text)]),
        "text.csv:2: value 1 ('abc') is not a number",
    );
    assert_clean_error(
        &pendulum(&["--actions", &p(&nan)]),
        "nan.csv:2: value 1 is NaN; actions must be finite",
    );
    assert_clean_error(&pendulum(&["--actions", &p(&empty)]), "no actions");
    assert_clean_error(
        &pendulum(&["--actions", "/nonexistent/actions.csv"]),
        "cannot read /nonexistent/actions.csv",
    );
    assert_clean_error(
        &pendulum(&["--actions", good, "--init-state", &p(&bad_json)]),
        "bad.json: not an initial state",
    );
    assert_clean_error(
        &pendulum(&["--actions", good, "--init-state", &p(&extra_key)]),
        "unknown field `act`",
    );
    assert_clean_error(
        &pendulum(&["--actions", good, "--init-state", &p(&bad_width)]),
        "invalid qpos for InvertedPendulum-v4: 1 values, the model has 2",
    );

    // Usage errors are clap's: exit code 2, no panic.
    let out = run(&["rollout", "--env", "InvertedPendulum-v4"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--actions"));
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"));
}

#[test]
fn bench_prints_both_rates_and_their_ratio() {
    let out = run(&[
        "bench",
        "--env",
        "InvertedPendulum-v4",
        "--steps",
        "2000",
        "--rounds",
        "1",
        "--gymnasium",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).expect("utf-8");
    assert!(text.contains("bare mj_step loop"), "{text}");
    assert!(text.contains("x bare"), "{text}");
    assert!(text.contains("x gymnasium"), "{text}");
}

#[test]
fn bench_reports_a_missing_python_cleanly() {
    let out = run(&[
        "bench",
        "--env",
        "InvertedPendulum-v4",
        "--steps",
        "100",
        "--rounds",
        "1",
        "--gymnasium",
        "--python",
        "/nonexistent/python",
    ]);
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("error: gymnasium benchmark failed: cannot run /nonexistent/python"));
}

#[test]
fn random_score_is_csv_reproducible_and_checks_its_options() {
    let args = [
        "random-score",
        "--env",
        "Hopper-v4",
        "--env",
        "Walker2d-v4",
        "--episodes",
        "4",
    ];
    let out = run(&args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).expect("utf-8");
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        "env,episodes,seed,return_mean,return_sem,return_std,length_mean"
    );
    assert_eq!(lines.len(), 3, "{text}");
    for (line, id) in lines[1..].iter().zip(["Hopper-v4", "Walker2d-v4"]) {
        let f: Vec<&str> = line.split(',').collect();
        assert_eq!((f[0], f[1], f[2]), (id, "4", "0"), "{line}");
        let nums: Vec<f64> = f[3..]
            .iter()
            .map(|v| v.parse().expect("a number"))
            .collect();
        assert!(
            nums.iter().all(|v| v.is_finite()) && nums[1] >= 0.0,
            "{line}"
        );
        assert!((1.0..=1000.0).contains(&nums[3]), "{line}");
    }
    // The same seed gives the same CSV; another seed other returns.
    assert_eq!(String::from_utf8(run(&args).stdout).expect("utf-8"), text);
    let mut other = args.to_vec();
    other.extend(["--seed", "7"]);
    assert_ne!(String::from_utf8(run(&other).stdout).expect("utf-8"), text);
    assert_clean_error(&run(&["random-score", "--env", "Nope-v0"]), "Nope-v0");
    assert_clean_error(
        &run(&["random-score", "--episodes", "1"]),
        "--episodes: 1: give at least 2",
    );
}

#[test]
fn report_covers_every_task() {
    let out = run(&["report", "--episodes", "1"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).expect("utf-8");
    for task in env::TASKS {
        let row = text
            .lines()
            .find(|l| l.starts_with(task.id))
            .unwrap_or_else(|| panic!("no row for {}: {text}", task.id));
        let cols: Vec<&str> = row.split_whitespace().collect();
        assert_eq!(cols.len(), 7, "{row}");
        let ret: f64 = cols[3].parse().expect("return is a number");
        let len: f64 = cols[5].parse().expect("length is a number");
        assert!(ret.is_finite());
        assert!((1.0..=1000.0).contains(&len), "{row}");
    }
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

/// Every packet of a rollout, in the order delivered: (origin_step, obs).
fn delivered(lines: &[Value]) -> Vec<(u64, Vec<f64>)> {
    lines
        .iter()
        .flat_map(|l| l["packets"].as_array().expect("packets").clone())
        .map(|p| {
            (
                p["origin_step"].as_u64().expect("origin"),
                floats(&p["obs"]),
            )
        })
        .collect()
}

#[test]
fn delayed_rollout_lines() {
    let actions = scratch("cheetah-delay.csv", "0.3,-0.2,0.1,0.5,-0.5,0.0\n");
    let a = actions.to_str().expect("utf-8 path");
    let base = [
        "rollout",
        "--env",
        "HalfCheetah-v4",
        "--actions",
        a,
        "--steps",
        "10",
    ];
    let fixed = stdout_lines(&run(&[&base[..], &["--delay", "fixed:3"]].concat()));
    assert_eq!(fixed.len(), 11);
    let truth: Vec<Vec<f64>> = fixed.iter().map(|l| floats(&l["true_obs"])).collect();
    for (t, line) in fixed.iter().enumerate() {
        assert_eq!(line["delay"], 3);
        let expected = if t >= 3 { &truth[t - 3] } else { &truth[0] };
        assert_eq!(
            &floats(&line["obs"]),
            expected,
            "t={t}: õ_t = s_(t-3), s_0 before"
        );
    }
    // Every sensed state exactly once, in order; the last line flushes the rest.
    let packets = delivered(&fixed);
    assert_eq!(
        packets.iter().map(|p| p.0).collect::<Vec<_>>(),
        (0..=10).collect::<Vec<_>>()
    );
    for (origin, obs) in &packets {
        assert_eq!(obs, &truth[*origin as usize]);
    }
    assert_eq!(
        fixed[10]["packets"].as_array().expect("packets").len(),
        4,
        "s_7..s_10"
    );

    // The true states do not depend on the delay; the zeros start shows zeros.
    let zeros = stdout_lines(&run(&[
        &base[..],
        &["--delay", "fixed:3", "--start", "zeros"],
    ]
    .concat()));
    for (t, line) in zeros.iter().enumerate() {
        assert_eq!(floats(&line["true_obs"]), truth[t]);
        if t < 3 {
            assert!(floats(&line["obs"]).iter().all(|v| *v == 0.0), "t={t}");
        }
    }

    let unfixed = stdout_lines(&run(&[
        &base[..],
        &["--delay", "unfixed:4", "--wrapper-seed", "9"],
    ]
    .concat()));
    let delays: Vec<u64> = unfixed
        .iter()
        .map(|l| l["delay"].as_u64().expect("delay"))
        .collect();
    assert_eq!(delays[0], 4);
    assert!(delays.iter().all(|d| *d <= 4));
    assert!(
        delays.windows(2).all(|w| w[0].abs_diff(w[1]) <= 1),
        "{delays:?}"
    );
    let origins: Vec<u64> = delivered(&unfixed).iter().map(|p| p.0).collect();
    assert_eq!(origins, (0..=10).collect::<Vec<_>>());

    // No options: exactly the undelayed lines.
    let plain = stdout_lines(&run(&base));
    for (t, line) in plain.iter().enumerate() {
        assert_eq!(line["delay"], 0);
        assert_eq!(line["obs"], line["true_obs"]);
        assert_eq!(floats(&line["obs"]), truth[t]);
    }
}

#[test]
fn bad_wrapper_options_give_one_clear_error() {
    let actions = scratch("pendulum-opts.csv", "0.0\n");
    let a = actions.to_str().expect("utf-8 path");
    let cases: [(&[&str], &str); 8] = [
        (
            &["--delay", "fixed:-1"],
            "--delay: must be between 0 and 1000 steps, got -1",
        ),
        (
            &["--delay", "slow:2"],
            "--delay: 'slow:2' is not fixed:T or unfixed:T",
        ),
        (
            &["--action-delay", "-2"],
            "--action-delay: must be ≥ 0, got -2",
        ),
        (
            &["--sticky-action", "1.5"],
            "--sticky-action: is a probability, must be in [0, 1], got 1.5",
        ),
        (
            &["--obs-noise", "-1"],
            "--obs-noise: must be a finite number ≥ 0, got -1",
        ),
        (
            &["--noisy-action", "nan"],
            "--noisy-action: must be a finite number ≥ 0, got NaN",
        ),
        (
            &["--start", "late"],
            "--start: 'late' is not repeat-first or zeros",
        ),
        (
            &["--delay", "unfixed:2000"],
            "--delay: must be between 0 and 1000 steps, got 2000",
        ),
    ];
    for (extra, message) in cases {
        let args = [
            &["rollout", "--env", "InvertedPendulum-v4", "--actions", a][..],
            extra,
        ]
        .concat();
        assert_clean_error(&run(&args), message);
    }
}

#[test]
fn bench_measures_the_delayed_stack() {
    let out = run(&[
        "bench",
        "--env",
        "InvertedPendulum-v4",
        "--steps",
        "2000",
        "--rounds",
        "1",
        "--delay",
        "fixed:8",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).expect("utf-8");
    let line = text
        .lines()
        .find(|l| l.contains("delayed stack"))
        .unwrap_or_else(|| panic!("no stack line: {text}"));
    assert!(line.contains("x task step (delay fixed:8"), "{line}");
}
