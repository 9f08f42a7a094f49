//! The learner's HTTP endpoint (`serve --metrics HOST:PORT`): `GET /metrics`
//! (Prometheus text, from the same status board as the gRPC `Status` call) and
//! `GET /healthz`; everything else is 404. hyper (through axum) serves it: clients
//! concurrently, requests bounded by hyper's header limits.

use std::net::SocketAddr;
use std::sync::Arc;

use delayrl_common::transport::grpc::LearnerServices;
use delayrl_proto::v1;
use tokio_util::sync::CancellationToken;

/// The body of `GET /metrics` for a status.
pub fn render(st: &v1::StatusResponse) -> String {
    let c = st.counters.unwrap_or_default();
    let run = st.run_id.replace('\\', "\\\\").replace('"', "\\\"");
    let mut out = String::new();
    let mut put = |name: &str, kind: &str, help: &str, value: f64| {
        out.push_str(&format!(
            "# HELP delayrl_{name} {help}\n# TYPE delayrl_{name} {kind}\ndelayrl_{name}{{run_id=\"{run}\"}} {value}\n"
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
        "env_steps_per_second",
        "gauge",
        "Env steps inserted per second, last interval.",
        st.env_steps_per_s,
    );
    put(
        "updates_per_second",
        "gauge",
        "Updates per second, last interval.",
        st.updates_per_s,
    );
    put(
        "records_total",
        "counter",
        "Records taken in.",
        c.records as f64,
    );
    put(
        "record_duplicates_total",
        "counter",
        "Records or packets that came twice or out of order.",
        c.duplicates as f64,
    );
    put(
        "record_gaps_total",
        "counter",
        "Records or packets that never came.",
        c.gaps as f64,
    );
    put(
        "record_malformed_total",
        "counter",
        "Malformed records or batches.",
        c.malformed as f64,
    );
    put(
        "records_stale_total",
        "counter",
        "Records dropped for policy lag.",
        c.stale as f64,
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
    out
}

/// The body of `GET /metrics`, or 503 while no status is there yet.
fn metrics_body(services: &dyn LearnerServices) -> axum::response::Response {
    use axum::response::IntoResponse;
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4",
        )],
        render(&services.status()),
    )
        .into_response()
}

/// Serves `GET /metrics` and `GET /healthz` on `listen` until `stop` is cancelled
/// (hyper through axum on a runtime of its own: concurrent clients, bounded requests);
/// returns the address bound.
pub fn start(
    listen: SocketAddr,
    services: Arc<dyn LearnerServices>,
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
                            let services = services.clone();
                            async move { metrics_body(services.as_ref()) }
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
        let text = render(&st);
        assert!(
            text.contains("delayrl_env_steps_total{run_id=\"r\\\"1\"} 7\n"),
            "{text}"
        );
        assert!(text.contains("delayrl_policy_version{run_id=\"r\\\"1\"} 3\n"));
        assert!(text.contains("delayrl_records_stale_total{run_id=\"r\\\"1\"} 2\n"));
        assert!(text.contains("delayrl_internal_errors_total{run_id=\"r\\\"1\"} 1\n"));
        assert_eq!(text.matches("# TYPE ").count(), 15);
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
