//! The delay process: how old the newest observation the agent holds is, step by step.
//!
//! Pure code: no env, no clock. [`DelayProcess::start`] gives `δ_0`,
//! [`DelayProcess::advance`] gives `δ_t` for the next step.
//!
//! - `fixed`: `δ_t = T` for all `t`.
//! - `unfixed` (paper E.1/E.5, official code's default): `δ_0 = T`, then each step
//!   `δ_t = clip(δ_{t−1} + u, 0, T)` with `u` uniform on {−1, 0, +1}. The newest held
//!   index `t − δ_t` then advances by 2, 1 or 0 per step: packets are delivered in
//!   order and never overtake. The walk is doubly stochastic, so its long-run
//!   distribution is uniform on {0, …, T}.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};

/// Which delay model.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DelayKind {
    /// `δ_t = T`. The default.
    #[default]
    Fixed,
    /// A clipped ±1 random walk on `[0, T]`, starting at `T`.
    Unfixed,
}

impl std::fmt::Display for DelayKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            DelayKind::Fixed => "fixed",
            DelayKind::Unfixed => "unfixed",
        })
    }
}

/// The delay process of one env.
#[derive(Debug, Clone)]
pub struct DelayProcess {
    kind: DelayKind,
    max: u32,
    current: u32,
    rng: Pcg64,
}

impl DelayProcess {
    /// A process of `kind` bounded by `max` (`T`), drawing from a stream seeded by `seed`.
    pub fn new(kind: DelayKind, max: u32, seed: u64) -> Self {
        Self {
            kind,
            max,
            current: max,
            rng: Pcg64::seed_from_u64(seed),
        }
    }

    /// The kind.
    pub fn kind(&self) -> DelayKind {
        self.kind
    }

    /// `T`.
    pub fn max(&self) -> u32 {
        self.max
    }

    /// Starts an episode: `δ_0 = T` for both kinds.
    pub fn start(&mut self) -> u32 {
        self.current = self.max;
        self.current
    }

    /// The delay of the next step.
    pub fn advance(&mut self) -> u32 {
        if self.kind == DelayKind::Unfixed && self.max > 0 {
            let change: i64 = self.rng.random_range(-1..=1);
            self.current = (i64::from(self.current) + change).clamp(0, i64::from(self.max)) as u32;
        }
        self.current
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_is_constant() {
        let mut p = DelayProcess::new(DelayKind::Fixed, 4, 1);
        assert_eq!(p.start(), 4);
        assert!((0..100).all(|_| p.advance() == 4));
    }

    #[test]
    fn unfixed_starts_at_max_and_moves_by_at_most_one() {
        let mut p = DelayProcess::new(DelayKind::Unfixed, 5, 2);
        let mut prev = p.start();
        assert_eq!(prev, 5);
        for _ in 0..10_000 {
            let d = p.advance();
            assert!(d <= 5);
            assert!(d.abs_diff(prev) <= 1);
            prev = d;
        }
        let mut zero = DelayProcess::new(DelayKind::Unfixed, 0, 2);
        assert_eq!(zero.start(), 0);
        assert!((0..100).all(|_| zero.advance() == 0));
    }

    /// The walk's transition matrix on {0, …, T}: ±1 or stay with 1/3 each, clipped.
    fn transition(max: usize) -> Vec<Vec<f64>> {
        let mut m = vec![vec![0.0; max + 1]; max + 1];
        for (i, row) in m.iter_mut().enumerate() {
            for change in [-1i64, 0, 1] {
                let j = (i as i64 + change).clamp(0, max as i64) as usize;
                row[j] += 1.0 / 3.0;
            }
        }
        m
    }

    #[test]
    fn unfixed_long_run_matches_the_walk() {
        for max in [1usize, 3, 8] {
            // The stationary distribution, by power iteration from the start state T.
            let m = transition(max);
            let mut pi = vec![0.0; max + 1];
            pi[max] = 1.0;
            for _ in 0..20_000 {
                let mut next = vec![0.0; max + 1];
                for (i, p) in pi.iter().enumerate() {
                    for (j, q) in m[i].iter().enumerate() {
                        next[j] += p * q;
                    }
                }
                pi = next;
            }
            // Doubly stochastic: the stationary law is uniform.
            for p in &pi {
                assert!((p - 1.0 / (max + 1) as f64).abs() < 1e-9, "{pi:?}");
            }
            let n = 400_000;
            let mut counts = vec![0usize; max + 1];
            let mut moves = vec![[0usize; 3]; max + 1];
            let mut proc = DelayProcess::new(DelayKind::Unfixed, max as u32, 11);
            let mut prev = proc.start() as usize;
            for _ in 0..n {
                let d = proc.advance() as usize;
                counts[d] += 1;
                moves[prev][(d as i64 - prev as i64 + 1) as usize] += 1;
                prev = d;
            }
            for (d, c) in counts.iter().enumerate() {
                let freq = *c as f64 / n as f64;
                assert!(
                    (freq - pi[d]).abs() < 0.01,
                    "T={max} δ={d}: {freq} vs {}",
                    pi[d]
                );
            }
            // Empirical transitions match the matrix row by row.
            for (i, row) in moves.iter().enumerate() {
                let total: usize = row.iter().sum();
                for (k, count) in row.iter().enumerate() {
                    let j = (i as i64 + k as i64 - 1).clamp(0, max as i64) as usize;
                    if j as i64 != i as i64 + k as i64 - 1 {
                        continue; // a clipped move is counted as staying
                    }
                    let expected = if j == i { m[i][i] } else { m[i][j] };
                    let freq = *count as f64 / total as f64;
                    assert!(
                        (freq - expected).abs() < 0.02,
                        "T={max} {i}->{j}: {freq} vs {expected}"
                    );
                }
            }
        }
    }
}
