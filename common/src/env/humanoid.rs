//! `Humanoid-v4`: walk a 3D humanoid forward (Gymnasium `humanoid_v4.py`).
//!
//! Observation (376): `qpos[2..]` (22), `qvel` (23), `cinert` (14 bodies × 10,
//! the world body included), `cvel` (14 × 6), `qfrc_actuator` (23) and `cfrc_ext`
//! (14 × 6), the last filled by `mj_rnePostConstraint` after the step. Reward
//! `1.25·x_velocity + 5 − 0.1·Σctrl²`, the velocity being that of the mass-weighted
//! centre of the bodies' `xipos`. Healthy while `qpos[2]` is in (1.0, 2.0) (strict);
//! unhealthy terminates. Reset noise uniform ±0.01 on both. Frame skip 5. `info`:
//! `reward_linvel`, `reward_quadctrl`, `reward_alive`, `x_position`, `y_position`,
//! `distance_from_origin`, `x_velocity`, `y_velocity`, `forward_reward`.

use mujoco_rs::prelude::MjModel;

use super::mujoco::{Data, Outcome, Task, VelocityNoise, numpy_pairwise_sum, numpy_sum_of_squares};
use super::{EnvError, Info};

const FORWARD_REWARD_WEIGHT: f64 = 1.25;
const CTRL_COST_WEIGHT: f64 = 0.1;
/// Paid on every step: `terminate_when_unhealthy=True` pays it unconditionally.
const HEALTHY_REWARD: f64 = 5.0;
const HEALTHY_Z_RANGE: (f64, f64) = (1.0, 2.0);

/// The `Humanoid-v4` task.
#[derive(Debug)]
pub struct Humanoid {
    body_mass: Vec<f64>,
    total_mass: f64,
}

impl Task for Humanoid {
    const ID: &'static str = "Humanoid-v4";
    const XML: &'static str = "humanoid.xml";
    const FRAME_SKIP: usize = 5;
    const OBS_DIM: usize = 376;
    const ACTION_DIM: usize = 17;
    const RESET_NOISE: f64 = 1e-2;
    const VELOCITY_NOISE: VelocityNoise = VelocityNoise::Uniform;
    const NEEDS_RNE_POST: bool = true;

    fn new(model: &MjModel) -> Result<Self, EnvError> {
        let body_mass = model.body_mass().to_vec();
        Ok(Self {
            // NumPy's `body_mass.sum()`.
            total_mass: numpy_pairwise_sum(&body_mass, |m| m),
            body_mass,
        })
    }

    /// Gymnasium's `mass_center`: `einsum("b,bj->j", body_mass, xipos) / Σ mass`.
    fn position(&self, data: &Data) -> [f64; 2] {
        let mut num = [0.0f64; 2];
        for (m, xipos) in self.body_mass.iter().zip(data.xipos()) {
            num[0] += m * xipos[0];
            num[1] += m * xipos[1];
        }
        [num[0] / self.total_mass, num[1] / self.total_mass]
    }

    fn observe(&self, data: &Data, obs: &mut Vec<f64>) {
        obs.extend_from_slice(&data.qpos()[2..]);
        obs.extend_from_slice(data.qvel());
        obs.extend(data.cinert().iter().flatten());
        obs.extend(data.cvel().iter().flatten());
        obs.extend_from_slice(data.qfrc_actuator());
        obs.extend(data.cfrc_ext().iter().flatten());
    }

    fn outcome(&self, data: &Data, _action: &[f64], before: [f64; 2], dt: f64) -> Outcome {
        let [x, y] = self.position(data);
        let x_velocity = (x - before[0]) / dt;
        let y_velocity = (y - before[1]) / dt;
        // Gymnasium's Humanoid charges the control actually written to `data.ctrl`.
        let ctrl_cost = CTRL_COST_WEIGHT * numpy_sum_of_squares(data.ctrl());
        let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
        let z = data.qpos()[2];
        let healthy = HEALTHY_Z_RANGE.0 < z && z < HEALTHY_Z_RANGE.1;
        Outcome {
            reward: (forward_reward + HEALTHY_REWARD) - ctrl_cost,
            terminated: !healthy,
            info: Info::from([
                ("reward_linvel", forward_reward),
                ("reward_quadctrl", -ctrl_cost),
                ("reward_alive", HEALTHY_REWARD),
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
