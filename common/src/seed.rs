//! Every random stream of a run, derived from one seed in one place.
//!
//! | [`Stream`] | seed, from the seed `s` it derives from |
//! |---|---|
//! | `Env(i)`: env `i` of a vector seeded `s` (its wrappers and first reset) | `s + i` |
//! | `Wrapper(w)`: wrapper `w` of an env stack seeded `s` (obs noise 1, sticky 2, noisy 3, the delay process 4) | SplitMix64 finaliser of `s ^ w·0x9E3779B97F4A7C15` |
//! | `Actor(id)`: actor process `id` of a run seeded `s` | `s + id·1 000 003` |
//! | `ActorWarmup`: an actor's uniform warm-up actions, from its own seed | `s ^ 0xAC7` |
//! | `ResumedEnvs(k)`: a one-process run's envs when it resumes at env step `k` (0 for a fresh run) | `s + k` |
//! | `AgentNoise`: the agent's sampling noise (checkpointed with it) | `s ^ 0xA6E7` |
//! | `Replay`: replay sampling (and a one-process run's warm-up actions) | `s ^ 0x5EED` |
//! | `Evaluation(k)`: the evaluation episodes at env step `k` | `s + 1 000 000 + k` |
//! | `ActSession(n)`: the `n`-th `Act` session of a learner | `s + 7919·(n + 1)` |
//!
//! The formulas are the ones every stream has used since it was written, gathered
//! here so that no caller makes up its own (and runs stay reproducible across the
//! change).

/// A random stream of a run (see the module table).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Env `i` of a vector.
    Env(u64),
    /// Wrapper `w` of an env stack.
    Wrapper(u64),
    /// Actor process `id`.
    Actor(u32),
    /// An actor's warm-up actions.
    ActorWarmup,
    /// A one-process run's envs, resumed at env step `k`.
    ResumedEnvs(u64),
    /// The agent's noise.
    AgentNoise,
    /// Replay sampling.
    Replay,
    /// The evaluation at env step `k`.
    Evaluation(u64),
    /// The `n`-th `Act` session.
    ActSession(u64),
}

/// The seed of `stream` from `seed`.
pub fn derive(seed: u64, stream: Stream) -> u64 {
    match stream {
        Stream::Env(i) => seed.wrapping_add(i),
        Stream::Wrapper(w) => {
            let mut z = seed ^ w.wrapping_mul(0x9E37_79B9_7F4A_7C15);
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        Stream::Actor(id) => seed.wrapping_add(u64::from(id).wrapping_mul(1_000_003)),
        Stream::ActorWarmup => seed ^ 0xAC7,
        Stream::ResumedEnvs(k) => seed.wrapping_add(k),
        Stream::AgentNoise => seed ^ 0xA6E7,
        Stream::Replay => seed ^ 0x5EED,
        Stream::Evaluation(k) => seed.wrapping_add(1_000_000u64.wrapping_add(k)),
        Stream::ActSession(n) => seed.wrapping_add(7919u64.wrapping_mul(n.wrapping_add(1))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_differ_and_keep_their_formulas() {
        let s = 42;
        let all = [
            Stream::Env(1),
            Stream::Wrapper(1),
            Stream::Wrapper(2),
            Stream::Actor(1),
            Stream::ActorWarmup,
            Stream::AgentNoise,
            Stream::Replay,
            Stream::Evaluation(0),
            Stream::ActSession(0),
        ];
        let seeds: std::collections::BTreeSet<u64> = all.iter().map(|x| derive(s, *x)).collect();
        assert_eq!(seeds.len(), all.len(), "every stream its own seed");
        // The formulas runs have been reproduced with (changing one changes every run).
        assert_eq!(derive(7, Stream::Env(3)), 10);
        assert_eq!(derive(7, Stream::Actor(2)), 2_000_013);
        assert_eq!(derive(7, Stream::Evaluation(5000)), 1_005_007);
        assert_eq!(derive(7, Stream::ActSession(0)), 7926);
        assert_eq!(derive(0, Stream::AgentNoise), 0xA6E7);
        assert_ne!(derive(7, Stream::Wrapper(1)), derive(8, Stream::Wrapper(1)));
    }
}
