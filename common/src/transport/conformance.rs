//! The transport conformance suite: every case runs against the in-process, the
//! shared-memory and the gRPC implementation, gRPC both plain and over mutual TLS.

use crossbeam_channel::Receiver;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use delayrl_proto::v1;

use super::grpc::{ActSession, GrpcActor, GrpcEndpoint, GrpcOptions, LearnerServices, SendProbe};
use super::inproc::InProcEndpoint;
use super::shm::{ShmActor, ShmEndpoint, ShmLimits};
use super::tls::test_pki::{TestPki, pki};
use super::*;
use crate::delay::Packet;
use crate::record::{EpisodeKey, StepRecord};
use crate::wire;

const OBS: usize = 17;
const ACT: usize = 6;

#[derive(Debug, Clone, Copy)]
enum Kind {
    InProc,
    Shm,
    Grpc,
    /// gRPC over mutual TLS, with certificates made for the test.
    GrpcTls,
}

impl Kind {
    fn grpc(self) -> bool {
        matches!(self, Kind::Grpc | Kind::GrpcTls)
    }
}

struct NoServices;

impl LearnerServices for NoServices {
    fn status(&self) -> v1::StatusResponse {
        v1::StatusResponse::default()
    }
    fn act_session(&self, _: &v1::ActStart) -> Result<Box<dyn ActSession>, tonic::Status> {
        Err(tonic::Status::unimplemented("no policy in this test"))
    }
}

type Connect = Box<dyn Fn(u32) -> Box<dyn ActorLink>>;
type Open = Rc<dyn Fn(u32) -> (Box<dyn ActorLink>, Watch)>;

struct Setup {
    endpoint: Box<dyn LearnerEndpoint>,
    rx: Receiver<Inbound>,
    hub: Hub,
    connect: Connect,
    /// As `connect`, with what shows that the link's `send` waits for room.
    open: Open,
}

/// Where a transport's `send` waits while the learner takes nothing, as a test sees
/// it (see [`wait_until_senders_wait`]).
#[derive(Clone)]
enum Watch {
    /// In-process: the sending thread itself waits inside the hub, with its batch
    /// counted (`Counters::batches`) and not yet in the queue.
    InHub,
    /// Shared memory: the learner's ingest thread waits inside the hub; the actor's
    /// publisher then retries against the full buffer, calling its backpressure
    /// handler (these are its calls so far).
    Shm(Arc<AtomicU64>),
    /// gRPC: the learner's stream task waits inside the hub; the actor's `send` then
    /// waits for one of its in-flight permits.
    Grpc(Arc<SendProbe>),
}

fn run_id() -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "conf-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

fn setup(kind: Kind, queue: usize) -> Setup {
    let (tx, rx) = crossbeam_channel::bounded(queue);
    let hub = Hub {
        spec: Arc::new(IngestSpec {
            run_id: run_id(),
            obs_dim: OBS,
            action_dim: ACT,
            max_delay: 4,
            max_batch_bytes: 1 << 20,
            external: None,
        }),
        tx,
        counters: Arc::default(),
        policies: Arc::default(),
        closed: Default::default(),
        turns: Default::default(),
    };
    let grpc = |a: GrpcActor| -> (Box<dyn ActorLink>, Watch) {
        let w = Watch::Grpc(a.probe());
        (Box::new(a), w)
    };
    let (endpoint, open): (Box<dyn LearnerEndpoint>, Open) = match kind {
        Kind::InProc => {
            let e = InProcEndpoint::new(hub.clone());
            let links = InProcEndpoint::new(hub.clone());
            (
                Box::new(e),
                Rc::new(move |_| (Box::new(links.connect()), Watch::InHub)),
            )
        }
        Kind::Shm => {
            let e = ShmEndpoint::start(hub.clone(), ShmLimits::default()).expect("shm endpoint");
            let run = hub.spec.run_id.clone();
            (
                Box::new(e),
                Rc::new(move |id| {
                    let a = ShmActor::connect(&run, id).expect("shm actor");
                    let w = Watch::Shm(a.backpressure_calls());
                    (Box::new(a), w)
                }),
            )
        }
        Kind::Grpc => {
            let e = GrpcEndpoint::start(
                hub.clone(),
                "127.0.0.1:0".parse().expect("addr"),
                Arc::new(NoServices),
            )
            .expect("grpc endpoint");
            let addr = e.local_addr().to_string();
            (
                Box::new(e),
                Rc::new(move |id| grpc(GrpcActor::connect(&addr, id).expect("grpc actor"))),
            )
        }
        Kind::GrpcTls => {
            let pki = pki();
            let e = GrpcEndpoint::start_with(
                hub.clone(),
                "127.0.0.1:0".parse().expect("addr"),
                Arc::new(NoServices),
                GrpcOptions {
                    tls: Some(ServerTls {
                        identity: pki.server.clone(),
                        client_ca_pem: Some(pki.ca_pem.clone().into_bytes()),
                    }),
                    ..GrpcOptions::default()
                },
            )
            .expect("grpc endpoint");
            let addr = format!("localhost:{}", e.local_addr().port());
            let tls = ClientTls {
                ca_pem: Some(pki.ca_pem.into_bytes()),
                identity: Some(pki.client),
            };
            (
                Box::new(e),
                Rc::new(move |id| {
                    grpc(
                        GrpcActor::connect_with(&addr, id, Some(&tls), None)
                            .expect("grpc tls actor"),
                    )
                }),
            )
        }
    };
    let links = open.clone();
    Setup {
        endpoint,
        rx,
        hub,
        connect: Box::new(move |id| links(id).0),
        open,
    }
}

/// Waits until every link of `watches` (each sending without end in a thread of its
/// own, all of one transport) waits in `send` and will until the learner takes a
/// batch: the queue is full, the learner holds one batch more per waiting push (one
/// in all over shared memory, where one thread takes every actor's batches), and each
/// link shows its transport's sign of waiting for room (see [`Watch`]). Nobody may
/// take from the queue meanwhile. False as soon as `ended` (a sender stopped instead);
/// panics after 20 s.
fn wait_until_senders_wait(s: &Setup, watches: &[Watch], ended: impl Fn() -> bool) -> bool {
    let deadline = Instant::now() + Duration::from_secs(20);
    let held = if watches.iter().any(|w| matches!(w, Watch::Shm(_))) {
        1
    } else {
        watches.len() as u64
    };
    // The backpressure calls when the learner was first seen stuck: one after that
    // is a retry that cannot succeed.
    let mut stuck_at: Option<Vec<u64>> = None;
    loop {
        if ended() {
            return false;
        }
        // Once full, nothing leaves the queue: `taken` and the learner's state are final.
        let full = s.rx.is_full();
        let taken = s.rx.len() as u64;
        let counted = s.hub.counters.batches.load(Ordering::SeqCst);
        let learner_stuck = full && counted == taken + held;
        if learner_stuck && stuck_at.is_none() {
            stuck_at = Some(
                watches
                    .iter()
                    .map(|w| match w {
                        Watch::Shm(calls) => calls.load(Ordering::SeqCst),
                        _ => 0,
                    })
                    .collect(),
            );
        }
        // gRPC: every acknowledgement the learner sends (one per batch taken) has
        // arrived, and each link found no permit after its last one.
        let acks: u64 = watches
            .iter()
            .map(|w| match w {
                Watch::Grpc(p) => p.now().acks,
                _ => 0,
            })
            .sum();
        let links_wait = stuck_at.as_ref().is_some_and(|at| {
            watches.iter().zip(at).all(|(w, at)| match w {
                Watch::InHub => true,
                Watch::Shm(calls) => calls.load(Ordering::SeqCst) > *at,
                Watch::Grpc(p) => {
                    let p = p.now();
                    acks == taken && p.stalled_after == Some(p.acks)
                }
            })
        });
        if learner_stuck && links_wait {
            return true;
        }
        assert!(
            Instant::now() < deadline,
            "the senders never all waited: queue {taken} (full: {full}), {counted} batches \
             counted ({held} expected held), learner stuck: {}, links: {:?}",
            stuck_at.is_some(),
            watches
                .iter()
                .map(|w| match w {
                    Watch::InHub => "in the hub".to_owned(),
                    Watch::Shm(calls) => format!("{} retries", calls.load(Ordering::SeqCst)),
                    Watch::Grpc(p) => format!("{:?}", p.now()),
                })
                .collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// The error a link reports once the server has ended its stream (over gRPC it
/// reaches the sender on a later call): sends `next` every 10 ms until a send
/// fails, for 20 s at most.
fn stream_end(link: &mut dyn ActorLink, next: &v1::RecordBatch) -> TransportError {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        std::thread::sleep(Duration::from_millis(10));
        if let Err(e) = link.send(next) {
            return e;
        }
        assert!(Instant::now() < deadline, "the stream was not ended");
    }
}

fn record(actor_id: u32, step: u64) -> StepRecord {
    StepRecord {
        key: EpisodeKey {
            actor_id,
            env_id: 0,
            episode_id: 0,
        },
        step,
        action: Some((0..ACT).map(|i| (step as f64 + i as f64) / 100.0).collect()),
        packets: vec![Packet {
            origin_step: step,
            sensed_at: 1000 + step,
            obs: (0..OBS)
                .map(|i| (step * 31 + i as u64) as f64 * 0.5)
                .collect(),
            reward: step as f64 * 0.25,
        }],
        delay: 0,
        terminated: false,
        truncated: false,
        policy_version: step / 10,
    }
}

fn batch(run_id: &str, actor_id: u32, seq: u64, per_batch: u64) -> v1::RecordBatch {
    wire::batch_to_wire(&wire::Batch {
        run_id: run_id.to_owned(),
        actor_id,
        batch_seq: seq,
        records: (seq * per_batch..(seq + 1) * per_batch)
            .map(|s| record(actor_id, s))
            .collect(),
    })
}

fn recv_n(rx: &Receiver<Inbound>, n: usize) -> Vec<Inbound> {
    (0..n)
        .map(|i| {
            rx.recv_timeout(Duration::from_secs(20))
                .unwrap_or_else(|e| panic!("batch {i} of {n} did not arrive: {e}"))
        })
        .collect()
}

fn snapshot(version: u64) -> Arc<v1::PolicySnapshot> {
    Arc::new(v1::PolicySnapshot {
        version,
        tensors: vec![v1::Tensor {
            name: "actor/head/l0/weight".into(),
            shape: vec![256, 256],
            dtype: v1::DType::DtypeF32 as i32,
            data: vec![version as u8; 256 * 256 * 4],
        }],
        ..Default::default()
    })
}

macro_rules! conformance {
    ($($name:ident),* $(,)?) => {
        mod inproc_backend { $( #[test] fn $name() { super::$name(super::Kind::InProc) } )* }
        mod shm_backend { $( #[test] fn $name() { super::$name(super::Kind::Shm) } )* }
        mod grpc_backend { $( #[test] fn $name() { super::$name(super::Kind::Grpc) } )* }
        mod grpc_tls_backend { $( #[test] fn $name() { super::$name(super::Kind::GrpcTls) } )* }
    };
}

conformance!(
    records_from_every_actor_arrive_intact_and_in_order,
    snapshots_reach_actors_newest_first_and_late_joiners,
    a_refused_batch_is_counted_and_the_learner_goes_on,
    a_learner_that_stops_taking_records_stops_its_actors_without_loss,
);

// Fairness between busy actors. Over shared memory this needs one actor per process
// (iceoryx2 publishers in one process that retry delivery serialise on each other),
// so the shared-memory case runs with real processes in
// `learner/tests/distributed.rs` (every actor's share of the records is checked).
#[test]
fn busy_actors_share_the_learner_inproc() {
    busy_actors_share_the_learner(Kind::InProc);
}

#[test]
fn busy_actors_share_the_learner_grpc() {
    busy_actors_share_the_learner(Kind::Grpc);
}

fn records_from_every_actor_arrive_intact_and_in_order(kind: Kind) {
    let s = setup(kind, 64);
    let run = s.hub.spec.run_id.clone();
    let mut links: Vec<_> = (1..=2).map(|id| (s.connect)(id)).collect();
    for seq in 0..20 {
        for (id, link) in (1..=2).zip(links.iter_mut()) {
            link.send(&batch(&run, id, seq, 8)).expect("send");
        }
    }
    let got = recv_n(&s.rx, 40);
    for id in 1..=2u32 {
        let mine: Vec<&Inbound> = got.iter().filter(|b| b.actor_id == id).collect();
        assert_eq!(mine.len(), 20);
        let seqs: Vec<u64> = mine.iter().map(|b| b.batch_seq).collect();
        assert_eq!(seqs, (0..20).collect::<Vec<_>>());
        let records: Vec<StepRecord> = mine.iter().flat_map(|b| b.records.clone()).collect();
        let expected: Vec<StepRecord> = (0..160).map(|st| record(id, st)).collect();
        assert_eq!(records, expected, "records of actor {id}");
    }
    assert_eq!(s.hub.counters.records.load(Ordering::Relaxed), 320);
    assert_eq!(s.hub.counters.rejected_batches.load(Ordering::Relaxed), 0);
}

fn snapshots_reach_actors_newest_first_and_late_joiners(kind: Kind) {
    let mut s = setup(kind, 8);
    let mut early = (s.connect)(1);
    assert!(
        early.poll_policy().expect("poll").is_none(),
        "nothing published yet"
    );
    let publish = |s: &mut Setup, v: u64| {
        let snap = snapshot(v);
        // Publishing is putting it in the store; the endpoint hands it on.
        s.hub.policies.put(snap);
        s.endpoint.maintain().expect("publish");
    };
    publish(&mut s, 1);
    let first = early
        .wait_policy(Duration::from_secs(10))
        .expect("wait")
        .expect("version 1 arrives");
    assert_eq!(first.version, 1);
    assert_eq!(first.tensors[0].data.len(), 256 * 256 * 4);
    assert!(first.tensors[0].data.iter().all(|b| *b == 1));
    publish(&mut s, 2);
    publish(&mut s, 3);
    // Versions only increase, each at most once, and the newest arrives.
    let mut versions = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while versions.last() != Some(&3) && Instant::now() < deadline {
        if let Some(p) = early.wait_policy(Duration::from_millis(100)).expect("wait") {
            versions.push(p.version);
        }
    }
    assert_eq!(versions.last(), Some(&3), "{versions:?}");
    assert!(versions.windows(2).all(|w| w[0] < w[1]), "{versions:?}");
    assert!(
        early.poll_policy().expect("poll").is_none(),
        "no version twice"
    );
    // A late joiner starts with the newest.
    let mut late = (s.connect)(2);
    let deadline = Instant::now() + Duration::from_secs(10);
    let p = loop {
        s.endpoint.maintain().expect("maintain");
        if let Some(p) = late.poll_policy().expect("poll") {
            break p;
        }
        assert!(Instant::now() < deadline, "the newest never arrived");
        std::thread::sleep(Duration::from_millis(2));
    };
    assert_eq!(p.version, 3);
}

fn a_refused_batch_is_counted_and_the_learner_goes_on(kind: Kind) {
    let s = setup(kind, 64);
    let run = s.hub.spec.run_id.clone();
    let counters = s.hub.counters.clone();
    let wait_rejected = |n: u64| {
        let deadline = Instant::now() + Duration::from_secs(10);
        while counters.rejected_batches.load(Ordering::Relaxed) < n && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(counters.rejected_batches.load(Ordering::Relaxed), n);
    };
    let mut wrong_width = batch(&run, 1, 0, 2);
    wrong_width.records[1].packets[0].obs.push(0.0);
    let mut nan = batch(&run, 1, 0, 2);
    nan.records[0].action[2] = f64::NAN;
    let other_run = batch("another-run", 1, 0, 2);
    let mut out_of_order = batch(&run, 1, 0, 3);
    out_of_order.records.swap(1, 2);
    // 100 000 empty records: 200 kB on the wire, ~60× that decoded (refused on the
    // bytes over shm and gRPC, before decoding; malformed in-process).
    let flood = v1::RecordBatch {
        env: None,
        run_id: run.clone(),
        actor_id: 1,
        batch_seq: 0,
        records: vec![v1::StepRecord::default(); 100_000],
    };
    let mut bad = vec![wrong_width, nan, other_run, flood];
    if !matches!(kind, Kind::Shm) {
        // Shared memory leaves step order to the reconciler (`StreamCheck::unordered`):
        // checked below that such a batch is passed on.
        bad.push(out_of_order.clone());
    }
    for (i, bad) in bad.iter().enumerate() {
        // A fresh link each time: over gRPC a refusal ends the stream.
        let mut link = (s.connect)(1);
        let first = link.send(bad);
        wait_rejected(i as u64 + 1);
        if let Err(e) = first {
            assert!(matches!(e, TransportError::Rejected(_)), "{e}");
        }
        if kind.grpc() {
            // The refusal reaches the sender on its next call.
            let e = stream_end(&mut *link, &batch(&run, 1, 0, 1));
            assert!(matches!(e, TransportError::Rejected(_)), "{e}");
        }
    }
    assert_eq!(counters.unknown_run.load(Ordering::Relaxed), 1);
    let malformed = if matches!(kind, Kind::Shm) { 3 } else { 4 };
    assert_eq!(counters.malformed.load(Ordering::Relaxed), malformed);
    if matches!(kind, Kind::Shm) {
        let mut link = (s.connect)(3);
        let mut disorder = out_of_order;
        disorder.actor_id = 3;
        for r in &mut disorder.records {
            r.key.as_mut().expect("key").actor_id = 3;
        }
        link.send(&disorder).expect("send");
        let got = recv_n(&s.rx, 1);
        let steps: Vec<u64> = got[0].records.iter().map(|r| r.step).collect();
        assert_eq!(steps, [0, 2, 1], "passed on for the reconciler to judge");
    }
    // Good batches from a healthy actor still arrive.
    let mut good = (s.connect)(2);
    for seq in 0..3 {
        good.send(&batch(&run, 2, seq, 4)).expect("send");
    }
    let got = recv_n(&s.rx, 3);
    assert!(got.iter().all(|b| b.actor_id == 2));
    assert_eq!(got.iter().map(|b| b.records.len()).sum::<usize>(), 12);
    assert!(s.rx.try_recv().is_err(), "nothing refused was passed on");
}

fn a_learner_that_stops_taking_records_stops_its_actors_without_loss(kind: Kind) {
    let s = setup(kind, 2);
    let run = s.hub.spec.run_id.clone();
    // 400 batches of ≈ 64 KB: 25 MB, far more than every buffer on the way (gRPC's
    // HTTP/2 windows are 4 MiB per stream) can hold.
    let total = 400u64;
    let sent = Arc::new(AtomicU64::new(0));
    let (mut link, watch) = (s.open)(1);
    let counter = sent.clone();
    let sender = std::thread::spawn(move || {
        for seq in 0..total {
            // 256 HalfCheetah-sized records: ≈ 64 KB per batch.
            link.send(&batch(&run, 1, seq, 256)).expect("send");
            counter.fetch_add(1, Ordering::SeqCst);
        }
    });
    // Not a time: until the sender waits for room (or has ended, sending everything).
    let waits = wait_until_senders_wait(&s, &[watch], || sender.is_finished());
    let before_draining = sent.load(Ordering::SeqCst);
    assert!(
        waits && before_draining < total,
        "the sender should wait for the learner ({before_draining} of {total} sent, \
         sender ended: {})",
        !waits
    );
    let got = recv_n(&s.rx, total as usize);
    sender.join().expect("sender");
    let seqs: Vec<u64> = got.iter().map(|b| b.batch_seq).collect();
    assert_eq!(
        seqs,
        (0..total).collect::<Vec<_>>(),
        "every batch, in order"
    );
}

fn busy_actors_share_the_learner(kind: Kind) {
    let s = setup(kind, 2);
    let run = s.hub.spec.run_id.clone();
    let mut watches = Vec::new();
    let senders: Vec<_> = (1..=3u32)
        .map(|id| {
            let (mut link, watch) = (s.open)(id);
            watches.push(watch);
            let run = run.clone();
            std::thread::spawn(move || {
                for seq in 0..150 {
                    if link.send(&batch(&run, id, seq, 16)).is_err() {
                        return;
                    }
                }
            })
        })
        .collect();
    // Every sender fills its buffers and waits for room (an event, not a time), then
    // the first 150 batches are taken slowly.
    assert!(
        wait_until_senders_wait(&s, &watches, || senders.iter().any(|t| t.is_finished())),
        "a sender ended before the learner took anything"
    );
    let mut per_actor = [0usize; 3];
    for b in recv_n(&s.rx, 150) {
        per_actor[b.actor_id as usize - 1] += 1;
        std::thread::sleep(Duration::from_micros(200));
    }
    assert!(
        per_actor.iter().all(|n| *n >= 20),
        "every busy actor is served: {per_actor:?}"
    );
    let rest = recv_n(&s.rx, 300);
    assert_eq!(rest.len(), 300);
    for t in senders {
        t.join().expect("sender");
    }
}

/// An `Act` session that panics at step 1, for the test below.
struct Panicky;

impl ActSession for Panicky {
    fn act(&mut self, o: &v1::ActObservation) -> Result<v1::ActResponse, tonic::Status> {
        assert!(o.step == 0, "a bug in the session at step {}", o.step);
        Ok(v1::ActResponse {
            step: o.step,
            action: vec![0.0; ACT],
            policy_version: 1,
            delay: 0,
        })
    }
}

struct PanickyServices;

impl LearnerServices for PanickyServices {
    fn status(&self) -> v1::StatusResponse {
        v1::StatusResponse::default()
    }
    fn act_session(&self, _: &v1::ActStart) -> Result<Box<dyn ActSession>, tonic::Status> {
        Ok(Box::new(Panicky))
    }
}

#[test]
fn a_panic_in_an_act_session_answers_internal_and_the_server_goes_on() {
    let s = setup(Kind::InProc, 4);
    let endpoint = GrpcEndpoint::start(
        s.hub.clone(),
        "127.0.0.1:0".parse().expect("addr"),
        Arc::new(PanickyServices),
    )
    .expect("grpc endpoint");
    let url = format!("http://{}", endpoint.local_addr());
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let steps = |n: u64| {
        let start = v1::ActRequest {
            kind: Some(v1::act_request::Kind::Start(v1::ActStart::default())),
        };
        let obs = (0..n).map(|step| v1::ActRequest {
            kind: Some(v1::act_request::Kind::Observation(v1::ActObservation {
                step,
                episode_start: step == 0,
                ..Default::default()
            })),
        });
        std::iter::once(start).chain(obs).collect::<Vec<_>>()
    };
    rt.block_on(async {
        let mut client = v1::learner_client::LearnerClient::connect(url)
            .await
            .expect("connect");
        for _ in 0..2 {
            // Step 0 is answered, step 1 panics inside the session: INTERNAL, stream over.
            let mut answers = client
                .act(tokio_stream::iter(steps(3)))
                .await
                .expect("act")
                .into_inner();
            assert_eq!(
                answers.message().await.expect("step 0").map(|a| a.step),
                Some(0)
            );
            let e = answers.message().await.expect_err("step 1");
            assert_eq!(e.code(), tonic::Code::Internal, "{e}");
            // The server still answers other calls.
            client
                .status(v1::StatusRequest::default())
                .await
                .expect("status after a panic");
        }
    });
    assert_eq!(s.hub.counters.internal_errors.load(Ordering::Relaxed), 2);
}

#[test]
fn a_grpc_stream_is_bound_to_one_actor_id() {
    let s = setup(Kind::Grpc, 64);
    let run = s.hub.spec.run_id.clone();
    // The error a link reports once the server has ended its stream.
    let refusal = |link: &mut Box<dyn ActorLink>, b: &v1::RecordBatch| {
        let first = link.send(b).err();
        first.unwrap_or_else(|| stream_end(&mut **link, &batch(&run, 9, 99, 1)))
    };
    let mut one = (s.connect)(1);
    one.send(&batch(&run, 1, 0, 2)).expect("actor 1");
    recv_n(&s.rx, 1);
    // A second connection claiming actor 1 is refused, retryably (it may be actor 1's
    // own previous connection, not yet gone).
    let mut impostor = (s.connect)(1);
    let e = refusal(&mut impostor, &batch(&run, 1, 1, 2));
    assert!(
        matches!(&e, TransportError::Disconnected(m) if m.contains("another connection")),
        "{e}"
    );
    // The first connection goes on; a batch for another actor on it is refused.
    one.send(&batch(&run, 1, 1, 2)).expect("actor 1 again");
    recv_n(&s.rx, 1);
    let e = refusal(&mut one, &batch(&run, 2, 0, 2));
    assert!(matches!(e, TransportError::Rejected(_)), "{e}");
    // Records of another actor inside a batch are refused on every stream.
    let mut mixed = batch(&run, 3, 0, 2);
    mixed.records[1].key.as_mut().expect("key").actor_id = 1;
    let mut three = (s.connect)(3);
    let e = refusal(&mut three, &mixed);
    assert!(
        matches!(&e, TransportError::Rejected(m) if m.contains("key.actor_id")),
        "{e}"
    );
    // Once actor 1's stream has ended, its id is free again.
    drop(one);
    let mut again = (s.connect)(1);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let sent = again.send(&batch(&run, 1, 0, 1));
        if sent.is_ok() && s.rx.recv_timeout(Duration::from_millis(200)).is_ok() {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "actor 1's id stays taken: {sent:?}"
        );
        again = (s.connect)(1);
    }
    assert!(s.hub.counters.rejected_batches.load(Ordering::Relaxed) >= 3);
}

#[test]
fn connections_beyond_the_limit_are_closed_and_counted() {
    use std::io::Read;
    let s = setup(Kind::InProc, 64);
    let run = s.hub.spec.run_id.clone();
    let endpoint = GrpcEndpoint::start_with(
        s.hub.clone(),
        "127.0.0.1:0".parse().expect("addr"),
        Arc::new(NoServices),
        GrpcOptions {
            max_connections: 2,
            ..GrpcOptions::default()
        },
    )
    .expect("grpc endpoint");
    let addr = endpoint.local_addr().to_string();
    let mut one = GrpcActor::connect(&addr, 1).expect("first");
    let mut two = GrpcActor::connect(&addr, 2).expect("second");
    one.send(&batch(&run, 1, 0, 1)).expect("send");
    two.send(&batch(&run, 2, 0, 1)).expect("send");
    recv_n(&s.rx, 2);
    // A third connection is closed as it comes: the server never answers it.
    let mut third = std::net::TcpStream::connect(&addr).expect("tcp");
    third
        .set_read_timeout(Some(Duration::from_secs(20)))
        .expect("timeout");
    let mut buf = [0u8; 64];
    assert_eq!(third.read(&mut buf).unwrap_or(0), 0, "closed by the server");
    assert_eq!(
        s.hub.counters.refused_connections.load(Ordering::Relaxed),
        1
    );
    // The two served go on; once one closes, its place is free.
    one.send(&batch(&run, 1, 1, 1)).expect("send");
    recv_n(&s.rx, 1);
    drop(two);
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let got = GrpcActor::connect(&addr, 3)
            .and_then(|mut l| l.send(&batch(&run, 3, 0, 1)).map(|()| l));
        if let Ok(_link) = got
            && s.rx.recv_timeout(Duration::from_secs(2)).is_ok()
        {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the closed connection's place stays taken"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A TLS learner with a client CA (`mtls`) or without, for the refusal tests.
fn tls_learner(pki: &TestPki, mtls: bool) -> (Setup, GrpcEndpoint, String) {
    let s = setup(Kind::InProc, 64);
    let e = GrpcEndpoint::start_with(
        s.hub.clone(),
        "127.0.0.1:0".parse().expect("addr"),
        Arc::new(NoServices),
        GrpcOptions {
            tls: Some(ServerTls {
                identity: pki.server.clone(),
                client_ca_pem: mtls.then(|| pki.ca_pem.clone().into_bytes()),
            }),
            token: Some("s3cret".into()),
            ..GrpcOptions::default()
        },
    )
    .expect("tls endpoint");
    let addr = format!("localhost:{}", e.local_addr().port());
    (s, e, addr)
}

#[test]
fn a_client_that_does_not_trust_the_learners_certificate_is_refused() {
    let pki = pki();
    let other = self::pki();
    let (s, _e, addr) = tls_learner(&pki, false);
    let run = s.hub.spec.run_id.clone();
    // The right CA and token: records arrive.
    let good = ClientTls {
        ca_pem: Some(pki.ca_pem.clone().into_bytes()),
        identity: None,
    };
    let mut link = GrpcActor::connect_with(&addr, 1, Some(&good), Some("s3cret")).expect("good");
    link.send(&batch(&run, 1, 0, 3)).expect("send");
    recv_n(&s.rx, 1);
    // Another CA: the handshake fails on the client, as a TLS error (not retried).
    let wrong = ClientTls {
        ca_pem: Some(other.ca_pem.into_bytes()),
        identity: None,
    };
    let e = GrpcActor::connect_with(&addr, 2, Some(&wrong), Some("s3cret")).expect_err("wrong CA");
    assert!(matches!(e, TransportError::Tls { .. }), "{e}");
    assert!(e.to_string().contains("certificate"), "{e}");
    // Plain HTTP/2 to a TLS learner gets nowhere either.
    assert!(GrpcActor::connect(&addr, 3).is_err());
    // The right CA without the token: refused by the token check, over TLS.
    let e = GrpcActor::connect_with(&addr, 4, Some(&good), None).expect_err("no token");
    assert!(matches!(e, TransportError::Rejected(_)), "{e}");
    assert!(s.rx.try_recv().is_err(), "nothing else arrived");
}

#[test]
fn mutual_tls_refuses_a_client_without_a_certificate_of_its_ca() {
    let pki = pki();
    let other = self::pki();
    let (s, _e, addr) = tls_learner(&pki, true);
    let run = s.hub.spec.run_id.clone();
    let ca = Some(pki.ca_pem.clone().into_bytes());
    for (what, identity) in [
        ("no client certificate", None),
        ("a certificate of another CA", Some(other.client)),
    ] {
        let tls = ClientTls {
            ca_pem: ca.clone(),
            identity,
        };
        let refused = GrpcActor::connect_with(&addr, 1, Some(&tls), Some("s3cret"))
            .and_then(|mut l| l.send(&batch(&run, 1, 0, 1)));
        assert!(refused.is_err(), "{what}: connected");
    }
    assert!(s.rx.try_recv().is_err(), "no record arrived");
    let tls = ClientTls {
        ca_pem: ca,
        identity: Some(pki.client),
    };
    let mut link = GrpcActor::connect_with(&addr, 1, Some(&tls), Some("s3cret")).expect("mtls");
    link.send(&batch(&run, 1, 0, 2)).expect("send");
    recv_n(&s.rx, 1);
}

#[test]
fn a_token_is_not_sent_in_clear_text_beyond_loopback() {
    // Refused before any connection is tried (nothing listens there).
    let e = GrpcActor::connect_with("192.0.2.1:50051", 1, None, Some("s3cret"))
        .expect_err("clear-text token");
    assert!(e.to_string().contains("only over TLS"), "{e}");
}

/// Threads of this process whose name is `name`.
fn threads_named(name: &str) -> usize {
    std::fs::read_dir("/proc/self/task")
        .expect("/proc/self/task")
        .flatten()
        .filter(|t| {
            std::fs::read_to_string(t.path().join("comm")).is_ok_and(|c| c.trim_end() == name)
        })
        .count()
}

#[test]
fn waiting_grpc_pushes_hold_no_threads_and_other_calls_are_answered() {
    // A queue of one batch that nobody drains: the first push fills it, the rest wait.
    let s = setup(Kind::InProc, 1);
    let run = s.hub.spec.run_id.clone();
    let e = GrpcEndpoint::start(
        s.hub.clone(),
        "127.0.0.1:0".parse().expect("addr"),
        Arc::new(NoServices),
    )
    .expect("grpc endpoint");
    let addr = e.local_addr().to_string();
    let name = format!("grpc-{}", e.local_addr().port());
    let pushes = 12u32;
    let mut links: Vec<GrpcActor> = (1..=pushes)
        .map(|id| GrpcActor::connect(&addr, id).expect("connect"))
        .collect();
    for (id, link) in (1..=pushes).zip(&mut links) {
        link.send(&batch(&run, id, 0, 1)).expect("send");
    }
    let deadline = Instant::now() + Duration::from_secs(20);
    while s.hub.counters.batches.load(Ordering::Relaxed) < u64::from(pushes) {
        assert!(Instant::now() < deadline, "the pushes did not all arrive");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(s.rx.is_full(), "the first push fills the queue");
    // Eleven pushes wait for room: parked tasks, not threads (each used to hold a
    // blocking thread): the runtime's two workers, and at most one more. A push that
    // held one took it before its batch was counted, so the threads would be there
    // from the first look; the later looks (every 20 ms for a second, then after a
    // call) only watch for one that comes late.
    let mut during = 0;
    for _ in 0..50 {
        during = during.max(threads_named(&name));
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        during <= 3,
        "{during} threads while {} pushes wait",
        pushes - 1
    );
    // Other calls are answered meanwhile.
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let status = rt.block_on(async {
        let ch = super::grpc::channel(&addr).await.expect("channel");
        let mut client = v1::learner_client::LearnerClient::new(ch);
        tokio::time::timeout(
            Duration::from_secs(5),
            client.status(v1::StatusRequest::default()),
        )
        .await
    });
    assert!(matches!(status, Ok(Ok(_))), "{status:?}");
    let during = threads_named(&name);
    assert!(
        during <= 3,
        "{during} threads while {} pushes wait",
        pushes - 1
    );
    // Room again: every waiting batch arrives.
    recv_n(&s.rx, pushes as usize);
}

#[test]
fn a_call_that_does_not_start_within_the_deadline_is_cut() {
    let s = setup(Kind::InProc, 4);
    let e = GrpcEndpoint::start_with(
        s.hub.clone(),
        "127.0.0.1:0".parse().expect("addr"),
        Arc::new(NoServices),
        GrpcOptions {
            call_timeout: Duration::from_secs(1),
            ..GrpcOptions::default()
        },
    )
    .expect("grpc endpoint");
    let addr = e.local_addr().to_string();
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        let ch = super::grpc::channel(&addr).await.expect("channel");
        let mut client = v1::learner_client::LearnerClient::new(ch);
        // Unary calls are answered well within it.
        client
            .status(v1::StatusRequest::default())
            .await
            .expect("status");
        // An `Act` stream that never sends its `start` holds nothing past the deadline.
        let (_keep, rx) = tokio::sync::mpsc::channel::<v1::ActRequest>(1);
        let started = Instant::now();
        let got = tokio::time::timeout(
            Duration::from_secs(10),
            client.act(tokio_stream::wrappers::ReceiverStream::new(rx)),
        )
        .await
        .expect("answered before the test's own limit");
        let e = got.expect_err("cut at the deadline");
        assert!(
            started.elapsed() >= Duration::from_millis(900),
            "{:?}",
            started.elapsed()
        );
        assert!(
            matches!(
                e.code(),
                tonic::Code::Cancelled | tonic::Code::DeadlineExceeded
            ),
            "{e:?}"
        );
    });
}

#[test]
fn a_panic_while_taking_a_pushed_batch_answers_internal_and_the_others_go_on() {
    let s = setup(Kind::Grpc, 64);
    let run = s.hub.spec.run_id.clone();
    let mut victim = (s.connect)(1);
    let mut other = (s.connect)(2);
    let mut poison = batch(&run, 1, 0, 1);
    poison.batch_seq = super::check::PANIC_IN_CHECK;
    let _ = victim.send(&poison);
    // The stream ends with INTERNAL (seen on a later send), counted once.
    let e = stream_end(&mut *victim, &batch(&run, 1, 1, 1));
    assert!(e.to_string().contains("Internal"), "{e}");
    assert_eq!(s.hub.counters.internal_errors.load(Ordering::Relaxed), 1);
    // Another actor's stream goes on, and the victim may reconnect.
    other.send(&batch(&run, 2, 0, 2)).expect("send");
    let got = recv_n(&s.rx, 1);
    assert_eq!(got[0].actor_id, 2);
    let mut again = (s.connect)(1);
    again.send(&batch(&run, 1, 0, 1)).expect("send");
    assert_eq!(recv_n(&s.rx, 1)[0].actor_id, 1);
}

#[test]
fn a_grpc_actor_keeps_at_most_its_bound_of_batches_unacknowledged() {
    // A learner whose queue (of one) nobody reads: every batch past what it holds
    // waits unacknowledged, and the actor's sends stop at its in-flight bound.
    let sent_with = |bound: usize| -> usize {
        let s = setup(Kind::Grpc, 1);
        let run = s.hub.spec.run_id.clone();
        let (mut link, watch) = (s.open)(1);
        link.set_in_flight(bound);
        let sent = Arc::new(AtomicU32::new(0));
        let counter = sent.clone();
        let sender = std::thread::spawn(move || {
            for seq in 0..64 {
                if link.send(&batch(&run, 1, seq, 2)).is_err() {
                    return;
                }
                counter.fetch_add(1, Ordering::SeqCst);
            }
        });
        // Until the send after the last one counted waits for a permit that cannot
        // come back (the learner took its one batch and acknowledged it), not a time.
        // A sender that ended (all 64 sent, or an error) is caught below.
        wait_until_senders_wait(&s, &[watch], || sender.is_finished());
        let n = sent.load(Ordering::SeqCst) as usize;
        drop(s);
        let _ = sender.join();
        n
    };
    let (one, five) = (sent_with(1), sent_with(5));
    assert!(
        one < 64 && five < 64,
        "the sends never stopped: {one}, {five}"
    );
    assert_eq!(
        five - one,
        4,
        "the bound moves the stop by its size: {one}, {five}"
    );
    assert!(one <= 4, "one in flight plus what the learner holds: {one}");
}
