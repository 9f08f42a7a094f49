//! The agent's fast CPU update, for the methods whose networks are MLPs over flat
//! inputs (every method but the sequence models): the same losses and gradients as the
//! autograd update, computed on raw buffers — batch rows straight into input matrices,
//! the MLPs through [`crate::nets::fast`] (MKL products, fused passes between them), the
//! losses' own derivatives written out by hand, gradients into one flat buffer per
//! network, fused Adam. The tests hold it to the autograd update.

use rand::Rng;
use rand_distr::StandardNormal;

use super::{Agent, Scalar};
use crate::blas::{Blas, GemmElem};
use crate::kernels::{Act, Bf16};
use crate::method::{Algo, Input};
use crate::nets::fast::{RawNet, RawParams, RawTape};
use crate::params::{ParamSet, Precision};
use crate::replay::Batch;
use delayrl_actor::policy::{AuxNet, PolicyTape, RawPolicy};

/// An activation type of the fast path, with where its weights are read.
pub(crate) trait FastElem: GemmElem + Act + Default {
    /// The set's weights in this kind (bf16 copy or f32 masters).
    fn weights(set: &ParamSet) -> &[Self];
}

impl FastElem for f32 {
    fn weights(set: &ParamSet) -> &[Self] {
        set.master_slice()
    }
}

impl FastElem for Bf16 {
    fn weights(set: &ParamSet) -> &[Self] {
        set.shadow_slice()
    }
}

fn params<T: FastElem>(blas: Blas, set: &ParamSet) -> RawParams<'_, T> {
    RawParams {
        blas,
        weights: T::weights(set),
        masters: set.master_slice(),
    }
}

/// The networks' raw descriptions (valid for a network and its target alike).
#[derive(Debug, Clone)]
struct Nets {
    policy: RawPolicy,
    critic: RawNet,
}

/// Buffers of the fast update, reused from one update to the next.
#[derive(Debug, Default)]
pub(crate) struct Work<T> {
    nets: Option<Nets>,
    blas: Option<Blas>,
    /// The actor network's pass.
    policy: PolicyTape<T>,
    critic: RawTape<T>,
    /// Actor inputs (f32 rows).
    x: Vec<f32>,
    /// Critic input rows `[features | action]`.
    cx: Vec<f32>,
    q: Vec<f32>,
    y: Vec<f32>,
    eps: Vec<f32>,
    a: Vec<f32>,
    logp: Vec<f32>,
    dq: Vec<f32>,
    dx: Vec<f32>,
    d_out: Vec<f32>,
    d_recon: Vec<f32>,
    d_head_in: Vec<f32>,
    /// Critic features of the current decisions.
    feats: Vec<f32>,
    actor_grad: Vec<f32>,
    critic_grad: Vec<f32>,
}

/// The fast path of an agent, by precision.
#[derive(Debug)]
pub(crate) enum FastPath {
    /// f32 products.
    F32(Box<Work<f32>>),
    /// bf16 products with f32 accumulation.
    Bf16(Box<Work<Bf16>>),
}

const HALF_LN_2PI: f32 = 0.918_938_5;
/// `1 + 1e-6` in f32, as libtorch adds the scalar.
const ONE_EPS: f32 = 1.0 + 1e-6;

impl Agent {
    /// The fast path when it applies: the CPU, MKL's products present, MLP networks
    /// over flat inputs, and (under bf16) every layer with a bf16 copy.
    pub(super) fn fast_path(&self) -> Option<FastPath> {
        let blas = Blas::get()?;
        if self.cfg.device != tch::Device::Cpu || self.critic_net.trunks.len() != 1 {
            return None;
        }
        let nets = Nets {
            policy: self.actor_net.raw(&self.actor)?,
            critic: self.critic_net.q.raw(&self.critic),
        };
        match self.cfg.precision {
            Precision::F32 => Some(FastPath::F32(Box::new(Work {
                nets: Some(nets),
                blas: Some(blas),
                ..Work::default()
            }))),
            Precision::Bf16 if self.actor.all_low() && self.critic.all_low() => {
                Some(FastPath::Bf16(Box::new(Work {
                    nets: Some(nets),
                    blas: Some(blas),
                    ..Work::default()
                })))
            }
            Precision::Bf16 => None,
        }
    }

    fn normals(&self, n: usize, out: &mut Vec<f32>) {
        let mut rng = self.rng.borrow_mut();
        out.clear();
        out.extend((0..n).map(|_| rng.sample::<f32, _>(StandardNormal)));
    }

    /// Rows of what a network reads, f32: `õ`, `s`, `s̄ = (õ, a_{t−H:t−1})` or
    /// `(s̄, δ/T)`, of the current or next decisions.
    fn input_rows(&self, input: Input, b: &Batch, next: bool, out: &mut Vec<f32>) {
        let (seen, state, hist, delay) = if next {
            (&b.next_seen, &b.next_state, &b.next_history, &b.next_delay)
        } else {
            (&b.seen, &b.state, &b.history, &b.delay)
        };
        let (obs, act) = (self.dims.obs as usize, self.dims.action as usize);
        let h = self.dims.history as usize * act;
        let scale = self.delay_scale();
        let (mid, half) = (self.actor_net.mid(), self.actor_net.half());
        out.clear();
        for r in 0..b.size {
            match input {
                Input::State => out.extend_from_slice(&state[r * obs..(r + 1) * obs]),
                Input::Seen => out.extend_from_slice(&seen[r * obs..(r + 1) * obs]),
                Input::Augmented | Input::AugmentedDelay => {
                    out.extend_from_slice(&seen[r * obs..(r + 1) * obs]);
                    out.extend(
                        hist[r * h..(r + 1) * h]
                            .iter()
                            .enumerate()
                            .map(|(i, v)| (v - mid[i % act]) / half[i % act]),
                    );
                    if input == Input::AugmentedDelay {
                        out.push(delay[r] / scale);
                    }
                }
                Input::Window | Input::SeenWindow => {
                    unreachable!("invariant: the fast path has no sequence inputs")
                }
            }
        }
    }

    /// The actor's forward pass on `w.x` rows: head output into `w.policy.out`, the
    /// reconstruction (auxiliary methods) into `w.policy.recon`.
    fn actor_forward<T: FastElem>(&self, w: &mut Work<T>, set: &ParamSet, rows: usize) {
        let nets = w.nets.as_ref().expect("invariant: built with its nets");
        let p = params::<T>(nets.policy.blas(), set);
        nets.policy.forward(p, rows, &mut w.policy, &w.x);
    }

    /// Every critic's Q on `w.cx` rows into `w.q` (`[rows, K]`).
    fn critic_forward<T: FastElem>(&self, w: &mut Work<T>, set: &ParamSet, rows: usize) {
        let blas = w.blas.expect("invariant: built with MKL");
        let nets = w.nets.as_ref().expect("invariant: built with its nets");
        T::cast(&w.cx, w.critic.input(w.cx.len(), T::default()));
        nets.critic
            .forward(params::<T>(blas, set), rows, &mut w.critic, &mut w.q);
    }

    /// `w.cx = [features | action]` rows.
    fn critic_rows(&self, features: &[f32], action: &[f32], rows: usize, out: &mut Vec<f32>) {
        let f = features.len() / rows.max(1);
        let a = self.dims.action as usize;
        out.clear();
        for r in 0..rows {
            out.extend_from_slice(&features[r * f..(r + 1) * f]);
            out.extend_from_slice(&action[r * a..(r + 1) * a]);
        }
    }

    /// SAC's squashed Gaussian on `w.policy.out` with noise `w.eps`: actions into `w.a`,
    /// log-probabilities into `w.logp`.
    fn squash<T>(&self, w: &mut Work<T>, rows: usize) {
        let a = self.dims.action as usize;
        w.a.resize(rows * a, 0.0);
        w.logp.resize(rows, 0.0);
        for r in 0..rows {
            let mut lp = 0.0f32;
            for j in 0..a {
                let mean = w.policy.out[r * 2 * a + j];
                let ls = w.policy.out[r * 2 * a + a + j].clamp(-20.0, 2.0);
                let e = w.eps[r * a + j];
                let act = (mean + ls.exp() * e).tanh();
                w.a[r * a + j] = act;
                lp += ((e * e * -0.5 - ls) - HALF_LN_2PI) - (-(act * act) + ONE_EPS).ln();
            }
            w.logp[r] = lp;
        }
    }

    /// One update on the fast path (see the module docs).
    pub(super) fn update_fast<T: FastElem>(&mut self, w: &mut Work<T>, b: &Batch, actor_due: bool) {
        let rows = b.size;
        let n = rows as f32;
        let a_dim = self.dims.action as usize;
        let sac = self.cfg.algo == Algo::Sac;
        let members = self.critic_net.q.members() as usize;
        let alpha = if sac {
            self.alpha.master_slice()[0].exp()
        } else {
            0.0
        };
        let gamma = self.cfg.gamma as f32;
        let critic_in = self.cfg.method.critic_input();
        let actor_in = self.cfg.method.actor_input();
        let mut feats = std::mem::take(&mut w.feats);

        // Target: y = r + γ (1 − terminated) · (min_k Q'_k(s', a') − α log π(a'|s̄')).
        self.input_rows(actor_in, b, true, &mut w.x);
        let mut eps = std::mem::take(&mut w.eps);
        match self.cfg.algo {
            Algo::Sac => {
                self.actor_forward(w, &self.actor, rows);
                self.normals(rows * a_dim, &mut eps);
                w.eps = eps;
                self.squash(w, rows);
            }
            Algo::Td3 | Algo::Ddpg => {
                let target = self
                    .actor_target
                    .as_ref()
                    .expect("invariant: TD3/DDPG have a target actor");
                self.actor_forward(w, target, rows);
                w.a.clear();
                w.a.extend(w.policy.out.iter().map(|v| v.tanh()));
                if self.cfg.algo == Algo::Td3 {
                    self.normals(rows * a_dim, &mut eps);
                    let (sigma, clip) = (self.cfg.target_noise as f32, self.cfg.noise_clip as f32);
                    for (a, e) in w.a.iter_mut().zip(&eps) {
                        *a = (*a + (e * sigma).clamp(-clip, clip)).clamp(-1.0, 1.0);
                    }
                }
                w.eps = eps;
            }
        }
        self.input_rows(critic_in, b, true, &mut feats);
        let (a2, mut cx) = (std::mem::take(&mut w.a), std::mem::take(&mut w.cx));
        self.critic_rows(&feats, &a2, rows, &mut cx);
        w.a = a2;
        w.cx = cx;
        self.critic_forward(w, &self.critic_target, rows);
        w.y.resize(rows, 0.0);
        for r in 0..rows {
            let q = &w.q[r * members..(r + 1) * members];
            let q_next = if self.cfg.algo == Algo::Ddpg {
                q[0]
            } else {
                q.iter().copied().fold(f32::INFINITY, f32::min)
            };
            let next = if sac {
                q_next - w.logp[r] * alpha
            } else {
                q_next
            };
            w.y[r] = b.reward[r] + ((1.0 - b.terminated[r]) * next) * gamma;
        }
        self.mark("target (actor + target critics, forward)");

        // Critics: Σ_k mean_b (Q_k(s, a) − y)².
        self.input_rows(critic_in, b, false, &mut feats);
        let mut action = std::mem::take(&mut w.a);
        let (mid, half) = (self.actor_net.mid(), self.actor_net.half());
        action.clear();
        action.extend(
            b.action
                .iter()
                .enumerate()
                .map(|(i, v)| (v - mid[i % a_dim]) / half[i % a_dim]),
        );
        let mut cx = std::mem::take(&mut w.cx);
        self.critic_rows(&feats, &action, rows, &mut cx);
        w.cx = cx;
        w.a = action;
        self.critic_forward(w, &self.critic, rows);
        w.dq.resize(rows * members, 0.0);
        let (mut loss, mut q0) = (0.0f64, 0.0f64);
        for r in 0..rows {
            for k in 0..members {
                let d = w.q[r * members + k] - w.y[r];
                loss += f64::from(d * d);
                w.dq[r * members + k] = d * (2.0 / n);
            }
            q0 += f64::from(w.q[r * members]);
        }
        self.last.critic = Some(Scalar::Host(loss / rows as f64));
        self.last.q = Some(Scalar::Host(q0 / rows as f64));
        self.mark("critics forward");
        {
            let blas = w.blas.expect("invariant: built with MKL");
            let nets = w.nets.as_ref().expect("invariant: built with its nets");
            w.critic_grad.resize(self.critic.numel(), 0.0);
            nets.critic.backward(
                params::<T>(blas, &self.critic),
                rows,
                &mut w.critic,
                &w.dq,
                Some(&mut w.critic_grad),
                None,
            );
        }
        self.mark("critics backward");
        self.critic_opt.step_flat(&mut self.critic, &w.critic_grad);
        self.mark("critics Adam");

        if !actor_due {
            w.feats = feats;
            return;
        }
        // Actor: mean(α log π(a|s̄) − min_k Q_k(s, a)) (SAC) or −mean Q_0(s, μ(s̄)),
        // plus the auxiliary loss.
        self.input_rows(actor_in, b, false, &mut w.x);
        self.actor_forward(w, &self.actor, rows);
        if sac {
            let mut eps = std::mem::take(&mut w.eps);
            self.normals(rows * a_dim, &mut eps);
            w.eps = eps;
            self.squash(w, rows);
        } else {
            w.a.clear();
            w.a.extend(w.policy.out.iter().map(|v| v.tanh()));
        }
        // `feats` still holds the current decisions' critic features.
        let (a_new, mut cx) = (std::mem::take(&mut w.a), std::mem::take(&mut w.cx));
        self.critic_rows(&feats, &a_new, rows, &mut cx);
        w.a = a_new;
        w.cx = cx;
        w.feats = feats;
        self.critic_forward(w, &self.critic, rows);
        let mut actor_loss = 0.0f64;
        for r in 0..rows {
            let q = &w.q[r * members..(r + 1) * members];
            let dq = &mut w.dq[r * members..(r + 1) * members];
            dq.fill(0.0);
            if sac {
                let q_min = q.iter().copied().fold(f32::INFINITY, f32::min);
                actor_loss += f64::from(w.logp[r] * alpha - q_min);
                // amin's backward: shared evenly among the members at the minimum.
                let ties = q.iter().filter(|v| **v == q_min).count() as f32;
                for k in 0..members {
                    if q[k] == q_min {
                        dq[k] = -1.0 / n / ties;
                    }
                }
            } else {
                actor_loss -= f64::from(q[0]);
                dq[0] = -1.0 / n;
            }
        }
        {
            let blas = w.blas.expect("invariant: built with MKL");
            let nets = w.nets.as_ref().expect("invariant: built with its nets");
            nets.critic.backward(
                params::<T>(blas, &self.critic),
                rows,
                &mut w.critic,
                &w.dq,
                None,
                Some(&mut w.dx),
            );
        }
        let width = w.dx.len() / rows;
        let features = width - a_dim;
        w.d_out.clear();
        w.d_out.resize(w.policy.out.len(), 0.0);
        let dlogp = alpha / n;
        for r in 0..rows {
            for j in 0..a_dim {
                let da = w.dx[r * width + features + j];
                let act = w.a[r * a_dim + j];
                if sac {
                    let raw = w.policy.out[r * 2 * a_dim + a_dim + j];
                    let ls = raw.clamp(-20.0, 2.0);
                    let e = w.eps[r * a_dim + j];
                    let da = da + dlogp * 2.0 * act / (-(act * act) + ONE_EPS);
                    let du = da * (1.0 - act * act);
                    let dls = du * ls.exp() * e - dlogp;
                    w.d_out[r * 2 * a_dim + j] = du;
                    w.d_out[r * 2 * a_dim + a_dim + j] = if (-20.0..=2.0).contains(&raw) {
                        dls
                    } else {
                        0.0
                    };
                } else {
                    w.d_out[r * a_dim + j] = da * (1.0 - act * act);
                }
            }
        }
        self.last.actor = Some(Scalar::Host(actor_loss / rows as f64));
        let has_aux = !matches!(self.actor_net.aux(), AuxNet::None);
        if has_aux {
            let obs = self.dims.obs as usize;
            let scale = 2.0 * self.cfg.aux_weight as f32 / (rows * obs) as f32;
            let mut aux = 0.0f64;
            w.d_recon.resize(rows * obs, 0.0);
            for i in 0..rows * obs {
                let d = w.policy.recon[i] - b.state[i];
                aux += f64::from(d * d);
                w.d_recon[i] = d * scale;
            }
            self.last.aux = Some(Scalar::Host(aux / (rows * obs) as f64));
        } else {
            self.last.aux = None;
        }
        self.mark("actor forward (actor + critics)");
        self.actor_backward(w, rows);
        self.mark("actor backward");
        self.actor_opt.step_flat(&mut self.actor, &w.actor_grad);
        self.mark("actor Adam");
        if sac {
            let mean_logp = w.logp.iter().map(|v| f64::from(*v)).sum::<f64>() / rows as f64;
            let g = -(mean_logp + self.target_entropy) as f32;
            self.alpha_opt.step_flat(&mut self.alpha, &[g]);
            self.mark("alpha");
        }
    }

    /// The actor's backward pass from `w.d_out` (and `w.d_recon`) into `w.actor_grad`.
    fn actor_backward<T: FastElem>(&self, w: &mut Work<T>, rows: usize) {
        let blas = w.blas.expect("invariant: built with MKL");
        let nets = w.nets.as_ref().expect("invariant: built with its nets");
        let p = params::<T>(blas, &self.actor);
        w.actor_grad.resize(self.actor.numel(), 0.0);
        let through = (nets.policy.predictor().is_some() || nets.policy.encoder().is_some())
            && !self.actor_net.detached();
        nets.policy.head().backward(
            p,
            rows,
            &mut w.policy.head,
            &w.d_out,
            Some(&mut w.actor_grad),
            through.then_some(&mut w.d_head_in),
        );
        match (nets.policy.predictor(), nets.policy.encoder()) {
            (Some(f), _) => {
                if through {
                    for (d, h) in w.d_recon.iter_mut().zip(&w.d_head_in) {
                        *d += h;
                    }
                }
                f.backward(
                    p,
                    rows,
                    &mut w.policy.aux,
                    &w.d_recon,
                    Some(&mut w.actor_grad),
                    None,
                );
            }
            (_, Some((enc, dec))) => {
                let mut dz = std::mem::take(&mut w.dx);
                dec.backward(
                    p,
                    rows,
                    &mut w.policy.dec,
                    &w.d_recon,
                    Some(&mut w.actor_grad),
                    Some(&mut dz),
                );
                if through {
                    for (d, h) in dz.iter_mut().zip(&w.d_head_in) {
                        *d += h;
                    }
                }
                for (d, z) in dz.iter_mut().zip(&w.policy.z) {
                    if *z <= 0.0 {
                        *d = 0.0;
                    }
                }
                enc.backward(
                    p,
                    rows,
                    &mut w.policy.aux,
                    &dz,
                    Some(&mut w.actor_grad),
                    None,
                );
                w.dx = dz;
            }
            _ => {}
        }
    }
}
