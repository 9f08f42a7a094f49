//! The actor-critic agent: one trainer for every method and algorithm.
//!
//! The [`Method`] decides what each network reads (through [`Trunk`]) and whether a
//! predictor or encoder sits in front of the actor's head; the [`Algo`] decides the
//! losses (SAC, TD3, DDPG). Actions are normalised to [−1, 1] inside the networks
//! (`a = mid + half · tanh(·)`), in env units outside. Parameters are named by path:
//! `actor/…`, `critic/q0/…`, `critic/q1/…`, `alpha/log_alpha`.
//!
//! Speed (see `docs/benchmarks.md`): each network group's parameters live in one flat
//! buffer ([`crate::params`]), so Adam, the soft update and the bf16 refresh are one
//! fused pass each; the twin critics (and their targets) are one [`EnsembleMlp`] with a
//! batched matmul per layer; a batch goes to the device as one tensor; losses stay on the
//! device until [`Agent::losses`] reads them. The device and precision come from the
//! config; acting reads the exact `f32` weights on the CPU, as a policy rebuilt from a
//! snapshot does.

use std::cell::RefCell;
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

use delayrl_actor::policy::{ActWork, PolicyNet, PolicySpec, normals_like};
use delayrl_actor::{Policy, PolicyInputs};
use delayrl_common::delay::StartPolicy;
use delayrl_common::env::BoxSpace;
use tch::nn::Init;
use tch::{Device, Kind, Tensor};

use crate::method::{Algo, Method};
use crate::nets::{Activation, Dims, EnsembleMlp, Inputs, Trunk};
use crate::params::{Adam, ParamBuilder, ParamError, ParamId, ParamSet, Precision, Weights};
use crate::replay::Batch;

/// The `[agent]` table: the method, the algorithm, the networks, the optimisers and
/// the hardware they train on (defaults: the paper's official code).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AgentSettings {
    /// The method row.
    pub method: Method,
    /// The algorithm.
    pub algo: Algo,
    /// Hidden layers of every MLP.
    pub hidden: Vec<i64>,
    /// The hidden layers' nonlinearity.
    pub activation: Activation,
    /// Rows per gradient update.
    pub batch_size: u32,
    /// `H`; default `T + T_a`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub history: Option<u32>,
    /// `W`, steps of the `(õ_i, a_{i−1})` window of the sequence methods; default
    /// `max(H, 1)`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub window: Option<u32>,
    /// Discount γ.
    pub gamma: f64,
    /// Target smoothing τ.
    pub tau: f64,
    /// Actor learning rate.
    pub actor_lr: f64,
    /// Critic learning rate.
    pub critic_lr: f64,
    /// Entropy-temperature learning rate (SAC).
    pub alpha_lr: f64,
    /// Initial α (SAC).
    pub init_alpha: f64,
    /// Weight of the prediction / encoding loss.
    pub aux_weight: f64,
    /// Exploration noise σ (TD3, DDPG), in normalised action units.
    pub exploration_noise: f64,
    /// Target policy smoothing noise σ (TD3).
    pub target_noise: f64,
    /// Clip of the smoothing noise (TD3).
    pub noise_clip: f64,
    /// Critic updates per actor update (TD3).
    pub policy_delay: u64,
    /// Where the networks, optimiser state, batches and losses live.
    pub device: crate::hardware::DeviceChoice,
    /// The matmuls' arithmetic.
    pub precision: crate::hardware::PrecisionChoice,
}

impl Default for AgentSettings {
    fn default() -> Self {
        Self {
            method: Method::AugmentedMlp,
            algo: Algo::Sac,
            hidden: vec![256, 256],
            activation: Activation::Relu,
            batch_size: 256,
            history: None,
            window: None,
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 3e-4,
            init_alpha: 1.0,
            aux_weight: 0.1,
            exploration_noise: 0.1,
            target_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            device: crate::hardware::DeviceChoice::Auto,
            precision: crate::hardware::PrecisionChoice::Auto,
        }
    }
}

/// Hyperparameters of the agent as it is built: [`AgentSettings`] with the device and
/// precision resolved and the delay bound of the env (derived in
/// `TrainConfig::agent`).
#[derive(Debug, Clone, PartialEq)]
pub struct AgentConfig {
    /// The method row.
    pub method: Method,
    /// The algorithm.
    pub algo: Algo,
    /// Hidden layers of every MLP.
    pub hidden: Vec<i64>,
    /// The hidden layers' nonlinearity.
    pub activation: Activation,
    /// Discount γ.
    pub gamma: f64,
    /// Target smoothing τ.
    pub tau: f64,
    /// Actor learning rate.
    pub actor_lr: f64,
    /// Critic learning rate.
    pub critic_lr: f64,
    /// Entropy-temperature learning rate (SAC).
    pub alpha_lr: f64,
    /// Initial α (SAC).
    pub init_alpha: f64,
    /// Weight of the prediction / encoding loss.
    pub aux_weight: f64,
    /// Exploration noise σ (TD3, DDPG), in normalised action units.
    pub exploration_noise: f64,
    /// Target policy smoothing noise σ (TD3).
    pub target_noise: f64,
    /// Clip of the smoothing noise (TD3).
    pub noise_clip: f64,
    /// Critic updates per actor update (TD3).
    pub policy_delay: u64,
    /// `T`, to normalise the packet age input.
    pub max_delay: u32,
    /// The env's start policy (part of the policy's spec: what it sees before any
    /// packet).
    pub start: StartPolicy,
    /// Where the networks, optimiser state, batches and losses live.
    pub device: Device,
    /// The matmuls' arithmetic (see [`crate::params`]).
    pub precision: Precision,
    /// Threads of the fast CPU update (`run.learner_threads`; 1: the caller alone).
    pub threads: usize,
}

/// Losses of one update (0 where not computed).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Losses {
    /// Critic loss.
    pub critic: f64,
    /// Actor loss.
    pub actor: f64,
    /// Prediction / encoding loss.
    pub aux: f64,
    /// Entropy temperature α (SAC; 0 otherwise).
    pub alpha: f64,
    /// Mean Q of the batch.
    pub q: f64,
}

mod fast;

/// A loss value: computed on the host, or a device scalar read only when asked for.
#[derive(Debug)]
enum Scalar {
    Host(f64),
    Device(Tensor),
}

impl Scalar {
    fn value(&self) -> f64 {
        match self {
            Scalar::Host(v) => *v,
            Scalar::Device(t) => t.double_value(&[]),
        }
    }
}

/// The last update's losses.
#[derive(Debug, Default)]
struct LossTensors {
    critic: Option<Scalar>,
    actor: Option<Scalar>,
    aux: Option<Scalar>,
    alpha: Option<Scalar>,
    q: Option<Scalar>,
}

/// Time spent in each part of [`Agent::update`], summed over the updates since
/// profiling was switched on (the device is synchronised at each boundary).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UpdateProfile {
    /// `(part, seconds)` in the order the parts run.
    pub parts: Vec<(&'static str, f64)>,
    /// Updates measured.
    pub updates: u64,
}

impl UpdateProfile {
    fn add(&mut self, part: &'static str, seconds: f64) {
        match self.parts.iter_mut().find(|(p, _)| *p == part) {
            Some((_, s)) => *s += seconds,
            None => self.parts.push((part, seconds)),
        }
    }
}

/// The critics' structure: `K` members (2 for SAC and TD3, 1 for DDPG) as one
/// ensemble; a flat trunk (input selection) is shared, a sequence trunk is per member.
#[derive(Debug)]
struct CriticNet {
    trunks: Vec<Trunk>,
    q: EnsembleMlp,
}

impl CriticNet {
    fn new(b: &mut ParamBuilder, cfg: &AgentConfig, dims: Dims, members: usize) -> Self {
        let input = cfg.method.critic_input();
        let seq = cfg.method.sequence_model();
        let probe = Trunk::new(&mut ParamBuilder::new(), "", input, seq, dims);
        let trunks = if probe.has_params() {
            (0..members)
                .map(|k| Trunk::new(b, &format!("critic/q{k}/trunk"), input, seq, dims))
                .collect()
        } else {
            vec![probe]
        };
        let paths: Vec<String> = (0..members).map(|k| format!("critic/q{k}/q")).collect();
        let q = EnsembleMlp::new(
            b,
            &paths,
            (trunks[0].features() + dims.action, &cfg.hidden, 1),
            cfg.activation,
            true,
        );
        Self { trunks, q }
    }

    fn input(&self, w: Weights<'_>, x: &Inputs, action: &Tensor) -> Tensor {
        if self.trunks.len() == 1 {
            Tensor::cat(&[&self.trunks[0].forward(w, x), action], 1)
        } else {
            let k = self.trunks.len() as i64;
            let features = Tensor::stack(
                &self
                    .trunks
                    .iter()
                    .map(|t| t.forward(w, x))
                    .collect::<Vec<_>>(),
                0,
            );
            let action = action.unsqueeze(0).expand([k, -1, -1], false);
            Tensor::cat(&[&features, &action], 2)
        }
    }

    /// Every member's Q: `[K, B, 1]`.
    fn forward(&self, w: Weights<'_>, x: &Inputs, action: &Tensor) -> Tensor {
        self.q.forward(w, &self.input(w, x, action))
    }

    /// The first member's Q: `[B, 1]`.
    fn first(&self, w: Weights<'_>, x: &Inputs, action: &Tensor) -> Tensor {
        if self.trunks.len() == 1 {
            self.q.forward_member(w, &self.input(w, x, action), 0)
        } else {
            let input = Tensor::cat(&[&self.trunks[0].forward(w, x), action], 1);
            self.q.forward_member(w, &input, 0)
        }
    }
}

/// One update's inputs.
#[derive(Debug, Clone, Copy)]
struct Step<'a> {
    cur: &'a Inputs,
    nxt: &'a Inputs,
    action: &'a Tensor,
    reward: &'a Tensor,
    not_done: &'a Tensor,
    alpha: Option<&'a Tensor>,
    /// The update's noise, in the order it is used.
    noise: &'a [Tensor],
    actor_due: bool,
}

/// The agent: networks, targets, optimisers, counters.
#[derive(Debug)]
pub struct Agent {
    cfg: AgentConfig,
    dims: Dims,
    actor_net: PolicyNet,
    actor: ParamSet,
    actor_target: Option<ParamSet>,
    critic_net: CriticNet,
    critic: ParamSet,
    critic_target: ParamSet,
    alpha: ParamSet,
    log_alpha: ParamId,
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    target_entropy: f64,
    updates: u64,
    version: u64,
    rng: RefCell<Pcg64>,
    /// Host staging for batches and policy inputs (reused).
    staging: Vec<f32>,
    last: LossTensors,
    /// A CPU copy of the actor for acting when the agent lives elsewhere, and the
    /// version it holds.
    mirror: Option<(u64, ParamSet)>,
    actor_builder: ParamBuilder,
    profile: Option<(UpdateProfile, Instant)>,
    /// The fast CPU update, where it applies (see [`fast`]).
    fast: Option<fast::FastPath>,
    /// Buffers for acting (the fast path where it applies).
    act_work: ActWork,
}

/// Appends `src` to `out`, each value mapped by `f`.
fn push_mapped(out: &mut Vec<f32>, src: &[f32], f: impl Fn(usize, f32) -> f32) {
    out.extend(src.iter().enumerate().map(|(i, v)| f(i, *v)));
}

/// Cuts a flat tensor into `[rows, …]` views, in the order the parts were packed.
struct Cutter<'a> {
    flat: &'a Tensor,
    at: i64,
}

impl Cutter<'_> {
    fn take(&mut self, shape: &[i64]) -> Tensor {
        let n: i64 = shape.iter().product();
        let t = self.flat.narrow(0, self.at, n).view(shape);
        self.at += n;
        t
    }
}

impl Agent {
    /// Builds the networks for `dims` and an action space on the config's device;
    /// seeds libtorch with `seed` (the initial weights are drawn on the CPU, so they
    /// are the same on every device and in every precision).
    pub fn new(cfg: AgentConfig, dims: Dims, action_space: &BoxSpace, seed: u64) -> Self {
        // libtorch's generator is global: hold it while the weights are drawn, so
        // agents built on other threads at the same time do not interleave draws.
        let _guard = crate::params::init_lock();
        tch::manual_seed(seed as i64);
        let (device, precision) = (cfg.device, cfg.precision);

        let mut ab = ParamBuilder::new();
        let actor_net = PolicyNet::new(&mut ab, policy_spec(&cfg, dims, action_space));
        let actor_builder = ab.clone();
        let actor = ab.build(device, precision, true);
        let actor_target = match cfg.algo {
            Algo::Sac => None,
            Algo::Td3 | Algo::Ddpg => Some(actor_builder.clone().build_copy(&actor, device, false)),
        };
        let members = if cfg.algo == Algo::Ddpg { 1 } else { 2 };
        let mut cb = ParamBuilder::new();
        let critic_net = CriticNet::new(&mut cb, &cfg, dims, members);
        let critic_target_builder = cb.clone();
        let critic = cb.build(device, precision, true);
        let critic_target = critic_target_builder.build_copy(&critic, device, false);

        let mut alpha_b = ParamBuilder::new();
        let log_alpha = alpha_b.add(
            "alpha/log_alpha",
            &[1],
            Init::Const(cfg.init_alpha.ln()),
            false,
        );
        let alpha = alpha_b.build(device, Precision::F32, true);

        let mut agent = Self {
            actor_opt: Adam::new(&actor, cfg.actor_lr),
            critic_opt: Adam::new(&critic, cfg.critic_lr),
            alpha_opt: Adam::new(&alpha, cfg.alpha_lr),
            target_entropy: -(dims.action as f64),
            cfg,
            dims,
            actor_net,
            actor,
            actor_target,
            critic_net,
            critic,
            critic_target,
            alpha,
            log_alpha,
            updates: 0,
            version: 0,
            rng: RefCell::new(Pcg64::seed_from_u64(delayrl_common::seed::derive(
                seed,
                delayrl_common::seed::Stream::AgentNoise,
            ))),
            staging: Vec::new(),
            last: LossTensors::default(),
            mirror: None,
            fast: None,
            act_work: ActWork::tensor_only(),
            actor_builder,
            profile: None,
        };
        agent.fast = agent.fast_path();
        agent.act_work = ActWork::new(&agent.actor_net, &agent.actor);
        agent
    }

    /// Whether updates take the fast CPU path (else autograd).
    pub fn fast(&self) -> bool {
        self.fast.is_some()
    }

    /// Whether acting takes the fast path (MLP actors on raw buffers, else libtorch).
    pub fn fast_act(&self) -> bool {
        self.act_work.fast()
    }

    /// Switches the fast CPU path off (updates and actions go through autograd;
    /// tests compare).
    pub fn use_autograd(&mut self) {
        self.fast = None;
        self.act_work = ActWork::tensor_only();
    }

    /// The policy's spec (what a snapshot of it carries).
    pub fn policy_spec(&self) -> &PolicySpec {
        self.actor_net.spec()
    }

    /// The policy network's parameters (on the agent's device; a snapshot copies
    /// their `f32` masters).
    pub fn policy_params(&self) -> &ParamSet {
        &self.actor
    }

    /// Standard normal noise shaped like `t`, from the agent's own generator (so
    /// concurrent agents stay reproducible and the stream is checkpointed), on `t`'s
    /// device.
    fn randn_like(&self, t: &Tensor) -> Tensor {
        normals_like(t, &mut self.rng.borrow_mut())
    }

    /// The configuration.
    pub fn config(&self) -> &AgentConfig {
        &self.cfg
    }

    /// The device the agent trains on.
    pub fn device(&self) -> Device {
        self.cfg.device
    }

    /// Gradient updates done.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Switches the per-part timing of [`Agent::update`] on (resetting it) or off.
    pub fn set_profiling(&mut self, on: bool) {
        self.profile = on.then(|| (UpdateProfile::default(), Instant::now()));
    }

    /// The per-part timing so far (empty when profiling is off).
    pub fn profile(&self) -> UpdateProfile {
        self.profile
            .as_ref()
            .map(|(p, _)| p.clone())
            .unwrap_or_default()
    }

    /// Closes the current part of the profile (synchronising the device first).
    fn mark(&mut self, part: &'static str) {
        if let Some((profile, since)) = &mut self.profile {
            if let Device::Cuda(i) = self.cfg.device {
                tch::Cuda::synchronize(i as i64);
            }
            let now = Instant::now();
            profile.add(part, (now - *since).as_secs_f64());
            *since = now;
        }
    }

    /// The policy's parameters by name, as CPU `f32` tensors (what a policy snapshot
    /// carries, whatever the device and precision of training).
    pub fn policy_variables(&self) -> HashMap<String, Tensor> {
        self.actor
            .named()
            .into_iter()
            .map(|(n, t)| (n, t.to_device(Device::Cpu)))
            .collect()
    }

    /// Copies the policy's parameters in by name (what a snapshot carries). Every
    /// parameter of the actor network must be there with its shape, nothing else;
    /// on an error nothing is changed.
    pub fn load_policy(&mut self, tensors: &HashMap<String, Tensor>) -> Result<(), ParamError> {
        self.actor.load_named(tensors)?;
        self.mirror = None;
        Ok(())
    }

    /// The current entropy temperature α.
    pub fn alpha(&self) -> f64 {
        self.alpha
            .exact()
            .get(self.log_alpha)
            .exp()
            .double_value(&[0])
    }

    /// The last update's losses (reads them from the device).
    pub fn losses(&self) -> Losses {
        let v = |t: &Option<Scalar>| t.as_ref().map_or(0.0, Scalar::value);
        Losses {
            critic: v(&self.last.critic),
            actor: v(&self.last.actor),
            aux: v(&self.last.aux),
            alpha: v(&self.last.alpha),
            q: v(&self.last.q),
        }
    }

    fn delay_scale(&self) -> f32 {
        self.actor_net.delay_scale()
    }

    /// Packs a batch into one host buffer (actions normalised, delays scaled), moves
    /// it to the device as one tensor, and cuts it into the inputs of the current and
    /// next decisions, the action, the reward and `1 − terminated`.
    fn batch_tensors(
        &mut self,
        b: &Batch,
    ) -> (Inputs, Inputs, Tensor, Tensor, Tensor, Vec<Tensor>) {
        let n = b.size as i64;
        let Dims {
            obs,
            action,
            history,
            window,
        } = self.dims;
        let w = if b.window_seen.is_empty() { 0 } else { window };
        let (mid, half, a) = (self.actor_net.mid(), self.actor_net.half(), action as usize);
        let norm = |i: usize, v: f32| (v - mid[i % a]) / half[i % a];
        let scale = self.delay_scale();
        let mut s = std::mem::take(&mut self.staging);
        s.clear();
        for (cur, nxt) in [(&b.state, &b.next_state), (&b.seen, &b.next_seen)] {
            s.extend_from_slice(cur);
            s.extend_from_slice(nxt);
        }
        push_mapped(&mut s, &b.history, norm);
        push_mapped(&mut s, &b.next_history, norm);
        push_mapped(&mut s, &b.delay, |_, d| d / scale);
        push_mapped(&mut s, &b.next_delay, |_, d| d / scale);
        push_mapped(&mut s, &b.action, norm);
        s.extend_from_slice(&b.reward);
        push_mapped(&mut s, &b.terminated, |_, t| 1.0 - t);
        s.extend_from_slice(&b.window_seen);
        push_mapped(&mut s, &b.window_actions, norm);
        s.extend_from_slice(&b.next_window_seen);
        push_mapped(&mut s, &b.next_window_actions, norm);
        // The update's noise, drawn in the order it is used (SAC: the target's action,
        // then the actor's; TD3: the target smoothing), travels with the batch: one
        // transfer per update.
        let draws = match self.cfg.algo {
            Algo::Sac => 2,
            Algo::Td3 => 1,
            Algo::Ddpg => 0,
        };
        {
            let mut rng = self.rng.borrow_mut();
            s.extend((0..draws * b.size * a).map(|_| rng.sample::<f32, _>(StandardNormal)));
        }
        let flat = Tensor::from_slice(&s).to_device(self.cfg.device);
        self.staging = s;
        let mut c = Cutter { flat: &flat, at: 0 };
        let (state, next_state) = (c.take(&[n, obs]), c.take(&[n, obs]));
        let (seen, next_seen) = (c.take(&[n, obs]), c.take(&[n, obs]));
        let (hist, next_hist) = (
            c.take(&[n, history * action]),
            c.take(&[n, history * action]),
        );
        let (delay, next_delay) = (c.take(&[n, 1]), c.take(&[n, 1]));
        let act = c.take(&[n, action]);
        let reward = c.take(&[n, 1]);
        let not_done = c.take(&[n, 1]);
        let (ws, wa) = (c.take(&[n, w, obs]), c.take(&[n, w, action]));
        let (nws, nwa) = (c.take(&[n, w, obs]), c.take(&[n, w, action]));
        let noise: Vec<Tensor> = (0..draws).map(|_| c.take(&[n, action])).collect();
        let cur = Inputs {
            state,
            seen,
            history: hist,
            delay,
            window_seen: ws,
            window_actions: wa,
        };
        let nxt = Inputs {
            state: next_state,
            seen: next_seen,
            history: next_hist,
            delay: next_delay,
            window_seen: nws,
            window_actions: nwa,
        };
        (cur, nxt, act, reward, not_done, noise)
    }

    /// Normalised action, its log-probability (SAC) and the auxiliary reconstruction;
    /// the noise of a sampled action is `noise` when given (drawn with the batch),
    /// else drawn now.
    fn sample(
        &self,
        w: Weights<'_>,
        x: &Inputs,
        deterministic: bool,
        noise: Option<&Tensor>,
    ) -> (Tensor, Tensor, Option<Tensor>) {
        self.actor_net.sample(w, x, deterministic, |t| {
            noise.map_or_else(|| self.randn_like(t), Tensor::shallow_clone)
        })
    }

    /// One gradient update from a batch.
    pub fn update(&mut self, b: &Batch) {
        if let Some((_, since)) = &mut self.profile {
            *since = Instant::now();
        }
        self.updates += 1;
        let actor_due =
            self.cfg.algo != Algo::Td3 || self.updates.is_multiple_of(self.cfg.policy_delay.max(1));
        let sac = self.cfg.algo == Algo::Sac;
        // Losses of this update only (0 where it computes none); α as it uses it.
        self.last = LossTensors::default();
        self.last.alpha = sac.then(|| match self.fast {
            Some(_) => Scalar::Host(f64::from(self.alpha.master_slice()[0].exp())),
            // A device scalar, read only when asked for (no synchronisation per update).
            None => Scalar::Device(self.alpha.exact().get(self.log_alpha).exp().squeeze()),
        });
        match self.fast.take() {
            Some(fast::FastPath::F32(mut w)) => {
                self.update_fast(&mut w, b, actor_due);
                self.fast = Some(fast::FastPath::F32(w));
            }
            Some(fast::FastPath::Bf16(mut w)) => {
                self.update_fast(&mut w, b, actor_due);
                self.fast = Some(fast::FastPath::Bf16(w));
            }
            None => {
                let (cur, nxt, action, reward, not_done, noise) = self.batch_tensors(b);
                let alpha = sac.then(|| self.alpha.exact().get(self.log_alpha).exp().detach());
                self.mark("batch to device");
                let step = Step {
                    cur: &cur,
                    nxt: &nxt,
                    action: &action,
                    reward: &reward,
                    not_done: &not_done,
                    alpha: alpha.as_ref(),
                    noise: &noise,
                    actor_due,
                };
                self.update_autograd(&step);
            }
        }
        // Split over the fast path's threads (bit for bit the one-thread result).
        let pool = self.fast.as_ref().map(fast::FastPath::pool);
        if actor_due {
            if let Some(t) = &mut self.actor_target {
                match pool {
                    Some(pool) => t.soft_update_from_par(&self.actor, self.cfg.tau, pool),
                    None => t.soft_update_from(&self.actor, self.cfg.tau),
                }
            }
            self.version += 1;
        }
        if actor_due || self.cfg.algo != Algo::Td3 {
            match pool {
                Some(pool) => {
                    self.critic_target
                        .soft_update_from_par(&self.critic, self.cfg.tau, pool)
                }
                None => self
                    .critic_target
                    .soft_update_from(&self.critic, self.cfg.tau),
            }
        }
        self.mark("soft update");
        if let Some((p, _)) = &mut self.profile {
            p.updates += 1;
        }
    }

    /// The update through autograd: every method (the sequence models need it), and
    /// the reference the fused path is tested against.
    fn update_autograd(&mut self, st: &Step<'_>) {
        let Step {
            cur,
            nxt,
            action,
            reward,
            not_done,
            alpha,
            noise,
            actor_due,
        } = *st;
        let sac = self.cfg.algo == Algo::Sac;

        let target = tch::no_grad(|| {
            let next_q = match self.cfg.algo {
                Algo::Sac => {
                    let (a2, logp2, _) =
                        self.sample(self.actor.compute(), nxt, false, noise.first());
                    let q = self
                        .critic_net
                        .forward(self.critic_target.compute(), nxt, &a2)
                        .amin(0, false);
                    q - logp2 * alpha.expect("invariant: SAC has α")
                }
                Algo::Td3 => {
                    let t = self
                        .actor_target
                        .as_ref()
                        .expect("invariant: TD3 has a target actor");
                    let (a2, _, _) = self.sample(t.compute(), nxt, true, None);
                    let noise = (noise
                        .first()
                        .expect("invariant: TD3 draws its smoothing noise")
                        * self.cfg.target_noise)
                        .clamp(-self.cfg.noise_clip, self.cfg.noise_clip);
                    let a2 = (a2 + noise).clamp(-1.0, 1.0);
                    self.critic_net
                        .forward(self.critic_target.compute(), nxt, &a2)
                        .amin(0, false)
                }
                Algo::Ddpg => {
                    let t = self
                        .actor_target
                        .as_ref()
                        .expect("invariant: DDPG has a target actor");
                    let (a2, _, _) = self.sample(t.compute(), nxt, true, None);
                    self.critic_net
                        .first(self.critic_target.compute(), nxt, &a2)
                }
            };
            reward + not_done * next_q * self.cfg.gamma
        });

        self.mark("target (actor + target critics, forward)");

        let q = self.critic_net.forward(self.critic.compute(), cur, action);
        let members = self.critic_net.q.members() as f64;
        // Σ_k mean_b (Q_k − y)² = K · mean over all.
        let critic_loss = (&q - target.unsqueeze(0)).square().mean(Kind::Float) * members;
        self.mark("critics forward");
        let grads = self.critic.grads(&critic_loss);
        self.mark("critics backward");
        self.critic_opt.step(&mut self.critic, &grads);
        self.mark("critics Adam");
        self.last.critic = Some(Scalar::Device(critic_loss.detach()));
        self.last.q = Some(Scalar::Device(q.select(0, 0).mean(Kind::Float).detach()));

        if actor_due {
            let (a_new, logp, recon) = self.sample(self.actor.compute(), cur, !sac, noise.get(1));
            // Gradients flow through the critics to the action only: the backward
            // pass asks for the actor's leaves, so no critic weight gradient is made.
            let actor_loss = if sac {
                let q_new = self
                    .critic_net
                    .forward(self.critic.compute(), cur, &a_new)
                    .amin(0, false);
                (&logp * alpha.expect("invariant: SAC has α") - q_new).mean(Kind::Float)
            } else {
                (-self.critic_net.first(self.critic.compute(), cur, &a_new)).mean(Kind::Float)
            };
            let aux_loss = recon.map(|r| (r - &cur.state).square().mean(Kind::Float));
            let total = match &aux_loss {
                Some(aux) => &actor_loss + aux * self.cfg.aux_weight,
                None => actor_loss.shallow_clone(),
            };
            self.mark("actor forward (actor + critics)");
            let grads = self.actor.grads(&total);
            self.mark("actor backward");
            self.actor_opt.step(&mut self.actor, &grads);
            self.mark("actor Adam");
            self.last.actor = Some(Scalar::Device(actor_loss.detach()));
            self.last.aux = aux_loss.map(|a| Scalar::Device(a.detach()));
            if sac {
                self.update_alpha(&logp);
                self.mark("alpha");
            }
        }
    }

    /// SAC's temperature step: minimise `−log α · (log π + H̄)` with `H̄ = −|A|`; its
    /// gradient with respect to `log α` is `−mean(log π + H̄)`.
    fn update_alpha(&mut self, logp: &Tensor) {
        let grad = -(logp.detach().mean(Kind::Float) + self.target_entropy);
        self.alpha_opt.step(&mut self.alpha, &[grad.view([1])]);
    }

    /// Writes the agent into `dir` (which must exist): weights, targets, α and every
    /// optimiser's state as safetensors (CPU `f32`, by parameter name, so any device
    /// and precision can load them), counters as JSON.
    pub fn save(&self, dir: &Path) -> Result<(), tch::TchError> {
        let write = |named: Vec<(String, Tensor)>, file: &str| {
            let cpu: Vec<(String, Tensor)> = named
                .into_iter()
                .map(|(n, t)| (n, t.to_device(Device::Cpu).contiguous()))
                .collect();
            let refs: Vec<(&str, &Tensor)> = cpu.iter().map(|(n, t)| (n.as_str(), t)).collect();
            Tensor::write_safetensors(&refs, dir.join(file))
        };
        write(self.actor.named(), "actor.safetensors")?;
        write(self.critic.named(), "critic.safetensors")?;
        write(self.critic_target.named(), "critic_target.safetensors")?;
        if let Some(t) = &self.actor_target {
            write(t.named(), "actor_target.safetensors")?;
        }
        write(self.alpha.named(), "alpha.safetensors")?;
        let mut state = self.actor_opt.state(&self.actor, "actor_opt");
        state.extend(self.critic_opt.state(&self.critic, "critic_opt"));
        state.extend(self.alpha_opt.state(&self.alpha, "alpha_opt"));
        state.push(("updates".into(), Tensor::from(self.updates as i64)));
        state.push(("version".into(), Tensor::from(self.version as i64)));
        write(state, "optim.safetensors")?;
        let rng = serde_json::to_string(&*self.rng.borrow())
            .expect("invariant: the generator serialises");
        std::fs::write(dir.join("rng.json"), rng)?;
        Ok(())
    }

    /// Restores what [`Agent::save`] wrote (on this agent's device and precision).
    pub fn load(&mut self, dir: &Path) -> Result<(), tch::TchError> {
        let read = |file: &str| -> Result<HashMap<String, Tensor>, tch::TchError> {
            Ok(Tensor::read_safetensors(dir.join(file))?
                .into_iter()
                .collect())
        };
        let bad = |file: &str, e: ParamError| tch::TchError::FileFormat(format!("{file}: {e}"));
        let file = "actor.safetensors";
        self.actor
            .load_named(&read(file)?)
            .map_err(|e| bad(file, e))?;
        let file = "critic.safetensors";
        self.critic
            .load_named(&read(file)?)
            .map_err(|e| bad(file, e))?;
        let file = "critic_target.safetensors";
        self.critic_target
            .load_named(&read(file)?)
            .map_err(|e| bad(file, e))?;
        if let Some(t) = &mut self.actor_target {
            let file = "actor_target.safetensors";
            t.load_named(&read(file)?).map_err(|e| bad(file, e))?;
        }
        let file = "alpha.safetensors";
        self.alpha
            .load_named(&read(file)?)
            .map_err(|e| bad(file, e))?;
        let file = "optim.safetensors";
        let state = read(file)?;
        self.actor_opt
            .load_state(&self.actor, "actor_opt", &state)
            .map_err(|e| bad(file, e))?;
        self.critic_opt
            .load_state(&self.critic, "critic_opt", &state)
            .map_err(|e| bad(file, e))?;
        self.alpha_opt
            .load_state(&self.alpha, "alpha_opt", &state)
            .map_err(|e| bad(file, e))?;
        let count = |name: &str| {
            state
                .get(name)
                .map(|t| t.int64_value(&[]) as u64)
                .ok_or_else(|| bad(file, ParamError::Missing(name.into())))
        };
        self.updates = count("updates")?;
        self.version = count("version")?;
        let rng = std::fs::read_to_string(dir.join("rng.json"))?;
        *self.rng.borrow_mut() = serde_json::from_str(&rng)
            .map_err(|e| tch::TchError::FileFormat(format!("rng.json: {e}")))?;
        self.mirror = None;
        Ok(())
    }

    /// Brings the CPU copy of the actor up to the current version (agents off the CPU).
    fn refresh_mirror(&mut self) {
        let fresh = matches!(&self.mirror, Some((v, _)) if *v == self.version);
        if !fresh {
            let m = match self.mirror.take() {
                Some((_, mut m)) => {
                    m.copy_from(&self.actor);
                    m
                }
                None => self
                    .actor_builder
                    .clone()
                    .build_copy(&self.actor, Device::Cpu, false),
            };
            self.mirror = Some((self.version, m));
        }
    }
}

impl Policy for Agent {
    fn act(&mut self, inputs: &PolicyInputs, deterministic: bool) -> Vec<f64> {
        if self.actor.device() != Device::Cpu {
            self.refresh_mirror();
        }
        let set = match &self.mirror {
            Some((_, m)) if self.actor.device() != Device::Cpu => m,
            _ => &self.actor,
        };
        self.actor_net.act(
            set,
            &mut self.act_work,
            inputs,
            deterministic,
            &mut self.rng.borrow_mut(),
        )
    }

    fn version(&self) -> u64 {
        self.version
    }
}

/// The policy network's spec for an agent of `cfg` on `dims` and `action_space`.
fn policy_spec(cfg: &AgentConfig, dims: Dims, action_space: &BoxSpace) -> PolicySpec {
    PolicySpec {
        method: cfg.method,
        algo: cfg.algo,
        obs_dim: dims.obs as usize,
        action_dim: dims.action as usize,
        history: dims.history as usize,
        window: dims.window as usize,
        hidden: cfg.hidden.clone(),
        activation: cfg.activation,
        action_low: action_space.low().to_vec(),
        action_high: action_space.high().to_vec(),
        start: cfg.start,
        max_delay: cfg.max_delay,
        exploration_noise: cfg.exploration_noise,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(method: Method, algo: Algo) -> AgentConfig {
        AgentConfig {
            method,
            algo,
            hidden: vec![16, 16],
            activation: Activation::Relu,
            start: StartPolicy::RepeatFirst,
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 3e-4,
            init_alpha: 1.0,
            aux_weight: 0.1,
            exploration_noise: 0.1,
            target_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            max_delay: 2,
            device: Device::Cpu,
            precision: Precision::F32,
            threads: 1,
        }
    }

    fn dims() -> Dims {
        Dims {
            obs: 3,
            action: 2,
            history: 2,
            window: 2,
        }
    }

    fn space() -> BoxSpace {
        BoxSpace::new(vec![-1.0, -2.0], vec![1.0, 2.0])
    }

    #[test]
    fn alpha_moves_against_the_entropy_gap() {
        // log π = −1 per sample: entropy 1 > target −|A| = −2, so α must shrink.
        // Adam's first step is lr · g / (|g| + ε) with g = −mean(log π + H̄) = 3.
        let mut agent = Agent::new(cfg(Method::AugmentedMlp, Algo::Sac), dims(), &space(), 0);
        assert!((agent.alpha() - 1.0).abs() < 1e-6);
        let logp = Tensor::from_slice(&[-1.0f32, -1.0, -1.0]).view([3, 1]);
        agent.update_alpha(&logp);
        let expected = (-3e-4f64 * 3.0 / (3.0 + 1e-8)).exp();
        assert!(
            (agent.alpha() - expected).abs() < 1e-6,
            "{} vs {expected}",
            agent.alpha()
        );
        // Entropy below the target (log π = −1 with |A| = 0.5 …): α grows.
        let logp = Tensor::from_slice(&[5.0f32]).view([1, 1]);
        let before = agent.alpha();
        agent.update_alpha(&logp);
        assert!(agent.alpha() > before);
    }

    fn batch(n: usize, d: Dims) -> Batch {
        let (o, a, h, w) = (
            d.obs as usize,
            d.action as usize,
            d.history as usize,
            d.window as usize,
        );
        let f = |len: usize, k: f32| {
            (0..len)
                .map(|i| ((i as f32) * 0.37 + k).sin())
                .collect::<Vec<f32>>()
        };
        Batch {
            size: n,
            state: f(n * o, 0.1),
            next_state: f(n * o, 0.2),
            seen: f(n * o, 0.3),
            next_seen: f(n * o, 0.4),
            history: f(n * h * a, 0.5),
            next_history: f(n * h * a, 0.6),
            delay: vec![1.0; n],
            next_delay: vec![2.0; n],
            action: f(n * a, 0.7),
            reward: f(n, 0.8),
            terminated: (0..n).map(|i| (i % 5 == 0) as u8 as f32).collect(),
            window_seen: f(n * w * o, 0.9),
            window_actions: f(n * w * a, 1.0),
            next_window_seen: f(n * w * o, 1.1),
            next_window_actions: f(n * w * a, 1.2),
        }
    }

    #[test]
    fn every_method_and_algorithm_updates_and_round_trips_a_checkpoint() {
        let dir = std::env::temp_dir().join(format!("delayrl-agent-{}", std::process::id()));
        for method in Method::ALL {
            for algo in [Algo::Sac, Algo::Td3, Algo::Ddpg] {
                let mut agent = Agent::new(cfg(method, algo), dims(), &space(), 3);
                let b = batch(8, dims());
                for _ in 0..4 {
                    agent.update(&b);
                }
                let last = agent.losses();
                assert!(
                    last.critic.is_finite() && last.actor.is_finite(),
                    "{method} {algo}: {last:?}"
                );
                let has_aux = method.aux() != crate::method::Aux::None;
                assert_eq!(
                    last.aux != 0.0,
                    has_aux,
                    "{method} {algo}: aux loss {}",
                    last.aux
                );
                let inputs = PolicyInputs {
                    num_envs: 2,
                    obs: vec![0.1, 0.2, 0.3, -0.1, -0.2, -0.3],
                    delay: vec![1, 2],
                    history: vec![0.5; 2 * 2 * 2],
                    window_seen: vec![0.1; 2 * 2 * 3],
                    window_actions: vec![0.2; 2 * 2 * 2],
                };
                let a = agent.act(&inputs, true);
                assert_eq!(a.len(), 4);
                assert!(
                    a[0].abs() <= 1.0 && a[1].abs() <= 2.0,
                    "{a:?} inside the action space"
                );
                std::fs::create_dir_all(&dir).expect("dir");
                agent.save(&dir).expect("save");
                let mut other = Agent::new(cfg(method, algo), dims(), &space(), 99);
                assert_ne!(
                    other.act(&inputs, true),
                    a,
                    "{method} {algo}: a fresh agent differs"
                );
                other.load(&dir).expect("load");
                assert_eq!(
                    other.act(&inputs, true),
                    a,
                    "{method} {algo}: loaded agent acts the same"
                );
                assert_eq!(other.updates(), 4);
                // Training continues identically after a load (optimiser and noise
                // generator states included).
                agent.update(&b);
                other.update(&b);
                let (l1, l2) = (agent.losses(), other.losses());
                assert_eq!(l1, l2, "{method} {algo}: resumed update differs");
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Largest absolute difference between two sets' master weights.
    fn max_diff(a: &ParamSet, b: &ParamSet) -> f64 {
        (a.flat() - b.flat()).abs().max().double_value(&[])
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / a.abs().max(b.abs()).max(1e-3)
    }

    /// Every loss of the last update of `a` and `b` within a relative `tol`.
    fn assert_losses_close(a: &Agent, b: &Agent, tol: f64, what: &str) {
        let (l1, l2) = (a.losses(), b.losses());
        for (name, x, y) in [
            ("critic", l1.critic, l2.critic),
            ("actor", l1.actor, l2.actor),
            ("aux", l1.aux, l2.aux),
            ("q", l1.q, l2.q),
            ("alpha", l1.alpha, l2.alpha),
        ] {
            assert!(rel(x, y) < tol, "{what}: {name} {x} vs {y}");
        }
    }

    fn fast_methods() -> impl Iterator<Item = Method> {
        Method::ALL
            .into_iter()
            .filter(|m| m.sequence_model().is_none())
    }

    /// A batch scaled down so that no squashed action saturates (see
    /// `the_fast_path_computes_what_autograd_computes`).
    fn quiet_batch(n: usize) -> Batch {
        let mut b = batch(n, dims());
        for v in [
            &mut b.state,
            &mut b.next_state,
            &mut b.seen,
            &mut b.next_seen,
            &mut b.history,
            &mut b.next_history,
        ] {
            v.iter_mut().for_each(|x| *x *= 0.3);
        }
        b
    }

    /// The flat master weights' bits.
    fn bits(set: &ParamSet) -> Vec<u32> {
        set.master_slice().iter().map(|v| v.to_bits()).collect()
    }

    /// The losses of an update as bits (absent: `u64::MAX`).
    fn loss_bits(a: &Agent) -> [u64; 5] {
        let l = a.losses();
        [l.critic, l.actor, l.aux, l.q, l.alpha]
            .map(|v| if v.is_nan() { u64::MAX } else { v.to_bits() })
    }

    #[test]
    fn a_thread_count_gives_the_same_bits_every_time() {
        // Threads split each update's rows; the same config, seed, batches and thread
        // count give the same losses and weights bit for bit, on every fast method,
        // algorithm and precision, with uneven parts (batch 37 over 2 and 3 threads).
        let b = batch(37, dims());
        for (method, algo) in
            fast_methods().flat_map(|m| [Algo::Sac, Algo::Td3, Algo::Ddpg].map(move |a| (m, a)))
        {
            for precision in [Precision::F32, Precision::Bf16] {
                for threads in [2, 3] {
                    let c = AgentConfig {
                        precision,
                        threads,
                        ..cfg(method, algo)
                    };
                    let mut x = Agent::new(c.clone(), dims(), &space(), 3);
                    let mut y = Agent::new(c, dims(), &space(), 3);
                    assert!(x.fast(), "{method} {algo} {precision}");
                    for step in 0..4 {
                        x.update(&b);
                        y.update(&b);
                        assert_eq!(
                            loss_bits(&x),
                            loss_bits(&y),
                            "{method} {algo} {precision} {threads} threads, step {step}"
                        );
                    }
                    for (name, p, q) in [
                        ("actor", &x.actor, &y.actor),
                        ("critic", &x.critic, &y.critic),
                        ("critic target", &x.critic_target, &y.critic_target),
                        ("alpha", &x.alpha, &y.alpha),
                    ] {
                        assert!(
                            bits(p) == bits(q),
                            "{method} {algo} {precision} {threads} threads: {name} differs"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn more_threads_change_only_the_rounding() {
        // 1 thread against 2, 3 (uneven parts) and 4, batch 256: the split changes the
        // order of the sums over rows, nothing else. Measured after 20 updates: weights
        // within 1.2e-7 (f32) and 5.4e-7 (bf16, where a different sum can flip a bf16
        // rounding of a product's input) of one thread's; asserted: 1e-6 and 1e-4, and
        // losses within a relative 1e-5 and 1e-3.
        let b = quiet_batch(256);
        for method in [Method::AugmentedMlp, Method::Prediction, Method::Encoding] {
            for precision in [Precision::F32, Precision::Bf16] {
                let c = |threads| AgentConfig {
                    precision,
                    threads,
                    ..cfg(method, Algo::Sac)
                };
                for threads in [2, 3, 4] {
                    let mut many = Agent::new(c(threads), dims(), &space(), 9);
                    let mut base = Agent::new(c(1), dims(), &space(), 9);
                    let (loss_tol, weight_tol) = match precision {
                        Precision::F32 => (1e-5, 1e-6),
                        Precision::Bf16 => (1e-3, 1e-4),
                    };
                    for step in 0..20 {
                        many.update(&b);
                        base.update(&b);
                        assert_losses_close(
                            &base,
                            &many,
                            loss_tol,
                            &format!("{method} {precision} {threads} threads, step {step}"),
                        );
                    }
                    for (name, p, q) in [
                        ("actor", &base.actor, &many.actor),
                        ("critic", &base.critic, &many.critic),
                        ("critic target", &base.critic_target, &many.critic_target),
                    ] {
                        let d = max_diff(p, q);
                        assert!(
                            d < weight_tol,
                            "{method} {precision} {threads} threads: {name} differs by {d:e}"
                        );
                    }
                    eprintln!(
                        "{method} {precision} {threads} threads: weights within {:e} / {:e} / {:e}",
                        max_diff(&base.actor, &many.actor),
                        max_diff(&base.critic, &many.critic),
                        max_diff(&base.critic_target, &many.critic_target)
                    );
                }
            }
        }
    }

    #[test]
    fn the_fast_path_computes_what_autograd_computes() {
        // Same seed, same batches: the fast CPU update and the autograd update give
        // the same losses and weights (f32; the products are the same MKL sgemm, only
        // summation orders and libm's tanh against libtorch's differ). The batch is
        // scaled down so no squashed action saturates: at |u| ≳ 8, 1 − tanh²(u) is
        // below f32's resolution and log(1 − a² + 1e-6) amplifies a 1-ulp difference
        // in tanh into 0.1 of log-probability.
        let b = quiet_batch(32);
        for (method, algo, activation) in fast_methods().flat_map(|m| {
            [Algo::Sac, Algo::Td3, Algo::Ddpg]
                .into_iter()
                .flat_map(move |a| {
                    [Activation::Relu, Activation::Tanh]
                        .into_iter()
                        .map(move |f| (m, a, f))
                })
        }) {
            {
                let cfg = |method, algo| AgentConfig {
                    activation,
                    ..cfg(method, algo)
                };
                let mut fast = Agent::new(cfg(method, algo), dims(), &space(), 5);
                let mut slow = Agent::new(cfg(method, algo), dims(), &space(), 5);
                assert!(fast.fast(), "{method} {algo}: the fast path applies");
                // tanh: the fused loops' rational approximation against libtorch's
                // tanh (a few ulps apart) on top of the summation orders; measured: a
                // relative 2.4e-4 on vanilla SAC's near-zero actor loss, ≤ 2.4e-5 elsewhere.
                let loss_tol = match activation {
                    Activation::Relu => 1e-4,
                    Activation::Tanh => 1e-3,
                };
                slow.use_autograd();
                for step in 0..6 {
                    fast.update(&b);
                    slow.update(&b);
                    assert_losses_close(
                        &fast,
                        &slow,
                        loss_tol,
                        &format!("{method} {algo} {activation:?} step {step}"),
                    );
                }
                let da = max_diff(&fast.actor, &slow.actor);
                let dc = max_diff(&fast.critic, &slow.critic);
                let dt = max_diff(&fast.critic_target, &slow.critic_target);
                // Measured: ≤ 1.2e-7 (ReLU), ≤ 2.4e-7 (tanh): a few f32 ulps, for
                // every method and algorithm.
                assert!(
                    da < 1e-6 && dc < 1e-6 && dt < 1e-6,
                    "{method} {algo} {activation:?}: weights differ by {da:e} / {dc:e} / {dt:e}"
                );
                // Acting: the same actions, deterministic and sampled (same noise).
                let inputs = PolicyInputs {
                    num_envs: 3,
                    obs: (0..9).map(|i| (f64::from(i) * 0.7).sin() * 0.3).collect(),
                    delay: vec![0, 1, 2],
                    history: (0..12).map(|i| (f64::from(i) * 0.3).cos()).collect(),
                    window_seen: vec![],
                    window_actions: vec![],
                };
                for deterministic in [true, false] {
                    let (x, y) = (
                        fast.act(&inputs, deterministic),
                        slow.act(&inputs, deterministic),
                    );
                    for (p, q) in x.iter().zip(&y) {
                        assert!((p - q).abs() < 1e-5, "{method} {algo} act: {x:?} vs {y:?}");
                    }
                }
                let moved = max_diff(
                    &fast.actor,
                    &Agent::new(cfg(method, algo), dims(), &space(), 5).actor,
                );
                assert!(
                    moved > 1e-3,
                    "{method} {algo}: the actor trained ({moved:e})"
                );
            }
        }
    }

    #[test]
    fn the_tensor_operation_path_matches_the_fused_cpu_loops() {
        // What a GPU runs (whole-buffer tensor ops for Adam, the soft update and the
        // bf16 refresh) against the fused CPU loops, both through autograd.
        let b = batch(16, dims());
        for precision in [Precision::F32, Precision::Bf16] {
            let c = AgentConfig {
                precision,
                ..cfg(Method::EncodingDetached, Algo::Sac)
            };
            let mut fused = Agent::new(c.clone(), dims(), &space(), 2);
            let mut ops = Agent::new(c, dims(), &space(), 2);
            fused.use_autograd();
            ops.use_autograd();
            for set in [
                &mut ops.actor,
                &mut ops.critic,
                &mut ops.critic_target,
                &mut ops.alpha,
            ] {
                set.use_tensor_ops();
            }
            for _ in 0..4 {
                fused.update(&b);
                ops.update(&b);
            }
            let d = max_diff(&fused.actor, &ops.actor).max(max_diff(&fused.critic, &ops.critic));
            assert!(d < 1e-5, "{precision}: {d:e}");
            assert!(max_diff(&fused.critic_target, &ops.critic_target) < 1e-6);
        }
    }

    #[test]
    fn bf16_updates_track_f32_updates() {
        // Same seed, same batches, bf16 against f32: the first update's losses agree
        // to bf16's resolution (8 bits of mantissa in the products' inputs, f32 sums),
        // and after 20 updates the policies still act alike.
        let b = batch(64, dims());
        for method in [Method::AugmentedMlp, Method::Prediction, Method::Vanilla] {
            let mut f = Agent::new(cfg(method, Algo::Sac), dims(), &space(), 8);
            let mut h = Agent::new(
                AgentConfig {
                    precision: Precision::Bf16,
                    ..cfg(method, Algo::Sac)
                },
                dims(),
                &space(),
                8,
            );
            assert!(h.fast(), "bf16 takes the fast path");
            f.update(&b);
            h.update(&b);
            let (lf, lh) = (f.losses(), h.losses());
            assert!(
                rel(lf.critic, lh.critic) < 2e-2,
                "{method}: critic {} vs {}",
                lf.critic,
                lh.critic
            );
            assert!(
                rel(lf.actor, lh.actor) < 2e-2,
                "{method}: actor {} vs {}",
                lf.actor,
                lh.actor
            );
            for _ in 0..19 {
                f.update(&b);
                h.update(&b);
            }
            // Adam moves a weight by at most lr = 1e-3 a step; bf16's rounding flips the
            // sign of near-zero gradient components, so some weights drift by a few lr.
            let d = max_diff(&f.actor, &h.actor);
            assert!(d < 1e-2, "{method}: weights {d:e} apart after 20 updates");
            let inputs = PolicyInputs {
                num_envs: 2,
                obs: vec![0.1, 0.2, 0.3, -0.1, -0.2, -0.3],
                delay: vec![1, 2],
                history: vec![0.5; 2 * 2 * 2],
                window_seen: vec![],
                window_actions: vec![],
            };
            let (af, ah) = (f.act(&inputs, true), h.act(&inputs, true));
            for (x, y) in af.iter().zip(&ah) {
                assert!((x - y).abs() < 2e-2, "{method}: actions {af:?} vs {ah:?}");
            }
        }
    }

    #[test]
    fn checkpoints_move_between_precisions() {
        let dir = std::env::temp_dir().join(format!("delayrl-prec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let b = batch(16, dims());
        let inputs = PolicyInputs {
            num_envs: 1,
            obs: vec![0.1, 0.2, 0.3],
            delay: vec![1],
            history: vec![0.5; 2 * 2],
            window_seen: vec![],
            window_actions: vec![],
        };
        for (from, to) in [
            (Precision::Bf16, Precision::F32),
            (Precision::F32, Precision::Bf16),
        ] {
            let mk = |p| {
                Agent::new(
                    AgentConfig {
                        precision: p,
                        ..cfg(Method::AugmentedMlp, Algo::Sac)
                    },
                    dims(),
                    &space(),
                    4,
                )
            };
            let mut a = mk(from);
            for _ in 0..5 {
                a.update(&b);
            }
            a.save(&dir).expect("save");
            let mut other = mk(to);
            other.load(&dir).expect("load");
            assert_eq!(
                max_diff(&a.actor, &other.actor),
                0.0,
                "{from} → {to}: master weights"
            );
            assert_eq!(max_diff(&a.critic_target, &other.critic_target), 0.0);
            assert_eq!(other.updates(), 5);
            // Acting reads the f32 masters in every precision: the same actions.
            assert_eq!(
                a.act(&inputs, true),
                other.act(&inputs, true),
                "{from} → {to}"
            );
            other.update(&b);
            assert!(other.losses().critic.is_finite());
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    #[ignore = "needs a CUDA device and the CUDA libtorch (deploy/bootstrap.sh --cuda); run by deploy/experiments/gpu_check.sh"]
    fn cuda_updates_match_the_cpu() {
        assert!(tch::Cuda::is_available(), "no CUDA device");
        let b = batch(64, dims());
        for precision in [Precision::F32, Precision::Bf16] {
            for method in [
                Method::AugmentedMlp,
                Method::EncodingDetached,
                Method::AugmentedRnn,
            ] {
                let c = AgentConfig {
                    precision,
                    ..cfg(method, Algo::Sac)
                };
                let mut cpu = Agent::new(c.clone(), dims(), &space(), 6);
                let mut gpu = Agent::new(
                    AgentConfig {
                        device: Device::Cuda(0),
                        ..c
                    },
                    dims(),
                    &space(),
                    6,
                );
                assert!(!gpu.fast());
                for _ in 0..5 {
                    cpu.update(&b);
                    gpu.update(&b);
                }
                let (lc, lg) = (cpu.losses(), gpu.losses());
                let tol = if precision == Precision::F32 {
                    1e-3
                } else {
                    5e-2
                };
                assert!(
                    rel(lc.critic, lg.critic) < tol,
                    "{method} {precision}: {lc:?} vs {lg:?}"
                );
                let on_cpu = gpu.policy_variables();
                assert!(on_cpu.values().all(|t| t.device() == Device::Cpu));
                let dir = std::env::temp_dir().join(format!("delayrl-cuda-{}", std::process::id()));
                std::fs::create_dir_all(&dir).expect("dir");
                gpu.save(&dir).expect("save");
                cpu.load(&dir).expect("a GPU checkpoint loads on the CPU");
                let _ = std::fs::remove_dir_all(&dir);
            }
        }
    }
}
