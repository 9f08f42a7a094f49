//! The learner's Prometheus text endpoint: `GET /metrics` on its own small HTTP/1.1
//! listener (`serve --metrics HOST:PORT`), answered from the same status board as the
//! gRPC `Status` call. Everything else is 404.

use std::io::{BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::time::Duration;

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
    out
}

fn answer(mut stream: TcpStream, services: &dyn LearnerServices) -> std::io::Result<()> {
    stream.set_read_timeout(Some(Duration::from_secs(2)))?;
    let mut line = String::new();
    BufReader::new(&stream).read_line(&mut line)?;
    let path = line.split_whitespace().nth(1).unwrap_or("");
    let (status, body) =
        if line.starts_with("GET ") && (path == "/metrics" || path.starts_with("/metrics?")) {
            ("200 OK", render(&services.status()))
        } else {
            ("404 Not Found", "only GET /metrics is served\n".to_owned())
        };
    write!(
        stream,
        "HTTP/1.1 {status}\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
}

/// Serves `GET /metrics` on `listen` until `stop` is cancelled; returns the address bound.
pub fn start(
    listen: SocketAddr,
    services: Arc<dyn LearnerServices>,
    stop: CancellationToken,
) -> std::io::Result<SocketAddr> {
    let listener = TcpListener::bind(listen)?;
    let addr = listener.local_addr()?;
    listener.set_nonblocking(true)?;
    std::thread::Builder::new()
        .name("metrics".into())
        .spawn(move || {
            while !stop.is_cancelled() {
                match listener.accept() {
                    Ok((stream, _)) => {
                        let _ = stream.set_nonblocking(false);
                        if let Err(e) = answer(stream, services.as_ref()) {
                            tracing::debug!("metrics request: {e}");
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    Err(e) => {
                        tracing::warn!("metrics listener: {e}");
                        std::thread::sleep(Duration::from_millis(100));
                    }
                }
            }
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
        assert_eq!(text.matches("# TYPE ").count(), 14);
    }
}
