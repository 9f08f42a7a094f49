//! Parameters of one network group (the actor, the critics, a target) in one flat
//! `f32` buffer on the learner's device, with named views for checkpoints and
//! snapshots, an optional `bf16` copy for the matmuls, and the optimiser and soft
//! update as a handful of whole-buffer operations.
//!
//! - **Master weights** (`f32`, always): one flat tensor; every parameter is a view of
//!   it. Checkpoints, snapshots and [`ParamSet::named`] see these, so a checkpoint is
//!   the same whatever the device or precision of the run that wrote it.
//! - **Compute weights**: what the forward passes read, as leaves that require grad.
//!   Under [`Precision::F32`] they are the master views themselves; under
//!   [`Precision::Bf16`] the parameters marked *low* (the MLP layers) read views of a
//!   second, `bf16` flat buffer instead, refreshed from the master weights once per
//!   optimiser step ([`Adam::step`], [`ParamSet::soft_update_from`] do it), never per op.
//!   Low parameters sit first in the layout so that copy is one operation.
//! - **Stacked parameters** ([`ParamBuilder::add_stacked`]): `K` same-shaped members in
//!   one `[K, …]` tensor (the twin critics' layers), each member exported under its own
//!   name, so an ensemble checkpoints exactly like `K` separate networks.
//!
//! Gradients come from [`Tensor::run_backward`] with the leaves as inputs: nothing
//! accumulates in `.grad`, nothing needs zeroing, and a backward pass computes only the
//! gradients the listed leaves need (the actor's loss runs through the critics without
//! touching their weight gradients). On the CPU, Adam and the soft update are fused
//! loops over the flat buffers ([`crate::kernels`]); elsewhere (CUDA) they are the equivalent
//! whole-buffer tensor operations. Both paths compute PyTorch's formulas and are tested
//! against each other.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};
use tch::nn::Init;
use tch::{Device, Kind, Tensor};

use crate::kernels;
use crate::pool::Pool;

/// The arithmetic of the matmuls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Everything in `f32`.
    F32,
    /// Mixed precision: `f32` master weights, optimiser moments and losses; `bf16`
    /// copies of the MLP layers' weights for their matmuls.
    Bf16,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        })
    }
}

/// Holds libtorch's global generator while weights are drawn: agents (or sets) built
/// on other threads at the same time must not interleave their draws.
pub fn init_lock() -> std::sync::MutexGuard<'static, ()> {
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    INIT.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// A parameter of a [`ParamSet`] (an index; valid for every set built from the same
/// builder sequence, e.g. a network and its target).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParamId(usize);

impl ParamId {
    /// The entry's position (what [`ParamSet::leaves`] and gradients are ordered by).
    pub fn index(self) -> usize {
        self.0
    }
}

#[derive(Debug, Clone)]
struct Spec {
    /// One name per member (one for a plain parameter).
    names: Vec<String>,
    member_shape: Vec<i64>,
    stacked: bool,
    init: Init,
    low: bool,
}

/// Collects parameter declarations; [`ParamBuilder::build`] makes the set.
#[derive(Debug, Default, Clone)]
pub struct ParamBuilder {
    specs: Vec<Spec>,
}

impl ParamBuilder {
    /// A new, empty builder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Declares a parameter `name` of `shape`; `low`: may compute in `bf16`.
    pub fn add(
        &mut self,
        name: impl Into<String>,
        shape: &[i64],
        init: Init,
        low: bool,
    ) -> ParamId {
        self.specs.push(Spec {
            names: vec![name.into()],
            member_shape: shape.to_vec(),
            stacked: false,
            init,
            low,
        });
        ParamId(self.specs.len() - 1)
    }

    /// Declares `names.len()` members of `member_shape` stacked as one
    /// `[K, member_shape…]` parameter; each member is initialised and exported alone.
    pub fn add_stacked(
        &mut self,
        names: Vec<String>,
        member_shape: &[i64],
        init: Init,
        low: bool,
    ) -> ParamId {
        assert!(!names.is_empty(), "invariant: a stack has members");
        self.specs.push(Spec {
            names,
            member_shape: member_shape.to_vec(),
            stacked: true,
            init,
            low,
        });
        ParamId(self.specs.len() - 1)
    }

    /// Lays the parameters out, draws their initial values (from libtorch's global
    /// generator, on the CPU, in declaration order, so the same seed gives the same
    /// weights on every device) and places them on `device`. `trainable`: the
    /// compute weights require grad.
    pub fn build(self, device: Device, precision: Precision, trainable: bool) -> ParamSet {
        self.make(device, precision, trainable, true)
    }

    /// A set of these declarations with every weight zero, nothing drawn from the
    /// generator (for weights about to be loaded, e.g. from a snapshot).
    pub fn build_zeroed(self, device: Device, precision: Precision, trainable: bool) -> ParamSet {
        self.make(device, precision, trainable, false)
    }

    /// A set of these declarations holding a copy of `source`'s weights (a target, a
    /// CPU copy): laid out as `source` (same precision), nothing drawn from the
    /// generator.
    pub fn build_copy(self, source: &ParamSet, device: Device, trainable: bool) -> ParamSet {
        let mut set = self.make(device, source.precision(), trainable, false);
        set.copy_from(source);
        set
    }

    fn make(self, device: Device, precision: Precision, trainable: bool, draw: bool) -> ParamSet {
        let low_of = |s: &Spec| precision == Precision::Bf16 && s.low;
        // Layout: low parameters first (one contiguous range for the bf16 copy).
        let mut order: Vec<usize> = (0..self.specs.len()).collect();
        order.sort_by_key(|&i| !low_of(&self.specs[i]));
        let mut offsets = vec![0usize; self.specs.len()];
        let mut at = 0usize;
        let mut low_numel = 0usize;
        for &i in &order {
            offsets[i] = at;
            let s = &self.specs[i];
            let numel = s.names.len() * s.member_shape.iter().product::<i64>() as usize;
            at += numel;
            if low_of(s) {
                low_numel = at;
            }
        }
        let total = at;
        let master_cpu = Tensor::zeros([total as i64], (Kind::Float, Device::Cpu));
        let mut entries = Vec::with_capacity(self.specs.len());
        for (i, s) in self.specs.into_iter().enumerate() {
            let member: usize = s.member_shape.iter().product::<i64>() as usize;
            let mut shape = s.member_shape.clone();
            if s.stacked {
                shape.insert(0, s.names.len() as i64);
            }
            let members = s
                .names
                .iter()
                .enumerate()
                .map(|(k, name)| Member {
                    name: name.clone(),
                    offset: offsets[i] + k * member,
                    shape: s.member_shape.clone(),
                })
                .collect::<Vec<_>>();
            tch::no_grad(|| {
                for m in members.iter().filter(|_| draw) {
                    let init = tch::nn::init::init(s.init, &m.shape, Device::Cpu);
                    master_cpu
                        .narrow(0, m.offset as i64, member as i64)
                        .copy_(&init.view([-1]));
                }
            });
            entries.push(Entry {
                offset: offsets[i],
                numel: member * s.names.len(),
                shape,
                low: low_of(&s),
                members,
            });
        }
        let master = master_cpu.to_device(device);
        let shadow =
            (low_numel > 0).then(|| Tensor::zeros([low_numel as i64], (Kind::BFloat16, device)));
        let mut set = ParamSet {
            device,
            precision,
            master,
            shadow,
            low_numel,
            entries,
            masters: Vec::new(),
            leaves: Vec::new(),
            trainable,
            tensor_ops: device != Device::Cpu,
        };
        set.make_views();
        set.refresh();
        set
    }
}

#[derive(Debug, Clone)]
struct Member {
    name: String,
    offset: usize,
    shape: Vec<i64>,
}

#[derive(Debug, Clone)]
struct Entry {
    offset: usize,
    numel: usize,
    shape: Vec<i64>,
    low: bool,
    members: Vec<Member>,
}

/// A parameter that cannot be loaded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParamError {
    /// A parameter of the network is not among the tensors.
    #[error("there is no tensor {0:?} (a parameter of the network)")]
    Missing(String),
    /// A tensor has the wrong shape.
    #[error("tensor {name:?} has shape {got:?}, the network needs {want:?}")]
    Shape {
        /// The parameter.
        name: String,
        /// The tensor's shape.
        got: Vec<i64>,
        /// The parameter's shape.
        want: Vec<i64>,
    },
    /// A tensor names no parameter of the network.
    #[error("the network has no parameter {0:?}")]
    Unknown(String),
    /// A tensor holds a NaN or an infinity.
    #[error("tensor {0:?} holds a value that is not finite")]
    NotFinite(String),
}

/// The parameters of one network group. See the module docs.
#[derive(Debug)]
pub struct ParamSet {
    device: Device,
    precision: Precision,
    master: Tensor,
    shadow: Option<Tensor>,
    low_numel: usize,
    entries: Vec<Entry>,
    /// Master views, entry order (no grad).
    masters: Vec<Tensor>,
    /// Compute views, entry order (leaves; require grad when trainable).
    leaves: Vec<Tensor>,
    trainable: bool,
    /// Use whole-buffer tensor operations instead of the fused CPU loops (always off
    /// the CPU; on the CPU for tests that check the two paths agree).
    tensor_ops: bool,
}

/// Which weights a forward pass reads.
#[derive(Debug, Clone, Copy)]
pub struct Weights<'a> {
    tensors: &'a [Tensor],
}

impl Weights<'_> {
    /// The tensor of `id`.
    pub fn get(&self, id: ParamId) -> &Tensor {
        &self.tensors[id.0]
    }
}

impl ParamSet {
    fn make_views(&mut self) {
        self.masters = self
            .entries
            .iter()
            .map(|e| {
                self.master
                    .narrow(0, e.offset as i64, e.numel as i64)
                    .view(e.shape.as_slice())
                    .detach()
            })
            .collect();
        self.leaves = self
            .entries
            .iter()
            .zip(&self.masters)
            .map(|(e, m)| {
                let t = match (&self.shadow, e.low) {
                    (Some(shadow), true) => shadow
                        .narrow(0, e.offset as i64, e.numel as i64)
                        .view(e.shape.as_slice())
                        .detach(),
                    _ => m.detach(),
                };
                t.set_requires_grad(self.trainable)
            })
            .collect();
    }

    /// Runs the optimiser, soft update and refresh with tensor operations (the path
    /// every non-CPU device takes) even on the CPU.
    pub fn use_tensor_ops(&mut self) {
        self.tensor_ops = true;
    }

    /// The device the parameters live on.
    pub fn device(&self) -> Device {
        self.device
    }

    /// The precision the set was built for.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Where parameter `id` sits in the flat buffers.
    pub fn range(&self, id: ParamId) -> std::ops::Range<usize> {
        let e = &self.entries[id.0];
        e.offset..e.offset + e.numel
    }

    /// The shape of parameter `id` (`[K, …]` for a stack).
    pub fn shape(&self, id: ParamId) -> &[i64] {
        &self.entries[id.0].shape
    }

    /// The f32 master weights as one slice (CPU sets only).
    pub fn master_slice(&self) -> &[f32] {
        // SAFETY: the flat buffer is this set's own contiguous CPU f32 tensor; it is
        // written only through `&mut self` (Adam, soft update, load), which the borrow
        // of `self` excludes while the slice lives.
        unsafe { kernels::slice_elem::<f32>(&self.master, self.master.numel()) }
    }

    /// The bf16 copy as one slice (covering the low parameters, at their master
    /// offsets); empty when the set has none.
    pub fn shadow_slice(&self) -> &[kernels::Bf16] {
        match &self.shadow {
            // SAFETY: as for `master_slice`.
            Some(s) => unsafe { kernels::slice_elem::<kernels::Bf16>(s, self.low_numel) },
            None => &[],
        }
    }

    /// True when every parameter is low (so the bf16 copy covers all weights).
    pub fn all_low(&self) -> bool {
        self.entries.iter().all(|e| e.low)
    }

    /// Elements in all.
    pub fn numel(&self) -> usize {
        self.entries.iter().map(|e| e.numel).sum()
    }

    /// What a training forward pass reads (bf16 copies where low).
    pub fn compute(&self) -> Weights<'_> {
        Weights {
            tensors: &self.leaves,
        }
    }

    /// The `f32` master weights (no grad): what acting and evaluation read, so they
    /// match a policy rebuilt from a snapshot exactly.
    pub fn exact(&self) -> Weights<'_> {
        Weights {
            tensors: &self.masters,
        }
    }

    /// The compute leaves in entry order (the inputs of a backward pass).
    pub fn leaves(&self) -> &[Tensor] {
        &self.leaves
    }

    /// The flat master buffer.
    pub fn flat(&self) -> &Tensor {
        &self.master
    }

    /// Member views of a flat tensor laid out like this set (the master weights, or
    /// an optimiser's moments), by name, sorted.
    pub fn named_views(&self, flat: &Tensor) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self
            .entries
            .iter()
            .flat_map(|e| e.members.iter())
            .map(|m| {
                let n: i64 = m.shape.iter().product();
                (
                    m.name.clone(),
                    flat.narrow(0, m.offset as i64, n).view(m.shape.as_slice()),
                )
            })
            .collect();
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// The master weights by name (views, on the set's device).
    pub fn named(&self) -> Vec<(String, Tensor)> {
        self.named_views(&self.master)
    }

    /// Copies named tensors into a flat tensor laid out like this set. Every member
    /// must be there with its shape, nothing else may be, every value must be
    /// finite; on an error nothing is changed.
    pub fn load_views(
        &self,
        flat: &mut Tensor,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<(), ParamError> {
        let views = self.named_views(flat);
        for (name, view) in &views {
            let src = tensors
                .get(name)
                .ok_or_else(|| ParamError::Missing(name.clone()))?;
            if src.size() != view.size() {
                return Err(ParamError::Shape {
                    name: name.clone(),
                    got: src.size(),
                    want: view.size(),
                });
            }
            let finite = src.isfinite().all().int64_value(&[]) != 0;
            if !finite {
                return Err(ParamError::NotFinite(name.clone()));
            }
        }
        if let Some(extra) = tensors
            .keys()
            .find(|k| views.binary_search_by(|(n, _)| n.cmp(k)).is_err())
        {
            return Err(ParamError::Unknown(extra.clone()));
        }
        tch::no_grad(|| {
            for (name, mut view) in views {
                view.copy_(&tensors[name.as_str()]);
            }
        });
        Ok(())
    }

    /// Loads the master weights by name (see [`ParamSet::load_views`]) and refreshes
    /// the compute copy.
    pub fn load_named(&mut self, tensors: &HashMap<String, Tensor>) -> Result<(), ParamError> {
        let mut flat = self.master.shallow_clone();
        self.load_views(&mut flat, tensors)?;
        self.refresh();
        Ok(())
    }

    /// Copies another set's master weights (same declarations, any device).
    pub fn copy_from(&mut self, other: &ParamSet) {
        assert_eq!(
            self.numel(),
            other.numel(),
            "invariant: copies between sets of the same structure"
        );
        tch::no_grad(|| self.master.copy_(&other.master));
        self.refresh();
    }

    /// Refreshes the bf16 compute copy from the master weights (one operation).
    pub fn refresh(&mut self) {
        if let Some(shadow) = &mut self.shadow {
            if !self.tensor_ops {
                // SAFETY: both buffers are contiguous CPU tensors of the right kinds
                // that this set owns; no graph holding them is alive between steps.
                let (master, shadow) = unsafe {
                    (
                        kernels::slice_elem::<f32>(&self.master, self.low_numel),
                        kernels::slice_elem_mut::<kernels::Bf16>(shadow, self.low_numel),
                    )
                };
                kernels::cast_bf16(master, shadow);
            } else {
                tch::no_grad(|| {
                    shadow.copy_(&self.master.narrow(0, 0, self.low_numel as i64));
                });
            }
        }
    }

    /// `θ_target ← θ_target + τ (θ − θ_target)` for the whole buffer, then the
    /// compute copy (PyTorch's `lerp_`).
    pub fn soft_update_from(&mut self, source: &ParamSet, tau: f64) {
        assert_eq!(
            self.numel(),
            source.numel(),
            "invariant: a target has its source's structure"
        );
        if !self.tensor_ops && source.device == Device::Cpu {
            let n = self.numel();
            // SAFETY: contiguous CPU f32 buffers owned by the two sets (distinct).
            let (target, src) = unsafe {
                (
                    kernels::slice_elem_mut::<f32>(&mut self.master, n),
                    kernels::slice_elem::<f32>(&source.master, n),
                )
            };
            kernels::lerp(target, src, tau as f32);
        } else {
            tch::no_grad(|| {
                let _ = self.master.lerp_(&source.master, tau);
            });
        }
        self.refresh();
    }

    /// [`ParamSet::soft_update_from`] with the buffer split over the threads of
    /// `pool` (bit for bit the one thread's result).
    pub fn soft_update_from_par(&mut self, source: &ParamSet, tau: f64, pool: &Pool) {
        if pool.threads() == 1 || self.tensor_ops || source.device != Device::Cpu {
            return self.soft_update_from(source, tau);
        }
        assert_eq!(
            self.numel(),
            source.numel(),
            "invariant: a target has its source's structure"
        );
        let (n, low) = (self.numel(), self.low_numel);
        let has_shadow = self.shadow.is_some();
        // SAFETY: contiguous CPU buffers owned by the two sets (distinct), the bf16
        // copy distinct from both.
        let (target, src, shadow) = unsafe {
            (
                kernels::slice_elem_mut::<f32>(&mut self.master, n),
                kernels::slice_elem::<f32>(&source.master, n),
                match self.shadow.as_mut() {
                    Some(s) => kernels::slice_elem_mut::<kernels::Bf16>(s, low),
                    None => &mut [],
                },
            )
        };
        let parts = Parts::new(n, low, pool.threads(), target, &mut [], &mut [], shadow);
        pool.run(|t| {
            let part = parts.take(t);
            kernels::lerp(part.p, &src[part.range.clone()], tau as f32);
            if has_shadow && part.low_len > 0 {
                kernels::cast_bf16(&part.p[..part.low_len], part.shadow);
            }
        });
    }

    /// The gradients of `loss` with respect to every compute leaf (entry order;
    /// undefined for leaves the loss does not reach).
    pub fn grads(&self, loss: &Tensor) -> Vec<Tensor> {
        Tensor::run_backward(&[loss], &self.leaves, false, false)
    }
}

/// Adam over a [`ParamSet`]'s flat buffer, its moments in two flat tensors of the same
/// layout (checkpointed by parameter name). PyTorch's `Adam` (no weight decay, no
/// amsgrad): `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
/// `θ ← θ − (lr / (1−β₁ᵗ)) · m / (√v / √(1−β₂ᵗ) + ε)`. A parameter without a gradient
/// counts as a zero gradient (the networks here give every parameter one).
#[derive(Debug)]
pub struct Adam {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: i64,
    m: Tensor,
    v: Tensor,
}

impl Adam {
    /// Adam with PyTorch's defaults (β = (0.9, 0.999), ε = 1e-8) for `set`.
    pub fn new(set: &ParamSet, lr: f64) -> Self {
        let zeros = || Tensor::zeros([set.numel() as i64], (Kind::Float, set.device()));
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            m: zeros(),
            v: zeros(),
        }
    }

    /// The fused kernel's scalars for a step with bias corrections `bc1`, `bc2`
    /// (every derived constant computed in f64, as PyTorch does).
    fn kernel_step(&self, bc1: f64, bc2: f64) -> kernels::AdamStep {
        kernels::AdamStep {
            one_minus_beta1: (1.0 - self.beta1) as f32,
            beta2: self.beta2 as f32,
            one_minus_beta2: (1.0 - self.beta2) as f32,
            eps: self.eps as f32,
            step_size: (self.lr / bc1) as f32,
            bc2_sqrt: bc2.sqrt() as f32,
        }
    }

    /// Steps taken.
    pub fn steps(&self) -> i64 {
        self.step
    }

    /// `grads(loss)`, then one step.
    pub fn backward_step(&mut self, set: &mut ParamSet, loss: &Tensor) {
        let grads = set.grads(loss);
        self.step(set, &grads);
    }

    /// One step from per-leaf gradients (as [`ParamSet::grads`] returns them), then
    /// the compute copy's refresh.
    pub fn step(&mut self, set: &mut ParamSet, grads: &[Tensor]) {
        debug_assert_eq!(grads.len(), set.entries.len());
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        if !set.tensor_ops {
            let k = self.kernel_step(bc1, bc2);
            let entries: Vec<(usize, usize, bool)> = set
                .entries
                .iter()
                .map(|e| (e.offset, e.numel, e.low))
                .collect();
            let (p, m, v, shadow) = cpu_slices(&mut self.m, &mut self.v, set);
            for ((offset, numel, low), g) in entries.into_iter().zip(grads) {
                let r = offset..offset + numel;
                let low = low.then(|| &mut shadow[r.clone()]);
                let (p, m, v) = (&mut p[r.clone()], &mut m[r.clone()], &mut v[r.clone()]);
                let g = if g.defined() {
                    g.contiguous()
                } else {
                    Tensor::zeros([numel as i64], (Kind::Float, Device::Cpu))
                };
                assert_eq!(g.numel(), numel, "invariant: a gradient per entry");
                // SAFETY: a contiguous CPU tensor of the entry's size, of the kind read.
                match g.kind() {
                    Kind::BFloat16 => {
                        let gs = unsafe { kernels::slice_elem::<kernels::Bf16>(&g, numel) };
                        kernels::adam_bf16(&k, p, gs, m, v, low);
                    }
                    _ => {
                        let g = g.to_kind(Kind::Float);
                        let gs = unsafe { kernels::slice_elem::<f32>(&g, numel) };
                        kernels::adam_f32(&k, p, gs, m, v, low);
                    }
                }
            }
        } else {
            // In layout order (low parameters first), not declaration order.
            let mut order: Vec<usize> = (0..set.entries.len()).collect();
            order.sort_by_key(|&i| set.entries[i].offset);
            let flat: Vec<Tensor> = order
                .into_iter()
                .map(|i| (&set.entries[i], &grads[i]))
                .map(|(e, g)| {
                    if g.defined() {
                        g.to_kind(Kind::Float).reshape([-1])
                    } else {
                        Tensor::zeros([e.numel as i64], (Kind::Float, set.device))
                    }
                })
                .collect();
            let g = Tensor::cat(&flat, 0);
            tch::no_grad(|| {
                let _ = self.m.lerp_(&g, 1.0 - self.beta1);
                let _ = self.v.g_mul_scalar_(self.beta2);
                let _ = self.v.addcmul_(&(&g * (1.0 - self.beta2)), &g);
                let denom = (self.v.sqrt() / bc2.sqrt()) + self.eps;
                let _ = set.master.g_sub_(&((&self.m / denom) * (self.lr / bc1)));
            });
            set.refresh();
        }
    }

    /// Counts a step from a flat gradient of `set` (checked) and gives its scalars.
    fn begin_flat(&mut self, set: &ParamSet, grad: &[f32]) -> kernels::AdamStep {
        assert!(
            !set.tensor_ops && grad.len() == set.numel(),
            "invariant: a CPU set and its gradient"
        );
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        self.kernel_step(bc1, bc2)
    }

    /// One step from a flat f32 gradient laid out like the set (CPU sets; every
    /// parameter's gradient written), refreshing the bf16 copy in the same pass.
    pub fn step_flat(&mut self, set: &mut ParamSet, grad: &[f32]) {
        let k = self.begin_flat(set, grad);
        let low = set.low_numel;
        let (p, m, v, shadow) = cpu_slices(&mut self.m, &mut self.v, set);
        let (p, p_rest) = p.split_at_mut(low);
        let (m, m_rest) = m.split_at_mut(low);
        let (v, v_rest) = v.split_at_mut(low);
        kernels::adam_f32(&k, p, &grad[..low], m, v, Some(shadow));
        kernels::adam_f32(&k, p_rest, &grad[low..], m_rest, v_rest, None);
    }

    /// [`Adam::step_flat`] with the buffer split over the threads of `pool` (each
    /// element's update is the same arithmetic, so the result is bit for bit the one
    /// thread's, whatever the thread count).
    pub fn step_flat_par(&mut self, set: &mut ParamSet, grad: &[f32], pool: &Pool) {
        if pool.threads() == 1 {
            return self.step_flat(set, grad);
        }
        let k = self.begin_flat(set, grad);
        let low = set.low_numel;
        let n = set.numel();
        let (p, m, v, shadow) = cpu_slices(&mut self.m, &mut self.v, set);
        let parts = Parts::new(n, low, pool.threads(), p, m, v, shadow);
        pool.run(|t| {
            let part = parts.take(t);
            let g = &grad[part.range.clone()];
            let (g_low, g_rest) = g.split_at(part.low_len);
            let (p_low, p_rest) = part.p.split_at_mut(part.low_len);
            let (m_low, m_rest) = part.m.split_at_mut(part.low_len);
            let (v_low, v_rest) = part.v.split_at_mut(part.low_len);
            if !p_low.is_empty() {
                kernels::adam_f32(&k, p_low, g_low, m_low, v_low, Some(&mut *part.shadow));
            }
            if !p_rest.is_empty() {
                kernels::adam_f32(&k, p_rest, g_rest, m_rest, v_rest, None);
            }
        });
    }

    /// The state as named tensors (`<prefix>.m/<param>`, `<prefix>.v/<param>`,
    /// `<prefix>.step`), for checkpoints.
    pub fn state(&self, set: &ParamSet, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (name, t) in set.named_views(&self.m) {
            out.push((format!("{prefix}.m/{name}"), t));
        }
        for (name, t) in set.named_views(&self.v) {
            out.push((format!("{prefix}.v/{name}"), t));
        }
        out.push((format!("{prefix}.step"), Tensor::from(self.step)));
        out
    }

    /// Restores [`Adam::state`]; an error names the first bad tensor.
    pub fn load_state(
        &mut self,
        set: &ParamSet,
        prefix: &str,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<(), ParamError> {
        let pick = |part: &str| -> HashMap<String, Tensor> {
            let head = format!("{prefix}.{part}/");
            tensors
                .iter()
                .filter_map(|(k, t)| Some((k.strip_prefix(&head)?.to_owned(), t.shallow_clone())))
                .collect()
        };
        let (m, v) = (pick("m"), pick("v"));
        let step_name = format!("{prefix}.step");
        let step = tensors
            .get(&step_name)
            .ok_or(ParamError::Missing(step_name))?
            .to_kind(Kind::Int64)
            .int64_value(&[]);
        // Validate both before changing either.
        let mut m_new = self.m.zeros_like();
        let mut v_new = self.v.zeros_like();
        set.load_views(&mut m_new, &m)?;
        set.load_views(&mut v_new, &v)?;
        tch::no_grad(|| {
            self.m.copy_(&m_new);
            self.v.copy_(&v_new);
        });
        self.step = step;
        Ok(())
    }
}

/// One part of a flat buffer and its moments and bf16 copy (a pool call's part).
struct Part<'a> {
    range: std::ops::Range<usize>,
    /// How many of its elements have a bf16 copy (they come first).
    low_len: usize,
    p: &'a mut [f32],
    m: &'a mut [f32],
    v: &'a mut [f32],
    shadow: &'a mut [kernels::Bf16],
}

/// A flat buffer (with moments and bf16 copy, where given: empty slices otherwise)
/// split into one [`Part`] per pool thread ([`crate::pool::part`], 64-element aligned).
struct Parts<'a>(Vec<std::sync::Mutex<Option<Part<'a>>>>);

impl<'a> Parts<'a> {
    fn new(
        n: usize,
        low: usize,
        threads: usize,
        mut p: &'a mut [f32],
        mut m: &'a mut [f32],
        mut v: &'a mut [f32],
        mut shadow: &'a mut [kernels::Bf16],
    ) -> Self {
        let moments = !m.is_empty();
        let mut parts = Vec::with_capacity(threads);
        for t in 0..threads {
            let range = crate::pool::part(n, threads, t, 64);
            let len = range.len();
            let low_len = low.saturating_sub(range.start).min(len);
            let (pp, rest) = std::mem::take(&mut p).split_at_mut(len);
            p = rest;
            let (mm, vv) = if moments {
                let (mm, rest) = std::mem::take(&mut m).split_at_mut(len);
                m = rest;
                let (vv, rest) = std::mem::take(&mut v).split_at_mut(len);
                v = rest;
                (mm, vv)
            } else {
                (<&mut [f32]>::default(), <&mut [f32]>::default())
            };
            let shadow_len = low_len.min(shadow.len());
            let (ss, rest) = std::mem::take(&mut shadow).split_at_mut(shadow_len);
            shadow = rest;
            parts.push(std::sync::Mutex::new(Some(Part {
                range,
                low_len,
                p: pp,
                m: mm,
                v: vv,
                shadow: ss,
            })));
        }
        Self(parts)
    }

    /// Part `t` (once, by whichever thread claims it).
    fn take(&self, t: usize) -> Part<'a> {
        self.0[t]
            .lock()
            .expect("invariant: never poisoned")
            .take()
            .expect("invariant: each part is taken once")
    }
}

/// The flat buffers a fused CPU step works on: the set's masters, the moments `m`, `v`,
/// and the bf16 copy (empty without one).
fn cpu_slices<'a>(
    m: &'a mut Tensor,
    v: &'a mut Tensor,
    set: &'a mut ParamSet,
) -> (
    &'a mut [f32],
    &'a mut [f32],
    &'a mut [f32],
    &'a mut [kernels::Bf16],
) {
    let total = set.numel();
    // SAFETY: the masters, `m` and `v` are distinct contiguous CPU f32 tensors of
    // `total` elements (made so by `ParamBuilder::build` and `Adam::new`), the copy a
    // distinct bf16 one; the borrows of `set` and the moments keep anyone else out.
    unsafe {
        (
            kernels::slice_elem_mut::<f32>(&mut set.master, total),
            kernels::slice_elem_mut::<f32>(m, total),
            kernels::slice_elem_mut::<f32>(v, total),
            match set.shadow.as_mut() {
                Some(s) => kernels::slice_elem_mut::<kernels::Bf16>(s, set.low_numel),
                None => &mut [],
            },
        )
    }
}

/// Kaiming-uniform weights and `U(±1/√in)` biases: `tch::nn::linear`'s defaults
/// (PyTorch's `nn.Linear`).
pub fn linear_inits(input: i64) -> (Init, Init) {
    let bound = 1.0 / (input as f64).sqrt();
    (
        tch::nn::init::DEFAULT_KAIMING_UNIFORM,
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(precision: Precision) -> (ParamSet, ParamId, ParamId, ParamId) {
        seeded_set(precision, 1)
    }

    fn seeded_set(precision: Precision, seed: i64) -> (ParamSet, ParamId, ParamId, ParamId) {
        let _guard = init_lock();
        tch::manual_seed(seed);
        let mut b = ParamBuilder::new();
        let (w, bias) = linear_inits(3);
        let a = b.add("net/l0/weight", &[4, 3], w, true);
        let c = b.add("net/l0/bias", &[4], bias, false);
        let s = b.add_stacked(
            vec!["net/q0/weight".into(), "net/q1/weight".into()],
            &[2, 4],
            w,
            true,
        );
        (b.build(Device::Cpu, precision, true), a, c, s)
    }

    fn grads_of(set: &ParamSet, a: ParamId, c: ParamId, s: ParamId) -> Vec<Tensor> {
        let w = set.compute();
        let x = Tensor::from_slice(&[0.5f32, -1.0, 2.0]).view([1, 3]);
        let x = x.to_kind(w.get(a).kind());
        let h = x.linear(w.get(a), None::<Tensor>).to_kind(Kind::Float) + w.get(c);
        let q = h.to_kind(w.get(s).kind()).matmul(&w.get(s).transpose(1, 2));
        let loss = q.to_kind(Kind::Float).square().sum(Kind::Float);
        set.grads(&loss)
    }

    #[test]
    fn layout_names_and_bf16_copy() {
        let (set, a, c, s) = set(Precision::Bf16);
        assert_eq!(set.numel(), 12 + 4 + 16);
        let names: Vec<String> = set.named().into_iter().map(|(n, _)| n).collect();
        assert_eq!(
            names,
            [
                "net/l0/bias",
                "net/l0/weight",
                "net/q0/weight",
                "net/q1/weight"
            ]
        );
        let w = set.compute();
        assert_eq!(w.get(a).kind(), Kind::BFloat16);
        assert_eq!(w.get(s).kind(), Kind::BFloat16);
        assert_eq!(w.get(s).size(), [2, 2, 4]);
        assert_eq!(w.get(c).kind(), Kind::Float, "not low: stays f32");
        // The copy is the master rounded to nearest even, as libtorch rounds.
        let exact = set.exact();
        let rounded = exact.get(a).to_kind(Kind::BFloat16);
        assert!(w.get(a).equal(&rounded));
        let f32_set = self::set(Precision::F32).0;
        assert_eq!(f32_set.compute().get(a).kind(), Kind::Float);
        assert!(
            f32_set.exact().get(a).equal(exact.get(a)),
            "same seed, same weights"
        );
    }

    #[test]
    fn fused_adam_matches_the_tensor_operations_and_hand_computed_steps() {
        for precision in [Precision::F32, Precision::Bf16] {
            let (mut fused_set, a, c, s) = set(precision);
            let (mut torch_set, ..) = set(precision);
            let mut fused = Adam::new(&fused_set, 0.01);
            let mut torch = Adam::new(&torch_set, 0.01);
            torch_set.use_tensor_ops();
            let before = Vec::<f32>::try_from(fused_set.flat()).expect("f32");
            for _ in 0..5 {
                let g1 = grads_of(&fused_set, a, c, s);
                let g2 = grads_of(&torch_set, a, c, s);
                fused.step(&mut fused_set, &g1);
                torch.step(&mut torch_set, &g2);
            }
            let x = Vec::<f32>::try_from(fused_set.flat()).expect("f32");
            let y = Vec::<f32>::try_from(torch_set.flat()).expect("f32");
            for (i, (p, q)) in x.iter().zip(&y).enumerate() {
                assert!(
                    (p - q).abs() <= 1e-6 * (1.0 + p.abs()),
                    "{precision} [{i}] {p} vs {q}"
                );
            }
            assert!(x.iter().zip(&before).any(|(p, q)| p != q), "the step moved");
            // Both paths refreshed the bf16 copy: it is their masters, rounded.
            for set in [&fused_set, &torch_set]
                .into_iter()
                .filter(|_| precision == Precision::Bf16)
            {
                let rounded = set.exact().get(a).to_kind(Kind::BFloat16);
                assert!(
                    set.compute().get(a).equal(&rounded),
                    "{precision}: copy refreshed"
                );
            }
        }
        // One scalar parameter, loss = p² (gradient 2p): two steps by hand.
        let mut b = ParamBuilder::new();
        let p = b.add("p", &[1], Init::Const(1.0), false);
        let mut set = b.build(Device::Cpu, Precision::F32, true);
        let mut adam = Adam::new(&set, 0.1);
        let (b1, b2, eps, lr) = (0.9f64, 0.999f64, 1e-8f64, 0.1f64);
        let (mut x, mut m, mut v) = (1.0f64, 0.0f64, 0.0f64);
        for t in 1..=2 {
            let leaf = set.compute().get(p).shallow_clone();
            let loss = (&leaf * &leaf).sum(Kind::Float);
            adam.backward_step(&mut set, &loss);
            let g = 2.0 * x;
            m = b1 * m + (1.0 - b1) * g;
            v = b2 * v + (1.0 - b2) * g * g;
            x -= lr * (m / (1.0 - b1.powi(t))) / ((v.sqrt() / (1.0 - b2.powi(t)).sqrt()) + eps);
            let got = set.exact().get(p).double_value(&[0]);
            assert!((got - x).abs() < 1e-6, "step {t}: {got} vs {x}");
        }
    }

    #[test]
    fn soft_update_paths_agree_and_state_round_trips() {
        let (mut target, ..) = set(Precision::Bf16);
        let (source, ..) = {
            let (s, a, c, st) = seeded_set(Precision::Bf16, 2);
            tch::no_grad(|| {
                let _ = s.flat().shallow_clone().g_add_scalar_(1.0);
            });
            (s, a, c, st)
        };
        let t0 = Vec::<f32>::try_from(target.flat()).expect("f32");
        let s0 = Vec::<f32>::try_from(source.flat()).expect("f32");
        let (mut other, ..) = set(Precision::Bf16);
        other.use_tensor_ops();
        target.soft_update_from(&source, 0.1);
        other.soft_update_from(&source, 0.1);
        let t1 = Vec::<f32>::try_from(target.flat()).expect("f32");
        let o1 = Vec::<f32>::try_from(other.flat()).expect("f32");
        for (a, b) in t1.iter().zip(&o1) {
            assert!((a - b).abs() <= 1e-6 * (1.0 + a.abs()), "paths: {a} vs {b}");
        }
        assert!(
            other
                .compute()
                .get(ParamId(0))
                .equal(target.compute().get(ParamId(0)))
        );
        for i in 0..t0.len() {
            let want = t0[i] + 0.1 * (s0[i] - t0[i]);
            assert!((t1[i] - want).abs() < 1e-6, "[{i}] {} vs {want}", t1[i]);
        }
        let rounded = target
            .flat()
            .narrow(0, 0, target.low_numel as i64)
            .to_kind(Kind::BFloat16);
        assert!(
            target.shadow.as_ref().expect("bf16").equal(&rounded),
            "refreshed"
        );

        let (mut set, a, c, s) = set(Precision::F32);
        let mut adam = Adam::new(&set, 0.01);
        let g = grads_of(&set, a, c, s);
        adam.step(&mut set, &g);
        let state: HashMap<String, Tensor> = adam.state(&set, "opt").into_iter().collect();
        let mut other = Adam::new(&set, 0.01);
        other.load_state(&set, "opt", &state).expect("loads");
        assert_eq!(other.steps(), 1);
        assert!(other.m.equal(&adam.m) && other.v.equal(&adam.v));
        let mut broken = state;
        broken.remove("opt.v/net/q1/weight");
        let e = other.load_state(&set, "opt", &broken).expect_err("missing");
        assert_eq!(e, ParamError::Missing("net/q1/weight".into()));
    }

    #[test]
    fn loading_checks_everything_before_changing_anything() {
        let (mut set, ..) = set(Precision::Bf16);
        let good: HashMap<String, Tensor> = set
            .named()
            .into_iter()
            .map(|(n, t)| (n, t.ones_like()))
            .collect();
        let before = set.flat().copy();
        let mut bad = good
            .iter()
            .map(|(k, v)| (k.clone(), v.shallow_clone()))
            .collect::<HashMap<_, _>>();
        bad.insert(
            "net/q1/weight".into(),
            Tensor::ones([4, 2], (Kind::Float, Device::Cpu)),
        );
        assert!(matches!(
            set.load_named(&bad),
            Err(ParamError::Shape { .. })
        ));
        bad.insert(
            "net/q1/weight".into(),
            Tensor::from_slice(&[f32::NAN; 8]).view([2, 4]),
        );
        assert!(matches!(
            set.load_named(&bad),
            Err(ParamError::NotFinite(_))
        ));
        bad.insert(
            "net/q1/weight".into(),
            Tensor::ones([2, 4], (Kind::Float, Device::Cpu)),
        );
        bad.insert(
            "net/extra".into(),
            Tensor::ones([1], (Kind::Float, Device::Cpu)),
        );
        assert_eq!(
            set.load_named(&bad),
            Err(ParamError::Unknown("net/extra".into()))
        );
        assert!(set.flat().equal(&before), "nothing changed");
        set.load_named(&good).expect("loads");
        assert!(set.flat().equal(&set.flat().ones_like()));
        assert!(
            set.compute()
                .get(ParamId(0))
                .equal(&set.compute().get(ParamId(0)).ones_like())
        );
    }
}
