//! `Walker2d-v4`: walk forward on two legs in the plane (Gymnasium `walker2d_v4.py`).
//!
//! Observation (17): `qpos[1..]` then `clip(qvel, −10, 10)`. Reward
//! `x_velocity + 1 − 0.001·Σa²`. Healthy while the height `qpos[1]` is in
//! (0.8, 2.0) and the angle `qpos[2]` in (−1, 1) (strict); unhealthy terminates.
//! Reset noise uniform ±0.005 on both. Frame skip 4. `info`: `x_position`,
//! `x_velocity`.

use mujoco_rs::prelude::MjModel;

use super::EnvError;
use super::hopper::{planar_walker_obs, planar_walker_outcome};
use super::mujoco::{Data, Outcome, Task, VelocityNoise};

const CTRL_COST_WEIGHT: f64 = 1e-3;
/// Paid on every step: `terminate_when_unhealthy=True` pays it unconditionally.
const HEALTHY_REWARD: f64 = 1.0;
const HEALTHY_Z_RANGE: (f64, f64) = (0.8, 2.0);
const HEALTHY_ANGLE_RANGE: (f64, f64) = (-1.0, 1.0);

/// The `Walker2d-v4` task.
#[derive(Debug)]
pub struct Walker2d;

impl Task for Walker2d {
    const ID: &'static str = "Walker2d-v4";
    const XML: &'static str = "walker2d.xml";
    const FRAME_SKIP: usize = 4;
    const OBS_DIM: usize = 17;
    const ACTION_DIM: usize = 6;
    const RESET_NOISE: f64 = 5e-3;
    const VELOCITY_NOISE: VelocityNoise = VelocityNoise::Uniform;
    const NEEDS_RNE_POST: bool = false;

    fn new(_model: &MjModel) -> Result<Self, EnvError> {
        Ok(Self)
    }

    fn position(&self, data: &Data) -> [f64; 2] {
        [data.qpos()[0], 0.0]
    }

    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        planar_walker_obs(data, obs);
    }

    fn outcome(&self, data: &Data, action: &[f64], before: [f64; 2], dt: f64) -> Outcome {
        let (z, angle) = (data.qpos()[1], data.qpos()[2]);
        let healthy = HEALTHY_Z_RANGE.0 < z
            && z < HEALTHY_Z_RANGE.1
            && HEALTHY_ANGLE_RANGE.0 < angle
            && angle < HEALTHY_ANGLE_RANGE.1;
        planar_walker_outcome(
            data,
            action,
            before,
            dt,
            CTRL_COST_WEIGHT,
            HEALTHY_REWARD,
            healthy,
        )
    }
}
