//! The policy: its typed spec, the actor network, and snapshots decoded into it.
//!
//! - [`PolicySpec`]: everything needed to build the policy's network and feed it
//!   (method, algorithm, widths, `H`, `W`, hidden sizes, activation, action bounds,
//!   start policy, delay bound), carried by every `delayrl.v1` snapshot as its
//!   `InputSpec`, so a client in any language can run the policy without the learner's
//!   configuration.
//! - [`PolicyNet`]: the actor network of every method (input selection and sequence
//!   encoder, the predictor or encoder of the auxiliary methods, the head), the input
//!   shaping (actions normalised to [−1, 1], `δ / max(T, 1)`), and the action
//!   distribution (SAC's squashed Gaussian, TD3/DDPG's deterministic tanh plus
//!   exploration noise). The learner trains this same network, so acting and training
//!   cannot drift apart.
//! - [`SnapshotPolicy`]: a [`PolicyNet`] on the CPU in `f32` built from a snapshot, the
//!   policy actor processes and `Act` sessions run; newer snapshots swap their weights in.
//!
//! Acting takes the fast path where it applies (MLP networks over flat inputs, MKL
//! present): the forward pass on raw buffers ([`delayrl_nn::nets::fast`]), else the
//! tch forward; both read the exact `f32` weights and draw the same noise.

use std::collections::HashMap;

use rand::Rng;
use rand::SeedableRng;
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;
use tch::{Device, Kind, Tensor};

use delayrl_common::delay::StartPolicy;
use delayrl_common::seed::{Stream, derive};
use delayrl_common::spec::EnvSpec;
use delayrl_common::wire;
use delayrl_nn::blas::Blas;
use delayrl_nn::kernels::Act;
use delayrl_nn::method::{Algo, Aux, Input, Method};
use delayrl_nn::nets::fast::{RawNet, RawParams, RawTape};
use delayrl_nn::nets::{Activation, Dims, Inputs, Mlp, Trunk};
use delayrl_nn::params::{ParamBuilder, ParamError, ParamSet, Precision, Weights};
use delayrl_proto::v1;

use crate::memory::Lens;
use crate::{Policy, PolicyInputs};

/// What a policy is: enough to build its network and its inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySpec {
    /// The method row.
    pub method: Method,
    /// The algorithm (decides the head's output and the action distribution).
    pub algo: Algo,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub action_dim: usize,
    /// `H`: actions in the augmented input.
    pub history: usize,
    /// `W`: steps of the sequence methods' window (0 for the others).
    pub window: usize,
    /// Hidden layer widths of every MLP of the network.
    pub hidden: Vec<i64>,
    /// The hidden layers' nonlinearity.
    pub activation: Activation,
    /// Lower action bounds.
    pub action_low: Vec<f64>,
    /// Upper action bounds.
    pub action_high: Vec<f64>,
    /// What the policy sees before its first packet.
    pub start: StartPolicy,
    /// `T`, the delay bound.
    pub max_delay: u32,
    /// TD3/DDPG exploration σ in normalised action units.
    pub exploration_noise: f64,
}

/// A policy spec that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("input.{field}: {problem}")]
pub struct SpecError {
    /// The field of `delayrl.v1.InputSpec`.
    pub field: &'static str,
    /// What is wrong with it.
    pub problem: String,
}

fn spec_error(field: &'static str, problem: impl Into<String>) -> SpecError {
    SpecError {
        field,
        problem: problem.into(),
    }
}

impl PolicySpec {
    /// The network sizes.
    pub fn dims(&self) -> Dims {
        Dims {
            obs: self.obs_dim as i64,
            action: self.action_dim as i64,
            history: self.history as i64,
            window: self.window as i64,
        }
    }

    /// What an agent's memory must hold for these inputs.
    pub fn lens(&self) -> Lens {
        Lens {
            history: self.history,
            window: self.window,
            start: self.start,
        }
    }

    /// The wire form (`env`: the env the policy was trained on, for actors).
    pub fn to_proto(&self, env: Option<&EnvSpec>) -> v1::InputSpec {
        v1::InputSpec {
            obs_dim: self.obs_dim as u32,
            action_dim: self.action_dim as u32,
            history: self.history as u32,
            window: self.window as u32,
            method: self.method.to_string(),
            algo: self.algo.to_string(),
            env: env.map(v1::EnvSpec::from),
            action_low: self.action_low.clone(),
            action_high: self.action_high.clone(),
            hidden: self.hidden.iter().map(|h| *h as u32).collect(),
            activation: match self.activation {
                Activation::Relu => v1::Activation::Relu,
                Activation::Tanh => v1::Activation::Tanh,
            } as i32,
            start: wire::start_policy_to_wire(self.start),
            max_delay: self.max_delay,
            exploration_noise: self.exploration_noise,
        }
    }

    /// Decodes and checks a wire spec; the error names the first bad field.
    pub fn from_proto(s: &v1::InputSpec) -> Result<Self, SpecError> {
        let method = Method::ALL
            .into_iter()
            .find(|m| m.to_string() == s.method)
            .ok_or_else(|| spec_error("method", format!("unknown method {:?}", s.method)))?;
        let algo = [Algo::Sac, Algo::Td3, Algo::Ddpg]
            .into_iter()
            .find(|a| a.to_string() == s.algo)
            .ok_or_else(|| spec_error("algo", format!("unknown algorithm {:?}", s.algo)))?;
        let activation = match v1::Activation::try_from(s.activation) {
            Ok(v1::Activation::Relu) => Activation::Relu,
            Ok(v1::Activation::Tanh) => Activation::Tanh,
            _ => {
                return Err(spec_error(
                    "activation",
                    format!("unknown value {}", s.activation),
                ));
            }
        };
        let start = wire::start_policy_from_wire(s.start)
            .ok_or_else(|| spec_error("start", format!("unknown value {}", s.start)))?;
        // Bounds that keep a network buildable on any machine.
        const MAX_WIDTH: u32 = 1 << 16;
        for (field, v) in [("obs_dim", s.obs_dim), ("action_dim", s.action_dim)] {
            if v == 0 || v > MAX_WIDTH {
                return Err(spec_error(field, format!("{v} is not in 1..={MAX_WIDTH}")));
            }
        }
        for (field, v) in [("history", s.history), ("window", s.window)] {
            if v > MAX_WIDTH {
                return Err(spec_error(field, format!("{v} is above {MAX_WIDTH}")));
            }
        }
        if method.sequence_model().is_some() != (s.window > 0) {
            return Err(spec_error(
                "window",
                format!(
                    "{method} needs a window only if it is a sequence method (got {})",
                    s.window
                ),
            ));
        }
        if s.hidden.is_empty() || s.hidden.iter().any(|h| *h == 0 || *h > MAX_WIDTH) {
            return Err(spec_error(
                "hidden",
                format!("{:?}: one or more widths in 1..={MAX_WIDTH}", s.hidden),
            ));
        }
        let dim = s.action_dim as usize;
        for (field, b) in [
            ("action_low", &s.action_low),
            ("action_high", &s.action_high),
        ] {
            if b.len() != dim || b.iter().any(|v| !v.is_finite()) {
                return Err(spec_error(
                    field,
                    format!("{} finite bounds needed, got {:?}", dim, b),
                ));
            }
        }
        if s.action_low.iter().zip(&s.action_high).any(|(l, h)| l >= h) {
            return Err(spec_error(
                "action_high",
                "every upper bound must exceed its lower bound",
            ));
        }
        if !(s.exploration_noise.is_finite() && s.exploration_noise >= 0.0) {
            return Err(spec_error(
                "exploration_noise",
                format!("{} is not a finite σ ≥ 0", s.exploration_noise),
            ));
        }
        Ok(Self {
            method,
            algo,
            obs_dim: s.obs_dim as usize,
            action_dim: dim,
            history: s.history as usize,
            window: s.window as usize,
            hidden: s.hidden.iter().map(|h| i64::from(*h)).collect(),
            activation,
            action_low: s.action_low.clone(),
            action_high: s.action_high.clone(),
            start,
            max_delay: s.max_delay,
            exploration_noise: s.exploration_noise,
        })
    }
}

/// What sits between the trunk and the head of the auxiliary methods.
#[derive(Debug)]
pub enum AuxNet {
    /// Nothing: the head reads the trunk's features.
    None,
    /// `ŝ = f(features)`; the head reads `ŝ`.
    Predictor(Mlp),
    /// `z = relu(enc(features))`, `dec(z)` reconstructs `s`; the head reads `z`.
    Encoder {
        /// The encoder.
        enc: Mlp,
        /// The decoder (trained, never read by acting).
        dec: Mlp,
    },
}

/// The actor network (its parameters live in a [`ParamSet`] built from the same
/// [`ParamBuilder`], named `actor/…`).
#[derive(Debug)]
pub struct PolicyNet {
    spec: PolicySpec,
    trunk: Trunk,
    aux: AuxNet,
    detached: bool,
    head: Mlp,
    mid: Vec<f32>,
    half: Vec<f32>,
}

impl PolicyNet {
    /// Declares the network's parameters in `b`.
    pub fn new(b: &mut ParamBuilder, spec: PolicySpec) -> Self {
        let dims = spec.dims();
        let method = spec.method;
        let trunk = Trunk::new(
            b,
            "actor/trunk",
            method.actor_input(),
            method.sequence_model(),
            dims,
        );
        let hidden = spec.hidden.as_slice();
        let latent = *hidden.last().unwrap_or(&256);
        let f = spec.activation;
        let (aux, detached, head_in) = match method.aux() {
            Aux::None => (AuxNet::None, false, trunk.features()),
            Aux::Prediction { detached } => (
                AuxNet::Predictor(Mlp::new(
                    b,
                    "actor/predictor",
                    (trunk.features(), hidden, dims.obs),
                    f,
                    true,
                )),
                detached,
                dims.obs,
            ),
            Aux::Encoding { detached } => (
                AuxNet::Encoder {
                    enc: Mlp::new(
                        b,
                        "actor/encoder",
                        (trunk.features(), hidden, latent),
                        f,
                        true,
                    ),
                    dec: Mlp::new(b, "actor/decoder", (latent, hidden, dims.obs), f, true),
                },
                detached,
                latent,
            ),
        };
        let out = match spec.algo {
            Algo::Sac => 2 * dims.action,
            Algo::Td3 | Algo::Ddpg => dims.action,
        };
        let head = Mlp::new(b, "actor/head", (head_in, hidden, out), f, true);
        let (mid, half) = spec
            .action_low
            .iter()
            .zip(&spec.action_high)
            .map(|(l, h)| (((l + h) / 2.0) as f32, ((h - l) / 2.0) as f32))
            .unzip();
        Self {
            spec,
            trunk,
            aux,
            detached,
            head,
            mid,
            half,
        }
    }

    /// The spec it was built from.
    pub fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    /// The input selection (and sequence encoder).
    pub fn trunk(&self) -> &Trunk {
        &self.trunk
    }

    /// The predictor or encoder of the auxiliary methods.
    pub fn aux(&self) -> &AuxNet {
        &self.aux
    }

    /// True when the head's input is detached from the predictor / encoder.
    pub fn detached(&self) -> bool {
        self.detached
    }

    /// The head.
    pub fn head(&self) -> &Mlp {
        &self.head
    }

    /// Midpoints of the action bounds (`a = mid + half · tanh(·)`).
    pub fn mid(&self) -> &[f32] {
        &self.mid
    }

    /// Half-ranges of the action bounds.
    pub fn half(&self) -> &[f32] {
        &self.half
    }

    /// `max(T, 1)`: what the delay feature is divided by.
    pub fn delay_scale(&self) -> f32 {
        self.spec.max_delay.max(1) as f32
    }

    /// The head's raw output and, for the auxiliary methods, the reconstruction of
    /// the true state its loss compares with `s`.
    pub fn forward(&self, w: Weights<'_>, x: &Inputs) -> (Tensor, Option<Tensor>) {
        let features = self.trunk.forward(w, x);
        let (head_in, recon) = match &self.aux {
            AuxNet::None => (features, None),
            AuxNet::Predictor(f) => {
                let s_hat = f.forward(w, &features);
                (s_hat.shallow_clone(), Some(s_hat))
            }
            AuxNet::Encoder { enc, dec } => {
                let z = enc.forward(w, &features).relu();
                let recon = dec.forward(w, &z);
                (z, Some(recon))
            }
        };
        let head_in = if self.detached {
            head_in.detach()
        } else {
            head_in
        };
        (self.head.forward(w, &head_in), recon)
    }

    /// Normalised actions, their log-probability (SAC; zeros otherwise) and the
    /// auxiliary reconstruction; `eps(t)` gives the standard normal noise shaped like
    /// `t` of a sampled action.
    pub fn sample(
        &self,
        w: Weights<'_>,
        x: &Inputs,
        deterministic: bool,
        eps: impl FnOnce(&Tensor) -> Tensor,
    ) -> (Tensor, Tensor, Option<Tensor>) {
        let (out, recon) = self.forward(w, x);
        let rows = x.seen.size()[0];
        let zeros = || Tensor::zeros([rows, 1], (Kind::Float, out.device()));
        match self.spec.algo {
            Algo::Sac => {
                let parts = out.chunk(2, 1);
                let (mean, log_std) = (&parts[0], parts[1].clamp(-20.0, 2.0));
                if deterministic {
                    return (mean.tanh(), zeros(), recon);
                }
                let eps = eps(mean);
                let u = mean + log_std.exp() * &eps;
                let a = u.tanh();
                let log_prob =
                    (eps.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
                        - (a.square().neg() + (1.0 + 1e-6)).log();
                (a, log_prob.sum_dim_intlist(1, true, Kind::Float), recon)
            }
            Algo::Td3 | Algo::Ddpg => {
                let a = out.tanh();
                if deterministic {
                    (a, zeros(), recon)
                } else {
                    let eps = eps(&a);
                    (
                        (a + eps * self.spec.exploration_noise).clamp(-1.0, 1.0),
                        zeros(),
                        recon,
                    )
                }
            }
        }
    }

    /// `actions` (whole actions one after another, env units) normalised to
    /// [−1, 1] per dimension: `(a − mid) / half`.
    fn normalised<'a>(&'a self, actions: &'a [f64]) -> impl Iterator<Item = f32> + 'a {
        let a = self.spec.action_dim;
        actions
            .iter()
            .enumerate()
            .map(move |(i, v)| (*v as f32 - self.mid[i % a]) / self.half[i % a])
    }

    /// Policy inputs as CPU tensors (actions normalised, delays scaled); `staging`
    /// is reused host memory.
    pub fn inputs(&self, x: &PolicyInputs, staging: &mut Vec<f32>) -> Inputs {
        let n = x.num_envs as i64;
        let Dims {
            obs,
            action,
            history,
            window,
        } = self.spec.dims();
        let w = if x.window_seen.is_empty() { 0 } else { window };
        let scale = self.delay_scale();
        let s = staging;
        s.clear();
        s.extend(x.obs.iter().map(|v| *v as f32));
        s.extend(self.normalised(&x.history));
        s.extend(x.delay.iter().map(|d| *d as f32 / scale));
        s.extend(x.window_seen.iter().map(|v| *v as f32));
        s.extend(self.normalised(&x.window_actions));
        let flat = Tensor::from_slice(s);
        let mut at = 0i64;
        let mut take = |shape: &[i64]| {
            let len: i64 = shape.iter().product();
            let t = flat.narrow(0, at, len).view(shape);
            at += len;
            t
        };
        let seen = take(&[n, obs]);
        Inputs {
            // The true state is never an actor input; the slot holds õ for the shapes.
            state: seen.shallow_clone(),
            seen,
            history: take(&[n, history * action]),
            delay: take(&[n, 1]),
            window_seen: take(&[n, w, obs]),
            window_actions: take(&[n, w, action]),
        }
    }

    /// The raw description of the network in `set`, where the fast path applies (MLP
    /// networks over flat inputs, and MKL in the loaded libtorch).
    pub fn raw(&self, set: &ParamSet) -> Option<RawPolicy> {
        if self.trunk.has_params() {
            return None;
        }
        Some(RawPolicy {
            blas: Blas::get()?,
            head: self.head.raw(set),
            predictor: match &self.aux {
                AuxNet::Predictor(f) => Some(f.raw(set)),
                _ => None,
            },
            encoder: match &self.aux {
                AuxNet::Encoder { enc, dec } => Some((enc.raw(set), dec.raw(set))),
                _ => None,
            },
        })
    }

    /// `rows` flat input rows (`õ`, the normalised history, `δ / max(T, 1)`, as the
    /// method reads them) into `out`.
    pub fn flat_rows(&self, x: &PolicyInputs, out: &mut Vec<f32>) {
        let (obs, act) = (self.spec.obs_dim, self.spec.action_dim);
        let h = self.spec.history * act;
        let scale = self.delay_scale();
        let input = self.spec.method.actor_input();
        out.clear();
        for r in 0..x.num_envs {
            out.extend(x.obs[r * obs..(r + 1) * obs].iter().map(|v| *v as f32));
            if matches!(input, Input::Augmented | Input::AugmentedDelay) {
                out.extend(self.normalised(&x.history[r * h..(r + 1) * h]));
            }
            if input == Input::AugmentedDelay {
                out.push(x.delay[r] as f32 / scale);
            }
        }
    }

    /// The slices of an exported policy's input row, in order: `(name, length,
    /// shape)` (see `docs/policy-export.md`). MLP methods read `õ_t`, the normalised
    /// action history and `δ_t / max(T, 1)` as their input selects them; sequence
    /// methods the window of `õ` and, except `rnn-baseline`, of normalised actions.
    pub fn row_layout(&self) -> Vec<(&'static str, usize, Vec<usize>)> {
        let (obs, act) = (self.spec.obs_dim, self.spec.action_dim);
        let (h, w) = (self.spec.history, self.spec.window);
        match self.spec.method.actor_input() {
            Input::Seen | Input::State => vec![("obs", obs, vec![obs])],
            Input::Augmented => vec![("obs", obs, vec![obs]), ("history", h * act, vec![h, act])],
            Input::AugmentedDelay => vec![
                ("obs", obs, vec![obs]),
                ("history", h * act, vec![h, act]),
                ("delay", 1, vec![1]),
            ],
            Input::Window => vec![
                ("window_seen", w * obs, vec![w, obs]),
                ("window_actions", w * act, vec![w, act]),
            ],
            Input::SeenWindow => vec![("window_seen", w * obs, vec![w, obs])],
        }
    }

    /// Width of an exported policy's input row.
    pub fn row_width(&self) -> usize {
        self.row_layout().iter().map(|(_, len, _)| len).sum()
    }

    /// The input rows of an exported policy for `x` (one per env, [`Self::row_layout`]).
    pub fn export_rows(&self, x: &PolicyInputs, out: &mut Vec<f32>) {
        if !self.trunk.has_params() {
            return self.flat_rows(x, out);
        }
        let (obs, act, w) = (self.spec.obs_dim, self.spec.action_dim, self.spec.window);
        let with_actions = self.spec.method.actor_input() == Input::Window;
        out.clear();
        for r in 0..x.num_envs {
            out.extend(
                x.window_seen[r * w * obs..(r + 1) * w * obs]
                    .iter()
                    .map(|v| *v as f32),
            );
            if with_actions {
                out.extend(self.normalised(&x.window_actions[r * w * act..(r + 1) * w * act]));
            }
        }
    }

    /// The network's [`Inputs`] taken apart from rows `x` `[B, row_width]` by tensor
    /// ops only (so a trace of it takes any batch).
    fn inputs_from_rows(&self, x: &Tensor) -> Inputs {
        let mut at = 0i64;
        let mut slices = HashMap::new();
        for (name, len, shape) in self.row_layout() {
            let mut dims = vec![-1i64];
            dims.extend(shape.iter().map(|d| *d as i64));
            let t = x.narrow(1, at, len as i64);
            // The windows are sequences; every other slice stays flat per row.
            let t = if name.starts_with("window") {
                t.reshape(&dims)
            } else {
                t
            };
            slices.insert(name, t);
            at += len as i64;
        }
        let mut take = |name: &str| slices.remove(name).unwrap_or_else(|| x.narrow(1, 0, 0));
        let seen = take("obs");
        Inputs {
            state: seen.shallow_clone(),
            seen,
            history: take("history"),
            delay: take("delay"),
            window_seen: take("window_seen"),
            window_actions: take("window_actions"),
        }
    }

    /// The deterministic actor as a TorchScript module (a trace over `set`'s weights,
    /// which it holds as constants): `forward(x: f32[B, row_width]) -> f32[B,
    /// action_dim]`, actions in env units. `set` must not require gradients.
    pub fn trace(&self, set: &ParamSet) -> Result<tch::CModule, tch::TchError> {
        let a = self.spec.action_dim as i64;
        let mid = Tensor::from_slice(&self.mid).view([1, a]);
        let half = Tensor::from_slice(&self.half).view([1, a]);
        let example = Tensor::zeros([2, self.row_width() as i64], (Kind::Float, Device::Cpu));
        tch::no_grad(|| {
            tch::CModule::create_by_tracing("DelayrlPolicy", "forward", &[example], &mut |xs| {
                let inputs = self.inputs_from_rows(&xs[0]);
                let (a, _, _) = self.sample(set.exact(), &inputs, true, |t| t.zeros_like());
                vec![&mid + &half * a]
            })
        })
    }

    /// Actions in env units for `x`, read from `set`'s exact `f32` weights on the CPU;
    /// sampled ones draw their noise from `rng`. `work` holds the buffers (and says
    /// whether the fast path is taken).
    pub fn act(
        &self,
        set: &ParamSet,
        work: &mut ActWork,
        x: &PolicyInputs,
        deterministic: bool,
        rng: &mut Pcg64,
    ) -> Vec<f64> {
        debug_assert_eq!(set.device(), Device::Cpu);
        let rows = x.num_envs;
        let a_dim = self.spec.action_dim;
        let mut out = Vec::with_capacity(rows * a_dim);
        let Some(raw) = &work.raw else {
            let inputs = self.inputs(x, &mut work.x);
            let a = tch::no_grad(|| {
                self.sample(set.exact(), &inputs, deterministic, |t| {
                    normals_like(t, rng)
                })
                .0
            });
            let flat: Vec<f32> =
                Vec::<f32>::try_from(a.flatten(0, -1)).expect("invariant: float tensor");
            out.extend(
                flat.iter()
                    .enumerate()
                    .map(|(i, v)| f64::from(self.mid[i % a_dim] + self.half[i % a_dim] * v)),
            );
            return out;
        };
        self.flat_rows(x, &mut work.x);
        let p = RawParams {
            blas: raw.blas,
            weights: set.master_slice(),
            masters: set.master_slice(),
        };
        raw.forward(p, rows, &mut work.tape, &work.x);
        let head = &work.tape.out;
        work.eps.clear();
        if !deterministic {
            work.eps
                .extend((0..rows * a_dim).map(|_| rng.sample::<f32, _>(StandardNormal)));
        }
        let sac = self.spec.algo == Algo::Sac;
        let sigma = self.spec.exploration_noise as f32;
        for r in 0..rows {
            for j in 0..a_dim {
                let i = r * a_dim + j;
                let a = if sac {
                    let mean = head[r * 2 * a_dim + j];
                    if deterministic {
                        mean.tanh()
                    } else {
                        let ls = head[r * 2 * a_dim + a_dim + j].clamp(-20.0, 2.0);
                        (mean + ls.exp() * work.eps[i]).tanh()
                    }
                } else {
                    let a = head[i].tanh();
                    if deterministic {
                        a
                    } else {
                        (a + work.eps[i] * sigma).clamp(-1.0, 1.0)
                    }
                };
                out.push(f64::from(self.mid[j] + self.half[j] * a));
            }
        }
        out
    }
}

/// Standard normal noise shaped like `t` (on `t`'s device), drawn from `rng`.
pub fn normals_like(t: &Tensor, rng: &mut Pcg64) -> Tensor {
    let shape = t.size();
    let n: i64 = shape.iter().product();
    let noise: Vec<f32> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
    Tensor::from_slice(&noise)
        .view(shape.as_slice())
        .to_device(t.device())
}

/// The actor network's MLPs on raw buffers (see [`PolicyNet::raw`]).
#[derive(Debug, Clone)]
pub struct RawPolicy {
    blas: Blas,
    head: RawNet,
    predictor: Option<RawNet>,
    encoder: Option<(RawNet, RawNet)>,
}

/// The buffers of one raw forward pass of the actor network (kept for its backward).
#[derive(Debug, Default)]
pub struct PolicyTape<T> {
    /// The head's layers.
    pub head: RawTape<T>,
    /// The predictor's or encoder's layers.
    pub aux: RawTape<T>,
    /// The decoder's layers.
    pub dec: RawTape<T>,
    /// The head's output.
    pub out: Vec<f32>,
    /// The reconstruction of `s` (auxiliary methods).
    pub recon: Vec<f32>,
    /// The encoder's latent `z` (after its ReLU).
    pub z: Vec<f32>,
}

impl RawPolicy {
    /// MKL's products.
    pub fn blas(&self) -> Blas {
        self.blas
    }

    /// The head.
    pub fn head(&self) -> &RawNet {
        &self.head
    }

    /// The predictor (prediction methods).
    pub fn predictor(&self) -> Option<&RawNet> {
        self.predictor.as_ref()
    }

    /// The encoder and decoder (encoding methods).
    pub fn encoder(&self) -> Option<&(RawNet, RawNet)> {
        self.encoder.as_ref()
    }

    /// The forward pass on `rows` input rows `x`: the head's output into `tape.out`,
    /// the reconstruction (auxiliary methods) into `tape.recon`.
    pub fn forward<T: delayrl_nn::blas::GemmElem + Act + Default>(
        &self,
        p: RawParams<'_, T>,
        rows: usize,
        tape: &mut PolicyTape<T>,
        x: &[f32],
    ) {
        let put = |t: &mut RawTape<T>, src: &[f32]| T::cast(src, t.input(src.len(), T::default()));
        match (&self.predictor, &self.encoder) {
            (Some(f), _) => {
                put(&mut tape.aux, x);
                f.forward(p, rows, &mut tape.aux, &mut tape.recon);
                put(&mut tape.head, &tape.recon);
            }
            (_, Some((enc, dec))) => {
                put(&mut tape.aux, x);
                enc.forward(p, rows, &mut tape.aux, &mut tape.z);
                for v in &mut tape.z {
                    *v = v.max(0.0);
                }
                put(&mut tape.dec, &tape.z);
                dec.forward(p, rows, &mut tape.dec, &mut tape.recon);
                put(&mut tape.head, &tape.z);
            }
            _ => put(&mut tape.head, x),
        }
        self.head.forward(p, rows, &mut tape.head, &mut tape.out);
    }
}

/// Buffers for acting, reused between calls.
#[derive(Debug, Default)]
pub struct ActWork {
    raw: Option<RawPolicy>,
    tape: PolicyTape<f32>,
    x: Vec<f32>,
    eps: Vec<f32>,
}

impl ActWork {
    /// Buffers for acting with `net`'s weights in `set`: the fast path where it
    /// applies.
    pub fn new(net: &PolicyNet, set: &ParamSet) -> Self {
        Self {
            raw: net.raw(set),
            ..Self::default()
        }
    }

    /// Buffers that always act through the tch forward (tests compare the two).
    pub fn tensor_only() -> Self {
        Self::default()
    }

    /// Whether acting takes the fast path.
    pub fn fast(&self) -> bool {
        self.raw.is_some()
    }
}

/// What is wrong with one tensor of a snapshot.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TensorProblem {
    /// Not `DTYPE_F32`.
    #[error("dtype {0} is not F32")]
    DType(i32),
    /// A negative dimension.
    #[error("shape {0:?} has a negative dimension")]
    NegativeShape(Vec<i64>),
    /// `data` does not hold the shape's elements.
    #[error("{got} bytes for shape {shape:?} (needs {want})")]
    Bytes {
        /// The shape.
        shape: Vec<i64>,
        /// Bytes held.
        got: usize,
        /// Bytes needed.
        want: i64,
    },
    /// A NaN or an infinity.
    #[error("value {0} is not finite")]
    NotFinite(usize),
    /// Two tensors of the same name.
    #[error("the name appears twice")]
    Duplicate,
}

/// A snapshot that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SnapshotError {
    /// No input spec.
    #[error("policy snapshot: input (the policy spec) is missing")]
    MissingSpec,
    /// The input spec is wrong.
    #[error("policy snapshot: {0}")]
    Spec(#[from] SpecError),
    /// A newer snapshot describes another network than the one running.
    #[error("policy snapshot: version {version} has another policy spec than the one running")]
    SpecChanged {
        /// The snapshot's version.
        version: u64,
    },
    /// A tensor is malformed.
    #[error("policy snapshot: tensors[{index}] ({name:?}): {problem}")]
    Tensor {
        /// Its position.
        index: usize,
        /// Its name.
        name: String,
        /// What is wrong.
        problem: TensorProblem,
    },
    /// The tensors do not fit the network: one missing, one extra, a shape, a value.
    #[error("policy snapshot: {0}")]
    Params(#[from] ParamError),
}

/// The snapshot's tensors by name, checked (dtype, shape, size, finite values).
pub fn decode_tensors(s: &v1::PolicySnapshot) -> Result<HashMap<String, Tensor>, SnapshotError> {
    let mut out = HashMap::with_capacity(s.tensors.len());
    for (index, t) in s.tensors.iter().enumerate() {
        let bad = |problem| SnapshotError::Tensor {
            index,
            name: t.name.clone(),
            problem,
        };
        if t.dtype != v1::DType::DtypeF32 as i32 {
            return Err(bad(TensorProblem::DType(t.dtype)));
        }
        if t.shape.iter().any(|d| *d < 0) {
            return Err(bad(TensorProblem::NegativeShape(t.shape.clone())));
        }
        let want = t
            .shape
            .iter()
            .try_fold(4i64, |n, d| n.checked_mul(*d))
            .unwrap_or(i64::MAX);
        if t.data.len() as i64 != want {
            return Err(bad(TensorProblem::Bytes {
                shape: t.shape.clone(),
                got: t.data.len(),
                want,
            }));
        }
        let values: Vec<f32> = t
            .data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if let Some(j) = values.iter().position(|v| !v.is_finite()) {
            return Err(bad(TensorProblem::NotFinite(j)));
        }
        let tensor = Tensor::from_slice(&values).view(t.shape.as_slice());
        if out.insert(t.name.clone(), tensor).is_some() {
            return Err(bad(TensorProblem::Duplicate));
        }
    }
    Ok(out)
}

/// The wire tensors of `set`'s master weights, sorted by name (f32 little-endian).
pub fn encode_tensors(set: &ParamSet) -> Vec<v1::Tensor> {
    let mut vars = set.named();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars.into_iter()
        .map(|(name, t)| {
            let shape = t.size();
            let flat: Vec<f32> =
                Vec::<f32>::try_from(t.detach().to_device(Device::Cpu).flatten(0, -1))
                    .expect("invariant: parameters are f32");
            let mut data = Vec::with_capacity(flat.len() * 4);
            for v in flat {
                data.extend_from_slice(&v.to_le_bytes());
            }
            v1::Tensor {
                name,
                shape,
                dtype: v1::DType::DtypeF32 as i32,
                data,
            }
        })
        .collect()
}

/// A policy rebuilt from snapshots: the actor network on the CPU in `f32`.
#[derive(Debug)]
pub struct SnapshotPolicy {
    net: PolicyNet,
    params: ParamSet,
    work: ActWork,
    rng: Pcg64,
    version: u64,
    warmup: bool,
    run_id: String,
}

impl SnapshotPolicy {
    /// Builds the network the snapshot's spec describes and loads its weights;
    /// `seed` drives the policy's sampling noise (nothing is drawn from libtorch's
    /// generator).
    pub fn from_snapshot(s: &v1::PolicySnapshot, seed: u64) -> Result<Self, SnapshotError> {
        let spec = PolicySpec::from_proto(s.input.as_ref().ok_or(SnapshotError::MissingSpec)?)?;
        let mut b = ParamBuilder::new();
        let net = PolicyNet::new(&mut b, spec);
        let params = b.build_zeroed(Device::Cpu, Precision::F32, false);
        let work = ActWork::new(&net, &params);
        let mut policy = Self {
            net,
            params,
            work,
            rng: Pcg64::seed_from_u64(derive(seed, Stream::AgentNoise)),
            version: 0,
            warmup: true,
            run_id: s.run_id.clone(),
        };
        policy.load(s)?;
        Ok(policy)
    }

    /// Swaps in a newer snapshot's weights (the same spec); on an error the old
    /// weights stay.
    pub fn swap(&mut self, s: &v1::PolicySnapshot) -> Result<(), SnapshotError> {
        let spec = PolicySpec::from_proto(s.input.as_ref().ok_or(SnapshotError::MissingSpec)?)?;
        if spec != *self.net.spec() {
            return Err(SnapshotError::SpecChanged { version: s.version });
        }
        self.load(s)
    }

    fn load(&mut self, s: &v1::PolicySnapshot) -> Result<(), SnapshotError> {
        self.params.load_named(&decode_tensors(s)?)?;
        self.version = s.version;
        self.warmup = s.warmup;
        self.run_id.clone_from(&s.run_id);
        Ok(())
    }

    /// The policy's spec.
    pub fn spec(&self) -> &PolicySpec {
        self.net.spec()
    }

    /// True while the learner warms up (act uniformly at random instead).
    pub fn warmup(&self) -> bool {
        self.warmup
    }

    /// The run the weights belong to.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// Whether acting takes the fast path.
    pub fn fast(&self) -> bool {
        self.work.fast()
    }

    /// The network.
    pub fn net(&self) -> &PolicyNet {
        &self.net
    }

    /// The deterministic actor as a TorchScript module ([`PolicyNet::trace`]).
    pub fn trace(&self) -> Result<tch::CModule, tch::TchError> {
        self.net.trace(&self.params)
    }
}

impl Policy for SnapshotPolicy {
    fn act(&mut self, inputs: &PolicyInputs, deterministic: bool) -> Vec<f64> {
        self.net.act(
            &self.params,
            &mut self.work,
            inputs,
            deterministic,
            &mut self.rng,
        )
    }

    fn version(&self) -> u64 {
        self.version
    }
}
