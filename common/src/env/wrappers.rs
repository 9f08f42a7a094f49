//! Probabilistic and action-delay wrappers: `Env` in, `Env` out, by delegation.
//!
//! - [`ObsNoise`]: Gaussian noise `N(0, σ²)` added to every observation (paper E.1 (4)).
//! - [`NoisyAction`]: `N(0, σ)` scaled to each dimension's half-range added to the
//!   action before the env applies it (paper F.5; default σ = 0.3).
//! - [`StickyAction`]: with probability `p` the env applies the previous applied
//!   action instead of the new one (paper F.6; default p = 0.3).
//! - [`ActionDelay`]: the env applies the action issued `T_a` steps ago; a default
//!   action (zeros unless configured) before that (paper Theorem 2.1).
//!
//! Each wrapper owns a PCG64 stream seeded at construction, so a stack built with the
//! same seeds behaves the same. None of them knows about observation delay; the
//! order in which [`crate::spec::EnvSpec`] stacks them is documented there.

use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

use super::{BoxSpace, Env, EnvError, Info, PhysicsState, Step};

/// Adds `N(0, σ²)` to every observation the inner env returns.
#[derive(Debug)]
pub struct ObsNoise<E> {
    inner: E,
    sigma: f64,
    rng: Pcg64,
}

impl<E: Env> ObsNoise<E> {
    /// Wraps `inner`; `sigma` must be finite and ≥ 0 (checked by the spec).
    pub fn new(inner: E, sigma: f64, seed: u64) -> Self {
        Self {
            inner,
            sigma,
            rng: Pcg64::seed_from_u64(seed),
        }
    }

    fn perturb(&mut self, obs: &mut [f64]) {
        for v in obs {
            *v += self.sigma * self.rng.sample::<f64, _>(StandardNormal);
        }
    }
}

impl<E: Env> Env for ObsNoise<E> {
    delegate_env!();

    fn reset(&mut self, seed: Option<u64>) -> Result<(Vec<f64>, Info), EnvError> {
        let (mut obs, info) = self.inner.reset(seed)?;
        self.perturb(&mut obs);
        Ok((obs, info))
    }

    fn reset_to(&mut self, state: &PhysicsState) -> Result<(Vec<f64>, Info), EnvError> {
        let (mut obs, info) = self.inner.reset_to(state)?;
        self.perturb(&mut obs);
        Ok((obs, info))
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        let mut step = self.inner.step(action)?;
        self.perturb(&mut step.obs);
        Ok(step)
    }
}

/// Checks an action's width and finiteness before a wrapper transforms it, so bad
/// actions are rejected exactly as the bare env would reject them.
fn validate(space: &BoxSpace, id: &str, action: &[f64]) -> Result<(), EnvError> {
    if action.len() != space.dim() {
        return Err(EnvError::ActionWidth {
            id: id.to_owned(),
            expected: space.dim(),
            got: action.len(),
        });
    }
    if let Some(index) = action.iter().position(|v| !v.is_finite()) {
        return Err(EnvError::NonFiniteAction {
            index,
            value: action[index],
        });
    }
    Ok(())
}

/// Adds `σ · half_range · N(0, 1)` to each action dimension (the env then clips).
#[derive(Debug)]
pub struct NoisyAction<E> {
    inner: E,
    sigma: f64,
    half_range: Vec<f64>,
    rng: Pcg64,
    buf: Vec<f64>,
}

impl<E: Env> NoisyAction<E> {
    /// Wraps `inner`; `sigma` is relative to the action half-range.
    pub fn new(inner: E, sigma: f64, seed: u64) -> Self {
        let space = inner.action_space();
        let half_range = space
            .low()
            .iter()
            .zip(space.high())
            .map(|(l, h)| (h - l) / 2.0)
            .collect();
        Self {
            buf: vec![0.0; space.dim()],
            inner,
            sigma,
            half_range,
            rng: Pcg64::seed_from_u64(seed),
        }
    }
}

impl<E: Env> Env for NoisyAction<E> {
    delegate_env!();

    fn reset(&mut self, seed: Option<u64>) -> Result<(Vec<f64>, Info), EnvError> {
        self.inner.reset(seed)
    }

    fn reset_to(&mut self, state: &PhysicsState) -> Result<(Vec<f64>, Info), EnvError> {
        self.inner.reset_to(state)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        validate(self.inner.action_space(), self.inner.id(), action)?;
        for ((b, a), h) in self.buf.iter_mut().zip(action).zip(&self.half_range) {
            *b = a + self.sigma * h * self.rng.sample::<f64, _>(StandardNormal);
        }
        self.inner.step(&self.buf)
    }
}

/// With probability `p`, applies the previously applied action instead of the new one.
#[derive(Debug)]
pub struct StickyAction<E> {
    inner: E,
    p: f64,
    rng: Pcg64,
    previous: Option<Vec<f64>>,
}

impl<E: Env> StickyAction<E> {
    /// Wraps `inner`; `p` in [0, 1] (checked by the spec).
    pub fn new(inner: E, p: f64, seed: u64) -> Self {
        Self {
            inner,
            p,
            rng: Pcg64::seed_from_u64(seed),
            previous: None,
        }
    }
}

impl<E: Env> Env for StickyAction<E> {
    delegate_env!();

    fn reset(&mut self, seed: Option<u64>) -> Result<(Vec<f64>, Info), EnvError> {
        self.previous = None;
        self.inner.reset(seed)
    }

    fn reset_to(&mut self, state: &PhysicsState) -> Result<(Vec<f64>, Info), EnvError> {
        self.previous = None;
        self.inner.reset_to(state)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        validate(self.inner.action_space(), self.inner.id(), action)?;
        // Draw every step, sticky or not, so the stream does not depend on the actions.
        let stick = self.rng.random_bool(self.p);
        let applied = match &mut self.previous {
            Some(previous) if stick => previous,
            slot => {
                let previous = slot.get_or_insert_with(Vec::new);
                previous.clear();
                previous.extend_from_slice(action);
                previous
            }
        };
        self.inner.step(applied)
    }
}

/// The env applies the action issued `delay` steps ago; before that, `default`.
#[derive(Debug)]
pub struct ActionDelay<E> {
    inner: E,
    delay: usize,
    default: Vec<f64>,
    /// Issued actions not yet applied, oldest first; refilled with `default` on reset.
    queue: std::collections::VecDeque<Vec<f64>>,
}

impl<E: Env> ActionDelay<E> {
    /// Wraps `inner`; `default` must have the action width (checked by the spec).
    pub fn new(inner: E, delay: usize, default: Vec<f64>) -> Self {
        let queue = std::iter::repeat_n(default.clone(), delay).collect();
        Self {
            inner,
            delay,
            default,
            queue,
        }
    }

    fn refill(&mut self) {
        self.queue.clear();
        self.queue
            .extend(std::iter::repeat_n(self.default.clone(), self.delay));
    }
}

impl<E: Env> Env for ActionDelay<E> {
    delegate_env!();

    fn reset(&mut self, seed: Option<u64>) -> Result<(Vec<f64>, Info), EnvError> {
        let out = self.inner.reset(seed)?;
        self.refill();
        Ok(out)
    }

    fn reset_to(&mut self, state: &PhysicsState) -> Result<(Vec<f64>, Info), EnvError> {
        let out = self.inner.reset_to(state)?;
        self.refill();
        Ok(out)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        if self.delay == 0 {
            return self.inner.step(action);
        }
        validate(self.inner.action_space(), self.inner.id(), action)?;
        let applied = self
            .queue
            .pop_front()
            .expect("invariant: the queue holds `delay` actions between steps");
        match self.inner.step(&applied) {
            Ok(step) => {
                let mut slot = applied;
                slot.clear();
                slot.extend_from_slice(action);
                self.queue.push_back(slot);
                Ok(step)
            }
            Err(e) => {
                // Nothing was applied: put the action back where it was.
                self.queue.push_front(applied);
                Err(e)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A one-dimensional env whose observation is the last applied action and whose
    /// reward is the step count: enough to see exactly what each wrapper applied.
    #[derive(Debug)]
    struct Echo {
        obs_space: BoxSpace,
        action_space: BoxSpace,
        t: u32,
    }

    impl Echo {
        fn new() -> Self {
            Self {
                obs_space: BoxSpace::unbounded(1),
                action_space: BoxSpace::new(vec![-10.0], vec![10.0]),
                t: 0,
            }
        }
    }

    impl Env for Echo {
        fn id(&self) -> &str {
            "Echo"
        }
        fn observation_space(&self) -> &BoxSpace {
            &self.obs_space
        }
        fn action_space(&self) -> &BoxSpace {
            &self.action_space
        }
        fn dt(&self) -> f64 {
            1.0
        }
        fn reset(&mut self, _seed: Option<u64>) -> Result<(Vec<f64>, Info), EnvError> {
            self.t = 0;
            Ok((vec![0.0], Info::new()))
        }
        fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
            self.t += 1;
            Ok(Step {
                obs: action.to_vec(),
                reward: f64::from(self.t),
                terminated: false,
                truncated: false,
                info: Info::new(),
            })
        }
    }

    #[test]
    fn action_delay_applies_the_action_issued_k_steps_ago() {
        let mut env = ActionDelay::new(Echo::new(), 2, vec![-1.0]);
        env.reset(None).expect("reset");
        let applied: Vec<f64> = (1..=5)
            .map(|a| env.step(&[f64::from(a)]).expect("step").obs[0])
            .collect();
        assert_eq!(applied, [-1.0, -1.0, 1.0, 2.0, 3.0]);
        env.reset(None).expect("reset");
        assert_eq!(
            env.step(&[9.0]).expect("step").obs,
            [-1.0],
            "reset refills defaults"
        );
        assert!(env.step(&[f64::NAN]).is_err());
        assert_eq!(env.step(&[7.0]).expect("step").obs, [-1.0]);
        assert_eq!(
            env.step(&[5.0]).expect("step").obs,
            [9.0],
            "a rejected action is not queued"
        );
        assert_eq!(env.step(&[5.0]).expect("step").obs, [7.0]);
    }

    #[test]
    fn sticky_action_repeats_with_probability_p() {
        let mut env = StickyAction::new(Echo::new(), 0.3, 5);
        env.reset(None).expect("reset");
        let n = 20_000;
        let mut sticks = 0;
        let mut previous = env.step(&[0.0]).expect("step").obs[0];
        for i in 1..n {
            let applied = env.step(&[f64::from(i)]).expect("step").obs[0];
            if applied == previous {
                sticks += 1;
            } else {
                assert_eq!(applied, f64::from(i));
            }
            previous = applied;
        }
        let rate = f64::from(sticks) / f64::from(n - 1);
        assert!((rate - 0.3).abs() < 0.02, "stick rate {rate}");
        let mut never = StickyAction::new(Echo::new(), 0.0, 5);
        never.reset(None).expect("reset");
        for i in 0..100 {
            assert_eq!(
                never.step(&[f64::from(i)]).expect("step").obs[0],
                f64::from(i)
            );
        }
    }

    #[test]
    fn noisy_action_scales_to_the_half_range() {
        let mut env = NoisyAction::new(Echo::new(), 0.3, 9);
        env.reset(None).expect("reset");
        let n = 20_000;
        let noise: Vec<f64> = (0..n)
            .map(|_| env.step(&[1.0]).expect("step").obs[0] - 1.0)
            .collect();
        let mean = noise.iter().sum::<f64>() / n as f64;
        let std = (noise.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        assert!(mean.abs() < 0.1, "mean {mean}");
        assert!((std - 3.0).abs() < 0.1, "std {std} (0.3 x half-range 10)");
    }

    #[test]
    fn obs_noise_perturbs_observations_only() {
        let mut env = ObsNoise::new(Echo::new(), 0.2, 4);
        let (obs, _) = env.reset(None).expect("reset");
        assert_ne!(obs, [0.0]);
        let n = 20_000;
        let mut sum_sq = 0.0;
        for t in 1..=n {
            let step = env.step(&[2.0]).expect("step");
            assert_eq!(step.reward, f64::from(t));
            sum_sq += (step.obs[0] - 2.0).powi(2);
        }
        let std = (sum_sq / f64::from(n)).sqrt();
        assert!((std - 0.2).abs() < 0.01, "std {std}");
    }

    #[test]
    fn same_seed_same_stream() {
        let run = |seed| {
            let mut env = NoisyAction::new(StickyAction::new(Echo::new(), 0.5, seed), 0.3, seed);
            env.reset(None).expect("reset");
            (0..50)
                .map(|i| env.step(&[f64::from(i) / 10.0]).expect("step").obs[0])
                .collect::<Vec<_>>()
        };
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
    }
}
