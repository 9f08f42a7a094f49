//! The MuJoCo base env: Gymnasium's `MujocoEnv` on mujoco-rs.
//!
//! [`MujocoEnv`] owns the model and data, the reset noise and the frame skip; a
//! [`Task`] (one module per Gymnasium task) says what the observation is, how the
//! reward and termination are computed and which `info` terms exist. The order of
//! operations follows Gymnasium's `mujoco_env.py` exactly, so the same `qpos/qvel`
//! and actions give the same numbers:
//!
//! - `reset`: `mj_resetData`, `qpos = qpos0 + noise`, `qvel = 0 + noise`, `mj_forward`;
//! - `step`: `ctrl = action`, `frame_skip` × `mj_step`, then `mj_rnePostConstraint`
//!   for the tasks that read `cfrc_ext` (Gymnasium calls it after every step; for the
//!   other tasks it only fills fields nobody reads, so they skip it).
//!
//! The MJCF files are Gymnasium's own, found at run time in the installed
//! `gymnasium/envs/mujoco/assets/` (see [`assets_dir`]); they are never copied.

use std::path::PathBuf;
use std::sync::{Arc, Once};

use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

use super::{BoxSpace, Env, EnvError, Info, PhysicsState, Step};

/// The simulator data every task reads.
pub type Data = MjData<Arc<MjModel>>;

/// Environment variable naming Gymnasium's `envs/mujoco/assets` folder.
pub const ASSETS_ENV: &str = "DELAYRL_GYM_ASSETS";

/// How `qvel` is perturbed at reset (`qpos` always gets uniform noise).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VelocityNoise {
    /// `uniform(-scale, scale)`.
    Uniform,
    /// `scale * standard_normal()`.
    Normal,
}

/// One Gymnasium MuJoCo task: its constants and its reward/termination/observation.
pub trait Task: Sized + Send + std::fmt::Debug + 'static {
    /// Gymnasium id.
    const ID: &'static str;
    /// MJCF file name in Gymnasium's assets folder.
    const XML: &'static str;
    /// MuJoCo steps per env step.
    const FRAME_SKIP: usize;
    /// Observation dimension.
    const OBS_DIM: usize;
    /// Action dimension (`nu`).
    const ACTION_DIM: usize;
    /// `reset_noise_scale`.
    const RESET_NOISE: f64;
    /// Distribution of the velocity reset noise.
    const VELOCITY_NOISE: VelocityNoise;
    /// Whether the task reads fields filled by `mj_rnePostConstraint` (`cfrc_ext`).
    const NEEDS_RNE_POST: bool;
    /// Gymnasium's `max_episode_steps`.
    const MAX_EPISODE_STEPS: u32 = 1000;

    /// Looks up what the task needs in the model (body ids, masses).
    fn new(model: &MjModel) -> Result<Self, EnvError>;

    /// The quantity whose change gives the forward velocity (x, or x and y), read
    /// before and after the step. Tasks without one return zeros.
    fn position(&self, data: &Data) -> [f64; 2];

    /// Appends the observation to `obs` (which is empty).
    fn observe(&self, data: &Data, obs: &mut Vec<f64>);

    /// Reward, termination and info of a step, from the data after it, the (clipped)
    /// action applied, the position before the step and `dt`.
    fn outcome(&self, data: &Data, action: &[f64], before: [f64; 2], dt: f64) -> Outcome;
}

/// What [`Task::outcome`] returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// Step reward.
    pub reward: f64,
    /// Whether the state is terminal.
    pub terminated: bool,
    /// Reward terms and diagnostics.
    pub info: Info,
}

/// Sum of squares, in the order NumPy's `np.sum(np.square(x))` adds, so control
/// costs match Gymnasium's bit for bit.
pub fn numpy_sum_of_squares(x: &[f64]) -> f64 {
    numpy_pairwise_sum(x, |v| v * v)
}

/// NumPy's pairwise sum of `f(x_i)` over a contiguous float64 array of at most 128
/// elements: a plain left-to-right loop below 8 elements, otherwise eight
/// interleaved partial sums combined as a tree, then the remainder.
pub fn numpy_pairwise_sum(x: &[f64], f: impl Fn(f64) -> f64) -> f64 {
    let n = x.len();
    debug_assert!(n <= 128, "pairwise blocks above 128 are not needed here");
    if n < 8 {
        return x.iter().fold(-0.0, |acc, v| acc + f(*v));
    }
    let mut r = [0.0f64; 8];
    for (rj, v) in r.iter_mut().zip(x) {
        *rj = f(*v);
    }
    let whole = n - n % 8;
    for block in x[8..whole].chunks_exact(8) {
        for (rj, v) in r.iter_mut().zip(block) {
            *rj += f(*v);
        }
    }
    let tree = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    x[whole..].iter().fold(tree, |acc, v| acc + f(*v))
}

/// The MuJoCo library this process runs, as it names itself (`mj_versionString`, e.g.
/// `3.17.0`).
pub fn mujoco_version() -> String {
    // SAFETY: mj_versionString takes nothing and returns a pointer to a static
    // NUL-terminated string owned by the library.
    let s = unsafe { std::ffi::CStr::from_ptr(mujoco_rs::mujoco_c::mj_versionString()) };
    s.to_string_lossy().into_owned()
}

/// Gymnasium's `envs/mujoco/assets` folder: `$DELAYRL_GYM_ASSETS` at run time, else
/// `share/assets` beside the running binary's `bin/` (a release bundle, see
/// `deploy/package.sh`), else the folder the bootstrap linked when this crate was built.
pub fn assets_dir() -> Result<PathBuf, EnvError> {
    let bundled =
        crate::process::bundled("assets").filter(|dir| dir.join("half_cheetah.xml").is_file());
    let (dir, source) = match (std::env::var_os(ASSETS_ENV), bundled) {
        (Some(dir), _) => (PathBuf::from(dir), "$DELAYRL_GYM_ASSETS"),
        (None, Some(dir)) => (dir, "the bundle's share/assets"),
        (None, None) => match option_env!("DELAYRL_GYM_ASSETS") {
            Some(dir) => (PathBuf::from(dir), "the build-time DELAYRL_GYM_ASSETS"),
            None => {
                return Err(EnvError::Assets {
                    reason: "DELAYRL_GYM_ASSETS is not set".into(),
                });
            }
        },
    };
    if dir.join("half_cheetah.xml").is_file() {
        Ok(dir)
    } else {
        Err(EnvError::Assets {
            reason: format!("{} from {source} holds no half_cheetah.xml", dir.display()),
        })
    }
}

/// Routes MuJoCo's messages to `log`/`tracing` instead of `MUJOCO_LOG.TXT`.
/// Every model load goes through [`load_model`], which calls this first; `Once`
/// makes concurrent first loads wait, so no thread uses MuJoCo while it runs.
fn install_mujoco_logging() {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        // SAFETY: all MuJoCo use in this process starts with a model load through
        // `load_model`, which blocks on this `Once` until the hook is installed.
        unsafe { install_logging_hook() };
    });
}

/// Loads `xml` from Gymnasium's assets folder.
pub fn load_model(xml: &str) -> Result<Arc<MjModel>, EnvError> {
    install_mujoco_logging();
    let path = assets_dir()?.join(xml);
    let model = MjModel::from_xml(&path).map_err(|e| EnvError::ModelLoad {
        path: path.display().to_string(),
        reason: e.to_string(),
    })?;
    Ok(Arc::new(model))
}

/// A Gymnasium MuJoCo env for task `T`.
#[derive(Debug)]
pub struct MujocoEnv<T: Task> {
    task: T,
    data: Data,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    observation_space: BoxSpace,
    action_space: BoxSpace,
    dt: f64,
    rng: Option<Pcg64>,
    ready: bool,
    action: Vec<f64>,
}

impl<T: Task> MujocoEnv<T> {
    /// Loads the task's model. The env must be [`Env::reset`] before stepping.
    pub fn new() -> Result<Self, EnvError> {
        let model = load_model(T::XML)?;
        let task = T::new(&model)?;
        let nu = model.ffi().nu as usize;
        if nu != T::ACTION_DIM {
            return Err(EnvError::ModelMismatch {
                id: T::ID,
                xml: T::XML,
                reason: format!("nu = {nu}, expected {}", T::ACTION_DIM),
            });
        }
        let (low, high) = model
            .actuator_ctrlrange()
            .iter()
            .map(|r| (r[0], r[1]))
            .unzip();
        let dt = model.opt().timestep * T::FRAME_SKIP as f64;
        let data = MjData::new(model);
        let env = Self {
            init_qpos: data.qpos().to_vec(),
            init_qvel: data.qvel().to_vec(),
            task,
            data,
            observation_space: BoxSpace::unbounded(T::OBS_DIM),
            action_space: BoxSpace::new(low, high),
            dt,
            rng: None,
            ready: false,
            action: vec![0.0; nu],
        };
        let mut obs = Vec::with_capacity(T::OBS_DIM);
        env.task.observe(&env.data, &mut obs);
        if obs.len() != T::OBS_DIM {
            return Err(EnvError::ModelMismatch {
                id: T::ID,
                xml: T::XML,
                reason: format!(
                    "observation has {} values, expected {}",
                    obs.len(),
                    T::OBS_DIM
                ),
            });
        }
        Ok(env)
    }

    /// The simulator data (read-only), for diagnostics and benchmarks.
    pub fn data(&self) -> &Data {
        &self.data
    }

    fn observation(&self) -> Vec<f64> {
        let mut obs = Vec::with_capacity(T::OBS_DIM);
        self.task.observe(&self.data, &mut obs);
        obs
    }

    /// Gymnasium's `set_state`: writes `qpos`/`qvel` and runs forward dynamics.
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    fn check_state(what: &'static str, values: &[f64], expected: usize) -> Result<(), EnvError> {
        if values.len() != expected {
            return Err(EnvError::InvalidState {
                id: T::ID,
                what,
                reason: format!("{} values, the model has {expected}", values.len()),
            });
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(EnvError::InvalidState {
                id: T::ID,
                what,
                reason: format!("value {i} is {}", values[i]),
            });
        }
        Ok(())
    }
}

impl<T: Task> Env for MujocoEnv<T> {
    fn id(&self) -> &str {
        T::ID
    }

    fn observation_space(&self) -> &BoxSpace {
        &self.observation_space
    }

    fn action_space(&self) -> &BoxSpace {
        &self.action_space
    }

    fn dt(&self) -> f64 {
        self.dt
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(Vec<f64>, Info), EnvError> {
        // Like Gymnasium: a seed reseeds; no seed continues, or draws one from the OS
        // on the very first reset.
        let rng = match (seed, self.rng.take()) {
            (Some(seed), _) => Pcg64::seed_from_u64(seed),
            (None, Some(rng)) => rng,
            (None, None) => Pcg64::from_rng(&mut rand::rng()),
        };
        let rng = self.rng.insert(rng);
        let s = T::RESET_NOISE;
        let qpos: Vec<f64> = self
            .init_qpos
            .iter()
            .map(|q| q + rng.random_range(-s..s))
            .collect();
        let qvel: Vec<f64> = self
            .init_qvel
            .iter()
            .map(|v| {
                v + match T::VELOCITY_NOISE {
                    VelocityNoise::Uniform => rng.random_range(-s..s),
                    VelocityNoise::Normal => s * rng.sample::<f64, _>(StandardNormal),
                }
            })
            .collect();
        self.data.reset();
        self.set_state(&qpos, &qvel);
        self.ready = true;
        Ok((self.observation(), Info::new()))
    }

    fn reset_to(&mut self, state: &PhysicsState) -> Result<(Vec<f64>, Info), EnvError> {
        Self::check_state("qpos", &state.qpos, self.init_qpos.len())?;
        Self::check_state("qvel", &state.qvel, self.init_qvel.len())?;
        self.data.reset();
        self.set_state(&state.qpos, &state.qvel);
        self.ready = true;
        Ok((self.observation(), Info::new()))
    }

    fn step(&mut self, action: &[f64]) -> Result<Step, EnvError> {
        if !self.ready {
            return Err(EnvError::NeedsReset("step before the first reset"));
        }
        if action.len() != T::ACTION_DIM {
            return Err(EnvError::ActionWidth {
                id: T::ID.to_owned(),
                expected: T::ACTION_DIM,
                got: action.len(),
            });
        }
        if let Some(index) = action.iter().position(|v| !v.is_finite()) {
            return Err(EnvError::NonFiniteAction {
                index,
                value: action[index],
            });
        }
        self.action.copy_from_slice(action);
        self.action_space.clip_in_place(&mut self.action);

        let before = self.task.position(&self.data);
        self.data.ctrl_mut().copy_from_slice(&self.action);
        for _ in 0..T::FRAME_SKIP {
            self.data.step();
        }
        if T::NEEDS_RNE_POST {
            self.data.rne_post_constraint();
        }
        let obs = self.observation();
        let Outcome {
            reward,
            terminated,
            info,
        } = self.task.outcome(&self.data, &self.action, before, self.dt);
        Ok(Step {
            obs,
            reward,
            terminated,
            truncated: false,
            info,
        })
    }

    fn physics_state(&self) -> Option<PhysicsState> {
        Some(PhysicsState {
            qpos: self.data.qpos().to_vec(),
            qvel: self.data.qvel().to_vec(),
        })
    }
}

/// Id of body `name`, or the mismatch error.
pub(crate) fn body_id<T: Task>(model: &MjModel, name: &str) -> Result<usize, EnvError> {
    model
        .name_to_id(MjtObjBase::mjOBJ_BODY, name)
        .ok_or_else(|| EnvError::ModelMismatch {
            id: T::ID,
            xml: T::XML,
            reason: format!("no body named '{name}'"),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_sum_short_is_left_to_right() {
        let x = [0.1, 0.2, 0.3];
        assert_eq!(numpy_pairwise_sum(&x, |v| v), (0.1 + 0.2) + 0.3);
        assert_eq!(numpy_sum_of_squares(&[]), -0.0);
    }

    #[test]
    fn numpy_sum_long_uses_eight_partial_sums() {
        let x: Vec<f64> = (1..=17).map(|i| 1.0 / i as f64).collect();
        let mut r = [0.0; 8];
        r.copy_from_slice(&x[..8]);
        for j in 0..8 {
            r[j] += x[8 + j];
        }
        let expected = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7])) + x[16];
        assert_eq!(numpy_pairwise_sum(&x, |v| v), expected);
        let naive: f64 = x.iter().sum();
        assert!((numpy_pairwise_sum(&x, |v| v) - naive).abs() < 1e-14);
    }
}
