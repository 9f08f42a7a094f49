//! Across hosts, for real: the learner, its actors and an outside client as containers
//! of the project's own image (`deploy/image.sh`, built here from a Debian root
//! filesystem the project makes: nothing is pulled), each on its own address on a
//! private Docker network, over gRPC with TLS and a bearer token. Actors are killed
//! (`docker kill`) and cut off (`docker network disconnect`), the learner is killed and
//! started again on its volume; the release bundle runs on a bare Debian base.
//!
//! Needs a running Docker Engine (the README's test command runs where one is). The
//! image is built once per test run; Docker keeps its layers, so a second run only
//! copies the changed binaries. The tests here run one at a time (two cores).

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use delayrl_common::transport::tls::test_pki::pki_for;

const LEARNER_BIN: &str = env!("CARGO_BIN_EXE_delayrl-learner");
const IMAGE: &str = "delayrl:test";
const BASE: &str = "delayrl-base:bookworm-1";
/// Every container, network and volume of these tests carries it (leftovers of a run
/// that was killed are removed at the next one's start).
const LABEL: &str = "delayrl.test=containers";

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_owned()
}

fn docker(args: &[&str]) -> Output {
    Command::new("docker")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("docker {}: {e} (is Docker installed?)", args.join(" ")))
}

/// `docker ARGS`, which must succeed; its stdout, trimmed.
fn docker_ok(args: &[&str]) -> String {
    let out = docker(args);
    assert!(
        out.status.success(),
        "docker {} failed: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_owned()
}

/// The image, built once per test binary; the tests, one at a time.
fn setup() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: Mutex<()> = Mutex::new(());
    static BUILT: OnceLock<()> = OnceLock::new();
    let guard = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    BUILT.get_or_init(|| {
        let info = docker(&["info", "--format", "{{.ServerVersion}}"]);
        assert!(
            info.status.success(),
            "these tests need a running Docker Engine: {}",
            String::from_utf8_lossy(&info.stderr)
        );
        for kind in ["container", "network", "volume"] {
            let ids = docker_ok(&[kind, "ls", "-q", "--filter", &format!("label={LABEL}")]);
            for id in ids.split_whitespace() {
                let _ = match kind {
                    "container" => docker(&["rm", "-f", id]),
                    _ => docker(&[kind, "rm", id]),
                };
            }
        }
        // The binaries of this test build: the workspace's test command built all three.
        let bin_dir = Path::new(LEARNER_BIN).parent().expect("bin dir");
        for b in ["delayrl-actor", "delayrl-env"] {
            assert!(
                bin_dir.join(b).exists(),
                "{} is missing: build it (`cargo test --workspace` does)",
                bin_dir.join(b).display()
            );
        }
        let started = Instant::now();
        let out = Command::new(root().join("deploy/image.sh"))
            .args(["--profile", "debug", "--tag", IMAGE])
            .output()
            .expect("deploy/image.sh");
        assert!(
            out.status.success(),
            "deploy/image.sh failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        eprintln!(
            "image {IMAGE} ready in {:.0?}: {}",
            started.elapsed(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    });
    guard
}

/// What a test made in Docker, removed when the test ends, whatever happens.
struct Lab {
    prefix: String,
    net: String,
    containers: Vec<String>,
    volumes: Vec<String>,
    dir: PathBuf,
}

impl Lab {
    fn new(name: &str) -> Self {
        let prefix = format!("dlrl-{}-{name}", std::process::id());
        let net = format!("{prefix}-net");
        docker_ok(&["network", "create", "--label", LABEL, &net]);
        let dir = std::env::temp_dir().join(&prefix);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch dir");
        Self {
            prefix,
            net,
            containers: Vec::new(),
            volumes: Vec::new(),
            dir,
        }
    }

    /// Certificates for the host name `learner` and a token, readable by the image's
    /// user, in a folder mounted read-only at /pki.
    fn pki(&self) -> String {
        let pki = self.dir.join("pki");
        let files = pki_for(&["learner"]).write(&pki).expect("pki");
        std::fs::write(pki.join("token"), "container-token\n").expect("token");
        for f in [
            &files.ca,
            &files.server.0,
            &files.server.1,
            &pki.join("token"),
        ] {
            set_mode(f, 0o644);
        }
        set_mode(&pki, 0o755);
        set_mode(&self.dir, 0o755);
        format!("{}:/pki:ro", pki.display())
    }

    fn volume(&mut self, name: &str) -> String {
        let v = format!("{}-{name}", self.prefix);
        docker_ok(&["volume", "create", "--label", LABEL, &v]);
        self.volumes.push(v.clone());
        v
    }

    /// Starts a container of the image on the lab's network, as host `name`.
    fn run(&mut self, name: &str, docker_args: &[&str], cmd: &[&str]) -> String {
        let full = format!("{}-{name}", self.prefix);
        let mut args = vec![
            "run",
            "-d",
            "--name",
            &full,
            "--hostname",
            name,
            "--network",
            &self.net,
            "--network-alias",
            name,
            "--label",
            LABEL,
            "-e",
            "RUST_LOG=info",
        ];
        args.extend_from_slice(docker_args);
        args.push(IMAGE);
        args.extend_from_slice(cmd);
        docker_ok(&args);
        self.containers.push(full.clone());
        full
    }

    /// Runs a container of the image to its end; its output.
    fn run_once(&self, name: &str, docker_args: &[&str], cmd: &[&str]) -> Output {
        let mut args = vec!["run", "--rm", "--network", &self.net, "--label", LABEL];
        let full = format!("{}-{name}", self.prefix);
        args.extend_from_slice(&["--name", &full]);
        args.extend_from_slice(docker_args);
        args.push(IMAGE);
        args.extend_from_slice(cmd);
        docker(&args)
    }
}

impl Drop for Lab {
    fn drop(&mut self) {
        for c in &self.containers {
            if std::thread::panicking() {
                // What it said, for the failure's report.
                let out = docker(&["logs", "--tail", "40", c]);
                eprintln!(
                    "--- {c}:\n{}{}",
                    String::from_utf8_lossy(&out.stdout),
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            let _ = docker(&["rm", "-f", c]);
        }
        for v in &self.volumes {
            let _ = docker(&["volume", "rm", "-f", v]);
        }
        let _ = docker(&["network", "rm", &self.net]);
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn set_mode(path: &Path, mode: u32) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode)).expect("chmod");
}

/// A container's stdout and stderr so far.
fn logs(container: &str) -> (String, String) {
    let out = docker(&["logs", container]);
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Waits for a container to exit; its exit code.
fn wait_exit(container: &str, limit: Duration) -> i64 {
    let deadline = Instant::now() + limit;
    loop {
        let state = docker_ok(&[
            "inspect",
            "--format",
            "{{.State.Running}} {{.State.ExitCode}}",
            container,
        ]);
        if let Some(code) = state.strip_prefix("false ") {
            return code.parse().expect("exit code");
        }
        assert!(
            Instant::now() < deadline,
            "{container} still runs after {limit:?}:\n{}",
            logs(container).1
        );
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// Waits until `what` holds, polling; panics with `context()` after `limit`.
fn wait_until(
    limit: Duration,
    what: &str,
    mut ok: impl FnMut() -> bool,
    context: impl Fn() -> String,
) {
    let deadline = Instant::now() + limit;
    while !ok() {
        assert!(
            Instant::now() < deadline,
            "{what}: not within {limit:?}\n{}",
            context()
        );
        std::thread::sleep(Duration::from_millis(300));
    }
}

/// The container's address on the lab's network (the host reaches it directly).
fn ip_of(container: &str) -> String {
    docker_ok(&[
        "inspect",
        "--format",
        "{{range .NetworkSettings.Networks}}{{.IPAddress}} {{end}}",
        container,
    ])
    .split_whitespace()
    .next()
    .unwrap_or_else(|| panic!("{container} has no address"))
    .to_owned()
}

/// `name` from the learner's `/metrics` once they answer (a minute at most; `context`
/// is shown if they do not).
fn metric_when_answering(ip: &str, name: &str, context: impl Fn() -> String) -> f64 {
    let mut value = None;
    wait_until(
        Duration::from_secs(60),
        "the learner's metrics answer",
        || {
            value = metric(ip, name);
            value.is_some()
        },
        context,
    );
    value.expect("read above")
}

/// One value of the learner's Prometheus text (`GET /metrics`), if it answers.
fn metric(ip: &str, name: &str) -> Option<f64> {
    let mut s = std::net::TcpStream::connect_timeout(
        &format!("{ip}:9100").parse().ok()?,
        Duration::from_secs(2),
    )
    .ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(s, "GET /metrics HTTP/1.0\r\nHost: learner\r\n\r\n").ok()?;
    let mut body = String::new();
    s.read_to_string(&mut body).ok()?;
    body.lines()
        .find(|l| l.starts_with(&format!("delayrl_{name}{{")))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
}

/// An actor's JSON report (its last stdout line) once it has exited successfully.
fn actor_report(container: &str) -> serde_json::Value {
    let code = wait_exit(container, Duration::from_secs(120));
    let (out, err) = logs(container);
    assert_eq!(code, 0, "{container} failed:\n{err}");
    let line = out.lines().last().unwrap_or_default();
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{container}'s report {out:?}: {e}"))
}

/// The learner's arguments: a short InvertedPendulum run over gRPC with TLS and a
/// token, health and metrics ports, the run directory on the volume.
fn learner_cmd(total_steps: u64, extra_sets: &[&str], flags: &[&'static str]) -> Vec<String> {
    let mut cmd: Vec<String> = [
        "delayrl-learner",
        "serve",
        "--config",
        "/config/quickstart.toml",
        "--run-dir",
        "/var/lib/delayrl/run",
        "--run-id",
        "containers",
        "--listen",
        "0.0.0.0:50051",
        "--health-listen",
        "0.0.0.0:50052",
        "--metrics",
        "0.0.0.0:9100",
        "--no-shm",
        "--no-progress",
        "--token-file",
        "/pki/token",
        "--tls-cert",
        "/pki/server.pem",
        "--tls-key",
        "/pki/server.key",
    ]
    .iter()
    .map(|s| (*s).to_owned())
    .collect();
    cmd.extend(flags.iter().map(|s| (*s).to_owned()));
    let sets = [
        format!("run.total_steps={total_steps}"),
        "run.warmup_steps=400".into(),
        format!("run.eval_every={total_steps}"),
        "run.eval_episodes=1".into(),
        "run.num_envs=2".into(),
        "distributed.actor_batch=16".into(),
        "distributed.publish_every=40".into(),
        "distributed.max_policy_lag=100000".into(),
        "run.learner_threads=1".into(),
    ];
    for kv in sets
        .iter()
        .map(String::as_str)
        .chain(extra_sets.iter().copied())
    {
        cmd.push("--set".into());
        cmd.push(kv.to_owned());
    }
    cmd
}

const ACTOR_CMD: [&str; 7] = [
    "delayrl-actor",
    "--learner",
    "grpcs://learner:50051",
    "--token-file",
    "/pki/token",
    "--tls-ca",
    "/pki/ca.pem",
];

fn config_mount() -> String {
    format!("{}:/config:ro", root().join("deploy/configs").display())
}

#[test]
fn the_bundle_runs_on_a_bare_debian_host_without_the_checkout() {
    let _serial = setup();
    let lab = Lab::new("bundle");
    // The bundle deploy/image.sh made, mounted into the bare base (no image layers of
    // ours, no checkout, no Python, no Rust): it must find its libraries, models and
    // font by itself.
    let bundle = root().join("target/image-ctx/delayrl_test/bundle");
    assert!(
        bundle.join("MANIFEST").is_file(),
        "no bundle at {}",
        bundle.display()
    );
    let mount = format!("{}:/opt/delayrl:ro", bundle.display());
    let out = docker(&[
        "run",
        "--rm",
        "--network",
        "none",
        "--label",
        LABEL,
        "-v",
        &mount,
        "--tmpfs",
        "/run-dir",
        BASE,
        "sh",
        "-c",
        "test ! -e /work && ! command -v python3 && ! command -v cargo \
         && /opt/delayrl/bin/delayrl-learner train --in-process --run-dir /run-dir/r --no-progress \
            --set env.id=InvertedPendulum-v4 --set run.total_steps=600 --set run.warmup_steps=200 \
            --set run.eval_every=300 --set run.eval_episodes=1 --set agent.hidden=[32,32] \
         && cat /run-dir/r/metrics.csv && test -s /run-dir/r/learning_curve.png",
    ]);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}\n{stderr}");
    let rows = stdout
        .lines()
        .filter(|l| l.starts_with("300,") || l.starts_with("600,"));
    assert_eq!(
        rows.count(),
        2,
        "two evaluation rows in metrics.csv:\n{stdout}"
    );
    // Nothing in the bundle points back into a checkout.
    for dir in ["bin", "lib"] {
        for f in std::fs::read_dir(bundle.join(dir))
            .expect("bundle dir")
            .flatten()
        {
            let out = Command::new("readelf")
                .arg("-d")
                .arg(f.path())
                .output()
                .expect("readelf");
            let text = String::from_utf8_lossy(&out.stdout);
            for line in text
                .lines()
                .filter(|l| l.contains("RUNPATH") || l.contains("RPATH"))
            {
                assert!(
                    line.contains("[$ORIGIN]") || line.contains("[$ORIGIN/../lib]"),
                    "{}: {line}",
                    f.path().display()
                );
            }
        }
    }
    drop(lab);
}

#[test]
fn three_actor_containers_train_over_tls_through_a_kill_and_a_partition_and_a_client_acts() {
    let _serial = setup();
    let mut lab = Lab::new("fleet");
    let pki = lab.pki();
    let config = config_mount();
    let vol = lab.volume("run");
    let run_mount = format!("{vol}:/var/lib/delayrl");
    let cmd = learner_cmd(
        FLEET_STEPS,
        &["distributed.actor_timeout_s=3", "replay.capacity=100000"],
        &["--keep-serving"],
    );
    let cmd: Vec<&str> = cmd.iter().map(String::as_str).collect();
    let learner = lab.run(
        "learner",
        &["-v", &pki, "-v", &config, "-v", &run_mount],
        &cmd,
    );
    let ip = ip_of(&learner);
    let learner_log = || logs(&learner).1;
    wait_until(
        Duration::from_secs(60),
        "the learner's metrics answer",
        || metric(&ip, "connected_actors").is_some(),
        learner_log,
    );
    let actors: Vec<String> = (1..=3)
        .map(|i| lab.run(&format!("actor-{i}"), &["-v", &pki], &ACTOR_CMD))
        .collect();
    let connected = || metric(&ip, "connected_actors").unwrap_or(-1.0);
    wait_until(
        Duration::from_secs(90),
        "three actors contribute",
        || connected() == 3.0,
        learner_log,
    );
    // One actor dies; another is cut off from the network. Its HTTP/2 pings go
    // unanswered, so it drops the connection and retries with backoff (at most 5 s),
    // still cut off; after 10 s without its records the learner no longer counts it.
    docker_ok(&["kill", &actors[2]]);
    // Before the disconnect: the partition starts no earlier, however long Docker
    // takes, so the elapsed time below is never shorter than the actor's.
    let cut = Instant::now();
    docker_ok(&["network", "disconnect", &lab.net, &actors[1]]);
    let retrying = |a: &str| logs(a).1.matches("learner not reachable, retrying").count();
    // Pings (10 s, then 10 s for the answer), two failed attempts (3 s each, with
    // backoff): about 40 s seen on two cores; the deadline leaves room for a slower box.
    wait_until(
        Duration::from_secs(120),
        "the cut-off actor notices and retries, and the learner sees only one actor",
        || retrying(&actors[1]) >= 2 && connected() == 1.0,
        || format!("{}\n--- actor-2:\n{}", learner_log(), logs(&actors[1]).1),
    );
    // Noticed through the unanswered pings (10 s), not at once.
    assert!(
        cut.elapsed() >= Duration::from_secs(5),
        "{:?}",
        cut.elapsed()
    );
    docker_ok(&[
        "network", "connect", "--alias", "actor-2", &lab.net, &actors[1],
    ]);
    wait_until(
        Duration::from_secs(60),
        "the cut-off actor rejoins by itself and contributes again",
        || logs(&actors[1]).1.matches("connected learner=").count() >= 2 && connected() == 2.0,
        || format!("{}\n--- actor-2:\n{}", learner_log(), logs(&actors[1]).1),
    );
    // The killed actor's open episodes were freed after its 3 s timeout, and counted.
    assert!(
        metric(&ip, "episodes_evicted_total").unwrap_or(0.0) >= 1.0,
        "{}",
        learner_log()
    );
    // Both survivors train on: the run goes on by AFTER_HEAL env steps more (however
    // fast this machine is: the run's budget is out of reach, and the test ends it).
    // Fail if the learner stalls for a minute.
    let healed = metric_when_answering(&ip, "env_steps_total", learner_log);
    let mut progress = (Instant::now(), healed);
    wait_until(
        Duration::from_secs(1800),
        "the run goes on after the partition is healed",
        || {
            let steps = metric(&ip, "env_steps_total").unwrap_or(progress.1);
            if steps > progress.1 {
                progress = (Instant::now(), steps);
            }
            assert!(
                progress.0.elapsed() < Duration::from_secs(60),
                "the learner made no progress for 60 s at {} env steps:\n{}",
                progress.1,
                learner_log()
            );
            steps >= healed + AFTER_HEAL as f64
        },
        learner_log,
    );
    // An outside client container fetches the learner's policy and drives an episode
    // with actions from Act while the run goes on.
    let client = |name: &str, token: bool| {
        let mut cmd = vec![
            "delayrl-learner",
            "client",
            "--learner",
            "grpcs://learner:50051",
            "--tls-ca",
            "/pki/ca.pem",
            "--act-steps",
            "50",
        ];
        if token {
            cmd.extend_from_slice(&["--token-file", "/pki/token"]);
        }
        lab.run_once(name, &["-v", &pki], &cmd)
    };
    let out = client("client", true);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let answer: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the client's JSON");
    assert_eq!(answer["env"], "InvertedPendulum-v4", "{answer}");
    assert!(
        answer["policy_version"].as_u64().unwrap_or(0) > 1,
        "{answer}"
    );
    assert!(answer["tensors"].as_u64().unwrap_or(0) > 0, "{answer}");
    assert!(answer["act"]["steps"].as_u64().unwrap_or(0) > 0, "{answer}");
    // Without the token the learner refuses.
    let out = client("stranger", false);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("Unauthenticated"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // SIGTERM ends the run cleanly: a checkpoint, then the last snapshot, which tells
    // the actors the run is over, and the run's summary.
    docker_ok(&["stop", "--time", "20", &learner]);
    assert_eq!(
        wait_exit(&learner, Duration::from_secs(30)),
        0,
        "{}",
        learner_log()
    );
    let finished = learner_log();
    assert!(
        finished.contains("stopped; checkpoint written"),
        "the test stopped the run, not its budget:\n{finished}"
    );
    let line = finished
        .lines()
        .find(|l| l.contains("run finished"))
        .expect("run finished line");
    assert!(
        !line.contains("incomplete_episodes=0"),
        "the killed actor's episodes are counted: {line}"
    );
    let survivors: Vec<serde_json::Value> = actors[..2].iter().map(|a| actor_report(a)).collect();
    for (a, r) in actors.iter().zip(&survivors) {
        assert_eq!(r["run_finished"], true, "{a}: {r}");
        assert!(r["records"].as_u64().unwrap_or(0) > 0, "{a}: {r}");
    }
    assert!(
        survivors[1]["connections"].as_u64().unwrap_or(0) >= 2,
        "the cut-off actor connected again: {}",
        survivors[1]
    );
    let ids: std::collections::HashSet<u64> = survivors
        .iter()
        .filter_map(|r| r["actor_id"].as_u64())
        .collect();
    assert_eq!(
        ids.len(),
        2,
        "actors in containers got distinct default ids: {ids:?}"
    );
    assert_eq!(
        docker_ok(&["inspect", "--format", "{{.State.ExitCode}}", &actors[2]]),
        "137",
        "the killed actor was killed"
    );
}

/// A budget the fleet run never reaches, on any machine: the test ends the run
/// itself (`docker stop`) once it has seen all it checks, so nothing it checks depends
/// on how fast the learner trains.
const FLEET_STEPS: u64 = 100_000_000;

/// Env steps the fleet run goes on for once its partition is healed.
const AFTER_HEAL: u64 = 2_000;

#[test]
fn a_killed_learner_container_resumes_on_its_volume_and_the_actors_follow() {
    let _serial = setup();
    let mut lab = Lab::new("resume");
    let pki = lab.pki();
    let config = config_mount();
    let vol = lab.volume("run");
    let run_mount = format!("{vol}:/var/lib/delayrl");
    let cmd = learner_cmd(
        RESUME_STEPS,
        &["run.checkpoint_every=1000"],
        &["--auto-resume"],
    );
    let cmd: Vec<&str> = cmd.iter().map(String::as_str).collect();
    let mounts = ["-v", &pki, "-v", &config, "-v", &run_mount];
    let first = lab.run("learner", &mounts, &cmd);
    let actors: Vec<String> = (1..=2)
        .map(|i| lab.run(&format!("actor-{i}"), &["-v", &pki], &ACTOR_CMD))
        .collect();
    let ip = ip_of(&first);
    wait_until(
        Duration::from_secs(120),
        "a checkpoint past 2000 env steps",
        || {
            let latest = docker(&[
                "exec",
                &first,
                "cat",
                "/var/lib/delayrl/run/checkpoints/latest",
            ]);
            String::from_utf8_lossy(&latest.stdout)
                .trim()
                .strip_prefix("step-")
                .and_then(|n| n.parse::<u64>().ok())
                .is_some_and(|n| n >= 2000)
        },
        || logs(&first).1,
    );
    // Stop what makes the run's steps before the kill, so that the run is cut off
    // mid-way on any machine: with its actors paused, the learner has only the few
    // batches still on their way (the ingest queue, each actor's unacknowledged ones:
    // a few hundred records) to take.
    for a in &actors {
        docker_ok(&["pause", a]);
    }
    let steps = metric_when_answering(&ip, "env_steps_total", || logs(&first).1);
    assert!(
        steps + 1000.0 < RESUME_STEPS as f64,
        "the run was at {steps} of its {RESUME_STEPS} env steps when its actors were \
         paused: make RESUME_STEPS larger"
    );
    let before = metric(&ip, "policy_version").unwrap_or(0.0);
    assert!(before > 1.0, "policies were published: {before}");
    docker_ok(&["kill", &first]);
    wait_exit(&first, Duration::from_secs(20));
    let (_, killed_log) = logs(&first);
    assert!(
        !killed_log.contains("run finished"),
        "the run finished before the kill: make RESUME_STEPS larger\n{killed_log}"
    );
    for a in &actors {
        docker_ok(&["unpause", a]);
    }
    // The same volume, the same name on the network: the actors find it again.
    docker_ok(&["rm", &first]);
    lab.containers.retain(|c| c != &first);
    let second = lab.run("learner", &mounts, &cmd);
    let second_log = || logs(&second).1;
    wait_until(
        Duration::from_secs(30),
        "the new learner resumes from the checkpoint",
        || second_log().contains("resuming from its latest checkpoint"),
        second_log,
    );
    wait_until(
        Duration::from_secs(300),
        "the resumed run finishes",
        || second_log().contains("run finished"),
        second_log,
    );
    assert_eq!(
        wait_exit(&second, Duration::from_secs(30)),
        0,
        "{}",
        second_log()
    );
    for a in &actors {
        let r = actor_report(a);
        assert_eq!(r["run_finished"], true, "{a}: {r}");
        assert!(
            r["connections"].as_u64().unwrap_or(0) >= 2,
            "{a} reconnected: {r}"
        );
        let versions: Vec<u64> = r["versions"]
            .as_array()
            .expect("versions")
            .iter()
            .filter_map(serde_json::Value::as_u64)
            .collect();
        assert!(
            versions.windows(2).all(|w| w[0] < w[1]),
            "{a}: policy versions keep increasing across the restart: {versions:?}"
        );
        assert!(
            versions.last().copied().unwrap_or(0) as f64 > before,
            "{a} ran the resumed learner's policies: {versions:?} (before the kill: {before})"
        );
    }
}

/// The resumed run: checkpoints every 1000 steps, killed after the second.
const RESUME_STEPS: u64 = 6_000;
