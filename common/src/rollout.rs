//! Scripted rollouts: the `delayrl-env rollout` contract.
//!
//! Inputs: an actions CSV file (one action per line, comma-separated numbers; blank
//! lines and lines starting with `#` are skipped) and an optional initial state, a
//! JSON file `{"qpos": [...], "qvel": [...]}` that replaces the reset noise.
//! Output: one [`RolloutLine`] per reset and per step, as JSON lines:
//!
//! ```text
//! {"t":0,"obs":[...],"reward":0.0,"terminated":false,"truncated":false,"delay":0,"true_obs":[...],"packets":[...]}
//! {"t":1,"obs":[...],"reward":...,"terminated":...,"truncated":...,"info":{...},"delay":...,"true_obs":[...],"packets":[...]}
//! ```
//!
//! The env is the whole delayed stack of an [`EnvSpec`](crate::spec::EnvSpec): `obs` is
//! what the agent sees (`õ_t`), `delay` is `δ_t`, `true_obs` the true state
//! (diagnostic), `packets` the packets that arrived at that step as
//! `{"origin_step": k, "obs": [...]}`; the final line (the episode's end, or the last
//! step asked for) carries every packet still in flight. `reward` and `info` are the env's for the step. With no delay and no noise
//! the lines are exactly the bare task's, with `true_obs == obs` and one packet each.
//!
//! Numbers are written in the shortest form that reads back to the same `f64`
//! (so no precision is lost); a non-finite number is written as `null`. The rollout
//! stops after the first step that terminates or truncates.

use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::delay::{Delayed, DelayedStep};
use crate::env::{Env, EnvError, Info, PhysicsState};

/// Errors of reading rollout inputs and running a rollout.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// A file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A value in the actions file is not a number.
    #[error("{}:{line}: value {column} ('{text}') is not a number", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// 1-based value position in the line.
        column: usize,
        /// The text found.
        text: String,
    },
    /// A value in the actions file is NaN or infinite.
    #[error("{}:{line}: value {column} is {value}; actions must be finite", path.display())]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// 1-based value position in the line.
        column: usize,
        /// The value.
        value: f64,
    },
    /// A line of the actions file has the wrong number of values.
    #[error("{}:{line}: {got} values, {id} takes actions of {expected}", path.display())]
    Width {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// Values on the line.
        got: usize,
        /// The action dimension.
        expected: usize,
        /// The env id.
        id: String,
    },
    /// The actions file holds no action.
    #[error("{}: no actions (expected one comma-separated action per line)", path.display())]
    NoActions {
        /// The file.
        path: PathBuf,
    },
    /// The initial-state file is not `{"qpos": [...], "qvel": [...]}`.
    #[error("{}: not an initial state {{\"qpos\": [...], \"qvel\": [...]}}: {reason}", path.display())]
    InitState {
        /// The file.
        path: PathBuf,
        /// What the JSON parser said.
        reason: String,
    },
    /// The env refused a call.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// Writing the output failed.
    #[error("cannot write the rollout: {0}")]
    Write(#[source] std::io::Error),
}

/// One actions line: its 1-based line number and values.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionLine {
    /// 1-based line number in the file.
    pub line: usize,
    /// The action.
    pub values: Vec<f64>,
}

/// Parses an actions CSV text read from `path` (used in messages).
pub fn parse_actions(text: &str, path: &Path) -> Result<Vec<ActionLine>, RolloutError> {
    let mut actions = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let trimmed = raw.trim();
        if trimmed.is_empty() || trimmed.starts_with('#') {
            continue;
        }
        let mut values = Vec::new();
        for (j, field) in trimmed.split(',').enumerate() {
            let field = field.trim();
            let value: f64 = field.parse().map_err(|_| RolloutError::Parse {
                path: path.to_owned(),
                line,
                column: j + 1,
                text: field.to_owned(),
            })?;
            if !value.is_finite() {
                return Err(RolloutError::NonFinite {
                    path: path.to_owned(),
                    line,
                    column: j + 1,
                    value,
                });
            }
            values.push(value);
        }
        actions.push(ActionLine { line, values });
    }
    if actions.is_empty() {
        return Err(RolloutError::NoActions {
            path: path.to_owned(),
        });
    }
    Ok(actions)
}

/// Reads and parses an actions CSV file.
pub fn read_actions(path: &Path) -> Result<Vec<ActionLine>, RolloutError> {
    let text = fs::read_to_string(path).map_err(|source| RolloutError::Io {
        path: path.to_owned(),
        source,
    })?;
    parse_actions(&text, path)
}

/// Reads an initial-state JSON file.
pub fn read_init_state(path: &Path) -> Result<PhysicsState, RolloutError> {
    let text = fs::read_to_string(path).map_err(|source| RolloutError::Io {
        path: path.to_owned(),
        source,
    })?;
    parse_init_state(&text, path)
}

/// Parses an initial-state file's text (`path` names it in errors).
pub fn parse_init_state(text: &str, path: &Path) -> Result<PhysicsState, RolloutError> {
    serde_json::from_str(text).map_err(|e| RolloutError::InitState {
        path: path.to_owned(),
        reason: e.to_string(),
    })
}

/// One output line of a rollout.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RolloutLine {
    /// 0 for the reset, then the step number.
    pub t: u64,
    /// The observation.
    pub obs: Vec<f64>,
    /// The step's reward (0 for the reset line).
    pub reward: f64,
    /// Gymnasium's `terminated`.
    pub terminated: bool,
    /// Gymnasium's `truncated`.
    pub truncated: bool,
    /// The step's info; absent on the reset line.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub info: Option<Info>,
    /// `δ_t`.
    pub delay: u32,
    /// The true state `s_t` (diagnostic).
    pub true_obs: Vec<f64>,
    /// Packets that arrived at this step.
    pub packets: Vec<PacketLine>,
}

/// A packet as a rollout line shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PacketLine {
    /// The step whose state it carries.
    pub origin_step: u64,
    /// The observation.
    pub obs: Vec<f64>,
}

impl RolloutLine {
    fn new(t: u64, step: DelayedStep, info: Option<Info>) -> Self {
        let diagnostic = step.diagnostic().clone();
        Self {
            t,
            obs: step.obs,
            reward: diagnostic.reward,
            terminated: step.terminated,
            truncated: step.truncated,
            info,
            delay: step.delay,
            true_obs: diagnostic.true_obs,
            packets: step
                .packets
                .into_iter()
                .map(|p| PacketLine {
                    origin_step: p.origin_step,
                    obs: p.obs,
                })
                .collect(),
        }
    }
}

/// What to roll out.
#[derive(Debug, Clone)]
pub struct RolloutSpec {
    /// Seed of the reset (its noise is replaced when `init_state` is given).
    pub seed: u64,
    /// Initial `qpos`/`qvel`, replacing the reset noise.
    pub init_state: Option<PhysicsState>,
    /// The actions, repeated in order when `steps` is longer.
    pub actions: Vec<ActionLine>,
    /// Steps to take at most; `None` takes one step per action.
    pub steps: Option<usize>,
    /// The actions file, for messages.
    pub actions_path: PathBuf,
}

/// Runs a rollout, handing each line to `emit` as soon as it exists.
pub fn rollout<E: Env>(
    env: &mut Delayed<E>,
    spec: &RolloutSpec,
    mut emit: impl FnMut(&RolloutLine) -> std::io::Result<()>,
) -> Result<(), RolloutError> {
    let expected = env.action_space().dim();
    if let Some(bad) = spec.actions.iter().find(|a| a.values.len() != expected) {
        return Err(RolloutError::Width {
            path: spec.actions_path.clone(),
            line: bad.line,
            got: bad.values.len(),
            expected,
            id: env.id().to_owned(),
        });
    }
    if spec.actions.is_empty() {
        return Err(RolloutError::NoActions {
            path: spec.actions_path.clone(),
        });
    }
    let mut start = env.reset(Some(spec.seed))?;
    if let Some(state) = &spec.init_state {
        start = env.reset_to(state)?;
    }
    let steps = spec.steps.unwrap_or(spec.actions.len());
    if steps == 0 {
        start.packets.extend(env.flush());
    }
    emit(&RolloutLine::new(0, start, None)).map_err(RolloutError::Write)?;
    for (t, action) in (1..=steps as u64).zip(spec.actions.iter().cycle()) {
        let mut step = env.step(&action.values)?;
        let done = step.done();
        if t == steps as u64 && !done {
            // The last line asked for: what is still in flight is delivered with it.
            step.packets.extend(env.flush());
        }
        let info = step.diagnostic().info.clone();
        emit(&RolloutLine::new(t, step, Some(info))).map_err(RolloutError::Write)?;
        if done {
            break;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> PathBuf {
        PathBuf::from("a.csv")
    }

    #[test]
    fn parses_lines_skipping_blanks_and_comments() {
        let got = parse_actions("# header\n0.5, -1\n\n1e-3,2\n", &p()).expect("valid");
        assert_eq!(
            got,
            vec![
                ActionLine {
                    line: 2,
                    values: vec![0.5, -1.0]
                },
                ActionLine {
                    line: 4,
                    values: vec![1e-3, 2.0]
                },
            ]
        );
    }

    #[test]
    fn names_the_bad_value() {
        let err = parse_actions("0.1,0.2\n0.3,abc\n", &p()).expect_err("invalid");
        assert_eq!(err.to_string(), "a.csv:2: value 2 ('abc') is not a number");
        let err = parse_actions("0.1,NaN\n", &p()).expect_err("NaN");
        assert_eq!(
            err.to_string(),
            "a.csv:1: value 2 is NaN; actions must be finite"
        );
        let err = parse_actions("\n# nothing\n", &p()).expect_err("empty");
        assert!(err.to_string().contains("no actions"));
    }

    #[test]
    fn shortest_round_trip_numbers() {
        let line = RolloutLine {
            t: 0,
            obs: vec![0.1, 1.0 / 3.0, f64::NAN],
            reward: 0.0,
            terminated: false,
            truncated: false,
            info: None,
            delay: 2,
            true_obs: vec![0.5],
            packets: vec![PacketLine {
                origin_step: 0,
                obs: vec![0.25],
            }],
        };
        let text = serde_json::to_string(&line).expect("serialises");
        assert_eq!(
            text,
            r#"{"t":0,"obs":[0.1,0.3333333333333333,null],"reward":0.0,"terminated":false,"truncated":false,"delay":2,"true_obs":[0.5],"packets":[{"origin_step":0,"obs":[0.25]}]}"#
        );
    }
}
