//! The distributed runtime for real: `delayrl-learner serve` and `delayrl-actor`
//! processes over iceoryx2 shared memory and over gRPC on 127.0.0.1, clients in Rust
//! and in Python (generated from `proto/` alone), malformed input.

#[path = "support/proc.rs"]
mod proc;

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use delayrl_common::delay::Packet;
use delayrl_common::env::Env;
use delayrl_common::record::{EpisodeKey, StepRecord};
use delayrl_common::wire;
use delayrl_learner::reconcile::Reconciler;
use delayrl_learner::serve::transition_json;
use delayrl_proto::v1;
use delayrl_proto::v1::learner_client::LearnerClient;
use prost::Message;

const LEARNER: &str = env!("CARGO_BIN_EXE_delayrl-learner");

/// `delayrl-actor`, a binary of the actor crate, beside this package's binaries (the
/// workspace's test command builds it; run alone, this test needs
/// `cargo build -p delayrl-actor` first).
fn actor_bin() -> PathBuf {
    let bin = Path::new(LEARNER).with_file_name("delayrl-actor");
    assert!(
        bin.exists(),
        "{} is missing: build it with `cargo build -p delayrl-actor` (cargo test --workspace does)",
        bin.display()
    );
    bin
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("delayrl-dist-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_owned()
}

/// A child process killed when the test ends, whatever happens.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Proc {
    fn wait_for(&mut self, limit: Duration) -> ExitStatus {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(s) = self.0.try_wait().expect("try_wait") {
                return s;
            }
            assert!(
                Instant::now() < deadline,
                "process did not exit in {limit:?}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn terminate(&mut self) {
        // SAFETY: a signal to our own child.
        unsafe {
            libc::kill(self.0.id() as libc::pid_t, libc::SIGTERM);
        }
    }
}

/// The small run every test serves: InvertedPendulum-v4, fixed delay 2.
fn run_args(total_steps: u64) -> Vec<String> {
    let quickstart = root().join("deploy/configs/quickstart.toml");
    let mut args = vec![
        "--config".to_owned(),
        quickstart.display().to_string(),
        "--no-progress".to_owned(),
    ];
    for kv in [
        format!("run.total_steps={total_steps}"),
        "run.warmup_steps=400".into(),
        format!("run.eval_every={total_steps}"),
        "run.eval_episodes=1".into(),
        // The default [256, 256] networks and batch: a learner-bound run long enough
        // (≈ 2.5 ms per update) that both actor processes, which take a moment to
        // start, are there for most of it (`train --actors 2`; `two_actors` also holds
        // its first actor back until the second has connected); with tiny networks
        // the fast learner can finish before the second actor has connected.
        "agent.batch_size=256".into(),
        "distributed.publish_every=40".into(),
        "run.num_envs=2".into(),
        "distributed.actor_batch=16".into(),
        "distributed.max_policy_lag=100000".into(),
    ] {
        args.push("--set".into());
        args.push(kv);
    }
    args
}

/// Starts `serve` and waits for its "listening on grpc://…" line.
fn serve(dir: &Path, run_id: &str, total_steps: u64, extra: &[&str]) -> (Proc, String) {
    let (p, grpc, _) = serve_metrics(dir, run_id, total_steps, extra);
    (p, grpc)
}

/// As [`serve`], also waiting for "metrics on http://…/metrics" when `--metrics` is given.
fn serve_metrics(
    dir: &Path,
    run_id: &str,
    total_steps: u64,
    extra: &[&str],
) -> (Proc, String, Option<String>) {
    serve_with(dir, run_id, total_steps, extra, &[])
}

/// As [`serve_metrics`], with these environment variables (`RUST_LOG`, …).
fn serve_with(
    dir: &Path,
    run_id: &str,
    total_steps: u64,
    extra: &[&str],
    envs: &[(&str, &str)],
) -> (Proc, String, Option<String>) {
    let mut cmd = Command::new(LEARNER);
    cmd.args([
        "serve",
        "--listen",
        "127.0.0.1:0",
        "--run-id",
        run_id,
        "--run-dir",
    ])
    .arg(dir)
    .args(run_args(total_steps))
    .args(extra)
    .envs(envs.iter().copied())
    .stdout(Stdio::piped())
    .stderr(std::fs::File::create(dir.with_extension("learner.log")).expect("log"));
    let mut child = cmd.spawn().expect("spawn serve");
    let stdout = child.stdout.take().expect("stdout");
    let proc = Proc(child);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let want_metrics = extra.contains(&"--metrics");
    let (mut grpc, mut metrics) = (None, None);
    while grpc.is_none() || (want_metrics && metrics.is_none()) {
        let line = rx
            .recv_timeout(Duration::from_secs(60))
            .unwrap_or_else(|_| {
                panic!(
                    "serve did not start; see {}",
                    dir.with_extension("learner.log").display()
                )
            });
        if let Some(addr) = line
            .strip_prefix("listening on grpc://")
            .or_else(|| line.strip_prefix("listening on grpcs://"))
        {
            grpc = Some(addr.to_owned());
        }
        if let Some(rest) = line.strip_prefix("metrics on http://") {
            metrics = Some(rest.trim_end_matches("/metrics").to_owned());
        }
    }
    (proc, grpc.expect("grpc"), metrics)
}

/// An actor process; its log (stderr, RUST_LOG=info) goes to `<dir>/actor-<id>.log`.
fn actor(url: &str, id: u32, dir: &Path) -> Proc {
    let log = std::fs::File::create(dir.join(format!("actor-{id}.log"))).expect("actor log");
    Proc(
        Command::new(actor_bin())
            .args([
                "--learner",
                url,
                "--actor-id",
                &id.to_string(),
                "--give-up-after",
                "30",
            ])
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .expect("spawn actor"),
    )
}

/// An actor's log (for failure messages).
fn actor_log(dir: &Path, id: usize) -> String {
    std::fs::read_to_string(dir.join(format!("actor-{id}.log"))).unwrap_or_default()
}

/// The line an actor logs for each connection that brought a policy.
const CONNECTED: &str = ": connected learner=";

/// Waits (up to `limit`) until `p`'s log at `log` has a line containing `needle`;
/// fails with the log if `p` exits first.
fn wait_for_line(p: &mut Proc, log: &Path, needle: &str, limit: Duration) {
    let deadline = Instant::now() + limit;
    loop {
        let text = std::fs::read_to_string(log).unwrap_or_default();
        if text.lines().any(|l| l.contains(needle)) {
            return;
        }
        if let Some(status) = p.0.try_wait().expect("try_wait") {
            panic!("exited ({status}) before logging {needle:?}:\n{text}");
        }
        assert!(
            Instant::now() < deadline,
            "no {needle:?} in {limit:?}:\n{text}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn actor_report(p: &mut Proc) -> serde_json::Value {
    let status = p.wait_for(Duration::from_secs(60));
    let mut out = String::new();
    p.0.stdout
        .take()
        .expect("stdout")
        .read_to_string(&mut out)
        .expect("read");
    assert!(status.success(), "actor failed: {status} {out}");
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("actor report {out:?}: {e}"))
}

fn ingest(dir: &Path) -> Vec<v1::RecordBatch> {
    let bytes = std::fs::read(dir.join("ingest.pb")).expect("ingest.pb");
    let mut buf = bytes.as_slice();
    let mut out = Vec::new();
    while !buf.is_empty() {
        out.push(v1::RecordBatch::decode_length_delimited(&mut buf).expect("a batch"));
    }
    out
}

fn two_actors(transport: &str) {
    let dir = scratch(transport);
    let run_id = format!("dist-{transport}-{}", std::process::id());
    let total = 2400;
    let (mut learner, addr) = serve(&dir, &run_id, total, &["--dump"]);
    let url = match transport {
        "shm" => format!("shm://{run_id}"),
        _ => format!("grpc://{addr}"),
    };
    // Actor 1 waits, stopped, from its connection until actor 2's: both then feed
    // nearly the whole run, however fast the learner trains and however slowly a
    // process starts on a loaded machine.
    let mut first = actor(&url, 1, &dir);
    wait_for_line(
        &mut first,
        &dir.join("actor-1.log"),
        CONNECTED,
        Duration::from_secs(120),
    );
    let paused = proc::Paused::new(first.0.id());
    let mut second = actor(&url, 2, &dir);
    wait_for_line(
        &mut second,
        &dir.join("actor-2.log"),
        CONNECTED,
        Duration::from_secs(120),
    );
    drop(paused);
    let mut actors = [first, second];
    let status = learner.wait_for(Duration::from_secs(300));
    assert!(status.success(), "learner: {status}");

    // Policy versions reached both actors, increasing.
    for (i, a) in actors.iter_mut().enumerate() {
        let r = actor_report(a);
        assert_eq!(r["run_finished"], true, "actor {}: {r}", i + 1);
        let versions: Vec<u64> = r["versions"]
            .as_array()
            .expect("versions")
            .iter()
            .map(|v| v.as_u64().expect("u64"))
            .collect();
        assert!(versions.len() >= 3, "actor {}: {r}", i + 1);
        assert!(
            versions.windows(2).all(|w| w[0] < w[1]),
            "actor {}: {versions:?}\n{}",
            i + 1,
            actor_log(&dir, i + 1)
        );
        assert!(r["records"].as_u64().expect("records") > 0);
    }

    // Records from every actor arrived; reconciling them anew gives exactly the
    // transitions the learner trained on.
    let batches = ingest(&dir);
    // Both actors are served: neither is starved by the other while both run. Actor 1
    // sends alone until it is stopped (and actor 2 for the moment until actor 1 is
    // continued), so shares count from the moment both have been heard from.
    let both_from = (1..=2u32)
        .map(|id| {
            batches
                .iter()
                .position(|b| b.actor_id == id)
                .unwrap_or_else(|| panic!("actor {id} sent nothing"))
        })
        .max()
        .expect("two actors");
    let shared = &batches[both_from..];
    let all: usize = shared.iter().map(|b| b.records.len()).sum();
    for id in 1..=2 {
        let mine: usize = shared
            .iter()
            .filter(|b| b.actor_id == id)
            .map(|b| b.records.len())
            .sum();
        assert!(
            mine * 5 >= all && all >= 500,
            "actor {id} sent {mine} of the {all} records taken while both ran"
        );
    }
    let env = delayrl_common::env::make("InvertedPendulum-v4").expect("env");
    let (obs, act) = (env.observation_space().dim(), env.action_space().dim());
    let mut reconciler = Reconciler::new(obs, act, 2);
    let mut steps = Vec::new();
    let mut env_steps = 0;
    for b in batches {
        for r in b.records {
            let r = wire::record_from_wire(r, "record").expect("a valid record");
            env_steps += u64::from(r.action.is_some());
            reconciler.push(r, &mut steps);
        }
    }
    let expected: Vec<String> = steps.iter().map(transition_json).collect();
    let got: Vec<String> = std::fs::read_to_string(dir.join("transitions.jsonl"))
        .expect("transitions.jsonl")
        .lines()
        .map(str::to_owned)
        .collect();
    assert!(expected.len() > 1000, "{} transitions", expected.len());
    assert_eq!(got.len(), expected.len());
    assert!(
        got == expected,
        "the learner's transitions differ from a fresh reconciliation"
    );
    let stats = reconciler.stats();
    assert_eq!((stats.gaps, stats.duplicates, stats.malformed), (0, 0, 0));
    assert!(env_steps >= total);

    // The run directory is the one-process trainer's.
    let metrics = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics");
    let last = metrics.lines().last().expect("a row");
    let cols: Vec<&str> = last.split(',').collect();
    assert_eq!(cols[0].parse::<u64>().expect("step"), env_steps);
    // The rate limiter held one update per inserted step after the warm-up.
    assert_eq!(cols[11].parse::<u64>().expect("updates"), env_steps - 400);
    assert!(dir.join("checkpoints/latest").exists());
}

#[test]
fn a_learner_and_two_actors_over_shared_memory() {
    two_actors("shm");
}

#[test]
fn a_learner_and_two_actors_over_grpc() {
    two_actors("grpc");
}

fn record(actor_id: u32, step: u64, obs: usize) -> StepRecord {
    StepRecord {
        key: EpisodeKey {
            actor_id,
            env_id: 0,
            episode_id: 0,
        },
        step,
        action: Some(vec![0.1]),
        packets: vec![Packet {
            origin_step: step,
            sensed_at: 1,
            obs: vec![0.0; obs],
            reward: 1.0,
        }],
        delay: 0,
        terminated: false,
        truncated: false,
        policy_version: 1,
    }
}

fn push_one(
    rt: &tokio::runtime::Runtime,
    client: &mut LearnerClient<tonic::transport::Channel>,
    batch: v1::RecordBatch,
) -> tonic::Code {
    rt.block_on(async {
        let stream = tokio_stream::iter(vec![batch]);
        match client.push_transitions(stream).await {
            Err(s) => s.code(),
            Ok(resp) => {
                let mut acks = resp.into_inner();
                loop {
                    match acks.message().await {
                        Ok(Some(_)) => continue,
                        Ok(None) => return tonic::Code::Ok,
                        Err(s) => return s.code(),
                    }
                }
            }
        }
    })
}

#[test]
fn clients_get_policies_and_actions_and_bad_input_is_refused() {
    let dir = scratch("clients");
    let run_id = format!("dist-clients-{}", std::process::id());
    let (mut learner, addr, metrics) =
        serve_metrics(&dir, &run_id, 100_000_000, &["--metrics", "127.0.0.1:0"]);
    let mut trainer = actor(&format!("shm://{run_id}"), 1, &dir);
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let mut client = rt
        .block_on(LearnerClient::connect(format!("http://{addr}")))
        .expect("connect")
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20);
    let status = |client: &mut LearnerClient<_>| {
        rt.block_on(client.status(v1::StatusRequest {}))
            .expect("status")
            .into_inner()
    };
    let deadline = Instant::now() + Duration::from_secs(120);
    while status(&mut client).env_steps < 600 {
        assert!(Instant::now() < deadline, "no training progress");
        std::thread::sleep(Duration::from_millis(100));
    }
    let st = status(&mut client);
    assert_eq!(st.run_id, run_id);
    assert!(st.connected_actors >= 1);

    // GetPolicy: the newest snapshot, with its input spec.
    let snap = rt
        .block_on(client.get_policy(v1::GetPolicyRequest {
            run_id: String::new(),
            version: 0,
        }))
        .expect("get policy")
        .into_inner();
    assert!(
        snap.version >= 2,
        "warm-up over, a new version: {}",
        snap.version
    );
    let input = snap.input.clone().expect("input");
    assert_eq!((input.obs_dim, input.action_dim, input.history), (4, 1, 2));
    assert!(!snap.tensors.is_empty());
    let wrong = rt
        .block_on(client.get_policy(v1::GetPolicyRequest {
            run_id: "another-run".into(),
            version: 0,
        }))
        .expect_err("another run");
    assert_eq!(wrong.code(), tonic::Code::NotFound);

    // Act: actions for a remote controller's packets.
    let requests = std::iter::once(v1::ActRequest {
        kind: Some(v1::act_request::Kind::Start(v1::ActStart {
            run_id: String::new(),
            deterministic: true,
            policy_version: 0,
        })),
    })
    .chain((0..10u64).map(|t| v1::ActRequest {
        kind: Some(v1::act_request::Kind::Observation(v1::ActObservation {
            step: t,
            packets: vec![v1::Packet {
                origin_step: t.saturating_sub(2),
                sensed_at_ns: 0,
                obs: vec![0.01 * t as f64; 4],
                reward: 1.0,
            }],
            episode_start: t == 0,
            first_obs: Vec::new(),
        })),
    }))
    .collect::<Vec<_>>();
    let responses: Vec<v1::ActResponse> = rt.block_on(async {
        let mut s = client
            .act(tokio_stream::iter(requests))
            .await
            .expect("act")
            .into_inner();
        let mut out = Vec::new();
        while let Some(r) = s.message().await.expect("act response") {
            out.push(r);
        }
        out
    });
    assert_eq!(responses.len(), 10);
    for (t, r) in responses.iter().enumerate() {
        assert_eq!(r.step, t as u64);
        assert_eq!(r.action.len(), 1);
        assert!((-3.0..=3.0).contains(&r.action[0]), "{:?}", r.action);
        assert_eq!(r.delay, (t as u32).min(2));
    }

    // Malformed input: refused with a status, counted; the learner goes on.
    let good = |records: Vec<StepRecord>| {
        wire::batch_to_wire(&wire::Batch {
            run_id: run_id.clone(),
            actor_id: 99,
            batch_seq: 0,
            records,
        })
    };
    let rejected_before = st.counters.unwrap_or_default().rejected_batches;
    let steps_before = status(&mut client).env_steps;
    let mut wide = good(vec![record(99, 0, 4)]);
    wide.records[0].packets[0].obs.push(1.0);
    let mut nan = good(vec![record(99, 0, 4)]);
    nan.records[0].packets[0].obs[1] = f64::NAN;
    let mut other = good(vec![record(99, 0, 4)]);
    other.run_id = "not-this-run".into();
    let disorder = good(vec![record(99, 0, 4), record(99, 2, 4), record(99, 1, 4)]);
    let huge = good((0..300_000).map(|s| record(99, s, 4)).collect());
    assert!(huge.encoded_len() > 16 << 20);
    for (what, batch, code) in [
        ("wrong obs width", wide, tonic::Code::InvalidArgument),
        ("NaN", nan, tonic::Code::InvalidArgument),
        ("unknown run id", other, tonic::Code::NotFound),
        ("out-of-order step", disorder, tonic::Code::InvalidArgument),
        ("oversized", huge, tonic::Code::InvalidArgument),
    ] {
        assert_eq!(push_one(&rt, &mut client, batch), code, "{what}");
    }
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let st = status(&mut client);
        let c = st.counters.unwrap_or_default();
        if c.rejected_batches >= rejected_before + 5 && st.env_steps > steps_before {
            assert!(c.malformed >= 4, "{c:?}");
            break;
        }
        assert!(
            Instant::now() < deadline,
            "counters or progress missing: {c:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }

    // Prometheus text, from the same counters.
    let metrics = metrics.expect("metrics address");
    let mut conn = std::net::TcpStream::connect(&metrics).expect("metrics");
    std::io::Write::write_all(
        &mut conn,
        b"GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
    )
    .expect("get");
    let mut text = String::new();
    conn.read_to_string(&mut text).expect("read");
    assert!(text.starts_with("HTTP/1.1 200 OK"), "{text}");
    let value = |name: &str| -> f64 {
        let prefix = format!("delayrl_{name}{{run_id=\"{run_id}\"}} ");
        text.lines()
            .find_map(|l| l.strip_prefix(&prefix))
            .unwrap_or_else(|| panic!("{name} missing: {text}"))
            .parse()
            .expect("a number")
    };
    assert!(value("env_steps_total") >= 600.0);
    assert!(value("batches_rejected_total") >= 5.0);
    assert!(value("policy_version") >= 2.0);
    // The learner's own timings, one observation per update and per publication.
    assert!(value("update_seconds_count") >= 1.0, "{text}");
    assert!(value("update_seconds_sum") > 0.0, "{text}");
    assert!(value("policy_broadcast_seconds_count") >= 2.0, "{text}");
    assert!(
        text.contains(&format!(
            "delayrl_records_dropped_total{{run_id=\"{run_id}\",reason=\"malformed\"}} "
        )),
        "{text}"
    );
    assert!(text.contains("delayrl_build_info{"), "{text}");

    // A client written against the .proto file alone (Python grpcio).
    let python = std::env::var("DELAYRL_PYTHON").unwrap_or_else(|_| ".venv/bin/python".into());
    let python = if Path::new(&python).is_absolute() {
        PathBuf::from(python)
    } else {
        root().join(python)
    };
    let out = Command::new(&python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/grpc_client.py"))
        .arg(root().join("proto"))
        .arg(dir.join("py"))
        .arg(&addr)
        .output()
        .expect("python");
    assert!(
        out.status.success(),
        "python client: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(py["run_id"], run_id.as_str());
    assert!(py["version"].as_u64().expect("version") >= 2);
    assert_eq!(py["obs_dim"], 4);
    assert!(py["tensor_bytes"].as_u64().expect("bytes") > 0);
    assert_eq!(py["method"], "augmented-mlp");
    let actions = py["actions"].as_array().expect("actions");
    assert_eq!(actions.len(), 20);
    for (t, a) in actions.iter().enumerate() {
        assert_eq!(a["step"], t as u64);
        let v = a["action"][0].as_f64().expect("action");
        assert!((-3.0..=3.0).contains(&v));
        assert_eq!(a["delay"], (t as u64).min(2));
    }

    // SIGTERM: clean exits — the actor's with its report, the learner's with a
    // checkpoint of where it stopped.
    trainer.terminate();
    let report = actor_report(&mut trainer);
    assert!(
        report["env_steps"].as_u64().expect("steps") >= 600,
        "{report}"
    );
    assert_eq!(report["run_finished"], false);
    learner.terminate();
    assert!(learner.wait_for(Duration::from_secs(60)).success());
    let latest = std::fs::read_to_string(dir.join("checkpoints/latest")).expect("a checkpoint");
    let at: u64 = latest
        .trim()
        .strip_prefix("step-")
        .and_then(|n| n.parse().ok())
        .expect("step-N");
    assert!(at >= 600, "checkpoint at {at}");
}

#[test]
fn train_launches_supervised_actor_processes() {
    let dir = scratch("launch");
    let out = Command::new(LEARNER)
        .args(["train", "--actors", "2", "--run-dir"])
        .arg(&dir)
        .args(run_args(1500))
        .output()
        .expect("train");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("actors: 2 started, 0 restarted"),
        "{stdout}"
    );
    assert!(stdout.contains("final evaluation return"), "{stdout}");
    for id in 1..=2 {
        let log = std::fs::read_to_string(dir.join(format!("actors/actor-{id}.log"))).expect("log");
        assert!(log.contains("\"run_finished\":true"), "actor {id}: {log}");
    }
}

#[test]
fn a_bearer_token_guards_the_learner() {
    let dir = scratch("token");
    let token_file = dir.with_extension("token");
    std::fs::write(&token_file, "s3cret-token\n").expect("token file");
    let run_id = format!("dist-token-{}", std::process::id());
    let tf = token_file.to_str().expect("utf-8");
    let (mut learner, addr) = serve(&dir, &run_id, 1200, &["--token-file", tf, "--no-shm"]);
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let get = |token: Option<&str>| {
        rt.block_on(async {
            let mut client = LearnerClient::connect(format!("http://{addr}"))
                .await
                .expect("connect")
                .max_decoding_message_size(256 << 20);
            let mut req = tonic::Request::new(v1::GetPolicyRequest::default());
            if let Some(t) = token {
                req.metadata_mut().insert(
                    "authorization",
                    format!("Bearer {t}").parse().expect("ascii"),
                );
            }
            client.get_policy(req).await.map(|r| r.into_inner().version)
        })
    };
    assert_eq!(
        get(None).expect_err("no token").code(),
        tonic::Code::Unauthenticated
    );
    assert_eq!(
        get(Some("guess")).expect_err("wrong token").code(),
        tonic::Code::Unauthenticated
    );
    assert!(get(Some("s3cret-token")).expect("the token") >= 1);

    // An actor without the token is refused at once (no retrying); with it, it trains.
    let url = format!("grpc://{addr}");
    let out = Command::new(actor_bin())
        .args(["--learner", &url, "--actor-id", "1"])
        .output()
        .expect("actor");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("Unauthenticated"), "{err}");
    let mut a = Proc(
        Command::new(actor_bin())
            .args(["--learner", &url, "--actor-id", "2", "--token-file", tf])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("actor"),
    );
    let report = actor_report(&mut a);
    assert_eq!(report["run_finished"], true, "{report}");
    assert!(learner.wait_for(Duration::from_secs(120)).success());

    // Beyond loopback, serve refuses to start without a token, and with a token but
    // without TLS (the token would cross the network in clear text).
    for (extra, missing) in [(&[][..], "token"), (&["--token-file", tf][..], "TLS")] {
        let out = Command::new(LEARNER)
            .args(["serve", "--listen", "0.0.0.0:0", "--run-dir"])
            .arg(dir.join("open"))
            .args(extra)
            .env_remove("DELAYRL_TOKEN")
            .output()
            .expect("serve");
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--listen") && err.contains(missing), "{err}");
        assert_eq!(
            err.trim()
                .lines()
                .filter(|l| l.starts_with("error:"))
                .count(),
            1,
            "{err}"
        );
    }
    // An actor does not send its token in clear text beyond loopback: refused at once.
    let out = Command::new(actor_bin())
        .args(["--learner", "grpc://192.0.2.1:50051", "--token-file", tf])
        .output()
        .expect("actor");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("only over TLS"), "{err}");
}

#[test]
fn a_mutual_tls_run_trains_to_the_end_and_strangers_are_refused() {
    use delayrl_common::transport::tls::test_pki::pki;
    let dir = scratch("tls");
    let files = pki().write(&dir.with_extension("pki")).expect("pki");
    let stranger = pki().write(&dir.with_extension("pki2")).expect("pki");
    let token_file = dir.with_extension("token");
    std::fs::write(&token_file, "tls-token\n").expect("token file");
    let (tf, ca) = (
        token_file.to_str().expect("utf-8"),
        files.ca.to_str().expect("utf-8"),
    );
    let s = |p: &Path| p.to_str().expect("utf-8").to_owned();
    let run_id = format!("dist-tls-{}", std::process::id());
    let (mut learner, addr) = serve(
        &dir,
        &run_id,
        1200,
        &[
            "--no-shm",
            "--token-file",
            tf,
            "--tls-cert",
            &s(&files.server.0),
            "--tls-key",
            &s(&files.server.1),
            "--tls-client-ca",
            ca,
        ],
    );
    // The server's certificate names 127.0.0.1 (an IP SAN) as well as localhost.
    let url = format!("grpcs://{addr}");
    let tls_actor = |id: &str, ca: &str, cert: &Path, key: &Path| {
        let mut cmd = Command::new(actor_bin());
        cmd.args(["--learner", &url, "--actor-id", id, "--token-file", tf])
            .args(["--tls-ca", ca, "--tls-cert", &s(cert), "--tls-key", &s(key)])
            .args(["--give-up-after", "5"]);
        cmd
    };
    // Another CA's view of the learner: its certificate is not trusted (no retrying).
    let out = tls_actor(
        "7",
        stranger.ca.to_str().expect("utf-8"),
        &files.client.0,
        &files.client.1,
    )
    .output()
    .expect("actor");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("TLS") && err.contains("certificate"), "{err}");
    // A client certificate of another CA: the learner refuses the handshake.
    let out = tls_actor("8", ca, &stranger.client.0, &stranger.client.1)
        .output()
        .expect("actor");
    assert!(
        !out.status.success(),
        "a stranger's certificate was admitted"
    );
    // Plain gRPC to the TLS port gets nowhere.
    let out = Command::new(actor_bin())
        .args(["--learner", &format!("grpc://{addr}"), "--actor-id", "9"])
        .args(["--token-file", tf, "--give-up-after", "3"])
        .output()
        .expect("actor");
    assert!(!out.status.success());
    // The actor with the run's certificates trains to the end.
    let mut a = Proc(
        tls_actor("1", ca, &files.client.0, &files.client.1)
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(dir.join("actor-1.log")).expect("log"))
            .spawn()
            .expect("actor"),
    );
    let report = actor_report(&mut a);
    assert_eq!(report["run_finished"], true, "{report}");
    assert!(report["records"].as_u64().expect("records") > 0, "{report}");
    assert!(learner.wait_for(Duration::from_secs(120)).success());
}

#[test]
fn a_resumed_service_numbers_its_policies_on_from_the_run() {
    let dir = scratch("resume");
    let run_id = format!("dist-resume-{}", std::process::id());
    let (mut learner, _) = serve(&dir, &run_id, 800, &[]);
    let mut a = actor(&format!("shm://{run_id}"), 1, &dir);
    assert!(learner.wait_for(Duration::from_secs(300)).success());
    let first = actor_report(&mut a);
    let last = first["versions"]
        .as_array()
        .and_then(|v| v.last())
        .and_then(serde_json::Value::as_u64)
        .expect("versions");
    assert!(last >= 3, "{first}");
    // The same run, resumed with a larger budget: its versions continue.
    let run_id2 = format!("{run_id}-2");
    let (mut learner, addr) = serve(&dir, &run_id2, 1200, &["--resume"]);
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let version = rt.block_on(async {
        let mut client = LearnerClient::connect(format!("http://{addr}"))
            .await
            .expect("connect")
            .max_decoding_message_size(256 << 20);
        client
            .get_policy(v1::GetPolicyRequest::default())
            .await
            .expect("get policy")
            .into_inner()
            .version
    });
    assert!(
        version > last + 1,
        "the resumed service's first version {version} follows the run's last ({last}, and its final snapshot)"
    );
    let mut b = actor(&format!("shm://{run_id2}"), 2, &dir);
    assert!(learner.wait_for(Duration::from_secs(300)).success());
    let second = actor_report(&mut b);
    assert_eq!(second["run_finished"], true, "{second}");
    // Started again once finished (a restarted container, `--auto-resume`): it ends at
    // once, without evaluating the same policy again or adding rows.
    let rows = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics");
    let (mut learner, _) = serve(&dir, &format!("{run_id}-3"), 1200, &["--auto-resume"]);
    assert!(learner.wait_for(Duration::from_secs(60)).success());
    assert_eq!(
        std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics"),
        rows,
        "no new rows"
    );
    let log = std::fs::read_to_string(dir.with_extension("learner.log")).expect("log");
    assert!(
        log.contains("the run had finished: nothing to train"),
        "{log}"
    );
}

/// The pid of `parent`'s child that runs actor `id` (`… actor … --actor-id ID …`).
fn actor_process(parent: u32, id: u32) -> Option<u32> {
    let id = id.to_string();
    proc::child_of(parent, |pid| {
        let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let args: Vec<&[u8]> = cmd.split(|&b| b == 0).collect();
        args.contains(&b"actor".as_slice())
            && args
                .windows(2)
                .any(|w| w[0] == b"--actor-id" && w[1] == id.as_bytes())
    })
}

/// The log of `train`'s actor `id` (appended to by every life of it).
fn train_actor_log(dir: &Path, id: u32) -> String {
    std::fs::read_to_string(dir.join(format!("actors/actor-{id}.log"))).unwrap_or_default()
}

/// The value of `name=` in a log line.
fn log_field(line: &str, name: &str) -> Option<u64> {
    line.split(&format!(" {name}="))
        .nth(1)?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// `(batch_seq, unfinished)` of every batch of `actor` the learner took, in order (its
/// trace line "batch", written after the batch is in).
fn batches_taken(learner_log: &str, actor: u64) -> Vec<(u64, u64)> {
    learner_log
        .lines()
        .filter(|l| l.contains(": batch ") && log_field(l, "actor_id") == Some(actor))
        .filter_map(|l| Some((log_field(l, "batch_seq")?, log_field(l, "unfinished")?)))
        .collect()
}

#[test]
fn a_killed_actor_of_train_is_restarted_and_the_run_finishes() {
    let dir = scratch("kill-actor");
    let log = dir.with_extension("train.log");
    let mut train = Proc(
        Command::new(LEARNER)
            .args(["train", "--actors", "2", "--run-dir"])
            .arg(&dir)
            .args(run_args(4000))
            // The learner's line per batch taken and the actors' per batch sent say
            // when a kill will cut an episode short.
            .env(
                "RUST_LOG",
                "info,delayrl_learner::serve=trace,delayrl_actor::run=trace",
            )
            // Plain text to search (tracing colours its fields otherwise).
            .env("NO_COLOR", "1")
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).expect("log"))
            .spawn()
            .expect("train"),
    );
    let pid = train.0.id();
    let learner_log = || std::fs::read_to_string(&log).unwrap_or_default();
    // The line of each connection that brought a policy (not "connected, but no
    // policy came", nor an error that says "disconnected").
    let connections = |id| {
        train_actor_log(&dir, id)
            .lines()
            .filter(|l| l.contains(": connected learner="))
            .count()
    };
    let deadline = Instant::now() + Duration::from_secs(120);
    let (victim, survivor) = loop {
        if let (Some(victim), Some(survivor)) = (actor_process(pid, 1), actor_process(pid, 2))
            && connections(1) >= 1
        {
            break (victim, survivor);
        }
        assert!(Instant::now() < deadline, "the actors did not start");
        std::thread::sleep(Duration::from_millis(100));
    };
    // Actor 2 waits, stopped, until actor 1's restarted self is heard: alone it could
    // finish the run first (a loaded machine starts processes slowly), and the restart
    // would then show nothing.
    let paused = proc::Paused::new(survivor);
    // SIGKILL actor 1 only while the learner holds an episode of it that its restarted
    // self will cut short: stop it, wait until the learner took the last batch it
    // sent, and read that batch's line; if its episodes there are all whole (nothing
    // sent yet, or a batch that ended at an episode's end), let it run a little longer.
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        assert!(
            Instant::now() < deadline,
            "actor 1 never had an open episode at the learner: {}",
            learner_log()
        );
        let stopped = proc::Paused::new(victim);
        let sent = train_actor_log(&dir, 1)
            .lines()
            .filter(|l| l.contains(": sent "))
            .filter_map(|l| log_field(l, "batch_seq"))
            .next_back();
        if let Some(sent) = sent {
            let taken = loop {
                let taken = batches_taken(&learner_log(), 1);
                if taken.last().is_some_and(|&(seq, _)| seq >= sent) {
                    break taken;
                }
                assert!(
                    Instant::now() < deadline,
                    "the learner never took batch {sent} of actor 1"
                );
                std::thread::sleep(Duration::from_millis(20));
            };
            if taken.last().is_some_and(|&(_, unfinished)| unfinished >= 1) {
                stopped.kill();
                break;
            }
        }
        drop(stopped);
        std::thread::sleep(Duration::from_millis(30));
    }
    let deadline = Instant::now() + Duration::from_secs(120);
    while connections(1) < 2 {
        assert!(
            Instant::now() < deadline,
            "actor 1 did not come back: {}",
            train_actor_log(&dir, 1)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // The restarted process numbers its batches from 0 again: once the learner took
    // that batch, the cut episode is counted.
    while batches_taken(&learner_log(), 1)
        .iter()
        .filter(|&&(seq, _)| seq == 0)
        .count()
        < 2
    {
        assert!(
            Instant::now() < deadline,
            "the learner took nothing of actor 1's restarted self: {}",
            train_actor_log(&dir, 1)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(paused);
    let status = train.wait_for(Duration::from_secs(300));
    let mut stdout = String::new();
    train
        .0
        .stdout
        .take()
        .expect("stdout")
        .read_to_string(&mut stdout)
        .expect("read");
    let learner_log = learner_log();
    let tail = |s: &str| {
        s.lines()
            .filter(|l| !l.contains(": batch "))
            .collect::<Vec<_>>()
            .join("\n")
    };
    assert!(status.success(), "{stdout}\n{}", tail(&learner_log));
    assert!(
        stdout.contains("actors: 3 started, 1 restarted"),
        "{stdout}"
    );
    // Nothing the restarted actor sent was refused: it starts new episodes.
    let finished = learner_log
        .lines()
        .find(|l| l.contains("run finished"))
        .unwrap_or_else(|| panic!("no end line: {}", tail(&learner_log)));
    assert!(finished.contains("rejected_batches=0"), "{finished}");
    // What the kill cost the learner is counted: the victim's open episode (cut short
    // when its restarted self began a new one), and the steps of it that waited for
    // the rest — at most one batch (quickstart: 8 records).
    let field =
        |name: &str| log_field(finished, name).unwrap_or_else(|| panic!("no {name} in {finished}"));
    assert!(field("incomplete_episodes") >= 1, "{finished}");
    assert!(field("dropped_steps") <= 8, "{finished}");
}

/// Waits for the run's first checkpoint, then SIGKILLs the learner mid-run: the
/// actor, which makes the run's steps, is stopped first, and continued once the
/// learner is gone. A run that ended before the kill all the same (a learner faster
/// than the budget allows for) fails here, not in what the resumed learner does.
fn kill_after_a_checkpoint(learner: &mut Proc, dir: &Path, actor: &Proc) {
    let deadline = Instant::now() + Duration::from_secs(120);
    while !dir.join("checkpoints/latest").exists() {
        assert!(Instant::now() < deadline, "no checkpoint was written");
        std::thread::sleep(Duration::from_millis(50));
    }
    let paused = proc::Paused::new(actor.0.id());
    // SAFETY: signalling our own child.
    unsafe { libc::kill(learner.0.id() as libc::pid_t, libc::SIGKILL) };
    let _ = learner.wait_for(Duration::from_secs(60));
    // The learner's whole log now: the end of a run evaluates (only there: eval_every
    // is the budget) and says "run finished".
    let log = std::fs::read_to_string(dir.with_extension("learner.log")).expect("learner log");
    assert!(
        !log.lines()
            .any(|l| l.contains("run finished") || l.contains(": evaluation ")),
        "the run ended before the learner was killed (make total_steps larger):\n{log}"
    );
    drop(paused);
}

/// Actor 1 reconnected to the resumed learner by itself and saw its run finish.
fn assert_reconnected_and_finished(actor: &mut Proc, dir: &Path) {
    let r = actor_report(actor);
    assert_eq!(r["run_finished"], true, "{r}\n{}", actor_log(dir, 1));
    assert!(r["connections"].as_u64().expect("connections") >= 2, "{r}");
}

#[test]
fn grpc_actors_outlive_a_killed_learner_that_resumes() {
    let dir = scratch("kill-serve");
    let run_id = format!("dist-kill-serve-{}", std::process::id());
    let (mut first, addr) = serve(
        &dir,
        &run_id,
        6000,
        &["--no-shm", "--set", "run.checkpoint_every=400"],
    );
    let url = format!("grpc://{addr}");
    let mut a = actor(&url, 1, &dir);
    kill_after_a_checkpoint(&mut first, &dir, &a);
    // The same run resumed on the same address: the actor finds it by itself.
    let mut cmd = Command::new(LEARNER);
    cmd.args([
        "serve", "--no-shm", "--resume", "--listen", &addr, "--run-id", &run_id,
    ])
    .arg("--run-dir")
    .arg(&dir)
    .args(run_args(6000))
    .args(["--set", "run.checkpoint_every=400"])
    .stdout(Stdio::null())
    .stderr(std::fs::File::create(dir.with_extension("resumed.log")).expect("log"));
    let mut second = Proc(cmd.spawn().expect("resume"));
    let status = second.wait_for(Duration::from_secs(300));
    let resumed_log =
        std::fs::read_to_string(dir.with_extension("resumed.log")).unwrap_or_default();
    assert!(status.success(), "{resumed_log}");
    assert_reconnected_and_finished(&mut a, &dir);
}

#[test]
fn shm_actors_outlive_a_killed_learner_that_resumes() {
    let dir = scratch("kill-serve-shm");
    let run_id = format!("dist-kill-shm-{}", std::process::id());
    let (mut first, _) = serve(&dir, &run_id, 6000, &["--set", "run.checkpoint_every=400"]);
    let mut a = actor(&format!("shm://{run_id}"), 1, &dir);
    kill_after_a_checkpoint(&mut first, &dir, &a);
    // The same run (and shared-memory names) resumed: the actor finds it by itself.
    let (mut second, _) = serve(
        &dir,
        &run_id,
        6000,
        &["--resume", "--set", "run.checkpoint_every=400"],
    );
    let status = second.wait_for(Duration::from_secs(300));
    let resumed_log =
        std::fs::read_to_string(dir.with_extension("learner.log")).unwrap_or_default();
    assert!(status.success(), "{resumed_log}");
    assert_reconnected_and_finished(&mut a, &dir);
}

#[test]
fn a_stopped_actors_open_episodes_are_freed_within_its_timeout() {
    let dir = scratch("silent");
    let run_id = format!("dist-silent-{}", std::process::id());
    // The learner's line per batch taken and its line per actor forgotten, both timed
    // by its own clock, say how long the actor had been silent when it was forgotten.
    // A live actor is never silent that long, even on a loaded machine.
    let (_learner, addr, _) = serve_with(
        &dir,
        &run_id,
        100_000_000,
        &["--no-shm", "--set", "distributed.actor_timeout_s=5"],
        &[
            ("RUST_LOG", "info,delayrl_learner::serve=trace"),
            ("NO_COLOR", "1"),
        ],
    );
    let learner_log = || std::fs::read_to_string(dir.with_extension("learner.log")).expect("log");
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let mut client = rt
        .block_on(LearnerClient::connect(format!("http://{addr}")))
        .expect("connect")
        .max_decoding_message_size(256 << 20);
    let mut counters = || {
        rt.block_on(client.status(v1::StatusRequest {}))
            .expect("status")
            .into_inner()
            .counters
            .unwrap_or_default()
    };
    // Four envs: when it is killed, some of their episodes are open.
    let mut a = Proc(
        Command::new(actor_bin())
            .args(["--learner", &format!("grpc://{addr}"), "--actor-id", "1"])
            .args(["--envs", "4"])
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.join("actor-1.log")).expect("log"))
            .spawn()
            .expect("actor"),
    );
    let deadline = Instant::now() + Duration::from_secs(120);
    while counters().records < 2000 {
        assert!(Instant::now() < deadline, "no records came");
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(
        counters().evicted_episodes,
        0,
        "nothing freed while it runs"
    );
    a.0.kill().expect("SIGKILL");
    let _ = a.0.wait();
    let deadline = Instant::now() + Duration::from_secs(60);
    while counters().evicted_episodes == 0 {
        assert!(
            Instant::now() < deadline,
            "a killed actor's open episodes are still held 60 s on: {}",
            learner_log()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let freed = counters().evicted_episodes;
    assert!((1..=4).contains(&freed), "{freed} episodes freed");
    // Freed no sooner than its timeout after the learner last heard from it. The line
    // of its last batch comes a moment after the contact the timeout counts from
    // (once the batch is in): one second is allowed for that.
    let log = learner_log();
    let lines: Vec<&str> = log.lines().collect();
    let of_actor_1 = |l: &str| log_field(l, "actor_id") == Some(1);
    let forgotten = lines
        .iter()
        .position(|l| {
            l.contains("actor silent for 5s: its open episodes were freed") && of_actor_1(l)
        })
        .unwrap_or_else(|| panic!("no line says actor 1 was forgotten:\n{log}"));
    let last_batch = lines[..forgotten]
        .iter()
        .rev()
        .find(|l| l.contains(": batch ") && of_actor_1(l))
        .unwrap_or_else(|| panic!("no batch of actor 1 was taken:\n{log}"));
    let at = |l: &str| log_time(l).unwrap_or_else(|| panic!("no time in {l:?}"));
    let silent = at(lines[forgotten]) - at(last_batch);
    assert!(
        silent >= 4.0,
        "forgotten {silent:.3} s after its last batch, before its 5 s timeout:\n{last_batch}\n{}",
        lines[forgotten]
    );
}

#[test]
fn log_lines_are_timed_from_their_stamps() {
    assert_eq!(
        log_time("1970-01-02T00:00:01.5Z  INFO x: y"),
        Some(86_401.5)
    );
    assert_eq!(log_time("2000-03-01T00:00:00Z"), Some(951_868_800.0));
    assert_eq!(log_time("2024-12-31T23:59:59Z"), Some(1_735_689_599.0));
    assert_eq!(log_time("INFO no stamp"), None);
}

/// The time of a log line (tracing's RFC 3339 UTC stamp that starts it,
/// `2025-01-31T12:34:56.123456Z`), in seconds since the Unix epoch.
fn log_time(line: &str) -> Option<f64> {
    let stamp = line.split_whitespace().next()?.strip_suffix('Z')?;
    let (date, time) = stamp.split_once('T')?;
    let mut ymd = date.splitn(3, '-').map(str::parse::<i64>);
    let (y, m, d) = (ymd.next()?.ok()?, ymd.next()?.ok()?, ymd.next()?.ok()?);
    let mut hms = time.splitn(3, ':').map(str::parse::<f64>);
    let (h, min, sec) = (hms.next()?.ok()?, hms.next()?.ok()?, hms.next()?.ok()?);
    // Days since 1970-01-01 of a proleptic Gregorian date (H. Hinnant's days_from_civil).
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * ((m + 9) % 12) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Some(days as f64 * 86_400.0 + h * 3600.0 + min * 60.0 + sec)
}

#[test]
fn the_health_service_answers_without_a_token_on_both_ports() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let dir = scratch("health");
    let token_file = dir.with_extension("token");
    std::fs::write(&token_file, "health-token\n").expect("token file");
    // No actor comes: the learner waits, serving, until it is stopped.
    let mut cmd = Command::new(LEARNER);
    cmd.args(["serve", "--listen", "127.0.0.1:0", "--no-shm"])
        .args(["--health-listen", "127.0.0.1:0", "--run-dir"])
        .arg(&dir)
        .arg("--token-file")
        .arg(&token_file)
        .args(run_args(1000))
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(dir.with_extension("learner.log")).expect("log"));
    let mut child = cmd.spawn().expect("spawn serve");
    let stdout = child.stdout.take().expect("stdout");
    let mut learner = Proc(child);
    let (mut grpc, mut health) = (None, None);
    let mut lines = BufReader::new(stdout).lines();
    for line in lines.by_ref().map_while(Result::ok) {
        if let Some(a) = line.strip_prefix("listening on grpc://") {
            grpc = Some(a.to_owned());
        }
        if let Some(a) = line.strip_prefix("health checks on grpc://") {
            health = Some(a.to_owned());
            break;
        }
    }
    // The rest (its summary at the end) is read too: a closed pipe would fail it.
    std::thread::spawn(move || lines.for_each(drop));
    let (grpc, health) = (
        grpc.expect("the gRPC address"),
        health.expect("the health address"),
    );
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        for at in [&health, &grpc] {
            let channel = tonic::transport::Channel::from_shared(format!("http://{at}"))
                .expect("uri")
                .connect()
                .await
                .expect("connect");
            let mut client = HealthClient::new(channel);
            for service in ["", "delayrl.v1.Learner"] {
                let answer = client
                    .check(HealthCheckRequest {
                        service: service.into(),
                    })
                    .await
                    .unwrap_or_else(|e| panic!("{at} {service:?}: {e}"))
                    .into_inner();
                assert_eq!(
                    answer.status,
                    ServingStatus::Serving as i32,
                    "{at} {service:?}"
                );
            }
            let unknown = client
                .check(HealthCheckRequest {
                    service: "no.such.Service".into(),
                })
                .await
                .expect_err("an unknown service");
            assert_eq!(unknown.code(), tonic::Code::NotFound);
        }
        // The health port serves nothing else; the gRPC port still wants the token.
        let channel = tonic::transport::Channel::from_shared(format!("http://{health}"))
            .expect("uri")
            .connect()
            .await
            .expect("connect");
        let e = LearnerClient::new(channel)
            .status(v1::StatusRequest {})
            .await
            .expect_err("no Learner service on the health port");
        assert_eq!(e.code(), tonic::Code::Unimplemented, "{e}");
        let mut learner_client = LearnerClient::connect(format!("http://{grpc}"))
            .await
            .expect("connect");
        let e = learner_client
            .status(v1::StatusRequest {})
            .await
            .expect_err("no token");
        assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e}");
    });
    learner.terminate();
    assert!(learner.wait_for(Duration::from_secs(30)).success());
}

#[test]
fn an_actor_told_to_wait_stays_after_the_run_until_it_is_stopped() {
    let dir = scratch("wait");
    let run_id = format!("dist-wait-{}", std::process::id());
    let (mut learner, _) = serve(&dir, &run_id, 600, &[]);
    let log = std::fs::File::create(dir.join("actor-1.log")).expect("log");
    let mut a = Proc(
        Command::new(actor_bin())
            .args(["--learner", &format!("shm://{run_id}"), "--actor-id", "1"])
            .args(["--after-finish", "wait"])
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .expect("spawn actor"),
    );
    assert!(learner.wait_for(Duration::from_secs(300)).success());
    // The run is over; the actor stays (a Deployment would restart one that exits).
    // Once it says so it only waits for its stop, so it is still there after.
    wait_for_line(
        &mut a,
        &dir.join("actor-1.log"),
        "the run is over; waiting for SIGINT/SIGTERM (--after-finish wait)",
        Duration::from_secs(60),
    );
    assert!(
        a.0.try_wait().expect("try_wait").is_none(),
        "the actor exited: {}",
        actor_log(&dir, 1)
    );
    a.terminate();
    let report = actor_report(&mut a);
    assert_eq!(report["run_finished"], true, "{report}");
    assert!(
        actor_log(&dir, 1).contains("waiting for SIGINT/SIGTERM"),
        "{}",
        actor_log(&dir, 1)
    );
}
