//! One environment spec names a task and its wrappers, and builds the whole stack.
//!
//! ```toml
//! id = "HalfCheetah-v4"
//! delay = { kind = "unfixed", max = 8 }   # kind: fixed | unfixed; max = T ≥ 0
//! action_delay = 0                         # T_a ≥ 0
//! obs_noise = 0.0                          # σ of N(0, σ²) on observations
//! noisy_action = 0.0                       # σ of N(0, σ) × action half-range
//! sticky_action = 0.0                      # p in [0, 1]
//! start = "repeat-first"                   # or "zeros"
//! # default_action = [0.0, ...]            # applied before T_a actions exist (zeros)
//! ```
//!
//! Every key but `id` is optional (defaults shown). Unknown keys, negative delays,
//! probabilities outside [0, 1] and the like are rejected with a [`SpecError`] naming
//! the field. [`EnvSpec::build`] stacks, innermost first:
//!
//! ```text
//! task (TimeLimit 1000) → ObsNoise → StickyAction → NoisyAction → ActionDelay → Delayed
//! ```
//!
//! The order is the paper's official code's: observation noise sits inside the
//! delay, so the state that travels in packets — the "true state" the learner later
//! sees — is the noisy one; action delay, action noise and stickiness act on the
//! action on its way to the simulator, outside the observation delay (which never
//! touches actions), so the action history an actor keeps and sends is the action it
//! issued. An action is first delayed, then perturbed, then possibly replaced by the
//! previously applied one. Wrappers whose parameter is zero are left out.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::delay::{DelayKind, DelayProcess, Delayed, StartPolicy};
use crate::env::external::{Described, EXTERNAL_ID, ExternalEnv};
use crate::env::wrappers::{ActionDelay, NoisyAction, ObsNoise, StickyAction};
use crate::env::{self, Env, EnvError};

/// Largest `T` or `T_a` accepted: an episode is at most 1000 steps.
pub const MAX_DELAY: i64 = 1000;

/// A spec field that is wrong, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct SpecError {
    /// Dotted path of the field, e.g. `delay.max`.
    pub field: String,
    /// What is wrong.
    pub reason: String,
}

impl SpecError {
    fn new(field: &str, reason: impl Into<String>) -> Self {
        Self {
            field: field.to_owned(),
            reason: reason.into(),
        }
    }

    /// The same error with `prefix.` in front of the field (for nested configs).
    pub fn within(mut self, prefix: &str) -> Self {
        self.field = format!("{prefix}.{}", self.field);
        self
    }
}

/// The observation delay: model and bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DelaySpec {
    /// `fixed` or `unfixed`.
    #[serde(default)]
    pub kind: DelayKind,
    /// `T` (for `unfixed`, the upper bound of the walk).
    #[serde(default)]
    pub max: u32,
}

impl Default for DelaySpec {
    fn default() -> Self {
        Self {
            kind: DelayKind::Fixed,
            max: 0,
        }
    }
}

impl fmt::Display for DelaySpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.kind, self.max)
    }
}

impl FromStr for DelaySpec {
    type Err = SpecError;

    /// `fixed:T` or `unfixed:T`.
    fn from_str(s: &str) -> Result<Self, SpecError> {
        let bad = || SpecError::new("delay", format!("'{s}' is not fixed:T or unfixed:T"));
        let (kind, max) = s.split_once(':').ok_or_else(bad)?;
        let kind = match kind {
            "fixed" => DelayKind::Fixed,
            "unfixed" => DelayKind::Unfixed,
            _ => return Err(bad()),
        };
        let max: i64 = max.trim().parse().map_err(|_| bad())?;
        Ok(Self {
            kind,
            max: check_delay("delay.max", max)?,
        })
    }
}

fn check_delay(field: &str, value: i64) -> Result<u32, SpecError> {
    if !(0..=MAX_DELAY).contains(&value) {
        return Err(SpecError::new(
            field,
            format!("must be between 0 and {MAX_DELAY} steps, got {value}"),
        ));
    }
    Ok(value as u32)
}

/// The spec as written: signed numbers, so a negative value gets a message naming
/// its field instead of a type error.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSpec {
    id: String,
    #[serde(default)]
    delay: RawDelay,
    #[serde(default)]
    action_delay: i64,
    #[serde(default)]
    obs_noise: f64,
    #[serde(default)]
    noisy_action: f64,
    #[serde(default)]
    sticky_action: f64,
    #[serde(default)]
    start: StartPolicy,
    #[serde(default)]
    default_action: Option<Vec<f64>>,
    #[serde(default)]
    external: Option<ExternalEnv>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDelay {
    #[serde(default)]
    kind: DelayKind,
    #[serde(default)]
    max: i64,
}

/// A validated environment spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawSpec")]
pub struct EnvSpec {
    /// Task id, e.g. `HalfCheetah-v4`.
    pub id: String,
    /// Observation delay.
    pub delay: DelaySpec,
    /// Action delay `T_a` in steps.
    pub action_delay: u32,
    /// σ of the Gaussian observation noise.
    pub obs_noise: f64,
    /// σ of the action noise, relative to the action half-range.
    pub noisy_action: f64,
    /// Probability that the previous action is applied again.
    pub sticky_action: f64,
    /// What the agent sees before the first packet arrives.
    pub start: StartPolicy,
    /// The action applied before `T_a` actions exist; zeros when absent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub default_action: Option<Vec<f64>>,
    /// With `id = "external"`: the env the external actors step, once described (by
    /// the first push of an external actor, or in the config).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub external: Option<ExternalEnv>,
}

impl TryFrom<RawSpec> for EnvSpec {
    type Error = SpecError;

    fn try_from(raw: RawSpec) -> Result<Self, SpecError> {
        if raw.id == EXTERNAL_ID {
            return Self::external(raw);
        }
        if raw.external.is_some() {
            return Err(SpecError::new(
                "external",
                format!("describes an external env; set id = \"{EXTERNAL_ID}\" to train on one"),
            ));
        }
        let task = env::task(&raw.id).map_err(|e| SpecError::new("id", e.to_string()))?;
        let nonneg = |field: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(v)
            } else {
                Err(SpecError::new(
                    field,
                    format!("must be a finite number ≥ 0, got {v}"),
                ))
            }
        };
        if !(0.0..=1.0).contains(&raw.sticky_action) {
            return Err(SpecError::new(
                "sticky_action",
                format!(
                    "is a probability, must be in [0, 1], got {}",
                    raw.sticky_action
                ),
            ));
        }
        if let Some(default) = &raw.default_action {
            if default.len() != task.action_dim {
                return Err(SpecError::new(
                    "default_action",
                    format!(
                        "has {} values, {} takes {}",
                        default.len(),
                        task.id,
                        task.action_dim
                    ),
                ));
            }
            if default.iter().any(|v| !v.is_finite()) {
                return Err(SpecError::new("default_action", "values must be finite"));
            }
        }
        Ok(Self {
            id: raw.id,
            delay: DelaySpec {
                kind: raw.delay.kind,
                max: check_delay("delay.max", raw.delay.max)?,
            },
            action_delay: check_delay("action_delay", raw.action_delay)?,
            obs_noise: nonneg("obs_noise", raw.obs_noise)?,
            noisy_action: nonneg("noisy_action", raw.noisy_action)?,
            sticky_action: raw.sticky_action,
            start: raw.start,
            default_action: raw.default_action,
            external: None,
        })
    }
}

impl EnvSpec {
    /// The spec of an external env: its actors apply their own wrappers, so only
    /// the delay model (which the learner's inputs and reconciliation need) is kept.
    fn external(raw: RawSpec) -> Result<Self, SpecError> {
        for (field, set) in [
            ("action_delay", raw.action_delay != 0),
            ("obs_noise", raw.obs_noise != 0.0),
            ("noisy_action", raw.noisy_action != 0.0),
            ("sticky_action", raw.sticky_action != 0.0),
            ("default_action", raw.default_action.is_some()),
        ] {
            if set {
                return Err(SpecError::new(
                    field,
                    format!(
                        "an external env's actors apply their own wrappers; with id = \"{EXTERNAL_ID}\" only delay and start are set"
                    ),
                ));
            }
        }
        if let Some(e) = &raw.external {
            e.validate()
                .map_err(|(field, reason)| SpecError::new(&format!("external.{field}"), reason))?;
        }
        Ok(Self {
            id: raw.id,
            delay: DelaySpec {
                kind: raw.delay.kind,
                max: check_delay("delay.max", raw.delay.max)?,
            },
            action_delay: 0,
            obs_noise: 0.0,
            noisy_action: 0.0,
            sticky_action: 0.0,
            start: raw.start,
            default_action: None,
            external: raw.external,
        })
    }

    /// True for a run on an external env.
    pub fn is_external(&self) -> bool {
        self.id == EXTERNAL_ID
    }
}

/// Seed of wrapper `salt`'s stream from the stack's seed.
fn derive_seed(seed: u64, salt: u64) -> u64 {
    crate::seed::derive(seed, crate::seed::Stream::Wrapper(salt))
}

impl EnvSpec {
    /// The undelayed, noiseless spec of task `id` (validated).
    pub fn plain(id: &str) -> Result<Self, SpecError> {
        Self::try_from(RawSpec {
            id: id.to_owned(),
            delay: RawDelay::default(),
            action_delay: 0,
            obs_noise: 0.0,
            noisy_action: 0.0,
            sticky_action: 0.0,
            start: StartPolicy::default(),
            default_action: None,
            external: None,
        })
    }

    /// Parses and validates a TOML spec.
    pub fn from_toml(text: &str) -> Result<Self, SpecError> {
        toml::from_str(text).map_err(|e| {
            let message = e.message().to_owned();
            // Validation errors come back as "field: reason"; keep them as they are.
            match message.split_once(": ") {
                Some((field, reason)) if !field.contains(' ') => SpecError::new(field, reason),
                _ => SpecError::new("spec", message),
            }
        })
    }

    /// Re-validates after fields were changed in place (e.g. by CLI overrides).
    pub fn validated(self) -> Result<Self, SpecError> {
        Self::try_from(RawSpec {
            id: self.id,
            delay: RawDelay {
                kind: self.delay.kind,
                max: i64::from(self.delay.max),
            },
            action_delay: i64::from(self.action_delay),
            obs_noise: self.obs_noise,
            noisy_action: self.noisy_action,
            sticky_action: self.sticky_action,
            start: self.start,
            default_action: self.default_action,
            external: self.external,
        })
    }

    /// Builds the stack; every wrapper's random stream derives from `seed`.
    pub fn build(&self, seed: u64) -> Result<Delayed<Box<dyn Env>>, EnvError> {
        let process = DelayProcess::new(self.delay.kind, self.delay.max, derive_seed(seed, 4));
        if self.is_external() {
            // The stand-in: the spaces, no dynamics (see `env::external`).
            let described = self.external.as_ref().ok_or_else(|| EnvError::External {
                reason: "the external env is not described yet (an external actor's first push describes it)".into(),
            })?;
            return Ok(Delayed::new(
                Box::new(Described::new(described)?),
                process,
                self.start,
            ));
        }
        let mut env: Box<dyn Env> = Box::new(env::make(&self.id)?);
        if self.obs_noise > 0.0 {
            env = Box::new(ObsNoise::new(env, self.obs_noise, derive_seed(seed, 1)));
        }
        if self.sticky_action > 0.0 {
            env = Box::new(StickyAction::new(
                env,
                self.sticky_action,
                derive_seed(seed, 2),
            ));
        }
        if self.noisy_action > 0.0 {
            env = Box::new(NoisyAction::new(
                env,
                self.noisy_action,
                derive_seed(seed, 3),
            ));
        }
        if self.action_delay > 0 {
            let default = self
                .default_action
                .clone()
                .unwrap_or_else(|| vec![0.0; env.action_space().dim()]);
            env = Box::new(ActionDelay::new(env, self.action_delay as usize, default));
        }
        Ok(Delayed::new(env, process, self.start))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_documented_form() {
        let spec = EnvSpec::from_toml(
            r#"id = "HalfCheetah-v4"
delay = { kind = "unfixed", max = 8 }
action_delay = 0
obs_noise = 0.0
noisy_action = 0.0
sticky_action = 0.0
start = "repeat-first"
"#,
        )
        .expect("valid spec");
        assert_eq!(
            spec.delay,
            DelaySpec {
                kind: DelayKind::Unfixed,
                max: 8
            }
        );
        assert_eq!(spec.start, StartPolicy::RepeatFirst);
        let minimal = EnvSpec::from_toml(r#"id = "Hopper-v4""#).expect("defaults");
        assert_eq!(minimal, EnvSpec::plain("Hopper-v4").expect("plain"));
        assert_eq!(minimal.delay.max, 0);
    }

    #[test]
    fn rejects_bad_fields_by_name() {
        let cases = [
            (
                r#"id = "Hopper-v4"
delay = { kind = "fixed", max = -1 }"#,
                "delay.max",
            ),
            (
                r#"id = "Hopper-v4"
action_delay = -3"#,
                "action_delay",
            ),
            (
                r#"id = "Hopper-v4"
sticky_action = 1.5"#,
                "sticky_action",
            ),
            (
                r#"id = "Hopper-v4"
obs_noise = -0.1"#,
                "obs_noise",
            ),
            (
                r#"id = "Hopper-v4"
noisy_action = nan"#,
                "noisy_action",
            ),
            (r#"id = "Hopper-v9""#, "id"),
            (
                r#"id = "Hopper-v4"
default_action = [0.0]"#,
                "default_action",
            ),
        ];
        for (text, field) in cases {
            let err = EnvSpec::from_toml(text).expect_err(text);
            assert_eq!(err.field, field, "{text}: {err}");
        }
        let err = EnvSpec::from_toml("id = \"Hopper-v4\"\ndelays = 3").expect_err("unknown key");
        assert!(err.to_string().contains("unknown field `delays`"), "{err}");
        let err = EnvSpec::from_toml("id = \"Hopper-v4\"\ndelay = { kind = \"late\" }")
            .expect_err("unknown kind");
        assert!(err.to_string().contains("late"), "{err}");
    }

    #[test]
    fn delay_flag_syntax() {
        assert_eq!(
            "unfixed:4".parse::<DelaySpec>().expect("valid"),
            DelaySpec {
                kind: DelayKind::Unfixed,
                max: 4
            }
        );
        assert_eq!("fixed:0".parse::<DelaySpec>().expect("valid").max, 0);
        for bad in ["fixed", "fixed:-1", "slow:3", "unfixed:x", "fixed:5000"] {
            assert!(bad.parse::<DelaySpec>().is_err(), "{bad}");
        }
    }

    #[test]
    fn derived_seeds_differ_per_wrapper() {
        let seeds: std::collections::BTreeSet<u64> = (1..=4).map(|s| derive_seed(7, s)).collect();
        assert_eq!(seeds.len(), 4);
        assert_ne!(derive_seed(7, 1), derive_seed(8, 1));
    }
}
