//! The agent's fast CPU update, for the methods whose networks are MLPs over flat
//! inputs (every method but the sequence models): the same losses and gradients as the
//! autograd update, computed on raw buffers — batch rows straight into input matrices,
//! the MLPs through [`crate::nets::fast`] (MKL products, fused passes between them), the
//! losses' own derivatives written out by hand, gradients into one flat buffer per
//! network, fused Adam. The tests hold it to the autograd update.
//!
//! **Threads** (`run.learner_threads`): the batch's rows are split into one contiguous
//! part per thread of the agent's [`Pool`]; whichever thread claims a part (a worker
//! the OS holds off its core leaves its part to the caller) runs the forward and
//! backward passes of the part's rows into buffers and a gradient of the part's own,
//! the gradients are summed in part order, and Adam and the soft update run split over
//! the flat buffers. Every random number is drawn before the split, from the agent's
//! one stream, in the order one thread draws them. So a thread count gives the same
//! bits run after run, however the threads are scheduled; with one thread the update
//! is exactly the single-threaded one (same operations, same order); other counts
//! differ from it only by the rounding of the split sums (over the rows inside each
//! product and across the parts).

use std::ops::Range;
use std::sync::Mutex;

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
use delayrl_nn::pool::{Pool, part};

/// An activation type of the fast path, with where its weights are read.
pub(crate) trait FastElem: GemmElem + Act + Default + Send + Sync {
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

/// One thread's buffers, reused from one update to the next.
#[derive(Debug, Default)]
struct Work<T> {
    /// The actor network's pass.
    policy: PolicyTape<T>,
    critic: RawTape<T>,
    /// Actor inputs (f32 rows).
    x: Vec<f32>,
    /// Critic input rows `[features | action]`.
    cx: Vec<f32>,
    q: Vec<f32>,
    y: Vec<f32>,
    /// This part's rows of the noise.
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
    /// This part's sums (in row order) of what the losses average.
    sums: Sums,
}

/// Sums over a part's rows, f64, in row order.
#[derive(Debug, Default, Clone, Copy)]
struct Sums {
    critic: f64,
    q0: f64,
    actor: f64,
    aux: f64,
    logp: f64,
}

/// The fast path's state: the networks, the threads and one [`Work`] per thread.
#[derive(Debug)]
pub(crate) struct Fast<T> {
    nets: Nets,
    blas: Blas,
    pool: Pool,
    works: Vec<Mutex<Work<T>>>,
    /// The noise of the target's actions and of the actor's (all rows).
    eps_next: Vec<f32>,
    eps_cur: Vec<f32>,
    /// The gradient summed over the threads (more than one thread).
    grad: Vec<f32>,
    /// The action space's centre and half-range (to normalise actions).
    mid: Vec<f32>,
    half: Vec<f32>,
}

impl<T: Default> Fast<T> {
    fn new(nets: Nets, blas: Blas, threads: usize, mid: &[f32], half: &[f32]) -> Self {
        // Every thread's products run on that thread alone (the caller's too, set at
        // each update: it may run on another thread than libtorch's `set_num_threads`
        // did).
        let pool = Pool::with_init(threads, std::sync::Arc::new(move || blas.one_thread_here()));
        Self {
            mid: mid.to_vec(),
            half: half.to_vec(),
            nets,
            blas,
            works: (0..pool.threads())
                .map(|_| Mutex::new(Work::default()))
                .collect(),
            pool,
            eps_next: Vec::new(),
            eps_cur: Vec::new(),
            grad: Vec::new(),
        }
    }
}

/// The fast path of an agent, by precision.
#[derive(Debug)]
pub(crate) enum FastPath {
    /// f32 products.
    F32(Box<Fast<f32>>),
    /// bf16 products with f32 accumulation.
    Bf16(Box<Fast<Bf16>>),
}

impl FastPath {
    /// The update's threads.
    pub(crate) fn pool(&self) -> &Pool {
        match self {
            FastPath::F32(f) => &f.pool,
            FastPath::Bf16(f) => &f.pool,
        }
    }
}

const HALF_LN_2PI: f32 = 0.918_938_5;
/// `1 + 1e-6` in f32, as libtorch adds the scalar.
const ONE_EPS: f32 = 1.0 + 1e-6;

/// What every part of an update reads: plain values and borrowed slices, shared by
/// the threads.
struct Ctx<'a> {
    /// Rows of the whole batch (the losses are means over all of them).
    n: usize,
    obs: usize,
    a_dim: usize,
    /// `H · action` values of action history per row.
    hist: usize,
    /// `δ` is divided by this.
    scale: f32,
    mid: &'a [f32],
    half: &'a [f32],
    algo: Algo,
    members: usize,
    alpha: f32,
    gamma: f32,
    critic_in: Input,
    actor_in: Input,
    target_noise: f32,
    noise_clip: f32,
    aux_weight: f32,
    has_aux: bool,
    /// The head's gradient flows into the predictor or encoder (not detached).
    through: bool,
    nets: &'a Nets,
}

impl Ctx<'_> {
    fn sac(&self) -> bool {
        self.algo == Algo::Sac
    }

    /// Rows `r` of what a network reads, f32: `õ`, `s`, `s̄ = (õ, a_{t−H:t−1})` or
    /// `(s̄, δ/T)`, of the current or next decisions.
    fn input_rows(&self, input: Input, b: &Batch, next: bool, r: Range<usize>, out: &mut Vec<f32>) {
        let (seen, state, hist, delay) = if next {
            (&b.next_seen, &b.next_state, &b.next_history, &b.next_delay)
        } else {
            (&b.seen, &b.state, &b.history, &b.delay)
        };
        let (obs, act, h) = (self.obs, self.a_dim, self.hist);
        out.clear();
        for r in r {
            match input {
                Input::State => out.extend_from_slice(&state[r * obs..(r + 1) * obs]),
                Input::Seen => out.extend_from_slice(&seen[r * obs..(r + 1) * obs]),
                Input::Augmented | Input::AugmentedDelay => {
                    out.extend_from_slice(&seen[r * obs..(r + 1) * obs]);
                    out.extend(
                        hist[r * h..(r + 1) * h]
                            .iter()
                            .enumerate()
                            .map(|(i, v)| (v - self.mid[i % act]) / self.half[i % act]),
                    );
                    if input == Input::AugmentedDelay {
                        out.push(delay[r] / self.scale);
                    }
                }
                Input::Window | Input::SeenWindow => {
                    unreachable!("invariant: the fast path has no sequence inputs")
                }
            }
        }
    }

    /// SAC's squashed Gaussian on `w.policy.out` with noise `w.eps`: actions into `w.a`,
    /// log-probabilities into `w.logp`.
    fn squash<T>(&self, w: &mut Work<T>, rows: usize) {
        let a = self.a_dim;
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

    /// Every critic's Q on `w.cx` rows into `w.q` (`[rows, K]`).
    fn critic_forward<T: FastElem>(&self, w: &mut Work<T>, p: RawParams<'_, T>, rows: usize) {
        T::cast(&w.cx, w.critic.input(w.cx.len(), T::default()));
        self.nets.critic.forward(p, rows, &mut w.critic, &mut w.q);
    }

    /// The critics' part of an update on rows `r`: the target
    /// `y = r + γ (1 − terminated) · (min_k Q'_k(s', a') − α log π(a'|s̄'))`, then the
    /// gradient of `Σ_k mean_b (Q_k(s, a) − y)²` into `w.critic_grad`.
    fn critic_part<T: FastElem>(
        &self,
        w: &mut Work<T>,
        b: &Batch,
        r: Range<usize>,
        p: &Params<'_, T>,
        eps_next: &[f32],
    ) {
        let rows = r.len();
        let n = self.n as f32;
        let (a_dim, members) = (self.a_dim, self.members);
        let mut feats = std::mem::take(&mut w.feats);
        self.input_rows(self.actor_in, b, true, r.clone(), &mut w.x);
        w.eps.clear();
        w.eps
            .extend_from_slice(eps_next.get(r.start * a_dim..r.end * a_dim).unwrap_or(&[]));
        match self.algo {
            Algo::Sac => {
                self.nets.policy.forward(p.actor, rows, &mut w.policy, &w.x);
                self.squash(w, rows);
            }
            Algo::Td3 | Algo::Ddpg => {
                let target = p
                    .actor_target
                    .expect("invariant: TD3/DDPG have a target actor");
                self.nets.policy.forward(target, rows, &mut w.policy, &w.x);
                w.a.clear();
                w.a.extend(w.policy.out.iter().map(|v| v.tanh()));
                if self.algo == Algo::Td3 {
                    let (sigma, clip) = (self.target_noise, self.noise_clip);
                    for (a, e) in w.a.iter_mut().zip(&w.eps) {
                        *a = (*a + (e * sigma).clamp(-clip, clip)).clamp(-1.0, 1.0);
                    }
                }
            }
        }
        self.input_rows(self.critic_in, b, true, r.clone(), &mut feats);
        critic_rows(&feats, &w.a, rows, &mut w.cx);
        self.critic_forward(w, p.critic_target, rows);
        w.y.resize(rows, 0.0);
        for i in 0..rows {
            let q = &w.q[i * members..(i + 1) * members];
            let q_next = if self.algo == Algo::Ddpg {
                q[0]
            } else {
                q.iter().copied().fold(f32::INFINITY, f32::min)
            };
            let next = if self.sac() {
                q_next - w.logp[i] * self.alpha
            } else {
                q_next
            };
            let row = r.start + i;
            w.y[i] = b.reward[row] + ((1.0 - b.terminated[row]) * next) * self.gamma;
        }

        self.input_rows(self.critic_in, b, false, r.clone(), &mut feats);
        w.a.clear();
        w.a.extend(
            b.action[r.start * a_dim..r.end * a_dim]
                .iter()
                .enumerate()
                .map(|(i, v)| (v - self.mid[i % a_dim]) / self.half[i % a_dim]),
        );
        critic_rows(&feats, &w.a, rows, &mut w.cx);
        self.critic_forward(w, p.critic, rows);
        w.dq.resize(rows * members, 0.0);
        let (mut loss, mut q0) = (0.0f64, 0.0f64);
        for i in 0..rows {
            for k in 0..members {
                let d = w.q[i * members + k] - w.y[i];
                loss += f64::from(d * d);
                w.dq[i * members + k] = d * (2.0 / n);
            }
            q0 += f64::from(w.q[i * members]);
        }
        w.sums.critic = loss;
        w.sums.q0 = q0;
        w.critic_grad.resize(p.critic_numel, 0.0);
        self.nets.critic.backward(
            p.critic,
            rows,
            &mut w.critic,
            &w.dq,
            Some(&mut w.critic_grad),
            None,
        );
        w.feats = feats;
    }

    /// The actor's part of an update on rows `r` (the critics already stepped):
    /// the gradient of `mean(α log π(a|s̄) − min_k Q_k(s, a))` (SAC) or
    /// `−mean Q_0(s, μ(s̄))`, plus the auxiliary loss, into `w.actor_grad`.
    fn actor_part<T: FastElem>(
        &self,
        w: &mut Work<T>,
        b: &Batch,
        r: Range<usize>,
        p: &Params<'_, T>,
        eps_cur: &[f32],
    ) {
        let rows = r.len();
        let n = self.n as f32;
        let (a_dim, members, sac) = (self.a_dim, self.members, self.sac());
        self.input_rows(self.actor_in, b, false, r.clone(), &mut w.x);
        self.nets.policy.forward(p.actor, rows, &mut w.policy, &w.x);
        if sac {
            w.eps.clear();
            w.eps
                .extend_from_slice(&eps_cur[r.start * a_dim..r.end * a_dim]);
            self.squash(w, rows);
        } else {
            w.a.clear();
            w.a.extend(w.policy.out.iter().map(|v| v.tanh()));
        }
        // `feats` still holds the current decisions' critic features.
        critic_rows(&w.feats, &w.a, rows, &mut w.cx);
        self.critic_forward(w, p.critic, rows);
        let mut actor_loss = 0.0f64;
        for i in 0..rows {
            let q = &w.q[i * members..(i + 1) * members];
            let dq = &mut w.dq[i * members..(i + 1) * members];
            dq.fill(0.0);
            if sac {
                let q_min = q.iter().copied().fold(f32::INFINITY, f32::min);
                actor_loss += f64::from(w.logp[i] * self.alpha - q_min);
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
        self.nets
            .critic
            .backward(p.critic, rows, &mut w.critic, &w.dq, None, Some(&mut w.dx));
        let width = w.dx.len() / rows.max(1);
        let features = width - a_dim;
        w.d_out.clear();
        w.d_out.resize(w.policy.out.len(), 0.0);
        let dlogp = self.alpha / n;
        for i in 0..rows {
            for j in 0..a_dim {
                let da = w.dx[i * width + features + j];
                let act = w.a[i * a_dim + j];
                if sac {
                    let raw = w.policy.out[i * 2 * a_dim + a_dim + j];
                    let ls = raw.clamp(-20.0, 2.0);
                    let e = w.eps[i * a_dim + j];
                    let da = da + dlogp * 2.0 * act / (-(act * act) + ONE_EPS);
                    let du = da * (1.0 - act * act);
                    let dls = du * ls.exp() * e - dlogp;
                    w.d_out[i * 2 * a_dim + j] = du;
                    w.d_out[i * 2 * a_dim + a_dim + j] = if (-20.0..=2.0).contains(&raw) {
                        dls
                    } else {
                        0.0
                    };
                } else {
                    w.d_out[i * a_dim + j] = da * (1.0 - act * act);
                }
            }
        }
        w.sums.actor = actor_loss;
        w.sums.aux = 0.0;
        if self.has_aux {
            let obs = self.obs;
            let scale = 2.0 * self.aux_weight / (self.n * obs) as f32;
            let mut aux = 0.0f64;
            w.d_recon.resize(rows * obs, 0.0);
            let state = &b.state[r.start * obs..r.end * obs];
            for ((dr, r), s) in w.d_recon.iter_mut().zip(&w.policy.recon).zip(state) {
                let d = r - s;
                aux += f64::from(d * d);
                *dr = d * scale;
            }
            w.sums.aux = aux;
        }
        w.sums.logp = if sac {
            w.logp.iter().map(|v| f64::from(*v)).sum::<f64>()
        } else {
            0.0
        };
        self.actor_backward(w, rows, p);
    }

    /// The actor's backward pass from `w.d_out` (and `w.d_recon`) into `w.actor_grad`.
    fn actor_backward<T: FastElem>(&self, w: &mut Work<T>, rows: usize, p: &Params<'_, T>) {
        let policy = &self.nets.policy;
        w.actor_grad.resize(p.actor_numel, 0.0);
        let through = self.through;
        policy.head().backward(
            p.actor,
            rows,
            &mut w.policy.head,
            &w.d_out,
            Some(&mut w.actor_grad),
            through.then_some(&mut w.d_head_in),
        );
        match (policy.predictor(), policy.encoder()) {
            (Some(f), _) => {
                if through {
                    for (d, h) in w.d_recon.iter_mut().zip(&w.d_head_in) {
                        *d += h;
                    }
                }
                f.backward(
                    p.actor,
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
                    p.actor,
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
                    p.actor,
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

/// The weights one part of an update reads.
struct Params<'a, T> {
    actor: RawParams<'a, T>,
    actor_target: Option<RawParams<'a, T>>,
    critic: RawParams<'a, T>,
    critic_target: RawParams<'a, T>,
    actor_numel: usize,
    critic_numel: usize,
}

/// `out = [features | action]` rows.
fn critic_rows(features: &[f32], action: &[f32], rows: usize, out: &mut Vec<f32>) {
    let f = features.len() / rows.max(1);
    let a = action.len() / rows.max(1);
    out.clear();
    for r in 0..rows {
        out.extend_from_slice(&features[r * f..(r + 1) * f]);
        out.extend_from_slice(&action[r * a..(r + 1) * a]);
    }
}

/// Runs `f(work, rows)` for each of `parts` parts of the `n` rows, part `p` in
/// `works[p]` (the update's `parts`: one per thread, fewer when there are fewer rows).
fn on_parts<T: Send>(
    pool: &Pool,
    works: &[Mutex<Work<T>>],
    n: usize,
    parts: usize,
    f: impl Fn(&mut Work<T>, Range<usize>) + Sync,
) {
    pool.run_parts(parts, |p| {
        let mut w = works[p].lock().expect("invariant: never poisoned");
        f(&mut w, part(n, parts, p, 1));
    });
}

/// `pick(work)` summed over the parts that ran, in thread order (the one part's own
/// value when one ran).
fn total<T>(works: &[Mutex<Work<T>>], parts: usize, pick: impl Fn(&Sums) -> f64) -> f64 {
    let mut it = works[..parts]
        .iter()
        .map(|w| pick(&w.lock().expect("invariant: never poisoned").sums));
    let first = it.next().unwrap_or(0.0);
    it.fold(first, |acc, v| acc + v)
}

/// The gradient of the whole batch: the one part's own (one thread), else the parts'
/// summed in thread order into `out`, split over the threads.
fn summed<'g, T: Send>(
    pool: &Pool,
    works: &'g mut [Mutex<Work<T>>],
    parts: usize,
    grad: impl Fn(&Work<T>) -> &[f32] + Sync,
    out: &'g mut Vec<f32>,
) -> &'g [f32] {
    if parts == 1 {
        return grad(works[0].get_mut().expect("invariant: never poisoned"));
    }
    let held: Vec<std::sync::MutexGuard<'_, Work<T>>> = works[..parts]
        .iter()
        .map(|w| w.lock().expect("invariant: never poisoned"))
        .collect();
    let grads: Vec<&[f32]> = held.iter().map(|w| grad(w)).collect();
    let numel = grads[0].len();
    out.resize(numel, 0.0);
    let threads = pool.threads();
    let mut chunks: Vec<Mutex<&mut [f32]>> = Vec::with_capacity(threads);
    let mut rest: &mut [f32] = out;
    for t in 0..threads {
        let (c, r) = std::mem::take(&mut rest).split_at_mut(part(numel, threads, t, 64).len());
        chunks.push(Mutex::new(c));
        rest = r;
    }
    pool.run(|t| {
        let range = part(numel, threads, t, 64);
        let mut chunk = chunks[t].lock().expect("invariant: never poisoned");
        chunk.copy_from_slice(&grads[0][range.clone()]);
        for g in &grads[1..] {
            for (o, v) in chunk.iter_mut().zip(&g[range.clone()]) {
                *o += v;
            }
        }
    });
    drop(chunks);
    drop(held);
    out
}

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
        let threads = self.cfg.threads.max(1);
        let (mid, half) = (self.actor_net.mid(), self.actor_net.half());
        match self.cfg.precision {
            Precision::F32 => Some(FastPath::F32(Box::new(Fast::new(
                nets, blas, threads, mid, half,
            )))),
            Precision::Bf16 if self.actor.all_low() && self.critic.all_low() => Some(
                FastPath::Bf16(Box::new(Fast::new(nets, blas, threads, mid, half))),
            ),
            Precision::Bf16 => None,
        }
    }

    fn normals(&self, n: usize, out: &mut Vec<f32>) {
        let mut rng = self.rng.borrow_mut();
        out.clear();
        out.extend((0..n).map(|_| rng.sample::<f32, _>(StandardNormal)));
    }

    /// One update on the fast path (see the module docs).
    pub(super) fn update_fast<T: FastElem>(&mut self, f: &mut Fast<T>, b: &Batch, actor_due: bool) {
        let n = b.size;
        let a_dim = self.dims.action as usize;
        let sac = self.cfg.algo == Algo::Sac;
        let parts = f.pool.threads().min(n.max(1));
        f.blas.one_thread_here();
        // The noise, drawn as one thread draws it: the target's, then the actor's.
        if sac || self.cfg.algo == Algo::Td3 {
            self.normals(n * a_dim, &mut f.eps_next);
        }
        if sac && actor_due {
            self.normals(n * a_dim, &mut f.eps_cur);
        }
        let alpha = if sac {
            self.alpha.master_slice()[0].exp()
        } else {
            0.0
        };
        let through = (f.nets.policy.predictor().is_some() || f.nets.policy.encoder().is_some())
            && !self.actor_net.detached();
        let ctx = Ctx {
            n,
            obs: self.dims.obs as usize,
            a_dim,
            hist: self.dims.history as usize * a_dim,
            scale: self.delay_scale(),
            mid: &f.mid,
            half: &f.half,
            algo: self.cfg.algo,
            members: self.critic_net.q.members() as usize,
            alpha,
            gamma: self.cfg.gamma as f32,
            critic_in: self.cfg.method.critic_input(),
            actor_in: self.cfg.method.actor_input(),
            target_noise: self.cfg.target_noise as f32,
            noise_clip: self.cfg.noise_clip as f32,
            aux_weight: self.cfg.aux_weight as f32,
            has_aux: !matches!(self.actor_net.aux(), AuxNet::None),
            through,
            nets: &f.nets,
        };
        let p = Params {
            actor: params::<T>(f.blas, &self.actor),
            actor_target: self.actor_target.as_ref().map(|s| params::<T>(f.blas, s)),
            critic: params::<T>(f.blas, &self.critic),
            critic_target: params::<T>(f.blas, &self.critic_target),
            actor_numel: self.actor.numel(),
            critic_numel: self.critic.numel(),
        };
        let eps_next = &f.eps_next;
        on_parts(&f.pool, &f.works, n, parts, |w, r| {
            ctx.critic_part(w, b, r, &p, eps_next);
        });
        let (loss, q0) = (
            total(&f.works, parts, |s| s.critic),
            total(&f.works, parts, |s| s.q0),
        );
        self.last.critic = Some(Scalar::Host(loss / n as f64));
        self.last.q = Some(Scalar::Host(q0 / n as f64));
        self.mark("critics: target, forward, backward");
        let grad = summed(
            &f.pool,
            &mut f.works,
            parts,
            |w| &w.critic_grad,
            &mut f.grad,
        );
        self.critic_opt
            .step_flat_par(&mut self.critic, grad, &f.pool);
        self.mark("critics: gradient sum, Adam");
        if !actor_due {
            return;
        }

        let p = Params {
            actor: params::<T>(f.blas, &self.actor),
            actor_target: None,
            critic: params::<T>(f.blas, &self.critic),
            critic_target: params::<T>(f.blas, &self.critic_target),
            actor_numel: self.actor.numel(),
            critic_numel: self.critic.numel(),
        };
        let eps_cur = &f.eps_cur;
        on_parts(&f.pool, &f.works, n, parts, |w, r| {
            ctx.actor_part(w, b, r, &p, eps_cur);
        });
        let has_aux = ctx.has_aux;
        let obs = ctx.obs;
        self.last.actor = Some(Scalar::Host(total(&f.works, parts, |s| s.actor) / n as f64));
        self.last.aux =
            has_aux.then(|| Scalar::Host(total(&f.works, parts, |s| s.aux) / (n * obs) as f64));
        let mean_logp = total(&f.works, parts, |s| s.logp) / n as f64;
        self.mark("actor: forward, critics, backward");
        let grad = summed(&f.pool, &mut f.works, parts, |w| &w.actor_grad, &mut f.grad);
        self.actor_opt.step_flat_par(&mut self.actor, grad, &f.pool);
        self.mark("actor: gradient sum, Adam");
        if sac {
            let g = -(mean_logp + self.target_entropy) as f32;
            self.alpha_opt.step_flat(&mut self.alpha, &[g]);
            self.mark("alpha");
        }
    }
}
