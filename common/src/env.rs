//! Environments in Gymnasium's shape.
//!
//! [`Env`] is the one interface every task and every wrapper implements:
//! `reset(seed) → (obs, info)` and `step(action) → Step {obs, reward, terminated,
//! truncated, info}`. Observations and actions are `f64`. Wrappers delegate, as
//! Gymnasium's do: [`TimeLimit`] sets `truncated` after a fixed number of steps; the
//! noise and action-delay wrappers ([`wrappers`]) and the observation delay
//! (`crate::delay::Delayed`) follow the same pattern. The MuJoCo tasks
//! (module [`mujoco`] and one module per task) know nothing of delay.
//!
//! [`make`] builds any registered task from its id, wrapped in its 1000-step
//! `TimeLimit` exactly as `gymnasium.make` does; [`TASKS`] lists them.

/// Forwards the `Env` methods a wrapper does not change to `self.inner`.
macro_rules! delegate_env {
    () => {
        fn id(&self) -> &str {
            self.inner.id()
        }
        fn observation_space(&self) -> &BoxSpace {
            self.inner.observation_space()
        }
        fn action_space(&self) -> &BoxSpace {
            self.inner.action_space()
        }
        fn dt(&self) -> f64 {
            self.inner.dt()
        }
        fn physics_state(&self) -> Option<PhysicsState> {
            self.inner.physics_state()
        }
    };
}

pub mod ant;
pub mod checker;
pub mod external;
pub mod half_cheetah;
pub mod hopper;
pub mod humanoid;
pub mod inverted_pendulum;
pub mod mujoco;
pub mod space;
pub mod walker2d;
pub mod wrappers;

use std::fmt;

use serde::ser::{Serialize, SerializeMap, Serializer};

pub use space::BoxSpace;

/// Errors of environment construction and stepping.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The id names no registered task.
    #[error("unknown environment '{id}' (known: {known})")]
    UnknownEnv {
        /// The id asked for.
        id: String,
        /// The registered ids, comma-separated.
        known: String,
    },
    /// Gymnasium's MJCF assets folder could not be found.
    #[error(
        "Gymnasium's MuJoCo assets not found ({reason}); run deploy/bootstrap.sh or set DELAYRL_GYM_ASSETS to gymnasium/envs/mujoco/assets"
    )]
    Assets {
        /// What was looked for and where.
        reason: String,
    },
    /// MuJoCo refused the model file.
    #[error("cannot load MuJoCo model {path}: {reason}")]
    ModelLoad {
        /// The MJCF file.
        path: String,
        /// MuJoCo's message.
        reason: String,
    },
    /// The model does not have the structure the task expects (a body name, a size).
    #[error("model {xml} does not fit task {id}: {reason}")]
    ModelMismatch {
        /// The task id.
        id: &'static str,
        /// The MJCF file name.
        xml: &'static str,
        /// What is missing or of the wrong size.
        reason: String,
    },
    /// An action of the wrong width.
    #[error("action has {got} values, {id} takes {expected}")]
    ActionWidth {
        /// The env id.
        id: String,
        /// The action-space dimension.
        expected: usize,
        /// The width given.
        got: usize,
    },
    /// An action holding NaN or an infinity.
    #[error("action value {index} is {value}, not a finite number")]
    NonFiniteAction {
        /// Position in the action vector.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// A `qpos`/`qvel` vector of the wrong width or with non-finite values.
    #[error("invalid {what} for {id}: {reason}")]
    InvalidState {
        /// The task id.
        id: &'static str,
        /// `qpos` or `qvel`.
        what: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// `step` was called before the first `reset`, or after the episode ended.
    #[error("{0}: call reset first")]
    NeedsReset(&'static str),
    /// An external env (see [`external`]): not described, or asked to step.
    #[error("{reason}")]
    External {
        /// What is wrong.
        reason: String,
    },
    /// The environment does not offer this operation.
    #[error("{id} does not support {what}")]
    Unsupported {
        /// The env id.
        id: String,
        /// The operation.
        what: &'static str,
    },
}

/// The `info` dictionary of a reset or a step: named scalars in Gymnasium's order
/// and with Gymnasium's names (`x_position`, `x_velocity`, `reward_ctrl`, …).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Info(Vec<(&'static str, f64)>);

impl Info {
    /// An empty info.
    pub fn new() -> Self {
        Self(Vec::new())
    }

    /// Appends (or replaces) the term `name`.
    pub fn insert(&mut self, name: &'static str, value: f64) {
        match self.0.iter_mut().find(|(n, _)| *n == name) {
            Some(slot) => slot.1 = value,
            None => self.0.push((name, value)),
        }
    }

    /// The value of the term `name`.
    pub fn get(&self, name: &str) -> Option<f64> {
        self.0.iter().find(|(n, _)| *n == name).map(|(_, v)| *v)
    }

    /// The terms in insertion order.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, f64)> + '_ {
        self.0.iter().copied()
    }

    /// Number of terms.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether there are no terms.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

impl<const N: usize> From<[(&'static str, f64); N]> for Info {
    fn from(terms: [(&'static str, f64); N]) -> Self {
        Self(terms.to_vec())
    }
}

impl Serialize for Info {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (name, value) in &self.0 {
            map.serialize_entry(name, value)?;
        }
        map.end()
    }
}

/// What one `step` returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// The observation after the step.
    pub obs: Vec<f64>,
    /// The reward of the step.
    pub reward: f64,
    /// The episode reached a terminal state of the MDP (do not bootstrap).
    pub terminated: bool,
    /// The episode was cut short from outside the MDP, e.g. by a time limit.
    pub truncated: bool,
    /// Named reward terms and diagnostics.
    pub info: Info,
}

/// The simulator's joint state, as Gymnasium's `set_state(qpos, qvel)` takes it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhysicsState {
    /// Generalised positions (`nq`).
    pub qpos: Vec<f64>,
    /// Generalised velocities (`nv`).
    pub qvel: Vec<f64>,
}

/// An environment in Gymnasium's shape.
///
/// The required core is small; wrappers delegate everything they do not change.
pub trait Env: Send + fmt::Debug {
    /// The id, e.g. `HalfCheetah-v4`.
    fn id(&self) -> &str;

    /// The observation space.
    fn observation_space(&self) -> &BoxSpace;

    /// The action space; [`Env::step`] clips actions into it.
    fn action_space(&self) -> &BoxSpace;

    /// Seconds of simulated time per step.
    fn dt(&self) -> f64;

    /// Starts an episode. `Some(seed)` reseeds the env's random generator (the same
    /// seed gives the same start); `None` continues its stream.
    fn reset(&mut self, seed: Option<u64>) -> Result<(Vec<f64>, Info), EnvError>;

    /// Advances one step with `action` (clipped to the action space).
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError>;

    /// Starts an episode from exactly `state` instead of the random reset noise, as
    /// Gymnasium's `reset()` followed by `set_state(qpos, qvel)` does.
    fn reset_to(&mut self, state: &PhysicsState) -> Result<(Vec<f64>, Info), EnvError> {
        let _ = state;
        Err(EnvError::Unsupported {
            id: self.id().to_owned(),
            what: "reset_to (setting the physics state)",
        })
    }

    /// The current joint state, for diagnostics and tests; `None` where the env has
    /// no physics state to show.
    fn physics_state(&self) -> Option<PhysicsState> {
        None
    }
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn id(&self) -> &str {
        (**self).id()
    }
    fn observation_space(&self) -> &BoxSpace {
        (**self).observation_space()
    }
    fn action_space(&self) -> &BoxSpace {
        (**self).action_space()
    }
    fn dt(&self) -> f64 {
        (**self).dt()
    }
    fn reset(&mut self, seed: Option<u64>) -> Result<(Vec<f64>, Info), EnvError> {
        (**self).reset(seed)
    }
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        (**self).step(action)
    }
    fn reset_to(&mut self, state: &PhysicsState) -> Result<(Vec<f64>, Info), EnvError> {
        (**self).reset_to(state)
    }
    fn physics_state(&self) -> Option<PhysicsState> {
        (**self).physics_state()
    }
}

/// Gymnasium's `TimeLimit`: `truncated` becomes true on the `max_episode_steps`-th
/// step of an episode (unless the step also terminated, which keeps both flags as
/// the inner env and the limit say). Stepping after the episode ended is an error.
#[derive(Debug)]
pub struct TimeLimit<E> {
    inner: E,
    max_episode_steps: u32,
    elapsed: u32,
    over: bool,
}

impl<E: Env> TimeLimit<E> {
    /// Wraps `inner` with a limit of `max_episode_steps` steps per episode.
    pub fn new(inner: E, max_episode_steps: u32) -> Self {
        Self {
            inner,
            max_episode_steps,
            elapsed: 0,
            // No episode is running until the first reset.
            over: true,
        }
    }

    /// The limit.
    pub fn max_episode_steps(&self) -> u32 {
        self.max_episode_steps
    }

    /// Steps taken in the current episode.
    pub fn elapsed_steps(&self) -> u32 {
        self.elapsed
    }

    /// The wrapped env.
    pub fn inner(&self) -> &E {
        &self.inner
    }
}

impl<E: Env> Env for TimeLimit<E> {
    delegate_env!();

    fn reset(&mut self, seed: Option<u64>) -> Result<(Vec<f64>, Info), EnvError> {
        let out = self.inner.reset(seed)?;
        self.elapsed = 0;
        self.over = false;
        Ok(out)
    }
    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        if self.over {
            return Err(EnvError::NeedsReset(
                "the episode is over (terminated or truncated)",
            ));
        }
        let mut step = self.inner.step(action)?;
        self.elapsed += 1;
        if self.elapsed >= self.max_episode_steps {
            step.truncated = true;
        }
        self.over = step.terminated || step.truncated;
        Ok(step)
    }
    fn reset_to(&mut self, state: &PhysicsState) -> Result<(Vec<f64>, Info), EnvError> {
        let out = self.inner.reset_to(state)?;
        self.elapsed = 0;
        self.over = false;
        Ok(out)
    }
}

/// A registered task: what `delayrl-env list` prints, and how to build it.
#[derive(Debug, Clone, Copy)]
pub struct TaskInfo {
    /// Gymnasium id.
    pub id: &'static str,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Gymnasium's `max_episode_steps` for the id.
    pub max_episode_steps: u32,
    /// MJCF file name in Gymnasium's assets folder.
    pub xml: &'static str,
    /// MuJoCo steps per env step.
    pub frame_skip: usize,
    build: fn() -> Result<Box<dyn Env>, EnvError>,
}

impl fmt::Display for TaskInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} obs={} act={}",
            self.id, self.obs_dim, self.action_dim
        )
    }
}

/// Every task [`make`] can build, in the order `delayrl-env list` prints them.
pub const TASKS: &[TaskInfo] = &[
    task_info::<inverted_pendulum::InvertedPendulum>(),
    task_info::<half_cheetah::HalfCheetah>(),
    task_info::<hopper::Hopper>(),
    task_info::<walker2d::Walker2d>(),
    task_info::<ant::Ant>(),
    task_info::<humanoid::Humanoid>(),
];

const fn task_info<T: mujoco::Task>() -> TaskInfo {
    TaskInfo {
        id: T::ID,
        obs_dim: T::OBS_DIM,
        action_dim: T::ACTION_DIM,
        max_episode_steps: T::MAX_EPISODE_STEPS,
        xml: T::XML,
        frame_skip: T::FRAME_SKIP,
        build: build_task::<T>,
    }
}

fn build_task<T: mujoco::Task>() -> Result<Box<dyn Env>, EnvError> {
    Ok(Box::new(mujoco::MujocoEnv::<T>::new()?))
}

/// The registry entry for `id`, or the error listing the known ids.
pub fn task(id: &str) -> Result<&'static TaskInfo, EnvError> {
    TASKS
        .iter()
        .find(|t| t.id == id)
        .ok_or_else(|| EnvError::UnknownEnv {
            id: id.to_owned(),
            known: TASKS.iter().map(|t| t.id).collect::<Vec<_>>().join(", "),
        })
}

/// Builds task `id` without its time limit.
pub fn make_unlimited(id: &str) -> Result<Box<dyn Env>, EnvError> {
    (task(id)?.build)()
}

/// Builds task `id` as `gymnasium.make(id)` does: the task inside its `TimeLimit`.
pub fn make(id: &str) -> Result<TimeLimit<Box<dyn Env>>, EnvError> {
    let info = task(id)?;
    Ok(TimeLimit::new((info.build)()?, info.max_episode_steps))
}
