//! Networks over a [`ParamSet`], every parameter named by path (`actor/head/l0/weight`,
//! …, the names `tch::nn` would give) so weights can be exported, saved and loaded by
//! name. A network holds only [`ParamId`]s; its forward pass takes the [`Weights`] to
//! read, so one structure serves a network, its target and a CPU copy alike.
//!
//! - [`Mlp`]: linear layers with ReLU (or tanh, [`Activation`]) between them (`[256, 256]`
//!   by default). Under
//!   bf16 precision every layer's matmul reads bf16 copies of the weights (one cast of
//!   the input); on the CPU fast path ([`fast`]) the products accumulate and return f32,
//!   so Q values, action means and log-stds reach the losses in full precision.
//! - [`EnsembleMlp`]: `K` MLPs of the same shape as stacked `[K, …]` parameters, one
//!   batched matmul per layer for all members (the twin critics and their targets).
//! - [`SeqEncoder`]: a window of per-step features → one feature vector: two GRU layers
//!   of 256, or two single-head self-attention blocks of 256 with learned positions
//!   (always f32).
//! - [`Trunk`]: what turns an [`Inputs`] into features for a head: the method's input
//!   selection, then optionally a sequence encoder.

pub mod fast;

use tch::nn::Init;
use tch::{Kind, Tensor};

use crate::method::{Input, SequenceModel};
use crate::params::{ParamBuilder, ParamId, Weights, linear_inits};

/// The hidden layers' nonlinearity (`agent.activation`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    /// `max(x, 0)` (the default).
    #[default]
    Relu,
    /// `tanh(x)` (the paper's official code).
    Tanh,
}

impl Activation {
    fn apply(self, x: &Tensor) -> Tensor {
        match self {
            Activation::Relu => x.relu(),
            Activation::Tanh => x.tanh(),
        }
    }

    /// The fused kernels' form.
    pub fn nonlinearity(self) -> crate::kernels::Nonlinearity {
        match self {
            Activation::Relu => crate::kernels::Nonlinearity::Relu,
            Activation::Tanh => crate::kernels::Nonlinearity::Tanh,
        }
    }
}

/// Casts `x` to `kind` unless it has it already.
fn as_kind(x: &Tensor, kind: Kind) -> Tensor {
    if x.kind() == kind {
        x.shallow_clone()
    } else {
        x.to_kind(kind)
    }
}

/// A fully connected layer: `weight [out, in]`, `bias [out]`.
#[derive(Debug, Clone, Copy)]
pub struct Linear {
    weight: ParamId,
    bias: ParamId,
}

impl Linear {
    /// `<path>/weight`, `<path>/bias`; `low`: may compute in bf16.
    pub fn new(b: &mut ParamBuilder, path: &str, input: i64, output: i64, low: bool) -> Self {
        let (w, bias) = linear_inits(input);
        Self {
            weight: b.add(format!("{path}/weight"), &[output, input], w, low),
            bias: b.add(format!("{path}/bias"), &[output], bias, low),
        }
    }

    /// `x Wᵀ + b`, in the weight's kind.
    pub fn forward(&self, w: Weights<'_>, x: &Tensor) -> Tensor {
        let weight = w.get(self.weight);
        as_kind(x, weight.kind()).linear(weight, Some(w.get(self.bias)))
    }
}

/// `[input, hidden…, output]`: the widths an MLP's layers go between.
fn widths(input: i64, hidden: &[i64], output: i64) -> Vec<i64> {
    let mut w = Vec::with_capacity(hidden.len() + 2);
    w.push(input);
    w.extend_from_slice(hidden);
    w.push(output);
    w
}

/// An MLP (ReLU or tanh between layers, none after the last). `f32` in, `f32` out.
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    activation: Activation,
}

impl Mlp {
    /// `input → hidden… → output`, layers named `<path>/l0`, `<path>/l1`, …; `low`:
    /// the layers may compute in bf16.
    pub fn new(
        b: &mut ParamBuilder,
        path: &str,
        (input, hidden, output): (i64, &[i64], i64),
        activation: Activation,
        low: bool,
    ) -> Self {
        let layers = widths(input, hidden, output)
            .windows(2)
            .enumerate()
            .map(|(i, d)| Linear::new(b, &format!("{path}/l{i}"), d[0], d[1], low))
            .collect();
        Self { layers, activation }
    }

    /// The forward pass.
    pub fn forward(&self, w: Weights<'_>, x: &Tensor) -> Tensor {
        let last = self.layers.len() - 1;
        let mut x = x.shallow_clone();
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(w, &x);
            if i < last {
                x = self.activation.apply(&x);
            }
        }
        as_kind(&x, Kind::Float)
    }
}

/// One stacked layer of an [`EnsembleMlp`]: `weight [K, out, in]`, `bias [K, out]`.
#[derive(Debug, Clone, Copy)]
struct StackedLinear {
    weight: ParamId,
    bias: ParamId,
    input: i64,
    output: i64,
}

/// `K` ReLU MLPs of one shape whose layers are stacked parameters: member `k`'s layer
/// `i` is exported as `<paths[k]>/l<i>/weight|bias`, exactly as `K` separate [`Mlp`]s.
#[derive(Debug)]
pub struct EnsembleMlp {
    members: i64,
    layers: Vec<StackedLinear>,
    activation: Activation,
}

impl EnsembleMlp {
    /// One member per path.
    pub fn new(
        b: &mut ParamBuilder,
        paths: &[String],
        (input, hidden, output): (i64, &[i64], i64),
        activation: Activation,
        low: bool,
    ) -> Self {
        let layers = widths(input, hidden, output)
            .windows(2)
            .enumerate()
            .map(|(i, d)| {
                let (w, bias) = linear_inits(d[0]);
                let names = |part: &str| -> Vec<String> {
                    paths.iter().map(|p| format!("{p}/l{i}/{part}")).collect()
                };
                StackedLinear {
                    weight: b.add_stacked(names("weight"), &[d[1], d[0]], w, low),
                    bias: b.add_stacked(names("bias"), &[d[1]], bias, low),
                    input: d[0],
                    output: d[1],
                }
            })
            .collect();
        Self {
            members: paths.len() as i64,
            layers,
            activation,
        }
    }

    /// Members.
    pub fn members(&self) -> i64 {
        self.members
    }

    /// All members: `x` is `[B, in]` (the same input for every member) or
    /// `[K, B, in]`; the result is `[K, B, out]`, `f32`.
    pub fn forward(&self, w: Weights<'_>, x: &Tensor) -> Tensor {
        let k = self.members;
        let last = self.layers.len() - 1;
        let mut h = x.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            let weight = w.get(l.weight);
            let bias = w.get(l.bias);
            h = as_kind(&h, weight.kind());
            h = if h.dim() == 2 {
                // One matmul for all members: [B, in] × [in, K·out].
                let rows = h.size()[0];
                h.linear(
                    &weight.view([k * l.output, l.input]),
                    Some(&bias.view([k * l.output])),
                )
                .view([rows, k, l.output])
                .transpose(0, 1)
            } else {
                bias.unsqueeze(1).baddbmm(&h, &weight.transpose(1, 2), 1, 1)
            };
            if i < last {
                h = self.activation.apply(&h);
            }
        }
        as_kind(&h, Kind::Float)
    }

    /// Member `k` alone: `x [B, in]` → `[B, out]`, `f32` (TD3's and DDPG's actor loss
    /// reads only the first critic).
    pub fn forward_member(&self, w: Weights<'_>, x: &Tensor, member: i64) -> Tensor {
        let last = self.layers.len() - 1;
        let mut h = x.shallow_clone();
        for (i, l) in self.layers.iter().enumerate() {
            let weight = w.get(l.weight).select(0, member);
            h = as_kind(&h, weight.kind()).linear(&weight, Some(&w.get(l.bias).select(0, member)));
            if i < last {
                h = self.activation.apply(&h);
            }
        }
        as_kind(&h, Kind::Float)
    }
}

/// One single-head self-attention block (post-norm, ReLU feed-forward).
#[derive(Debug)]
struct AttentionBlock {
    qkv: Linear,
    out: Linear,
    norm1: (ParamId, ParamId),
    ff: Mlp,
    norm2: (ParamId, ParamId),
    dim: i64,
}

fn layer_norm(b: &mut ParamBuilder, path: &str, dim: i64) -> (ParamId, ParamId) {
    (
        b.add(format!("{path}/weight"), &[dim], Init::Const(1.0), false),
        b.add(format!("{path}/bias"), &[dim], Init::Const(0.0), false),
    )
}

impl AttentionBlock {
    fn new(b: &mut ParamBuilder, p: &str, dim: i64) -> Self {
        Self {
            qkv: Linear::new(b, &format!("{p}/qkv"), dim, 3 * dim, false),
            out: Linear::new(b, &format!("{p}/out"), dim, dim, false),
            norm1: layer_norm(b, &format!("{p}/norm1"), dim),
            ff: Mlp::new(
                b,
                &format!("{p}/ff"),
                (dim, &[dim], dim),
                Activation::Relu,
                false,
            ),
            norm2: layer_norm(b, &format!("{p}/norm2"), dim),
            dim,
        }
    }

    fn forward(&self, w: Weights<'_>, x: &Tensor) -> Tensor {
        let norm = |x: &Tensor, (g, b): (ParamId, ParamId)| {
            x.layer_norm([self.dim], Some(w.get(g)), Some(w.get(b)), 1e-5, true)
        };
        let qkv = self.qkv.forward(w, x).chunk(3, -1);
        let scores = qkv[0].matmul(&qkv[1].transpose(-2, -1)) / (self.dim as f64).sqrt();
        let att = scores.softmax(-1, Kind::Float).matmul(&qkv[2]);
        let x = norm(&(x + self.out.forward(w, &att)), self.norm1);
        norm(&(&x + self.ff.forward(w, &x)), self.norm2)
    }
}

/// A sequence network: `[batch, window, features]` → `[batch, 256]`.
#[derive(Debug)]
pub enum SeqEncoder {
    /// Two GRU layers; the last step's output. Parameters in libtorch's order
    /// (`weight_ih_l0`, `weight_hh_l0`, `bias_ih_l0`, `bias_hh_l0`, then layer 1).
    Gru(Vec<ParamId>),
    /// An embedding, learned positions, two attention blocks; the last position.
    Attention {
        /// Per-step embedding.
        embed: Linear,
        /// Learned position embeddings, `[window, 256]`.
        positions: ParamId,
        /// The blocks.
        blocks: Vec<AttentionBlockBox>,
    },
}

/// An attention block (boxed so [`SeqEncoder`] stays small).
#[derive(Debug)]
pub struct AttentionBlockBox(Box<AttentionBlock>);

/// Width of the sequence models.
pub const SEQ_DIM: i64 = 256;
const GRU_LAYERS: i64 = 2;

impl SeqEncoder {
    /// A sequence model over windows of `window` steps of `input` features.
    pub fn new(
        b: &mut ParamBuilder,
        p: &str,
        kind: SequenceModel,
        input: i64,
        window: i64,
    ) -> Self {
        match kind {
            SequenceModel::Gru => {
                let gate = 3 * SEQ_DIM;
                let kaiming = tch::nn::init::DEFAULT_KAIMING_UNIFORM;
                let mut ids = Vec::new();
                for layer in 0..GRU_LAYERS {
                    let inp = if layer == 0 { input } else { SEQ_DIM };
                    let name = |part: &str| format!("{p}/gru/{part}_l{layer}");
                    ids.push(b.add(name("weight_ih"), &[gate, inp], kaiming, false));
                    ids.push(b.add(name("weight_hh"), &[gate, SEQ_DIM], kaiming, false));
                    ids.push(b.add(name("bias_ih"), &[gate], Init::Const(0.0), false));
                    ids.push(b.add(name("bias_hh"), &[gate], Init::Const(0.0), false));
                }
                SeqEncoder::Gru(ids)
            }
            SequenceModel::Attention => SeqEncoder::Attention {
                embed: Linear::new(b, &format!("{p}/embed"), input, SEQ_DIM, false),
                positions: b.add(
                    format!("{p}/positions"),
                    &[window, SEQ_DIM],
                    Init::Randn {
                        mean: 0.0,
                        stdev: 0.02,
                    },
                    false,
                ),
                blocks: (0..2)
                    .map(|i| {
                        AttentionBlockBox(Box::new(AttentionBlock::new(
                            b,
                            &format!("{p}/block{i}"),
                            SEQ_DIM,
                        )))
                    })
                    .collect(),
            },
        }
    }

    /// `[batch, window, input]` → `[batch, 256]`.
    pub fn forward(&self, w: Weights<'_>, x: &Tensor) -> Tensor {
        match self {
            SeqEncoder::Gru(ids) => {
                let params: Vec<&Tensor> = ids.iter().map(|id| w.get(*id)).collect();
                // Zeros `[layers, batch, 256]` shaped from `x` by tensor ops, not from
                // its size read as a number: a traced module (a policy export) then
                // takes any batch size.
                let h0 = x
                    .select(1, 0)
                    .narrow(1, 0, 1)
                    .zeros_like()
                    .unsqueeze(0)
                    .expand([GRU_LAYERS, -1, SEQ_DIM], false)
                    .contiguous();
                let (out, _) = x.gru(&h0, &params, true, GRU_LAYERS, 0.0, true, false, true);
                out.select(1, -1)
            }
            SeqEncoder::Attention {
                embed,
                positions,
                blocks,
            } => {
                let mut h = embed.forward(w, x) + w.get(*positions);
                for block in blocks {
                    h = block.0.forward(w, &h);
                }
                h.select(1, -1)
            }
        }
    }
}

/// The tensors a network may read, for a batch of rows.
#[derive(Debug)]
pub struct Inputs {
    /// `s` `[B, obs]`.
    pub state: Tensor,
    /// `õ` `[B, obs]`.
    pub seen: Tensor,
    /// `a_{t−H..t−1}` normalised to [−1, 1], `[B, H·act]`.
    pub history: Tensor,
    /// `δ / max(T, 1)` `[B, 1]`.
    pub delay: Tensor,
    /// `õ_{t−W+1..t}` `[B, W, obs]` (empty for methods without a window).
    pub window_seen: Tensor,
    /// `a_{t−W..t−1}` normalised, `[B, W, act]`.
    pub window_actions: Tensor,
}

/// Input selection (and sequence encoding) for one network.
#[derive(Debug)]
pub struct Trunk {
    input: Input,
    seq: Option<SeqEncoder>,
    features: i64,
}

impl Trunk {
    /// The trunk reading `input`; `seq` is required for the window inputs.
    pub fn new(
        b: &mut ParamBuilder,
        p: &str,
        input: Input,
        seq: Option<SequenceModel>,
        dims: Dims,
    ) -> Self {
        let flat = match input {
            Input::Seen | Input::State => dims.obs,
            Input::Augmented => dims.obs + dims.history * dims.action,
            Input::AugmentedDelay => dims.obs + dims.history * dims.action + 1,
            Input::Window => dims.obs + dims.action,
            Input::SeenWindow => dims.obs,
        };
        match input {
            Input::Window | Input::SeenWindow => {
                let kind = seq.expect("invariant: window inputs have a sequence model");
                Self {
                    input,
                    seq: Some(SeqEncoder::new(
                        b,
                        &format!("{p}/seq"),
                        kind,
                        flat,
                        dims.window.max(1),
                    )),
                    features: SEQ_DIM,
                }
            }
            _ => Self {
                input,
                seq: None,
                features: flat,
            },
        }
    }

    /// Width of the features.
    pub fn features(&self) -> i64 {
        self.features
    }

    /// True when the trunk has parameters (a sequence encoder).
    pub fn has_params(&self) -> bool {
        self.seq.is_some()
    }

    /// The features of `x`.
    pub fn forward(&self, w: Weights<'_>, x: &Inputs) -> Tensor {
        match self.input {
            Input::Seen => x.seen.shallow_clone(),
            Input::State => x.state.shallow_clone(),
            Input::Augmented => Tensor::cat(&[&x.seen, &x.history], 1),
            Input::AugmentedDelay => Tensor::cat(&[&x.seen, &x.history, &x.delay], 1),
            Input::Window => {
                let seq = Tensor::cat(&[&x.window_seen, &x.window_actions], 2);
                self.encoder().forward(w, &seq)
            }
            Input::SeenWindow => self.encoder().forward(w, &x.window_seen),
        }
    }

    fn encoder(&self) -> &SeqEncoder {
        self.seq
            .as_ref()
            .expect("invariant: window inputs have a sequence encoder")
    }
}

/// Sizes the networks are built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    /// Observation (= state) width.
    pub obs: i64,
    /// Action width.
    pub action: i64,
    /// `H`.
    pub history: i64,
    /// Window length `W` of the sequence methods.
    pub window: i64,
}
