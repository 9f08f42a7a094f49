//! Shared build script of the delayrl crates that link native libraries.
//!
//! `deploy/bootstrap.sh` puts libtorch and MuJoCo under `.deps/`, and
//! `.cargo/config.toml` exports their folders as `LIBTORCH` and
//! `MUJOCO_DYNAMIC_LINK_DIR`. This script records both as rpaths of every binary,
//! test and example of the crate, so they start without `LD_LIBRARY_PATH`.

use std::env;
use std::path::PathBuf;

fn main() {
    for (var, sub) in [("LIBTORCH", "lib"), ("MUJOCO_DYNAMIC_LINK_DIR", "")] {
        println!("cargo::rerun-if-env-changed={var}");
        if let Ok(dir) = env::var(var) {
            let dir = PathBuf::from(dir).join(sub);
            // The `.deps/` link itself, not its target: a rebuilt `.venv/` keeps it valid.
            println!("cargo::rustc-link-arg=-Wl,-rpath,{}", dir.display());
        }
    }
}
