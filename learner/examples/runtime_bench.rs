//! Benchmarks of the distributed runtime's parts (docs/benchmarks.md):
//!
//! 1. Transport throughput of HalfCheetah-sized records (obs 17, action 6, one packet
//!    each) in batches, shared memory vs gRPC over loopback, and the latency of one
//!    batch in flight at a time (send → in the learner's queue), p50 / p99.
//! 2. Policy broadcast over shared memory: learner publishes an augmented-mlp
//!    [256, 256] snapshot → an actor has it swapped into its network, p50 / p99.
//! 3. The learner's ingest ceiling: records/s its training thread can reconcile and
//!    insert into the replay (no updates).
//!
//! 4. Throughput again with the sender in a second process (what actors are).
//!
//! `runtime_bench --container IMAGE [SECONDS]` instead compares gRPC with the sender in
//! a container of IMAGE (`deploy/image.sh`: its own address on a Docker network) against
//! the sender as a process on loopback, alternating, in the same run.
//!
//! `cargo run --release -p delayrl-learner --example runtime_bench [SECONDS]`

use std::sync::Arc;
use std::time::{Duration, Instant};

use delayrl_actor::Actor;
use delayrl_actor::policy::SnapshotPolicy;
use delayrl_common::delay::{Packet, monotonic_ns};
use delayrl_common::record::{EpisodeKey, StepRecord};
use delayrl_common::transport::grpc::{ActSession, GrpcActor, GrpcEndpoint, LearnerServices};
use delayrl_common::transport::shm::{ShmActor, ShmEndpoint, ShmLimits};
use delayrl_common::transport::{ActorLink, Hub, Inbound, IngestSpec, LearnerEndpoint};
use delayrl_common::wire;
use delayrl_learner::config::TrainConfig;
use delayrl_learner::reconcile::Reconciler;
use delayrl_learner::replay::{Replay, ReplayConfig};
use delayrl_learner::snapshot::{SnapshotMeta, snapshot};
use delayrl_learner::train::build_agent;
use delayrl_proto::v1;

struct NoServices;

impl LearnerServices for NoServices {
    fn status(&self) -> v1::StatusResponse {
        v1::StatusResponse::default()
    }
    fn act_session(&self, _: &v1::ActStart) -> Result<Box<dyn ActSession>, tonic::Status> {
        Err(tonic::Status::unimplemented("bench"))
    }
}

fn hub(run_id: &str, queue: usize) -> (Hub, crossbeam_channel::Receiver<Inbound>) {
    let (tx, rx) = crossbeam_channel::bounded(queue);
    (
        Hub {
            spec: Arc::new(IngestSpec {
                run_id: run_id.into(),
                obs_dim: 17,
                action_dim: 6,
                max_delay: 8,
                max_batch_bytes: 64 << 20,
                external: None,
            }),
            tx,
            counters: Arc::default(),
            policies: Arc::default(),
            closed: Default::default(),
            turns: Default::default(),
        },
        rx,
    )
}

fn batch(run_id: &str, seq: u64, n: u64) -> v1::RecordBatch {
    let now = monotonic_ns();
    wire::batch_to_wire(&wire::Batch {
        run_id: run_id.into(),
        actor_id: 1,
        batch_seq: seq,
        records: (seq * n..(seq + 1) * n)
            .map(|step| StepRecord {
                key: EpisodeKey {
                    actor_id: 1,
                    env_id: 0,
                    episode_id: 0,
                },
                step,
                action: Some(vec![0.25; 6]),
                packets: vec![Packet {
                    origin_step: step,
                    sensed_at: now,
                    obs: (0..17).map(|i| i as f64 * 0.1 + step as f64).collect(),
                    reward: 1.0,
                }],
                delay: 0,
                terminated: false,
                truncated: false,
                policy_version: 1,
            })
            .collect(),
    })
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Records/s arriving at the learner's queue over `secs` seconds.
fn records_per_s(rx: &crossbeam_channel::Receiver<Inbound>, secs: f64) -> f64 {
    let mut records = 0u64;
    let t = Instant::now();
    while t.elapsed().as_secs_f64() < secs {
        if let Ok(b) = rx.recv_timeout(Duration::from_millis(100)) {
            records += b.records.len() as u64;
        }
    }
    records as f64 / t.elapsed().as_secs_f64()
}

/// The learner side of `name` (`shm` or `grpc`) and, for gRPC, its address.
fn learner_endpoint(name: &str, h: Hub) -> (Box<dyn LearnerEndpoint>, String) {
    match name {
        "shm" => (
            Box::new(ShmEndpoint::start(h, ShmLimits::default()).expect("shm")),
            String::new(),
        ),
        _ => {
            let e = GrpcEndpoint::start(
                h,
                "127.0.0.1:0".parse().expect("addr"),
                Arc::new(NoServices),
            )
            .expect("grpc");
            let addr = e.local_addr().to_string();
            (Box::new(e), addr)
        }
    }
}

fn transport(name: &str, secs: f64, per_batch: u64) {
    let run_id = format!("bench-{name}-{}-{per_batch}", std::process::id());
    let (h, rx) = hub(&run_id, 64);
    let (endpoint, addr) = learner_endpoint(name, h);
    let mut link: Box<dyn ActorLink> = match name {
        "shm" => Box::new(ShmActor::connect(&run_id, 1).expect("actor")),
        _ => Box::new(GrpcActor::connect(&addr, 1).expect("actor")),
    };
    // Latency: one batch in flight at a time.
    let mut lat = Vec::new();
    let mut seq = 0;
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < secs / 2.0 {
        link.send(&batch(&run_id, seq, per_batch)).expect("send");
        seq += 1;
        let b = rx.recv_timeout(Duration::from_secs(5)).expect("recv");
        lat.push((monotonic_ns() - b.records[0].packets[0].sensed_at) as f64 / 1e3);
    }
    // Throughput: a sender thread as fast as it can.
    let run = run_id.clone();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s2 = stop.clone();
    let start_seq = seq;
    let sender = std::thread::spawn(move || {
        let mut seq = start_seq;
        // Batches are encoded as an actor would, each step.
        while !s2.load(std::sync::atomic::Ordering::Relaxed) {
            if link.send(&batch(&run, seq, per_batch)).is_err() {
                break;
            }
            seq += 1;
        }
        drop(link);
    });
    let rate = records_per_s(&rx, secs / 2.0);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    while rx.recv_timeout(Duration::from_millis(200)).is_ok() {}
    let _ = sender.join();
    drop(endpoint);
    println!(
        "{name:4} batch {per_batch:4}: {:>10.0} records/s   latency (1 batch in flight) p50 {:>7.1} µs  p99 {:>7.1} µs  ({} samples)",
        rate,
        pct(&mut lat, 0.5),
        pct(&mut lat, 0.99),
        lat.len()
    );
}

/// The child side of [`cross_process`]: send batches to `addr` until killed.
fn send_forever(transport: &str, addr: &str, run_id: &str, per_batch: u64) {
    let mut link: Box<dyn ActorLink> = match transport {
        "shm" => Box::new(ShmActor::connect(run_id, 1).expect("actor")),
        _ => Box::new(GrpcActor::connect(addr, 1).expect("actor")),
    };
    let mut seq = 0;
    while link.send(&batch(run_id, seq, per_batch)).is_ok() {
        seq += 1;
    }
}

fn cross_process(name: &str, secs: f64, per_batch: u64) {
    let run_id = format!("bench-x{name}-{}-{per_batch}", std::process::id());
    let (h, rx) = hub(&run_id, 64);
    let (endpoint, addr) = learner_endpoint(name, h);
    let exe = std::env::current_exe().expect("exe");
    let mut child = std::process::Command::new(exe)
        .args(["--send", name, &addr, &run_id, &per_batch.to_string()])
        .spawn()
        .expect("sender process");
    // Warm up, then count.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(500) {
        let _ = rx.recv_timeout(Duration::from_millis(100));
    }
    let rate = records_per_s(&rx, secs / 2.0);
    let _ = child.kill();
    let _ = child.wait();
    drop(endpoint);
    println!("{name:4} batch {per_batch:4}, sender in another process: {rate:>10.0} records/s");
}

/// gRPC records/s with the sender in a container of `image` on a Docker network of its
/// own (its own address; the learner side here, reached through the network's gateway) and,
/// alternating in the same run, with the sender as a process on loopback.
fn over_containers(image: &str, secs: f64) {
    // A network of its own: Docker gives it a gateway address on this host.
    let net = format!("delayrl-bench-{}", std::process::id());
    docker_out(&["network", "create", &net]);
    let gateway = docker_out(&[
        "network",
        "inspect",
        &net,
        "--format",
        "{{(index .IPAM.Config 0).Gateway}}",
    ]);
    let exe = std::env::current_exe().expect("exe");
    for round in 1..=2 {
        for per_batch in [64u64, 256] {
            cross_process("grpc", secs, per_batch);
            let run_id = format!("bench-c-{}-{per_batch}-{round}", std::process::id());
            let (h, rx) = hub(&run_id, 64);
            let e =
                GrpcEndpoint::start(h, "0.0.0.0:0".parse().expect("addr"), Arc::new(NoServices))
                    .expect("grpc");
            let addr = format!("{gateway}:{}", e.local_addr().port());
            let name = format!("delayrl-bench-{}", std::process::id());
            let mount = format!("{}:/bench:ro", exe.display());
            let mut child = std::process::Command::new("docker")
                .args([
                    "run",
                    "--rm",
                    "--name",
                    &name,
                    "--network",
                    &net,
                    "-v",
                    &mount,
                ])
                .args([
                    "-e",
                    "LD_LIBRARY_PATH=/opt/delayrl/lib",
                    image,
                    "/bench",
                    "--send",
                    "grpc",
                ])
                .args([&addr, &run_id, &per_batch.to_string()])
                .spawn()
                .expect("docker run");
            // The container's start, then a warm-up, then count.
            let t0 = Instant::now();
            while rx.recv_timeout(Duration::from_millis(100)).is_err() {
                assert!(
                    t0.elapsed() < Duration::from_secs(60),
                    "no records from the container"
                );
            }
            let t1 = Instant::now();
            while t1.elapsed() < Duration::from_millis(500) {
                let _ = rx.recv_timeout(Duration::from_millis(100));
            }
            let rate = records_per_s(&rx, secs / 2.0);
            let _ = std::process::Command::new("docker")
                .args(["rm", "-f", &name])
                .output();
            let _ = child.wait();
            drop(e);
            println!("grpc batch {per_batch:4}, sender in a container:     {rate:>10.0} records/s");
        }
    }
    docker_out(&["network", "rm", &net]);
}

fn docker_out(args: &[&str]) -> String {
    let out = std::process::Command::new("docker")
        .args(args)
        .output()
        .expect("docker");
    assert!(
        out.status.success(),
        "docker {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).trim().to_owned()
}

fn broadcast(n: usize) {
    let cfg = TrainConfig::from_toml(
        "[agent]\nmethod = \"augmented-mlp\"\nhidden = [256, 256]\n[env]\nid = \"HalfCheetah-v4\"\ndelay = { kind = \"fixed\", max = 4 }\n",
    )
    .expect("config");
    let agent = build_agent(&cfg).expect("agent");
    let run_id = format!("bench-bcast-{}", std::process::id());
    let (h, _rx) = hub(&run_id, 4);
    let store = h.policies.clone();
    let mut endpoint = ShmEndpoint::start(h, ShmLimits::default()).expect("shm");
    let mut link = ShmActor::connect(&run_id, 1).expect("actor");
    let snap = |v: u64| {
        snapshot(
            &agent,
            &cfg,
            SnapshotMeta {
                run_id: &run_id,
                version: v,
                env_steps: 0,
                warmup: false,
            },
        )
    };
    let first = Arc::new(snap(1));
    // Publishing: into the store, then the endpoint hands it on.
    store.put(first.clone());
    endpoint.maintain().expect("publish");
    let got = link
        .wait_policy(Duration::from_secs(10))
        .expect("wait")
        .expect("first");
    let mut policy = SnapshotPolicy::from_snapshot(&got, 0).expect("build");
    let bytes = prost::Message::encoded_len(&*first);
    let mut lat = Vec::new();
    for v in 2..(n as u64 + 2) {
        let s = Arc::new(snap(v));
        let t = Instant::now();
        store.put(s);
        endpoint.maintain().expect("publish");
        let got = loop {
            if let Some(g) = link.poll_policy().expect("poll") {
                break g;
            }
        };
        policy.swap(&got).expect("swap");
        lat.push(t.elapsed().as_secs_f64() * 1e3);
        std::thread::sleep(Duration::from_millis(2));
    }
    println!(
        "policy broadcast over shm, augmented-mlp [256, 256] HalfCheetah delay 4 ({} KiB): publish → swapped p50 {:.2} ms  p99 {:.2} ms  max {:.2} ms  ({n} publications)",
        bytes / 1024,
        pct(&mut lat, 0.5),
        pct(&mut lat, 0.99),
        pct(&mut lat, 1.0)
    );
}

fn ingest_ceiling(secs: f64) {
    let spec = delayrl_common::spec::EnvSpec {
        delay: "fixed:4".parse().expect("delay"),
        ..delayrl_common::spec::EnvSpec::plain("HalfCheetah-v4").expect("id")
    };
    // Real records from a real actor (random actions), made before the clock starts.
    let mut actor = Actor::new(1, &spec, 4, 0, 4, 0).expect("actor");
    let mut records = Vec::new();
    let mut rng = rand::rng();
    let space = actor.envs().env(0).expect("env").action_space().clone();
    while records.len() < 200_000 {
        let a: Vec<f64> = (0..4).flat_map(|_| space.sample(&mut rng)).collect();
        records.extend(actor.step(&a, 1).expect("step").records);
    }
    let mut reconciler = Reconciler::new(17, 6, 4);
    let mut replay = Replay::new(ReplayConfig {
        capacity: 1_000_000,
        obs_dim: 17,
        action_dim: 6,
        history: 4,
        action_delay: 0,
        window: 0,
        start: spec.start,
    });
    let mut out = Vec::new();
    let t = Instant::now();
    let mut n = 0u64;
    for r in records {
        reconciler.push(r, &mut out);
        for s in out.drain(..) {
            replay.insert(&s);
        }
        n += 1;
        if t.elapsed().as_secs_f64() > secs {
            break;
        }
    }
    println!(
        "learner ingest ceiling (reconcile + replay insert, HalfCheetah delay 4, one thread): {:.0} records/s",
        n as f64 / t.elapsed().as_secs_f64()
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--send") {
        let per_batch = args[5].parse().expect("batch size");
        send_forever(&args[2], &args[3], &args[4], per_batch);
        return;
    }
    if args.get(1).map(String::as_str) == Some("--container") {
        let image = args.get(2).expect("--container IMAGE [SECONDS]");
        let secs = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(4.0);
        over_containers(image, secs);
        return;
    }
    let secs: f64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(4.0);
    tch::set_num_threads(1);
    for per_batch in [64, 256] {
        transport("shm", secs, per_batch);
        transport("grpc", secs, per_batch);
    }
    for per_batch in [64, 256] {
        cross_process("shm", secs, per_batch);
        cross_process("grpc", secs, per_batch);
    }
    broadcast(200);
    ingest_ceiling(secs);
}
