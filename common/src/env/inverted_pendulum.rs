//! `InvertedPendulum-v4`: keep a pole upright on a cart (Gymnasium
//! `inverted_pendulum_v4.py`).
//!
//! Observation (4): `qpos` (cart position, pole angle) then `qvel`. Reward 1 per
//! step; terminated when the observation is not finite or `|angle| > 0.2`. Reset
//! noise uniform ±0.01 on both. Frame skip 2. `info` is empty.

use mujoco_rs::prelude::MjModel;

use super::mujoco::{Data, Outcome, Task, VelocityNoise};
use super::{EnvError, Info};

/// The `InvertedPendulum-v4` task.
#[derive(Debug)]
pub struct InvertedPendulum;

impl Task for InvertedPendulum {
    const ID: &'static str = "InvertedPendulum-v4";
    const XML: &'static str = "inverted_pendulum.xml";
    const FRAME_SKIP: usize = 2;
    const OBS_DIM: usize = 4;
    const ACTION_DIM: usize = 1;
    const RESET_NOISE: f64 = 0.01;
    const VELOCITY_NOISE: VelocityNoise = VelocityNoise::Uniform;
    const NEEDS_RNE_POST: bool = false;

    fn new(_model: &MjModel) -> Result<Self, EnvError> {
        Ok(Self)
    }

    fn position(&self, _data: &Data) -> [f64; 2] {
        [0.0; 2]
    }

    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        obs.extend_from_slice(data.qpos());
        obs.extend_from_slice(data.qvel());
    }

    fn outcome(&self, data: &Data, _action: &[f64], _before: [f64; 2], _dt: f64) -> Outcome {
        let finite = data.qpos().iter().chain(data.qvel()).all(|v| v.is_finite());
        Outcome {
            reward: 1.0,
            terminated: !finite || data.qpos()[1].abs() > 0.2,
            info: Info::new(),
        }
    }
}
