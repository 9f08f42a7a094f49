//! The `delayrl-actor` binary for real: bad input and an absent learner end in one
//! `error:` line and a failure exit, never a panic trace.

use std::process::Command;

const ACTOR: &str = env!("CARGO_BIN_EXE_delayrl-actor");

fn errors(args: &[&str]) -> String {
    let out = Command::new(ACTOR)
        .args(args)
        .env_remove("DELAYRL_TOKEN")
        .output()
        .expect("delayrl-actor runs");
    assert_eq!(out.status.code(), Some(1), "{args:?}: {out:?}");
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!err.contains("panicked"), "{err}");
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(lines.len(), 1, "{err}");
    lines[0].to_owned()
}

#[test]
fn a_bad_learner_address_is_one_error_line() {
    for bad in ["tcp://x:1", "grpc://", "shm://"] {
        let e = errors(&["--learner", bad]);
        assert!(e.contains("--learner"), "{bad}: {e}");
    }
}

#[test]
fn an_unreadable_or_empty_token_is_one_error_line() {
    let e = errors(&[
        "--learner",
        "grpc://127.0.0.1:1",
        "--token-file",
        "/nonexistent/token",
    ]);
    assert!(
        e.contains("--token-file") && e.contains("/nonexistent/token"),
        "{e}"
    );
    let empty = std::env::temp_dir().join(format!("delayrl-empty-token-{}", std::process::id()));
    std::fs::write(&empty, "  \n").expect("token file");
    let path = empty.to_str().expect("utf-8 path");
    let e = errors(&["--learner", "grpc://127.0.0.1:1", "--token-file", path]);
    assert!(e.contains("empty"), "{e}");
    let _ = std::fs::remove_file(&empty);
}

#[test]
fn an_absent_learner_is_given_up_on() {
    // Port 1 on loopback: nothing listens there.
    let e = errors(&["--learner", "grpc://127.0.0.1:1", "--give-up-after", "1"]);
    assert!(e.contains("gave up"), "{e}");
}
