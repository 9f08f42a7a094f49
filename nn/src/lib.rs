//! delayrl's networks, shared by the actors (policy inference) and the learner
//! (training), so a policy is built by one piece of code wherever it runs.
//!
//! - [`method`]: the method rows of the paper (what each network reads, which auxiliary
//!   loss runs) and the algorithms (SAC, TD3, DDPG).
//! - [`params`]: parameters of a network group in one flat `f32` buffer, named views,
//!   a `bf16` compute copy, fused Adam and soft update.
//! - [`nets`]: MLPs, twin-critic ensembles, sequence encoders (GRU, attention) and the
//!   input selection ([`nets::Trunk`]) over a parameter set; [`nets::fast`] runs the
//!   MLPs on raw CPU buffers.
//! - [`kernels`], [`blas`]: the fused CPU loops (AVX-512 / AVX2 / baseline, chosen at
//!   run time) and MKL's products, found in the loaded libtorch; [`dpbf16`]: the bf16
//!   product on AVX-512 BF16 CPUs without AMX.
//! - [`pool`]: the learner's own worker threads (a persistent fork–join pool) and the
//!   fixed split of work over them.

pub mod blas;
pub mod dpbf16;
pub mod kernels;
pub mod method;
pub mod nets;
pub mod params;
pub mod pool;
