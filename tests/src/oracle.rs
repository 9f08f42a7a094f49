//! Gymnasium, driven through `tests/gym_oracle.py`, as the reference for parity.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, bail};

/// The project's Python: `$DELAYRL_PYTHON` (set for every cargo command by
/// `.cargo/config.toml`), else `.venv/bin/python` at the repository root.
pub fn python() -> PathBuf {
    std::env::var_os("DELAYRL_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join(".venv/bin/python"))
}

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("invariant: the tests crate sits in the repository root")
        .to_path_buf()
}

/// `tests/gym_oracle.py`.
pub fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("gym_oracle.py")
}

/// Runs `gym_oracle.py rollout` and parses its JSON lines.
pub fn gym_rollout(
    env: &str,
    seed: u64,
    init_state: Option<&Path>,
    actions: &Path,
    steps: Option<usize>,
) -> anyhow::Result<Vec<serde_json::Value>> {
    let mut cmd = Command::new(python());
    cmd.arg(script())
        .args(["rollout", "--env", env, "--seed"])
        .arg(seed.to_string())
        .arg("--actions")
        .arg(actions);
    if let Some(path) = init_state {
        cmd.arg("--init-state").arg(path);
    }
    if let Some(steps) = steps {
        cmd.arg("--steps").arg(steps.to_string());
    }
    let output = cmd
        .output()
        .with_context(|| format!("running {} (run deploy/bootstrap.sh)", python().display()))?;
    if !output.status.success() {
        bail!(
            "gym_oracle.py rollout --env {env} failed: {}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
    String::from_utf8(output.stdout)?
        .lines()
        .map(|line| serde_json::from_str(line).with_context(|| format!("oracle line {line}")))
        .collect()
}
