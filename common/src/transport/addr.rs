//! Where a learner is: `grpc://HOST:PORT`, `grpcs://HOST:PORT` (TLS) or `shm://RUN_ID`,
//! and what a run id may be.

use std::fmt;

use super::TransportError;

/// Where a learner is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LearnerAddr {
    /// gRPC at `host:port`, plain HTTP/2.
    Grpc(String),
    /// gRPC over TLS at `host:port`.
    Grpcs(String),
    /// iceoryx2 shared memory of the run with this id (same host, same uid).
    Shm(String),
}

impl fmt::Display for LearnerAddr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LearnerAddr::Grpc(hp) => write!(f, "grpc://{hp}"),
            LearnerAddr::Grpcs(hp) => write!(f, "grpcs://{hp}"),
            LearnerAddr::Shm(run) => write!(f, "shm://{run}"),
        }
    }
}

impl std::str::FromStr for LearnerAddr {
    type Err = TransportError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |reason: &str| TransportError::Address {
            addr: s.to_owned(),
            reason: reason.to_owned(),
        };
        let host_port = |rest: &str, scheme: &str| {
            let (host, port) = rest
                .rsplit_once(':')
                .ok_or_else(|| bad(&format!("expected {scheme}://HOST:PORT")))?;
            if host.is_empty() || port.parse::<u16>().is_err() {
                return Err(bad(&format!(
                    "expected {scheme}://HOST:PORT with a port number"
                )));
            }
            Ok(rest.to_owned())
        };
        if let Some(rest) = s.strip_prefix("grpc://") {
            Ok(LearnerAddr::Grpc(host_port(rest, "grpc")?))
        } else if let Some(rest) = s.strip_prefix("grpcs://") {
            Ok(LearnerAddr::Grpcs(host_port(rest, "grpcs")?))
        } else if let Some(run) = s.strip_prefix("shm://") {
            valid_run_id(run).map_err(|r| bad(&r))?;
            Ok(LearnerAddr::Shm(run.to_owned()))
        } else {
            Err(bad(
                "expected grpc://HOST:PORT, grpcs://HOST:PORT or shm://RUN_ID",
            ))
        }
    }
}

/// A run id names shared-memory services: letters, digits, `-`, `_`, `.`; 1–64 long.
pub fn valid_run_id(id: &str) -> Result<(), String> {
    if id.is_empty() || id.len() > 64 {
        return Err(format!("run id {id:?} must be 1 to 64 characters"));
    }
    if let Some(c) = id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')))
    {
        return Err(format!(
            "run id {id:?} holds {c:?}; use letters, digits, '-', '_' or '.'"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_or_say_what_is_wrong() {
        assert_eq!(
            "grpc://127.0.0.1:50051".parse::<LearnerAddr>(),
            Ok(LearnerAddr::Grpc("127.0.0.1:50051".into()))
        );
        assert_eq!(
            "grpcs://learner.lan:443".parse::<LearnerAddr>(),
            Ok(LearnerAddr::Grpcs("learner.lan:443".into()))
        );
        assert_eq!(
            "shm://run-1".parse::<LearnerAddr>(),
            Ok(LearnerAddr::Shm("run-1".into()))
        );
        for bad in [
            "http://x:1",
            "grpc://host",
            "grpc://:5",
            "grpcs://host",
            "grpcs://h:port",
            "shm://a b",
            "shm://",
        ] {
            let e = bad.parse::<LearnerAddr>().expect_err(bad).to_string();
            assert!(e.contains(bad), "{e}");
        }
    }
}
