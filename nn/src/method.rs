//! The methods of the paper's Table 1 (and `delay-aware`), as configurations of one
//! trainer: what the critic sees, what the actor sees, and which auxiliary loss runs.
//!
//! | method | critic input | actor input | extra |
//! |---|---|---|---|
//! | `vanilla` | õ_t | õ_t | |
//! | `reconciled-critic` | s_t | õ_t | |
//! | `augmented-mlp` | s_t | s̄_t = (õ_t, a_{t−H:t−1}) | |
//! | `augmented-rnn` | s_t | GRU over (õ_i, a_{i−1}), i ∈ (t−H, t] | |
//! | `augmented-transformer` | s_t | 2 attention blocks over the same window | |
//! | `prediction` | s_t | ŝ_t = f(s̄_t) | ‖ŝ_t − s_t‖² (weight 0.1) |
//! | `prediction-detached` | s_t | ŝ_t, no actor gradient into f | same |
//! | `encoding` | s_t | z_t = enc(s̄_t) | ‖dec(z_t) − s_t‖² |
//! | `encoding-detached` | s_t | z_t, no actor gradient into enc | same |
//! | `symmetric` | s̄_t | s̄_t | |
//! | `rnn-baseline` | GRU over õ window | GRU over õ window | Ni et al. 2022 |
//! | `delay-aware` | s_t | (s̄_t, δ_t / T) | packet age as input |
//!
//! Under an action delay `T_a`, "s_t" is the state the action acts on, `s_{t+T_a}`.

use serde::{Deserialize, Serialize};

/// One method row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Plain actor-critic on the delayed observation.
    Vanilla,
    /// Critic on the reconciled true state, actor on `õ_t`.
    ReconciledCritic,
    /// Critic on `s_t`, actor on `s̄_t` (MLP).
    AugmentedMlp,
    /// Critic on `s_t`, GRU actor over the `(õ_i, a_{i−1})` window.
    AugmentedRnn,
    /// Critic on `s_t`, attention actor over the `(õ_i, a_{i−1})` window.
    AugmentedTransformer,
    /// Actor on a predicted state `ŝ_t = f(s̄_t)`, trained jointly.
    Prediction,
    /// As `prediction`, the actor's gradient stopped at `ŝ_t`.
    PredictionDetached,
    /// Actor on an encoding `z_t = enc(s̄_t)` with a decoder loss to `s_t`.
    Encoding,
    /// As `encoding`, the actor's gradient stopped at `z_t`.
    EncodingDetached,
    /// Critic and actor both on `s̄_t`.
    Symmetric,
    /// GRU critic and actor over the `õ` window, no true state (Ni et al. 2022).
    RnnBaseline,
    /// `augmented-mlp` plus the packet age `δ_t / T` as an actor input.
    DelayAware,
}

/// What a network reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input {
    /// `õ_t`.
    Seen,
    /// The true state `s_t`.
    State,
    /// `s̄_t = (õ_t, a_{t−H:t−1})`.
    Augmented,
    /// `s̄_t` and `δ_t / T`.
    AugmentedDelay,
    /// The window `(õ_i, a_{i−1})` as a sequence.
    Window,
    /// The window of `õ_i` alone, as a sequence.
    SeenWindow,
}

/// The auxiliary representation of the prediction and encoding methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Aux {
    /// None.
    None,
    /// `ŝ = f(s̄)`, the actor reads `ŝ`.
    Prediction {
        /// Stop the actor's gradient at `ŝ`.
        detached: bool,
    },
    /// `z = enc(s̄)`, `dec(z) ≈ s`, the actor reads `z`.
    Encoding {
        /// Stop the actor's gradient at `z`.
        detached: bool,
    },
}

impl Method {
    /// Every method, in the table's order.
    pub const ALL: [Method; 12] = [
        Method::Vanilla,
        Method::ReconciledCritic,
        Method::AugmentedMlp,
        Method::AugmentedRnn,
        Method::AugmentedTransformer,
        Method::Prediction,
        Method::PredictionDetached,
        Method::Encoding,
        Method::EncodingDetached,
        Method::Symmetric,
        Method::RnnBaseline,
        Method::DelayAware,
    ];

    /// The config name.
    pub fn name(self) -> &'static str {
        match self {
            Method::Vanilla => "vanilla",
            Method::ReconciledCritic => "reconciled-critic",
            Method::AugmentedMlp => "augmented-mlp",
            Method::AugmentedRnn => "augmented-rnn",
            Method::AugmentedTransformer => "augmented-transformer",
            Method::Prediction => "prediction",
            Method::PredictionDetached => "prediction-detached",
            Method::Encoding => "encoding",
            Method::EncodingDetached => "encoding-detached",
            Method::Symmetric => "symmetric",
            Method::RnnBaseline => "rnn-baseline",
            Method::DelayAware => "delay-aware",
        }
    }

    /// What the critic reads.
    pub fn critic_input(self) -> Input {
        match self {
            Method::Vanilla => Input::Seen,
            Method::Symmetric => Input::Augmented,
            Method::RnnBaseline => Input::SeenWindow,
            _ => Input::State,
        }
    }

    /// What the actor reads (before any auxiliary representation).
    pub fn actor_input(self) -> Input {
        match self {
            Method::Vanilla | Method::ReconciledCritic => Input::Seen,
            Method::AugmentedRnn | Method::AugmentedTransformer => Input::Window,
            Method::RnnBaseline => Input::SeenWindow,
            Method::DelayAware => Input::AugmentedDelay,
            _ => Input::Augmented,
        }
    }

    /// The auxiliary representation.
    pub fn aux(self) -> Aux {
        match self {
            Method::Prediction => Aux::Prediction { detached: false },
            Method::PredictionDetached => Aux::Prediction { detached: true },
            Method::Encoding => Aux::Encoding { detached: false },
            Method::EncodingDetached => Aux::Encoding { detached: true },
            _ => Aux::None,
        }
    }

    /// Which sequence model the actor (and for `rnn-baseline` the critic) uses.
    pub fn sequence_model(self) -> Option<SequenceModel> {
        match self {
            Method::AugmentedRnn | Method::RnnBaseline => Some(SequenceModel::Gru),
            Method::AugmentedTransformer => Some(SequenceModel::Attention),
            _ => None,
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A sequence network over the input window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SequenceModel {
    /// Two GRU layers of 256.
    Gru,
    /// Two single-head self-attention blocks of 256.
    Attention,
}

/// The actor-critic algorithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// Soft actor-critic: twin Q, target critics, automatic entropy temperature α.
    Sac,
    /// TD3: twin Q, target policy smoothing, delayed actor updates.
    Td3,
    /// DDPG: one Q, target actor and critic.
    Ddpg,
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Algo::Sac => "sac",
            Algo::Td3 => "td3",
            Algo::Ddpg => "ddpg",
        })
    }
}
