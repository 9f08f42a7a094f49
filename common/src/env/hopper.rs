//! `Hopper-v4`: hop forward on one leg (Gymnasium `hopper_v4.py`).
//!
//! Observation (11): `qpos[1..]` then `clip(qvel, −10, 10)`. Reward
//! `x_velocity + 1 − 0.001·Σa²`. Healthy while every entry of
//! `(qpos, qvel)[2..]` lies in (−100, 100), the height `qpos[1] > 0.7` and the
//! angle `qpos[2]` in (−0.2, 0.2) (all strict); unhealthy terminates. Reset noise
//! uniform ±0.005 on both. Frame skip 4. `info`: `x_position`, `x_velocity`.

use mujoco_rs::prelude::MjModel;

use super::mujoco::{Data, Outcome, Task, VelocityNoise, numpy_sum_of_squares};
use super::{EnvError, Info};

const FORWARD_REWARD_WEIGHT: f64 = 1.0;
const CTRL_COST_WEIGHT: f64 = 1e-3;
/// Paid on every step: `terminate_when_unhealthy=True` pays it unconditionally.
const HEALTHY_REWARD: f64 = 1.0;
const HEALTHY_STATE_RANGE: (f64, f64) = (-100.0, 100.0);
const HEALTHY_Z_RANGE: (f64, f64) = (0.7, f64::INFINITY);
const HEALTHY_ANGLE_RANGE: (f64, f64) = (-0.2, 0.2);

/// The `Hopper-v4` task.
#[derive(Debug)]
pub struct Hopper;

impl Hopper {
    fn is_healthy(data: &Data) -> bool {
        let (qpos, qvel) = (data.qpos(), data.qvel());
        let inside = |(lo, hi): (f64, f64), v: f64| lo < v && v < hi;
        let state_ok = qpos[2..]
            .iter()
            .chain(qvel)
            .all(|v| inside(HEALTHY_STATE_RANGE, *v));
        state_ok && inside(HEALTHY_Z_RANGE, qpos[1]) && inside(HEALTHY_ANGLE_RANGE, qpos[2])
    }
}

impl Task for Hopper {
    const ID: &'static str = "Hopper-v4";
    const XML: &'static str = "hopper.xml";
    const FRAME_SKIP: usize = 4;
    const OBS_DIM: usize = 11;
    const ACTION_DIM: usize = 3;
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
        planar_walker_outcome(
            data,
            action,
            before,
            dt,
            CTRL_COST_WEIGHT,
            HEALTHY_REWARD,
            Self::is_healthy(data),
        )
    }
}

/// Hopper's and Walker2d's observation: `qpos[1..]`, then `qvel` clipped to ±10.
pub(crate) fn planar_walker_obs(data: &Data, obs: &mut Vec<f64>) {
    obs.extend_from_slice(&data.qpos()[1..]);
    obs.extend(data.qvel().iter().map(|v| v.clamp(-10.0, 10.0)));
}

/// Hopper's and Walker2d's reward (`forward + healthy − ctrl`, in Gymnasium's order
/// of additions), termination and info.
pub(crate) fn planar_walker_outcome(
    data: &Data,
    action: &[f64],
    before: [f64; 2],
    dt: f64,
    ctrl_cost_weight: f64,
    healthy_reward: f64,
    healthy: bool,
) -> Outcome {
    let x_position = data.qpos()[0];
    let x_velocity = (x_position - before[0]) / dt;
    let ctrl_cost = ctrl_cost_weight * numpy_sum_of_squares(action);
    let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
    Outcome {
        reward: (forward_reward + healthy_reward) - ctrl_cost,
        terminated: !healthy,
        info: Info::from([("x_position", x_position), ("x_velocity", x_velocity)]),
    }
}
