//! The learner's HTTP endpoint (`serve --metrics HOST:PORT`, `train --metrics`):
//! `GET /metrics` (Prometheus text: counters and gauges from the same status board as
//! the gRPC `Status` call, dropped records by reason, histograms of the update time and
//! the policy broadcast, `delayrl_build_info`) and `GET /healthz`; everything else is
//! 404. hyper (through axum) serves it: clients concurrently, requests bounded by
//! hyper's header limits. Rates are for the scraper to take (`rate()`), not gauges.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use delayrl_common::transport::grpc::LearnerServices;
use delayrl_proto::v1;
use tokio_util::sync::CancellationToken;

/// A Prometheus histogram of durations: fixed bucket bounds (seconds), lock-free.
#[derive(Debug)]
pub struct Histogram {
    bounds: &'static [f64],
    /// Observations at most `bounds[i]` (not cumulative; summed when rendered), and one
    /// more for those above the last bound.
    counts: Vec<AtomicU64>,
    sum_ns: AtomicU64,
}

impl Histogram {
    /// An empty histogram with these upper bounds (seconds, increasing).
    pub fn new(bounds: &'static [f64]) -> Self {
        Self {
            bounds,
            counts: (0..=bounds.len()).map(|_| AtomicU64::new(0)).collect(),
            sum_ns: AtomicU64::new(0),
        }
    }

    /// Counts one duration.
    pub fn observe(&self, d: Duration) {
        let secs = d.as_secs_f64();
        let i = self.bounds.partition_point(|&b| b < secs);
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        self.sum_ns.fetch_add(
            u64::try_from(d.as_nanos()).unwrap_or(u64::MAX),
            Ordering::Relaxed,
        );
    }

    fn render(&self, out: &mut String, name: &str, help: &str, labels: &str) {
        out.push_str(&format!(
            "# HELP delayrl_{name} {help}\n# TYPE delayrl_{name} histogram\n"
        ));
        let mut cumulative = 0;
        for (i, c) in self.counts.iter().enumerate() {
            cumulative += c.load(Ordering::Relaxed);
            let le = self
                .bounds
                .get(i)
                .map_or_else(|| "+Inf".to_owned(), |b| b.to_string());
            out.push_str(&format!(
                "delayrl_{name}_bucket{{{labels},le=\"{le}\"}} {cumulative}\n"
            ));
        }
        let sum = self.sum_ns.load(Ordering::Relaxed) as f64 / 1e9;
        out.push_str(&format!("delayrl_{name}_sum{{{labels}}} {sum}\n"));
        out.push_str(&format!("delayrl_{name}_count{{{labels}}} {cumulative}\n"));
    }
}

/// What the learner times, for `/metrics`.
#[derive(Debug)]
pub struct Timings {
    /// One gradient update (all its critic and actor steps).
    pub update: Histogram,
    /// One policy publication: the snapshot into the store and handed to every
    /// transport (encoded and copied into shared memory, handed to gRPC watchers).
    pub broadcast: Histogram,
}

/// Bucket bounds of both histograms: 100 µs to 10 s.
const DURATION_BOUNDS: [f64; 12] = [
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 1.0, 10.0,
];

impl Default for Timings {
    fn default() -> Self {
        Self {
            update: Histogram::new(&DURATION_BOUNDS),
            broadcast: Histogram::new(&DURATION_BOUNDS),
        }
    }
}

/// The body of `GET /metrics` for a status and the learner's timings.
pub fn render(st: &v1::StatusResponse, timings: &Timings) -> String {
    let c = st.counters.unwrap_or_default();
    let run = st.run_id.replace('\\', "\\\\").replace('"', "\\\"");
    let labels = format!("run_id=\"{run}\"");
    let mut out = String::new();
    let mut put = |name: &str, kind: &str, help: &str, value: f64| {
        out.push_str(&format!(
            "# HELP delayrl_{name} {help}\n# TYPE delayrl_{name} {kind}\ndelayrl_{name}{{{labels}}} {value}\n"
        ));
    };
    put(
        "env_steps_total",
        "counter",
        "Env steps inserted (all actors).",
        st.env_steps as f64,
    );
    put(
        "updates_total",
        "counter",
        "Gradient updates done.",
        st.updates as f64,
    );
    put(
        "policy_version",
        "gauge",
        "Newest published policy version.",
        st.policy_version as f64,
    );
    put(
        "connected_actors",
        "gauge",
        "Actors that sent records in the last 10 s.",
        f64::from(st.connected_actors),
    );
    put(
        "records_total",
        "counter",
        "Records taken in.",
        c.records as f64,
    );
    put(
        "batches_rejected_total",
        "counter",
        "Batches refused whole.",
        c.rejected_batches as f64,
    );
    put(
        "internal_errors_total",
        "counter",
        "Calls that failed inside the learner (answered INTERNAL).",
        c.internal_errors as f64,
    );
    put(
        "episodes_evicted_total",
        "counter",
        "Open episodes forgotten (idle too long, or too many open).",
        c.evicted_episodes as f64,
    );
    put(
        "connections_refused_total",
        "counter",
        "gRPC connections closed as they came (the most were open).",
        c.refused_connections as f64,
    );
    out.push_str(
        "# HELP delayrl_records_dropped_total Records or packets not trained on, by reason: \
         duplicate (came twice or out of order), gap (never came), malformed, stale (policy lag).\n\
         # TYPE delayrl_records_dropped_total counter\n",
    );
    for (reason, n) in [
        ("duplicate", c.duplicates),
        ("gap", c.gaps),
        ("malformed", c.malformed),
        ("stale", c.stale),
    ] {
        out.push_str(&format!(
            "delayrl_records_dropped_total{{{labels},reason=\"{reason}\"}} {n}\n"
        ));
    }
    timings.update.render(
        &mut out,
        "update_seconds",
        "Time of one gradient update.",
        &labels,
    );
    timings.broadcast.render(
        &mut out,
        "policy_broadcast_seconds",
        "Time to publish one policy snapshot to every transport.",
        &labels,
    );
    out.push_str(&format!(
        "# HELP delayrl_build_info The learner's version.\n# TYPE delayrl_build_info gauge\n\
         delayrl_build_info{{{labels},version=\"{}\"}} 1\n",
        env!("CARGO_PKG_VERSION")
    ));
    out
}

/// The body of `GET /metrics`, or 503 while no status is there yet.
fn metrics_body(services: &dyn LearnerServices, timings: &Timings) -> axum::response::Response {
    use axum::response::IntoResponse;
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4",
        )],
        render(&services.status(), timings),
    )
        .into_response()
}

/// Serves `GET /metrics` and `GET /healthz` on `listen` until `stop` is cancelled
/// (hyper through axum on a runtime of its own: concurrent clients, bounded requests);
/// returns the address bound.
pub fn start(
    listen: SocketAddr,
    services: Arc<dyn LearnerServices>,
    timings: Arc<Timings>,
    stop: CancellationToken,
) -> std::io::Result<SocketAddr> {
    use axum::routing::get;
    let listener = std::net::TcpListener::bind(listen)?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("metrics")
        .enable_all()
        .build()?;
    std::thread::Builder::new()
        .name("metrics".into())
        .spawn(move || {
            runtime.block_on(async move {
                let listener = match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => l,
                    Err(e) => {
                        tracing::error!("metrics listener: {e}");
                        return;
                    }
                };
                let app = axum::Router::new()
                    .route(
                        "/metrics",
                        get(move || {
                            let (services, timings) = (services.clone(), timings.clone());
                            async move { metrics_body(services.as_ref(), &timings) }
                        }),
                    )
                    .route("/healthz", get(|| async { "ok\n" }))
                    .fallback(|| async {
                        (
                            axum::http::StatusCode::NOT_FOUND,
                            "served here: GET /metrics, GET /healthz\n",
                        )
                    });
                let served = axum::serve(listener, app)
                    .with_graceful_shutdown(stop.cancelled_owned())
                    .await;
                if let Err(e) = served {
                    tracing::warn!("metrics listener stopped: {e}");
                }
            });
        })?;
    Ok(addr)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_text_format_names_every_counter() {
        let st = v1::StatusResponse {
            run_id: "r\"1".into(),
            env_steps: 7,
            policy_version: 3,
            counters: Some(v1::RecordCounters {
                stale: 2,
                internal_errors: 1,
                ..Default::default()
            }),
            ..Default::default()
        };
        let timings = Timings::default();
        timings.update.observe(Duration::from_micros(300));
        timings.update.observe(Duration::from_millis(2));
        timings.update.observe(Duration::from_secs(20));
        let text = render(&st, &timings);
        assert!(
            text.contains("delayrl_env_steps_total{run_id=\"r\\\"1\"} 7\n"),
            "{text}"
        );
        assert!(text.contains("delayrl_policy_version{run_id=\"r\\\"1\"} 3\n"));
        assert!(
            text.contains("delayrl_records_dropped_total{run_id=\"r\\\"1\",reason=\"stale\"} 2\n")
        );
        assert!(
            text.contains("delayrl_records_dropped_total{run_id=\"r\\\"1\",reason=\"gap\"} 0\n")
        );
        assert!(text.contains("delayrl_internal_errors_total{run_id=\"r\\\"1\"} 1\n"));
        // Cumulative buckets: 300 µs is in le=0.0005 and above, 2 ms in le=0.0025 and
        // above, 20 s only in +Inf.
        let bucket = |le: &str| {
            let key = format!("delayrl_update_seconds_bucket{{run_id=\"r\\\"1\",le=\"{le}\"}} ");
            text.lines()
                .find_map(|l| l.strip_prefix(&key))
                .unwrap_or_else(|| panic!("no bucket {le}: {text}"))
                .to_owned()
        };
        assert_eq!(bucket("0.00025"), "0");
        assert_eq!(bucket("0.0005"), "1");
        assert_eq!(bucket("0.0025"), "2");
        assert_eq!(bucket("10"), "2");
        assert_eq!(bucket("+Inf"), "3");
        assert!(text.contains("delayrl_update_seconds_count{run_id=\"r\\\"1\"} 3\n"));
        assert!(text.contains("delayrl_policy_broadcast_seconds_count{run_id=\"r\\\"1\"} 0\n"));
        assert!(text.contains(&format!(
            "delayrl_build_info{{run_id=\"r\\\"1\",version=\"{}\"}} 1\n",
            env!("CARGO_PKG_VERSION")
        )));
        assert!(!text.contains("per_second"), "rates are for rate(): {text}");
        // Every family is declared once.
        assert_eq!(text.matches("# TYPE ").count(), 13);
    }

    struct Fixed;

    impl LearnerServices for Fixed {
        fn status(&self) -> v1::StatusResponse {
            v1::StatusResponse {
                run_id: "r".into(),
                env_steps: 42,
                ..Default::default()
            }
        }
        fn act_session(
            &self,
            _: &v1::ActStart,
        ) -> Result<Box<dyn delayrl_common::transport::grpc::ActSession>, tonic::Status> {
            Err(tonic::Status::unimplemented("not here"))
        }
    }

    /// One request (`Connection: close`), its whole answer; generous read timeout.
    fn get(addr: SocketAddr, request: &str) -> String {
        use std::io::{Read, Write};
        let mut conn = std::net::TcpStream::connect(addr).expect("connect");
        conn.set_read_timeout(Some(std::time::Duration::from_secs(20)))
            .expect("timeout");
        conn.write_all(request.as_bytes()).expect("send");
        let mut text = String::new();
        let _ = conn.read_to_string(&mut text);
        text
    }

    #[test]
    fn metrics_and_health_are_served_to_every_client_while_one_dawdles() {
        let stop = CancellationToken::new();
        let addr = start(
            "127.0.0.1:0".parse().expect("addr"),
            Arc::new(Fixed),
            Arc::default(),
            stop.clone(),
        )
        .expect("listen");
        // A client that trickles a request line and never ends it (the old one-thread
        // listener waited on it forever).
        let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let trickling = done.clone();
        let trickle = std::thread::spawn(move || {
            use std::io::Write;
            let Ok(mut c) = std::net::TcpStream::connect(addr) else {
                return;
            };
            while !trickling.load(std::sync::atomic::Ordering::Relaxed) {
                if c.write_all(b"G").is_err() {
                    return;
                }
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
        });
        std::thread::sleep(std::time::Duration::from_millis(200));
        let m = get(
            addr,
            "GET /metrics HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        );
        assert!(m.starts_with("HTTP/1.1 200 OK"), "{m}");
        assert!(
            m.contains("delayrl_env_steps_total{run_id=\"r\"} 42"),
            "{m}"
        );
        assert!(
            m.to_ascii_lowercase()
                .contains("content-type: text/plain; version=0.0.4"),
            "{m}"
        );
        let h = get(
            addr,
            "GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        );
        assert!(
            h.starts_with("HTTP/1.1 200 OK") && h.ends_with("ok\n"),
            "{h}"
        );
        let n = get(
            addr,
            "GET /other HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        );
        assert!(n.starts_with("HTTP/1.1 404"), "{n}");
        // A request with a header far beyond hyper's limits is refused, and the next
        // client is served.
        let huge = format!(
            "GET /metrics HTTP/1.1\r\nHost: x\r\nX-Big: {}\r\n\r\n",
            "a".repeat(1 << 20)
        );
        let refused = get(addr, &huge);
        assert!(!refused.starts_with("HTTP/1.1 200"), "{refused}");
        let again = get(
            addr,
            "GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
        );
        assert!(again.starts_with("HTTP/1.1 200 OK"), "{again}");
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        stop.cancel();
        let _ = trickle.join();
    }
}
