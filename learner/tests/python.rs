//! The Python package's own test suite (`python/tests`, pytest) as one test of the
//! workspace: `cargo test --workspace` runs it against the binaries it has just built
//! (`DELAYRL_BIN_DIR`), with the `.venv` Python the bootstrap set up (`DELAYRL_PYTHON`,
//! the package installed editable, so pytest reads the sources).

use std::path::{Path, PathBuf};
use std::process::Command;

const LEARNER: &str = env!("CARGO_BIN_EXE_delayrl-learner");

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace root")
        .to_owned()
}

/// `$DELAYRL_PYTHON` (set for cargo by `.cargo/config.toml`), relative to the
/// workspace root unless absolute.
fn python() -> PathBuf {
    let python = std::env::var("DELAYRL_PYTHON").unwrap_or_else(|_| ".venv/bin/python".into());
    if Path::new(&python).is_absolute() {
        PathBuf::from(python)
    } else {
        root().join(python)
    }
}

/// The number before "passed" in pytest's summary line ("12 passed, 1 skipped in 3.2s").
fn passed(output: &str) -> u64 {
    output
        .lines()
        .rev()
        .find_map(|line| {
            let words: Vec<&str> = line.split([' ', ',']).filter(|w| !w.is_empty()).collect();
            words
                .windows(2)
                .find(|w| w[1] == "passed")
                .and_then(|w| w[0].parse().ok())
        })
        .unwrap_or(0)
}

#[test]
fn the_python_package_passes_its_tests() {
    let bin_dir = Path::new(LEARNER).parent().expect("the binaries' folder");
    // The other crates' binaries, which the workspace's test command builds beside this
    // package's (run alone, this test needs `cargo build --workspace --bins` first).
    for bin in ["delayrl-actor", "delayrl-env"] {
        assert!(
            bin_dir.join(bin).exists(),
            "{} is missing: build it first (cargo test --workspace does)",
            bin_dir.join(bin).display()
        );
    }
    let out = Command::new(python())
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
        .arg(root().join("python/tests"))
        .env("DELAYRL_BIN_DIR", bin_dir)
        .current_dir(root())
        .output()
        .unwrap_or_else(|e| panic!("{}: {e} (run deploy/bootstrap.sh)", python().display()));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "pytest failed ({}):\n{text}",
        out.status
    );
    assert!(passed(&text) > 0, "pytest passed no test:\n{text}");
}
