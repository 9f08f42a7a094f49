//! Environments delayrl does not have built in, stepped by external actors.
//!
//! A run whose env `id` is [`EXTERNAL_ID`] trains on records that external actors
//! (e.g. `delayrl.Actor` in Python, stepping any Gymnasium env) push; the learner
//! never steps that env itself. What it must know of it, [`ExternalEnv`] — a name,
//! the observation width and the action bounds — comes from the first push of an
//! external actor (`RecordBatch.env`) or from the run's config (`[env.external]`,
//! which a resumed run has). The stand-in [`Described`] has the env's spaces, so the
//! learner's networks, replay and checks are built from it as from any task, and
//! refuses to be stepped.

use serde::{Deserialize, Serialize};

use super::{BoxSpace, Env, EnvError, Info, Step};

/// The env id of a run on an external env.
pub const EXTERNAL_ID: &str = "external";

/// Widest observation or action an external env may have.
pub const MAX_WIDTH: usize = 1 << 16;

/// Longest name accepted.
pub const MAX_NAME: usize = 200;

/// What the learner knows of an external env.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExternalEnv {
    /// What the actor calls it (e.g. `Pendulum-v1`), for the record.
    pub name: String,
    /// Observation width.
    pub obs_dim: usize,
    /// Lower action bounds.
    pub action_low: Vec<f64>,
    /// Upper action bounds.
    pub action_high: Vec<f64>,
}

impl ExternalEnv {
    /// Checks the description; the error names the first bad field.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if self.name.is_empty()
            || self.name.len() > MAX_NAME
            || self.name.chars().any(char::is_control)
        {
            return Err((
                "name",
                format!("{:?}: 1 to {MAX_NAME} printable characters", self.name),
            ));
        }
        if self.obs_dim == 0 || self.obs_dim > MAX_WIDTH {
            return Err((
                "obs_dim",
                format!("{} is not in 1..={MAX_WIDTH}", self.obs_dim),
            ));
        }
        let dim = self.action_low.len();
        if dim == 0 || dim > MAX_WIDTH {
            return Err((
                "action_low",
                format!("{dim} bounds; an action has 1 to {MAX_WIDTH} values"),
            ));
        }
        if self.action_high.len() != dim {
            return Err((
                "action_high",
                format!("{} bounds, action_low has {dim}", self.action_high.len()),
            ));
        }
        for (i, (l, h)) in self.action_low.iter().zip(&self.action_high).enumerate() {
            if !(l.is_finite() && h.is_finite() && l < h) {
                return Err((
                    "action_high",
                    format!("dimension {i}: [{l}, {h}] is not a finite range with low < high"),
                ));
            }
        }
        Ok(())
    }

    /// Action width.
    pub fn action_dim(&self) -> usize {
        self.action_low.len()
    }
}

/// The learner's stand-in for an external env: its spaces, and no dynamics.
#[derive(Debug, Clone)]
pub struct Described {
    name: String,
    observation: BoxSpace,
    action: BoxSpace,
}

impl Described {
    /// The stand-in for `env` (validated).
    pub fn new(env: &ExternalEnv) -> Result<Self, EnvError> {
        env.validate()
            .map_err(|(field, reason)| EnvError::External {
                reason: format!("env.external.{field}: {reason}"),
            })?;
        Ok(Self {
            name: env.name.clone(),
            observation: BoxSpace::new(
                vec![f64::NEG_INFINITY; env.obs_dim],
                vec![f64::INFINITY; env.obs_dim],
            ),
            action: BoxSpace::new(env.action_low.clone(), env.action_high.clone()),
        })
    }

    fn refuse(&self) -> EnvError {
        EnvError::External {
            reason: format!(
                "{} is stepped by its external actors; the learner cannot step it",
                self.name
            ),
        }
    }
}

impl Env for Described {
    fn id(&self) -> &str {
        &self.name
    }

    fn observation_space(&self) -> &BoxSpace {
        &self.observation
    }

    fn action_space(&self) -> &BoxSpace {
        &self.action
    }

    fn dt(&self) -> f64 {
        0.0
    }

    fn reset(&mut self, _seed: Option<u64>) -> Result<(Vec<f64>, Info), EnvError> {
        Err(self.refuse())
    }

    fn step(&mut self, _action: &[f64]) -> Result<Step, EnvError> {
        Err(self.refuse())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pendulum() -> ExternalEnv {
        ExternalEnv {
            name: "Pendulum-v1".into(),
            obs_dim: 3,
            action_low: vec![-2.0],
            action_high: vec![2.0],
        }
    }

    #[test]
    fn the_stand_in_has_the_spaces_and_refuses_to_step() {
        let mut env = Described::new(&pendulum()).expect("valid");
        assert_eq!(env.observation_space().dim(), 3);
        assert_eq!(env.action_space().high(), [2.0]);
        let e = env.reset(Some(1)).expect_err("no dynamics");
        assert!(e.to_string().contains("external actors"), "{e}");
        assert!(env.step(&[0.0]).is_err());
    }

    #[test]
    fn bad_descriptions_name_their_field() {
        type Break = fn(&mut ExternalEnv);
        let cases: [(Break, &str); 6] = [
            (|e| e.name.clear(), "name"),
            (|e| e.obs_dim = 0, "obs_dim"),
            (|e| e.action_low.clear(), "action_low"),
            (|e| e.action_high.push(1.0), "action_high"),
            (|e| e.action_high[0] = -3.0, "action_high"),
            (|e| e.action_low[0] = f64::NAN, "action_high"),
        ];
        for (breaks, field) in cases {
            let mut env = pendulum();
            breaks(&mut env);
            assert_eq!(env.validate().expect_err("invalid").0, field);
        }
        assert!(pendulum().validate().is_ok());
    }
}
