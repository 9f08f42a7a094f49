//! `HalfCheetah-v4`: run forward in the plane (Gymnasium `half_cheetah_v4.py`).
//!
//! Observation (17): `qpos[1..]` (the root x is excluded) then `qvel`.
//! Reward `x_velocity − 0.1·Σa²`; never terminates. Reset noise: `qpos` uniform
//! ±0.1, `qvel` 0.1·N(0, 1). Frame skip 5. `info`: `x_position`, `x_velocity`,
//! `reward_run`, `reward_ctrl`.

use mujoco_rs::prelude::MjModel;

use super::mujoco::{Data, Outcome, Task, VelocityNoise, numpy_sum_of_squares};
use super::{EnvError, Info};

const FORWARD_REWARD_WEIGHT: f64 = 1.0;
const CTRL_COST_WEIGHT: f64 = 0.1;

/// The `HalfCheetah-v4` task.
#[derive(Debug)]
pub struct HalfCheetah;

impl Task for HalfCheetah {
    const ID: &'static str = "HalfCheetah-v4";
    const XML: &'static str = "half_cheetah.xml";
    const FRAME_SKIP: usize = 5;
    const OBS_DIM: usize = 17;
    const ACTION_DIM: usize = 6;
    const RESET_NOISE: f64 = 0.1;
    const VELOCITY_NOISE: VelocityNoise = VelocityNoise::Normal;
    const NEEDS_RNE_POST: bool = false;

    fn new(_model: &MjModel) -> Result<Self, EnvError> {
        Ok(Self)
    }

    fn position(&self, data: &Data) -> [f64; 2] {
        [data.qpos()[0], 0.0]
    }

    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        obs.extend_from_slice(&data.qpos()[1..]);
        obs.extend_from_slice(data.qvel());
    }

    fn outcome(&self, data: &Data, action: &[f64], before: [f64; 2], dt: f64) -> Outcome {
        let x_position = data.qpos()[0];
        let x_velocity = (x_position - before[0]) / dt;
        let ctrl_cost = CTRL_COST_WEIGHT * numpy_sum_of_squares(action);
        let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
        Outcome {
            reward: forward_reward - ctrl_cost,
            terminated: false,
            info: Info::from([
                ("x_position", x_position),
                ("x_velocity", x_velocity),
                ("reward_run", forward_reward),
                ("reward_ctrl", -ctrl_cost),
            ]),
        }
    }
}
