//! The fuzz targets' saved corpus (`fuzz/corpus/<target>/`), replayed through the
//! targets' bodies (`delayrl_tests::fuzz`) on the stable toolchain: every input that
//! libFuzzer kept, and every crash it found (fixed, and kept there), runs here without
//! a panic. `DELAYRL_WRITE_FUZZ_SEEDS=1` (re)writes the seed inputs into the corpus.

use std::path::{Path, PathBuf};

use delayrl_tests::fuzz;

/// A fuzz target's body.
type Body = fn(&[u8]);

const TARGETS: [(&str, Body); 4] = [
    ("ingest", fuzz::ingest),
    ("act", fuzz::act),
    ("config", fuzz::config),
    ("rollout_files", fuzz::rollout_files),
];

fn corpus(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fuzz/corpus")
        .join(target)
}

#[test]
fn every_saved_fuzz_input_runs_without_a_panic() {
    for (target, body) in TARGETS {
        let dir = corpus(target);
        if std::env::var_os("DELAYRL_WRITE_FUZZ_SEEDS").is_some() {
            std::fs::create_dir_all(&dir).expect("corpus dir");
            for (i, seed) in fuzz::seeds(target).iter().enumerate() {
                std::fs::write(dir.join(format!("seed-{i}")), seed).expect("seed");
            }
        }
        let mut inputs: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_file())
            .collect();
        inputs.sort();
        assert!(
            inputs.len() >= fuzz::seeds(target).len(),
            "{target}: the corpus lost its seeds"
        );
        for path in &inputs {
            let data = std::fs::read(path).expect("input");
            body(&data);
        }
        // The seeds themselves, as the code makes them now.
        for seed in fuzz::seeds(target) {
            body(&seed);
        }
    }
}

#[test]
fn the_seeds_reach_past_the_decoders() {
    // A seed that stopped at the decoder would fuzz nothing behind it: the first one
    // must get a whole episode through the checks.
    let seed = &fuzz::seeds("ingest")[0];
    assert!(fuzz::ingest_accepted(seed) >= 2, "batches accepted");
    // Likewise the first `Act` seed gets answers.
    assert!(
        fuzz::act_answered(&fuzz::seeds("act")[0]) >= 3,
        "observations answered"
    );
}
