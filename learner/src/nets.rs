//! Networks on tch, every variable named by path (`actor/trunk/l0/weight`, …) so
//! weights can be exported, saved and loaded by name.
//!
//! - [`Mlp`]: linear layers with ReLU between them (`[256, 256]` by default).
//! - [`SeqEncoder`]: a window of per-step features → one feature vector: two GRU layers
//!   of 256, or two single-head self-attention blocks of 256 with learned positions.
//! - [`Trunk`]: what turns an [`Inputs`] into features for a head: the method's input
//!   selection, then optionally a sequence encoder.

use tch::nn::{self, Module, RNN};
use tch::{Kind, Tensor};

use crate::method::{Input, SequenceModel};

/// ReLU MLP; no activation after the last layer.
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
}

impl Mlp {
    /// `input → hidden… → output`, layers named `l0`, `l1`, ….
    pub fn new(p: &nn::Path, input: i64, hidden: &[i64], output: i64) -> Self {
        let mut dims = vec![input];
        dims.extend_from_slice(hidden);
        dims.push(output);
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| nn::linear(p / format!("l{i}"), w[0], w[1], Default::default()))
            .collect();
        Self { layers }
    }

    /// The forward pass.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        let mut x = x.shallow_clone();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(&x);
            if i < last {
                x = x.relu();
            }
        }
        x
    }
}

/// One single-head self-attention block (post-norm, ReLU feed-forward).
#[derive(Debug)]
struct AttentionBlock {
    qkv: nn::Linear,
    out: nn::Linear,
    norm1: nn::LayerNorm,
    ff: Mlp,
    norm2: nn::LayerNorm,
    dim: i64,
}

impl AttentionBlock {
    fn new(p: &nn::Path, dim: i64) -> Self {
        Self {
            qkv: nn::linear(p / "qkv", dim, 3 * dim, Default::default()),
            out: nn::linear(p / "out", dim, dim, Default::default()),
            norm1: nn::layer_norm(p / "norm1", vec![dim], Default::default()),
            ff: Mlp::new(&(p / "ff"), dim, &[dim], dim),
            norm2: nn::layer_norm(p / "norm2", vec![dim], Default::default()),
            dim,
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let qkv = self.qkv.forward(x).chunk(3, -1);
        let scores = qkv[0].matmul(&qkv[1].transpose(-2, -1)) / (self.dim as f64).sqrt();
        let att = scores.softmax(-1, Kind::Float).matmul(&qkv[2]);
        let x = self.norm1.forward(&(x + self.out.forward(&att)));
        self.norm2.forward(&(&x + self.ff.forward(&x)))
    }
}

/// A sequence network: `[batch, window, features]` → `[batch, 256]`.
#[derive(Debug)]
pub enum SeqEncoder {
    /// Two GRU layers; the last step's output.
    Gru(nn::GRU),
    /// An embedding, learned positions, two attention blocks; the last position.
    Attention {
        /// Per-step embedding.
        embed: nn::Linear,
        /// Learned position embeddings, `[window, 256]`.
        positions: Tensor,
        /// The blocks.
        blocks: Vec<AttentionBlockBox>,
    },
}

/// An attention block (boxed so [`SeqEncoder`] stays small).
#[derive(Debug)]
pub struct AttentionBlockBox(Box<AttentionBlock>);

/// Width of the sequence models.
pub const SEQ_DIM: i64 = 256;

impl SeqEncoder {
    /// A sequence model over windows of `window` steps of `input` features.
    pub fn new(p: &nn::Path, kind: SequenceModel, input: i64, window: i64) -> Self {
        match kind {
            SequenceModel::Gru => {
                let cfg = nn::RNNConfig {
                    num_layers: 2,
                    batch_first: true,
                    ..Default::default()
                };
                SeqEncoder::Gru(nn::gru(p / "gru", input, SEQ_DIM, cfg))
            }
            SequenceModel::Attention => SeqEncoder::Attention {
                embed: nn::linear(p / "embed", input, SEQ_DIM, Default::default()),
                positions: p.var(
                    "positions",
                    &[window, SEQ_DIM],
                    nn::Init::Randn {
                        mean: 0.0,
                        stdev: 0.02,
                    },
                ),
                blocks: (0..2)
                    .map(|i| {
                        AttentionBlockBox(Box::new(AttentionBlock::new(
                            &(p / format!("block{i}")),
                            SEQ_DIM,
                        )))
                    })
                    .collect(),
            },
        }
    }

    /// `[batch, window, input]` → `[batch, 256]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        match self {
            SeqEncoder::Gru(gru) => {
                let (out, _) = gru.seq(x);
                out.select(1, -1)
            }
            SeqEncoder::Attention {
                embed,
                positions,
                blocks,
            } => {
                let mut h = embed.forward(x) + positions;
                for block in blocks {
                    h = block.0.forward(&h);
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
    pub fn new(p: &nn::Path, input: Input, seq: Option<SequenceModel>, dims: Dims) -> Self {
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
                        &(p / "seq"),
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

    /// The features of `x`.
    pub fn forward(&self, x: &Inputs) -> Tensor {
        match self.input {
            Input::Seen => x.seen.shallow_clone(),
            Input::State => x.state.shallow_clone(),
            Input::Augmented => Tensor::cat(&[&x.seen, &x.history], 1),
            Input::AugmentedDelay => Tensor::cat(&[&x.seen, &x.history, &x.delay], 1),
            Input::Window => {
                let seq = Tensor::cat(&[&x.window_seen, &x.window_actions], 2);
                self.encoder().forward(&seq)
            }
            Input::SeenWindow => self.encoder().forward(&x.window_seen),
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
