//! Shared build script of the delayrl crates that link native libraries.
//!
//! `deploy/bootstrap.sh` puts libtorch and MuJoCo under `.deps/`, and
//! `.cargo/config.toml` exports their folders as `LIBTORCH` and
//! `MUJOCO_DYNAMIC_LINK_DIR`. This script records both as rpaths of every binary,
//! test and example of the crate, so they start without `LD_LIBRARY_PATH`.
//!
//! With a CUDA libtorch (`deploy/bootstrap.sh --cuda`), the crates that use tch also
//! link `libtorch_cuda` explicitly: the linker would otherwise drop it as unneeded and
//! `tch::Cuda::is_available()` would report false.
//!
//! For the learner it also records what a run's `provenance.json` names of the build:
//! the git commit, whether the sources differed from it, and the rustc version
//! (`DELAYRL_COMMIT`, `DELAYRL_DIRTY`, `DELAYRL_RUSTC`; `unknown` outside a git checkout).

use std::env;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Crates whose binaries use libtorch.
const TORCH_CRATES: [&str; 2] = ["delayrl-learner", "delayrl-tests"];

fn main() {
    for (var, sub) in [("LIBTORCH", "lib"), ("MUJOCO_DYNAMIC_LINK_DIR", "")] {
        println!("cargo::rerun-if-env-changed={var}");
        if let Ok(dir) = env::var(var) {
            // The `.deps/` link itself, not its target: a rebuilt `.venv/` keeps it valid.
            let dir = PathBuf::from(dir).join(sub);
            println!("cargo::rustc-link-arg=-Wl,-rpath,{}", dir.display());
        }
    }
    let package = env::var("CARGO_PKG_NAME").unwrap_or_default();
    if let Ok(libtorch) = env::var("LIBTORCH") {
        let libtorch = PathBuf::from(libtorch);
        let lib = libtorch.join("lib");
        // Even the lean CPU set ships libtorch_cuda.so (without the CUDA libraries it
        // needs), so ask the bootstrap which set it installed.
        let flavour = libtorch.parent().map(|deps| deps.join("flavour"));
        println!(
            "cargo::rerun-if-changed={}",
            flavour
                .as_ref()
                .map_or(String::new(), |f| f.display().to_string())
        );
        let cuda = flavour
            .and_then(|f| std::fs::read_to_string(f).ok())
            .is_some_and(|f| f.trim() == "cuda");
        if TORCH_CRATES.contains(&package.as_str()) && cuda {
            println!("cargo::rustc-link-search=native={}", lib.display());
            println!("cargo::rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,-ltorch,--as-needed");
        }
    }
    if package == "delayrl-learner" {
        provenance();
    }
}

/// The folders and files whose contents make the binaries: a change there makes the tree
/// dirty (docs and results do not).
const SOURCES: [&str; 8] = [
    "Cargo.toml",
    "Cargo.lock",
    "common",
    "actor",
    "learner",
    "nn",
    "proto",
    "deploy/build-rpath.rs",
];

/// `git ARGS` in `root`, its trimmed stdout when it succeeds.
fn git(root: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(root)
        .args(args)
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_owned())
}

fn provenance() {
    let manifest = PathBuf::from(env::var("CARGO_MANIFEST_DIR").unwrap_or_default());
    let root = manifest.parent().unwrap_or(&manifest).to_owned();
    let commit = git(&root, &["rev-parse", "HEAD"]);
    let dirty = commit.as_ref().and_then(|_| {
        let mut args = vec![
            "--no-optional-locks",
            "status",
            "--porcelain",
            "--untracked-files=normal",
            "--",
        ];
        args.extend(SOURCES);
        git(&root, &args).map(|s| !s.is_empty())
    });
    // Rerun when a commit, a checkout or an edit of the sources could change either.
    if let Some(dir) = git(&root, &["rev-parse", "--absolute-git-dir"]) {
        let dir = PathBuf::from(dir);
        for f in ["HEAD", "index", "logs/HEAD", "packed-refs"] {
            println!("cargo::rerun-if-changed={}", dir.join(f).display());
        }
        if let Some(r) = git(&root, &["symbolic-ref", "-q", "HEAD"]) {
            println!("cargo::rerun-if-changed={}", dir.join(r).display());
        }
    }
    for s in SOURCES {
        println!("cargo::rerun-if-changed={}", root.join(s).display());
    }
    let rustc = Command::new(env::var("RUSTC").unwrap_or_else(|_| "rustc".into()))
        .arg("--version")
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned());
    println!(
        "cargo::rustc-env=DELAYRL_COMMIT={}",
        commit.unwrap_or_else(|| "unknown".into())
    );
    println!(
        "cargo::rustc-env=DELAYRL_DIRTY={}",
        dirty.map_or("unknown", |d| if d { "true" } else { "false" })
    );
    println!(
        "cargo::rustc-env=DELAYRL_RUSTC={}",
        rustc.unwrap_or_else(|| "unknown".into())
    );
}
