//! `Ant-v4` with Gymnasium's defaults (`use_contact_forces=False`): walk a
//! four-legged robot forward (Gymnasium `ant_v4.py`).
//!
//! Observation (27): `qpos[2..]` (the torso's x and y are excluded) then `qvel`.
//! Reward `x_velocity + 1 − 0.5·Σa²`, where the velocity is that of the torso body
//! frame. Healthy while the state is finite and the torso height `qpos[2]` is in
//! [0.2, 1.0] (inclusive); unhealthy terminates. Reset noise: `qpos` uniform ±0.1,
//! `qvel` 0.1·N(0, 1). Frame skip 5. `info`: `reward_forward`, `reward_ctrl`,
//! `reward_survive`, `x_position`, `y_position`, `distance_from_origin`,
//! `x_velocity`, `y_velocity`, `forward_reward`.

use mujoco_rs::prelude::MjModel;

use super::mujoco::{Data, Outcome, Task, VelocityNoise, body_id, numpy_sum_of_squares};
use super::{EnvError, Info};

const CTRL_COST_WEIGHT: f64 = 0.5;
/// Paid on every step: `terminate_when_unhealthy=True` pays it unconditionally.
const HEALTHY_REWARD: f64 = 1.0;
const HEALTHY_Z_RANGE: (f64, f64) = (0.2, 1.0);

/// The `Ant-v4` task.
#[derive(Debug)]
pub struct Ant {
    torso: usize,
}

impl Task for Ant {
    const ID: &'static str = "Ant-v4";
    const XML: &'static str = "ant.xml";
    const FRAME_SKIP: usize = 5;
    const OBS_DIM: usize = 27;
    const ACTION_DIM: usize = 8;
    const RESET_NOISE: f64 = 0.1;
    const VELOCITY_NOISE: VelocityNoise = VelocityNoise::Normal;
    const NEEDS_RNE_POST: bool = false;

    fn new(model: &MjModel) -> Result<Self, EnvError> {
        Ok(Self {
            torso: body_id::<Self>(model, "torso")?,
        })
    }

    fn position(&self, data: &Data) -> [f64; 2] {
        let xpos = data.xpos()[self.torso];
        [xpos[0], xpos[1]]
    }

    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        obs.extend_from_slice(&data.qpos()[2..]);
        obs.extend_from_slice(data.qvel());
    }

    fn outcome(&self, data: &Data, action: &[f64], before: [f64; 2], dt: f64) -> Outcome {
        let [x, y] = self.position(data);
        let x_velocity = (x - before[0]) / dt;
        let y_velocity = (y - before[1]) / dt;
        let forward_reward = x_velocity;
        let ctrl_cost = CTRL_COST_WEIGHT * numpy_sum_of_squares(action);
        let z = data.qpos()[2];
        let finite = data.qpos().iter().chain(data.qvel()).all(|v| v.is_finite());
        let healthy = finite && HEALTHY_Z_RANGE.0 <= z && z <= HEALTHY_Z_RANGE.1;
        Outcome {
            reward: (forward_reward + HEALTHY_REWARD) - ctrl_cost,
            terminated: !healthy,
            info: Info::from([
                ("reward_forward", forward_reward),
                ("reward_ctrl", -ctrl_cost),
                ("reward_survive", HEALTHY_REWARD),
                ("x_position", x),
                ("y_position", y),
                ("distance_from_origin", y.mul_add(y, x * x).sqrt()),
                ("x_velocity", x_velocity),
                ("y_velocity", y_velocity),
                ("forward_reward", forward_reward),
            ]),
        }
    }
}
