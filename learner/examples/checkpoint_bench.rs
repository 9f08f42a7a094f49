//! What keeping the replay in a checkpoint costs: a buffer of N steps shaped like
//! HalfCheetah-v4 (obs 17, action 6, 1000-step episodes), written as `replay.bin`,
//! checksummed (CRC-32C, as `CHECKSUMS` does) and read back.
//! `cargo run --release -p delayrl-learner --example checkpoint_bench -- [N] [DIR]`
use std::time::Instant;

use delayrl_common::delay::StartPolicy;
use delayrl_common::record::EpisodeKey;
use delayrl_learner::reconcile::ReconciledStep;
use delayrl_learner::replay::{Replay, ReplayConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let n: usize = args.next().map_or(Ok(1_000_000), |a| a.parse())?;
    let dir = std::path::PathBuf::from(args.next().unwrap_or_else(|| "/tmp".into()));
    let cfg = ReplayConfig {
        capacity: n,
        obs_dim: 17,
        action_dim: 6,
        history: 4,
        action_delay: 0,
        window: 0,
        start: StartPolicy::RepeatFirst,
    };
    let mut replay = Replay::new(cfg.clone());
    for i in 0..n as u64 {
        let (episode_id, step) = (i / 1001, i % 1001);
        replay.insert(&ReconciledStep {
            key: EpisodeKey {
                actor_id: 1,
                env_id: 0,
                episode_id,
            },
            step,
            state: (0..17).map(|k| (i * 17 + k) as f64 * 1e-3).collect(),
            delay: 4,
            action: (step < 1000).then(|| vec![0.25; 6]),
            reward: 1.0,
            terminated: false,
            truncated: step == 999,
            policy_version: 0,
        });
    }
    let path = dir.join("replay-bench.bin");
    let t = Instant::now();
    let mut w = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&path)?);
    replay.write_to(&mut w)?;
    std::io::Write::flush(&mut w)?;
    w.get_ref().sync_all()?;
    drop(w);
    let write_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let bytes = std::fs::read(&path)?;
    let crc = delayrl_learner::tensorboard::crc32c(&bytes);
    let crc_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut back = Replay::new(cfg);
    back.read_from(&mut bytes.as_slice())?;
    let read_s = t.elapsed().as_secs_f64();
    assert_eq!(back.inserted(), replay.inserted());
    println!(
        "{n} steps: replay.bin {:.1} MiB ({:.1} B/step); write+fsync {write_s:.2} s, read+CRC-32C {crc_s:.2} s (crc {crc:08x}), load {read_s:.2} s",
        bytes.len() as f64 / (1 << 20) as f64,
        bytes.len() as f64 / n as f64
    );
    std::fs::remove_file(&path)?;
    Ok(())
}
