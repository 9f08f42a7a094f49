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

use std::env;
use std::path::PathBuf;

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
}
