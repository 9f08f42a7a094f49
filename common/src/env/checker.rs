//! An env checker in the spirit of Gymnasium's `env_checker.check_env`.
//!
//! [`check_env`] builds two instances of a task through a constructor and checks
//! what every env of this project must satisfy: bounded, finite action space;
//! `reset(seed)` deterministic and seed-sensitive; `reset(None)` continuing the
//! seeded stream; `step` deterministic under the same seed and actions; every
//! observation of the right width and inside the observation space; finite rewards;
//! out-of-range actions clipped exactly as the action space says; bad actions
//! rejected with an error rather than a panic.

use rand::SeedableRng;
use rand_pcg::Pcg64;

use super::{Env, EnvError};

/// Why an env failed a check.
#[derive(Debug, thiserror::Error)]
pub enum CheckError {
    /// The env returned an error where none was expected.
    #[error("{id}: {during}: {source}")]
    Env {
        /// The env id.
        id: String,
        /// The call that failed.
        during: &'static str,
        /// The env's error.
        #[source]
        source: EnvError,
    },
    /// A property does not hold.
    #[error("{id}: {what}")]
    Violated {
        /// The env id.
        id: String,
        /// The property and how it failed.
        what: String,
    },
}

/// What the checker saw, for reports.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckReport {
    /// Steps taken per instance.
    pub steps: usize,
    /// Episodes that ended (terminated or truncated) during the stepping check.
    pub episodes_ended: usize,
}

/// Runs every check on envs built by `make`, stepping `steps` times.
pub fn check_env<E: Env>(
    make: impl Fn() -> Result<E, EnvError>,
    steps: usize,
) -> Result<CheckReport, CheckError> {
    let mut a = make().map_err(|source| CheckError::Env {
        id: "<constructor>".into(),
        during: "construction",
        source,
    })?;
    let id = a.id().to_owned();
    let env_err = |during| {
        let id = id.clone();
        move |source| CheckError::Env { id, during, source }
    };
    let violated = |what: String| CheckError::Violated {
        id: id.clone(),
        what,
    };
    let mut b = make().map_err(env_err("construction"))?;

    // Spaces.
    let action_space = a.action_space().clone();
    let obs_space = a.observation_space().clone();
    if action_space.dim() == 0 || !action_space.is_bounded() {
        return Err(violated(format!(
            "action space must be bounded and non-empty, got dim {}",
            action_space.dim()
        )));
    }
    if obs_space.dim() == 0 {
        return Err(violated("observation space is empty".into()));
    }
    if !a.dt().is_finite() || a.dt() <= 0.0 {
        return Err(violated(format!("dt must be positive, got {}", a.dt())));
    }

    // Stepping before the first reset is an error, not a panic.
    let zeros = vec![0.0; action_space.dim()];
    if a.step(&zeros).is_ok() {
        return Err(violated("step before reset succeeded".into()));
    }

    // reset(seed) determinism and seed sensitivity.
    let (obs_a, _) = a.reset(Some(7)).map_err(env_err("reset(Some(7))"))?;
    let (obs_b, _) = b.reset(Some(7)).map_err(env_err("reset(Some(7))"))?;
    check_obs(&obs_space, &obs_a, "reset").map_err(&violated)?;
    if obs_a != obs_b {
        return Err(violated(
            "reset(Some(7)) differs between two instances".into(),
        ));
    }
    let (obs_again, _) = a.reset(Some(7)).map_err(env_err("reset(Some(7))"))?;
    if obs_again != obs_a {
        return Err(violated(
            "reset(Some(7)) twice on one instance differs".into(),
        ));
    }
    let (obs_other, _) = b.reset(Some(8)).map_err(env_err("reset(Some(8))"))?;
    if obs_other == obs_a {
        return Err(violated("reset(Some(8)) equals reset(Some(7))".into()));
    }
    // reset(None) continues the seeded stream: same on both, different from the seed's.
    a.reset(Some(11)).map_err(env_err("reset(Some(11))"))?;
    b.reset(Some(11)).map_err(env_err("reset(Some(11))"))?;
    let (next_a, _) = a.reset(None).map_err(env_err("reset(None)"))?;
    let (next_b, _) = b.reset(None).map_err(env_err("reset(None)"))?;
    if next_a != next_b {
        return Err(violated("reset(None) after the same seed differs".into()));
    }

    // step determinism, containment, finiteness.
    let mut rng = Pcg64::seed_from_u64(2024);
    a.reset(Some(3)).map_err(env_err("reset(Some(3))"))?;
    b.reset(Some(3)).map_err(env_err("reset(Some(3))"))?;
    let mut episodes_ended = 0;
    for t in 0..steps {
        let action = action_space.sample(&mut rng);
        let sa = a.step(&action).map_err(env_err("step"))?;
        let sb = b.step(&action).map_err(env_err("step"))?;
        if sa != sb {
            return Err(violated(format!(
                "step {t}: two instances with the same seed and actions differ"
            )));
        }
        check_obs(&obs_space, &sa.obs, "step").map_err(&violated)?;
        if !sa.reward.is_finite() {
            return Err(violated(format!(
                "step {t}: reward {} is not finite",
                sa.reward
            )));
        }
        if sa.terminated || sa.truncated {
            episodes_ended += 1;
            let seed = Some(100 + t as u64);
            a.reset(seed).map_err(env_err("reset"))?;
            b.reset(seed).map_err(env_err("reset"))?;
        }
    }

    // Out-of-range actions are clipped: the same as stepping the clipped action.
    a.reset(Some(5)).map_err(env_err("reset(Some(5))"))?;
    b.reset(Some(5)).map_err(env_err("reset(Some(5))"))?;
    let wild: Vec<f64> = (0..action_space.dim())
        .map(|i| if i % 2 == 0 { 1e3 } else { -1e3 })
        .collect();
    let mut clipped = wild.clone();
    action_space.clip_in_place(&mut clipped);
    let sa = a
        .step(&wild)
        .map_err(env_err("step(out-of-range action)"))?;
    let sb = b.step(&clipped).map_err(env_err("step(clipped action)"))?;
    if sa != sb {
        return Err(violated(
            "an out-of-range action does not act as its clipped value".into(),
        ));
    }

    // Bad actions are errors, and leave the episode usable.
    let mut nan = zeros.clone();
    nan[0] = f64::NAN;
    if a.step(&nan).is_ok() {
        return Err(violated("a NaN action was accepted".into()));
    }
    if a.step(&zeros[1..]).is_ok() {
        return Err(violated("an action of the wrong width was accepted".into()));
    }
    let after_a = a
        .step(&zeros)
        .map_err(env_err("step after rejected actions"))?;
    let after_b = b.step(&zeros).map_err(env_err("step"))?;
    if after_a != after_b {
        return Err(violated("a rejected action changed the env's state".into()));
    }

    Ok(CheckReport {
        steps,
        episodes_ended,
    })
}

fn check_obs(space: &super::BoxSpace, obs: &[f64], during: &str) -> Result<(), String> {
    if obs.len() != space.dim() {
        return Err(format!(
            "{during}: observation has {} values, the space {}",
            obs.len(),
            space.dim()
        ));
    }
    if !space.contains(obs) {
        return Err(format!(
            "{during}: observation outside the observation space"
        ));
    }
    Ok(())
}
