//! The actor-critic agent: one trainer for every method and algorithm.
//!
//! The [`Method`] decides what each network reads (through [`Trunk`]) and whether a
//! predictor or encoder sits in front of the actor's head; the [`Algo`] decides the
//! losses (SAC, TD3, DDPG). Actions are normalised to [−1, 1] inside the networks
//! (`a = mid + half · tanh(·)`), in env units outside. Variables are named by path:
//! `actor/…`, `critic/q0/…`, `critic/q1/…`, `alpha/log_alpha`.

use std::cell::RefCell;
use std::collections::HashMap;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

use delayrl_actor::{Policy, PolicyInputs};
use delayrl_common::env::BoxSpace;
use tch::nn::{self, VarStore};
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::method::{Algo, Aux, Method};
use crate::nets::{Dims, Inputs, Mlp, Trunk};
use crate::replay::Batch;

/// Hyperparameters of the agent (defaults: the paper's official code).
#[derive(Debug, Clone, PartialEq)]
pub struct AgentConfig {
    /// The method row.
    pub method: Method,
    /// The algorithm.
    pub algo: Algo,
    /// Hidden layers of every MLP.
    pub hidden: Vec<i64>,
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

#[derive(Debug)]
enum AuxNet {
    None,
    Predictor(Mlp),
    Encoder { enc: Mlp, dec: Mlp },
}

#[derive(Debug)]
struct ActorNet {
    trunk: Trunk,
    aux: AuxNet,
    detached: bool,
    head: Mlp,
}

impl ActorNet {
    fn new(p: &nn::Path, cfg: &AgentConfig, dims: Dims) -> Self {
        let method = cfg.method;
        let trunk = Trunk::new(
            &(p / "trunk"),
            method.actor_input(),
            method.sequence_model(),
            dims,
        );
        let latent = *cfg.hidden.last().unwrap_or(&256);
        let (aux, detached, head_in) = match method.aux() {
            Aux::None => (AuxNet::None, false, trunk.features()),
            Aux::Prediction { detached } => (
                AuxNet::Predictor(Mlp::new(
                    &(p / "predictor"),
                    trunk.features(),
                    &cfg.hidden,
                    dims.obs,
                )),
                detached,
                dims.obs,
            ),
            Aux::Encoding { detached } => (
                AuxNet::Encoder {
                    enc: Mlp::new(&(p / "encoder"), trunk.features(), &cfg.hidden, latent),
                    dec: Mlp::new(&(p / "decoder"), latent, &cfg.hidden, dims.obs),
                },
                detached,
                latent,
            ),
        };
        let out = match cfg.algo {
            Algo::Sac => 2 * dims.action,
            Algo::Td3 | Algo::Ddpg => dims.action,
        };
        let head = Mlp::new(&(p / "head"), head_in, &cfg.hidden, out);
        Self {
            trunk,
            aux,
            detached,
            head,
        }
    }

    /// The head's raw output and, for the auxiliary methods, the reconstruction of
    /// the true state its loss compares with `s`.
    fn forward(&self, x: &Inputs) -> (Tensor, Option<Tensor>) {
        let features = self.trunk.forward(x);
        let (head_in, recon) = match &self.aux {
            AuxNet::None => (features, None),
            AuxNet::Predictor(f) => {
                let s_hat = f.forward(&features);
                (s_hat.shallow_clone(), Some(s_hat))
            }
            AuxNet::Encoder { enc, dec } => {
                let z = enc.forward(&features).relu();
                let recon = dec.forward(&z);
                (z, Some(recon))
            }
        };
        let head_in = if self.detached {
            head_in.detach()
        } else {
            head_in
        };
        (self.head.forward(&head_in), recon)
    }
}

#[derive(Debug)]
struct Critic {
    trunk: Trunk,
    q: Mlp,
}

impl Critic {
    fn new(p: &nn::Path, cfg: &AgentConfig, dims: Dims) -> Self {
        let trunk = Trunk::new(
            &(p / "trunk"),
            cfg.method.critic_input(),
            cfg.method.sequence_model(),
            dims,
        );
        let q = Mlp::new(&(p / "q"), trunk.features() + dims.action, &cfg.hidden, 1);
        Self { trunk, q }
    }

    fn forward(&self, x: &Inputs, action: &Tensor) -> Tensor {
        self.q
            .forward(&Tensor::cat(&[&self.trunk.forward(x), action], 1))
    }
}

/// Pairs of (target, source) variables with the same name.
fn pairs(target: &VarStore, source: &VarStore) -> Vec<(Tensor, Tensor)> {
    let src = source.variables();
    let mut out: Vec<(String, Tensor, Tensor)> = target
        .variables()
        .into_iter()
        .map(|(name, t)| {
            let s = src
                .get(&name)
                .expect("invariant: target and source have the same structure")
                .shallow_clone();
            (name, t, s)
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out.into_iter().map(|(_, t, s)| (t, s)).collect()
}

fn soft_update(pairs: &mut [(Tensor, Tensor)], tau: f64) {
    tch::no_grad(|| {
        for (t, s) in pairs.iter_mut() {
            let _ = t.lerp_(s, tau);
        }
    });
}

/// Trainable variables in name order (a stable order for optimiser state).
fn params(vs: &VarStore) -> Vec<Tensor> {
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .map(|(_, t)| t)
        .collect()
}

/// The target actor of TD3 / DDPG: its store, its network, and its (target, source)
/// variable pairs for the soft update.
type TargetActor = (VarStore, ActorNet, Vec<(Tensor, Tensor)>);

/// The agent: networks, targets, optimisers, counters.
#[derive(Debug)]
pub struct Agent {
    cfg: AgentConfig,
    dims: Dims,
    mid: Vec<f32>,
    half: Vec<f32>,
    actor_vs: VarStore,
    actor: ActorNet,
    actor_target: Option<TargetActor>,
    critic_vs: VarStore,
    critics: Vec<Critic>,
    critic_target_vs: VarStore,
    critic_targets: Vec<Critic>,
    critic_pairs: Vec<(Tensor, Tensor)>,
    alpha_vs: VarStore,
    log_alpha: Tensor,
    actor_opt: Adam,
    critic_opt: Adam,
    alpha_opt: Adam,
    target_entropy: f64,
    updates: u64,
    version: u64,
    rng: RefCell<Pcg64>,
}

/// Row-major parts of a batch of network inputs.
#[derive(Debug, Clone, Copy)]
struct RawInputs<'a> {
    rows: usize,
    state: &'a [f32],
    seen: &'a [f32],
    history: &'a [f32],
    delay: &'a [f32],
    window_seen: &'a [f32],
    window_actions: &'a [f32],
}

fn tensor(v: &[f32], shape: &[i64]) -> Tensor {
    Tensor::from_slice(v).view(shape)
}

impl Agent {
    /// Builds the networks for `dims` and an action space; seeds libtorch with `seed`.
    pub fn new(cfg: AgentConfig, dims: Dims, action_space: &BoxSpace, seed: u64) -> Self {
        // libtorch's generator is global: hold it while the weights are drawn, so
        // agents built on other threads at the same time do not interleave draws.
        static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _guard = INIT.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        tch::manual_seed(seed as i64);
        let device = Device::Cpu;
        let actor_vs = VarStore::new(device);
        let actor = ActorNet::new(&(actor_vs.root() / "actor"), &cfg, dims);
        let actor_target = match cfg.algo {
            Algo::Sac => None,
            Algo::Td3 | Algo::Ddpg => {
                let mut vs = VarStore::new(device);
                let net = ActorNet::new(&(vs.root() / "actor"), &cfg, dims);
                vs.copy(&actor_vs).expect("invariant: same structure");
                let p = pairs(&vs, &actor_vs);
                Some((vs, net, p))
            }
        };
        let n_critics = if cfg.algo == Algo::Ddpg { 1 } else { 2 };
        let critic_vs = VarStore::new(device);
        let critics: Vec<Critic> = (0..n_critics)
            .map(|i| Critic::new(&(critic_vs.root() / "critic" / format!("q{i}")), &cfg, dims))
            .collect();
        let mut critic_target_vs = VarStore::new(device);
        let critic_targets: Vec<Critic> = (0..n_critics)
            .map(|i| {
                Critic::new(
                    &(critic_target_vs.root() / "critic" / format!("q{i}")),
                    &cfg,
                    dims,
                )
            })
            .collect();
        critic_target_vs
            .copy(&critic_vs)
            .expect("invariant: same structure");
        let critic_pairs = pairs(&critic_target_vs, &critic_vs);
        let alpha_vs = VarStore::new(device);
        let log_alpha = alpha_vs.root().sub("alpha").var(
            "log_alpha",
            &[1],
            nn::Init::Const(cfg.init_alpha.ln()),
        );
        let (mid, half) = action_space
            .low()
            .iter()
            .zip(action_space.high())
            .map(|(l, h)| (((l + h) / 2.0) as f32, ((h - l) / 2.0) as f32))
            .unzip();
        Self {
            actor_opt: Adam::new(params(&actor_vs), cfg.actor_lr),
            critic_opt: Adam::new(params(&critic_vs), cfg.critic_lr),
            alpha_opt: Adam::new(vec![log_alpha.shallow_clone()], cfg.alpha_lr),
            target_entropy: -(dims.action as f64),
            cfg,
            dims,
            mid,
            half,
            actor_vs,
            actor,
            actor_target,
            critic_vs,
            critics,
            critic_target_vs,
            critic_targets,
            critic_pairs,
            alpha_vs,
            log_alpha,
            updates: 0,
            version: 0,
            rng: RefCell::new(Pcg64::seed_from_u64(seed ^ 0xA6E7)),
        }
    }

    /// Standard normal noise shaped like `t`, from the agent's own generator (so
    /// concurrent agents stay reproducible and the stream is checkpointed).
    fn randn_like(&self, t: &Tensor) -> Tensor {
        let shape = t.size();
        let n: i64 = shape.iter().product();
        let mut rng = self.rng.borrow_mut();
        let noise: Vec<f32> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
        Tensor::from_slice(&noise).view(shape.as_slice())
    }

    /// The configuration.
    pub fn config(&self) -> &AgentConfig {
        &self.cfg
    }

    /// Gradient updates done.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The policy's variables by name (what a policy snapshot carries).
    pub fn policy_variables(&self) -> HashMap<String, Tensor> {
        self.actor_vs.variables()
    }

    /// Copies the policy's variables in by name (what a snapshot carries). Every
    /// variable of the actor network must be there with its shape; on an error
    /// nothing is changed.
    pub fn load_policy(&mut self, tensors: &HashMap<String, Tensor>) -> Result<(), String> {
        let mut vars: Vec<(String, Tensor)> = self.actor_vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, var) in &vars {
            let src = tensors
                .get(name)
                .ok_or_else(|| format!("the snapshot has no tensor {name:?}"))?;
            if src.size() != var.size() {
                return Err(format!(
                    "tensor {name:?} has shape {:?}, the network needs {:?}",
                    src.size(),
                    var.size()
                ));
            }
        }
        if let Some(extra) = tensors.keys().find(|k| !vars.iter().any(|(n, _)| n == *k)) {
            return Err(format!("the network has no variable {extra:?}"));
        }
        tch::no_grad(|| {
            for (name, var) in &mut vars {
                var.copy_(&tensors[name.as_str()]);
            }
        });
        Ok(())
    }

    /// The current entropy temperature α.
    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp().double_value(&[0])
    }

    fn normalise(&self, actions: &[f32]) -> Vec<f32> {
        let a = self.dims.action as usize;
        actions
            .iter()
            .enumerate()
            .map(|(i, v)| (v - self.mid[i % a]) / self.half[i % a])
            .collect()
    }

    fn delay_scale(&self) -> f32 {
        self.cfg.max_delay.max(1) as f32
    }

    /// Tensors from row-major `f32` parts (env-unit actions, raw delays).
    fn inputs(&self, raw: RawInputs<'_>) -> Inputs {
        let n = raw.rows as i64;
        let Dims {
            obs,
            action,
            history,
            window,
        } = self.dims;
        let w = if raw.window_seen.is_empty() {
            0
        } else {
            window
        };
        let delay: Vec<f32> = raw.delay.iter().map(|d| d / self.delay_scale()).collect();
        Inputs {
            state: tensor(raw.state, &[n, obs]),
            seen: tensor(raw.seen, &[n, obs]),
            history: tensor(&self.normalise(raw.history), &[n, history * action]),
            delay: tensor(&delay, &[n, 1]),
            window_seen: tensor(raw.window_seen, &[n, w, obs]),
            window_actions: tensor(&self.normalise(raw.window_actions), &[n, w, action]),
        }
    }

    /// Inputs of the current (`next = false`) or next decision of a batch.
    fn batch_inputs(&self, b: &Batch, next: bool) -> Inputs {
        fn pick<'a>(next: bool, cur: &'a [f32], nxt: &'a [f32]) -> &'a [f32] {
            if next { nxt } else { cur }
        }
        self.inputs(RawInputs {
            rows: b.size,
            state: pick(next, &b.state, &b.next_state),
            seen: pick(next, &b.seen, &b.next_seen),
            history: pick(next, &b.history, &b.next_history),
            delay: pick(next, &b.delay, &b.next_delay),
            window_seen: pick(next, &b.window_seen, &b.next_window_seen),
            window_actions: pick(next, &b.window_actions, &b.next_window_actions),
        })
    }

    fn policy_inputs(&self, x: &PolicyInputs) -> Inputs {
        let f = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
        let seen = f(&x.obs);
        let delay: Vec<f32> = x.delay.iter().map(|d| *d as f32).collect();
        self.inputs(RawInputs {
            rows: x.num_envs,
            // The true state is never an actor input; the slot holds õ for the shapes.
            state: &seen,
            seen: &seen,
            history: &f(&x.history),
            delay: &delay,
            window_seen: &f(&x.window_seen),
            window_actions: &f(&x.window_actions),
        })
    }

    /// Normalised action, its log-probability (SAC) and the auxiliary reconstruction.
    fn sample(
        &self,
        net: &ActorNet,
        x: &Inputs,
        deterministic: bool,
    ) -> (Tensor, Tensor, Option<Tensor>) {
        let (out, recon) = net.forward(x);
        match self.cfg.algo {
            Algo::Sac => {
                let parts = out.chunk(2, 1);
                let (mean, log_std) = (&parts[0], parts[1].clamp(-20.0, 2.0));
                if deterministic {
                    return (
                        mean.tanh(),
                        Tensor::zeros([x.seen.size()[0], 1], (Kind::Float, Device::Cpu)),
                        recon,
                    );
                }
                let eps = self.randn_like(mean);
                let u = mean + log_std.exp() * &eps;
                let a = u.tanh();
                let log_prob =
                    (eps.square() * -0.5 - &log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
                        - (a.square().neg() + (1.0 + 1e-6)).log();
                (a, log_prob.sum_dim_intlist(1, true, Kind::Float), recon)
            }
            Algo::Td3 | Algo::Ddpg => {
                let a = out.tanh();
                let zeros = Tensor::zeros([x.seen.size()[0], 1], (Kind::Float, Device::Cpu));
                if deterministic {
                    (a, zeros, recon)
                } else {
                    let noise = self.randn_like(&a) * self.cfg.exploration_noise;
                    ((a + noise).clamp(-1.0, 1.0), zeros, recon)
                }
            }
        }
    }

    fn min_q(critics: &[Critic], x: &Inputs, a: &Tensor) -> Tensor {
        let mut q = critics[0].forward(x, a);
        for c in &critics[1..] {
            q = q.minimum(&c.forward(x, a));
        }
        q
    }

    /// One gradient update from a batch.
    pub fn update(&mut self, b: &Batch) -> Losses {
        let cur = self.batch_inputs(b, false);
        let nxt = self.batch_inputs(b, true);
        let n = b.size as i64;
        let action = tensor(&self.normalise(&b.action), &[n, self.dims.action]);
        let reward = tensor(&b.reward, &[n, 1]);
        let not_done = 1.0 - tensor(&b.terminated, &[n, 1]);
        let alpha = if self.cfg.algo == Algo::Sac {
            self.alpha()
        } else {
            0.0
        };
        self.updates += 1;

        let target = tch::no_grad(|| {
            let next_q = match self.cfg.algo {
                Algo::Sac => {
                    let (a2, logp2, _) = self.sample(&self.actor, &nxt, false);
                    Self::min_q(&self.critic_targets, &nxt, &a2) - logp2 * alpha
                }
                Algo::Td3 => {
                    let (_, net, _) = self
                        .actor_target
                        .as_ref()
                        .expect("invariant: TD3 has a target actor");
                    let (a2, _, _) = self.sample(net, &nxt, true);
                    let noise = (self.randn_like(&a2) * self.cfg.target_noise)
                        .clamp(-self.cfg.noise_clip, self.cfg.noise_clip);
                    let a2 = (a2 + noise).clamp(-1.0, 1.0);
                    Self::min_q(&self.critic_targets, &nxt, &a2)
                }
                Algo::Ddpg => {
                    let (_, net, _) = self
                        .actor_target
                        .as_ref()
                        .expect("invariant: DDPG has a target actor");
                    let (a2, _, _) = self.sample(net, &nxt, true);
                    self.critic_targets[0].forward(&nxt, &a2)
                }
            };
            &reward + not_done * next_q * self.cfg.gamma
        });
        let qs: Vec<Tensor> = self
            .critics
            .iter()
            .map(|c| c.forward(&cur, &action))
            .collect();
        let critic_loss = qs
            .iter()
            .map(|q| (q - &target).square().mean(Kind::Float))
            .reduce(|a, b| a + b)
            .expect("invariant: at least one critic");
        self.critic_opt.backward_step(&critic_loss);
        let mut losses = Losses {
            critic: critic_loss.double_value(&[]),
            q: qs[0].mean(Kind::Float).double_value(&[]),
            alpha,
            ..Losses::default()
        };

        let actor_due =
            self.cfg.algo != Algo::Td3 || self.updates.is_multiple_of(self.cfg.policy_delay.max(1));
        if actor_due {
            // The actor's loss needs gradients through the critics to the action, not
            // into the critics' weights: freeze them for this backward pass.
            self.critic_opt.set_frozen(true);
            let (a_new, logp, recon) = self.sample(&self.actor, &cur, self.cfg.algo != Algo::Sac);
            let q_new = match self.cfg.algo {
                Algo::Sac => Self::min_q(&self.critics, &cur, &a_new),
                Algo::Td3 | Algo::Ddpg => self.critics[0].forward(&cur, &a_new),
            };
            let actor_loss = match self.cfg.algo {
                Algo::Sac => (&logp * alpha - q_new).mean(Kind::Float),
                Algo::Td3 | Algo::Ddpg => (-q_new).mean(Kind::Float),
            };
            let aux_loss = recon.map(|r| (r - &cur.state).square().mean(Kind::Float));
            let total = match &aux_loss {
                Some(aux) => &actor_loss + aux * self.cfg.aux_weight,
                None => actor_loss.shallow_clone(),
            };
            self.actor_opt.backward_step(&total);
            self.critic_opt.set_frozen(false);
            losses.actor = actor_loss.double_value(&[]);
            losses.aux = aux_loss.map_or(0.0, |a| a.double_value(&[]));
            if self.cfg.algo == Algo::Sac {
                self.update_alpha(&logp);
            }
            if let Some((_, _, pairs)) = &mut self.actor_target {
                soft_update(pairs, self.cfg.tau);
            }
            self.version += 1;
        }
        if actor_due || self.cfg.algo != Algo::Td3 {
            soft_update(&mut self.critic_pairs, self.cfg.tau);
        }
        losses
    }

    /// SAC's temperature step: minimise `−log α · (log π + H̄)` with `H̄ = −|A|`.
    fn update_alpha(&mut self, logp: &Tensor) {
        let alpha_loss =
            -(&self.log_alpha * (logp.detach() + self.target_entropy)).mean(Kind::Float);
        self.alpha_opt.backward_step(&alpha_loss);
    }

    /// Writes the agent into `dir` (which must exist): weights, targets, α and every
    /// optimiser's state as safetensors, counters as JSON.
    pub fn save(&self, dir: &Path) -> Result<(), tch::TchError> {
        self.actor_vs.save(dir.join("actor.safetensors"))?;
        self.critic_vs.save(dir.join("critic.safetensors"))?;
        self.critic_target_vs
            .save(dir.join("critic_target.safetensors"))?;
        if let Some((vs, _, _)) = &self.actor_target {
            vs.save(dir.join("actor_target.safetensors"))?;
        }
        self.alpha_vs.save(dir.join("alpha.safetensors"))?;
        let mut state = self.actor_opt.state("actor_opt");
        state.extend(self.critic_opt.state("critic_opt"));
        state.extend(self.alpha_opt.state("alpha_opt"));
        state.push(("updates".into(), Tensor::from(self.updates as i64)));
        state.push(("version".into(), Tensor::from(self.version as i64)));
        let refs: Vec<(&str, &Tensor)> = state.iter().map(|(n, t)| (n.as_str(), t)).collect();
        Tensor::write_safetensors(&refs, dir.join("optim.safetensors"))?;
        let rng = serde_json::to_string(&*self.rng.borrow())
            .expect("invariant: the generator serialises");
        std::fs::write(dir.join("rng.json"), rng)?;
        Ok(())
    }

    /// Restores what [`Agent::save`] wrote.
    pub fn load(&mut self, dir: &Path) -> Result<(), tch::TchError> {
        self.actor_vs.load(dir.join("actor.safetensors"))?;
        self.critic_vs.load(dir.join("critic.safetensors"))?;
        self.critic_target_vs
            .load(dir.join("critic_target.safetensors"))?;
        if let Some((vs, _, _)) = &mut self.actor_target {
            vs.load(dir.join("actor_target.safetensors"))?;
        }
        self.alpha_vs.load(dir.join("alpha.safetensors"))?;
        let state: HashMap<String, Tensor> =
            Tensor::read_safetensors(dir.join("optim.safetensors"))?
                .into_iter()
                .collect();
        let bad =
            || tch::TchError::FileFormat("optim.safetensors does not match this agent".into());
        self.actor_opt
            .load_state("actor_opt", &state)
            .ok_or_else(bad)?;
        self.critic_opt
            .load_state("critic_opt", &state)
            .ok_or_else(bad)?;
        self.alpha_opt
            .load_state("alpha_opt", &state)
            .ok_or_else(bad)?;
        let count = |name: &str| {
            state
                .get(name)
                .map(|t| t.int64_value(&[]) as u64)
                .ok_or_else(bad)
        };
        self.updates = count("updates")?;
        self.version = count("version")?;
        let rng = std::fs::read_to_string(dir.join("rng.json"))?;
        *self.rng.borrow_mut() = serde_json::from_str(&rng)
            .map_err(|e| tch::TchError::FileFormat(format!("rng.json: {e}")))?;
        Ok(())
    }
}

impl Policy for Agent {
    fn act(&mut self, inputs: &PolicyInputs, deterministic: bool) -> Vec<f64> {
        let x = self.policy_inputs(inputs);
        let a = tch::no_grad(|| self.sample(&self.actor, &x, deterministic).0);
        let flat: Vec<f32> =
            Vec::<f32>::try_from(a.flatten(0, -1)).expect("invariant: float tensor");
        let dim = self.dims.action as usize;
        flat.iter()
            .enumerate()
            .map(|(i, v)| f64::from(self.mid[i % dim] + self.half[i % dim] * v))
            .collect()
    }

    fn version(&self) -> u64 {
        self.version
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
    fn soft_update_moves_targets_by_tau() {
        let target = Tensor::from_slice(&[0.0f32, 10.0]);
        let source = Tensor::from_slice(&[1.0f32, 20.0]);
        let mut pairs = vec![(target.shallow_clone(), source)];
        soft_update(&mut pairs, 0.1);
        let got = Vec::<f32>::try_from(&target).expect("floats");
        assert!(
            (got[0] - 0.1).abs() < 1e-6 && (got[1] - 11.0).abs() < 1e-5,
            "{got:?}"
        );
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
                let mut last = Losses::default();
                for _ in 0..4 {
                    last = agent.update(&b);
                }
                assert!(
                    last.critic.is_finite() && last.actor.is_finite(),
                    "{method} {algo}: {last:?}"
                );
                let has_aux = method.aux() != Aux::None;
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
                let l1 = agent.update(&b);
                let l2 = other.update(&b);
                assert_eq!(l1, l2, "{method} {algo}: resumed update differs");
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
