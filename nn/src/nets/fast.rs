//! MLPs on raw CPU buffers, for the agent's fast update: the products go straight to
//! MKL ([`crate::blas`]: bf16 inputs with f32 accumulation and output under bf16, f32
//! otherwise), everything between them is one fused pass per layer
//! ([`crate::kernels`]: bias + ReLU + the cast to the next layer's input kind forward;
//! ReLU's mask + the bias gradient backward). No tensor is made, no graph recorded,
//! nothing allocated once the buffers have grown to size.
//!
//! A [`RawNet`] is `K` same-shaped MLPs (an [`EnsembleMlp`]; an [`Mlp`] is `K = 1`) laid
//! out side by side: activations are `[rows, K·width]`, the first layer is one product
//! for all members (they read the same input), the others one product per member on
//! strided views. The weights are read at their offsets in the parameter set's flat
//! buffers (the bf16 copy under bf16, the f32 masters under f32; biases always f32),
//! and weight gradients are written at the same offsets of a flat f32 buffer that
//! [`crate::params::Adam::step_flat`] takes.
//!
//! The autograd forward of the same networks is the reference: the agent's tests hold
//! this path to it.

use super::{EnsembleMlp, Mlp};
use crate::blas::{Blas, GemmElem, Mat};
use crate::kernels::{Act, Nonlinearity};
use crate::params::ParamSet;

/// One layer: offsets of its weight `[K, out, in]` and bias `[K, out]` in the set.
#[derive(Debug, Clone, Copy)]
struct RawLayer {
    weight: usize,
    bias: usize,
    input: usize,
    output: usize,
}

/// `K` MLPs of one shape, described by offsets into their parameter set.
#[derive(Debug, Clone)]
pub struct RawNet {
    members: usize,
    layers: Vec<RawLayer>,
    /// After every layer but the last.
    act: Nonlinearity,
}

/// The parameters a [`RawNet`] reads: the whole set's weights in the compute kind and
/// its f32 masters (for the biases).
#[derive(Debug, Clone, Copy)]
pub struct RawParams<'a, T> {
    /// MKL's products.
    pub blas: Blas,
    /// The set's weights in the compute kind.
    pub weights: &'a [T],
    /// The set's f32 masters.
    pub masters: &'a [f32],
}

/// Buffers of one forward pass kept for its backward pass (and reused).
#[derive(Debug, Default)]
pub struct RawTape<T> {
    /// The input of every layer (`xs[0]`: the net's input, set by the caller).
    pub xs: Vec<Vec<T>>,
    y: Vec<f32>,
    dh: Vec<f32>,
    dh_next: Vec<f32>,
    dz: Vec<T>,
    db: Vec<f32>,
}

impl<T: Copy> RawTape<T> {
    /// The input buffer, sized `rows × width` (contents: whatever it held).
    pub fn input(&mut self, len: usize, zero: T) -> &mut Vec<T> {
        if self.xs.is_empty() {
            self.xs.push(Vec::new());
        }
        self.xs[0].resize(len, zero);
        &mut self.xs[0]
    }
}

impl Mlp {
    /// The raw description of this network in `set`.
    pub fn raw(&self, set: &ParamSet) -> RawNet {
        RawNet {
            members: 1,
            act: self.activation.nonlinearity(),
            layers: self
                .layers
                .iter()
                .map(|l| {
                    let (o, i) = {
                        let shape = set.shape(l.weight);
                        (shape[0] as usize, shape[1] as usize)
                    };
                    RawLayer {
                        weight: set.range(l.weight).start,
                        bias: set.range(l.bias).start,
                        input: i,
                        output: o,
                    }
                })
                .collect(),
        }
    }
}

impl EnsembleMlp {
    /// The raw description of this ensemble in `set`.
    pub fn raw(&self, set: &ParamSet) -> RawNet {
        RawNet {
            members: self.members as usize,
            act: self.activation.nonlinearity(),
            layers: self
                .layers
                .iter()
                .map(|l| RawLayer {
                    weight: set.range(l.weight).start,
                    bias: set.range(l.bias).start,
                    input: l.input as usize,
                    output: l.output as usize,
                })
                .collect(),
        }
    }
}

impl RawNet {
    /// Width of the output, all members: `K · out`.
    pub fn output_width(&self) -> usize {
        self.members * self.layers[self.layers.len() - 1].output
    }

    /// The forward pass over `rows` rows: the input in `tape.xs[0]` (`rows × in`), the
    /// output (`rows × K·out`, f32, member-major within a row) into `out`.
    pub fn forward<T: GemmElem + Act + Default>(
        &self,
        p: RawParams<'_, T>,
        rows: usize,
        tape: &mut RawTape<T>,
        out: &mut Vec<f32>,
    ) {
        let k = self.members;
        let last = self.layers.len() - 1;
        tape.xs.resize_with(self.layers.len(), Vec::new);
        for (i, l) in self.layers.iter().enumerate() {
            let width = k * l.output;
            tape.y.resize(rows * width, 0.0);
            let w = &p.weights[l.weight..l.weight + k * l.output * l.input];
            if i == 0 {
                // All members at once: [rows, in] · [K·out, in]ᵀ.
                T::gemm(
                    &p.blas,
                    rows,
                    width,
                    l.input,
                    Mat::new(&tape.xs[0], l.input),
                    Mat::new(w, l.input).t(),
                    0.0,
                    &mut tape.y,
                    width,
                );
            } else {
                for m in 0..k {
                    T::gemm(
                        &p.blas,
                        rows,
                        l.output,
                        l.input,
                        Mat::new(&tape.xs[i][m * l.input..], k * l.input),
                        Mat::new(&w[m * l.output * l.input..], l.input).t(),
                        0.0,
                        &mut tape.y[m * l.output..],
                        width,
                    );
                }
            }
            let b = &p.masters[l.bias..l.bias + width];
            if i < last {
                let (head, tail) = tape.xs.split_at_mut(i + 1);
                let _ = head;
                let next = &mut tail[0];
                next.resize(rows * width, T::default());
                T::bias_act(&tape.y, b, next, self.act);
            } else {
                out.resize(rows * width, 0.0);
                f32::bias_act(&tape.y, b, out, Nonlinearity::Identity);
            }
        }
    }

    /// The backward pass from `dout` (`rows × K·out`, f32): weight and bias gradients
    /// written at their offsets into `grad` when given; the input's gradient
    /// (`rows × in`, summed over members, f32) into `dx` when given.
    pub fn backward<T: GemmElem + Act + Default>(
        &self,
        p: RawParams<'_, T>,
        rows: usize,
        tape: &mut RawTape<T>,
        dout: &[f32],
        mut grad: Option<&mut [f32]>,
        mut dx: Option<&mut Vec<f32>>,
    ) {
        let k = self.members;
        let last = self.layers.len() - 1;
        tape.dh.clear();
        tape.dh
            .extend_from_slice(&dout[..rows * self.output_width()]);
        for i in (0..=last).rev() {
            let l = self.layers[i];
            let width = k * l.output;
            tape.dz.resize(rows * width, T::default());
            tape.db.resize(width, 0.0);
            let (h, f): (&[T], _) = if i == last {
                (&[], Nonlinearity::Identity)
            } else {
                (&tape.xs[i + 1], self.act)
            };
            match grad.as_deref_mut() {
                Some(g) => {
                    T::mask_colsum(&tape.dh, h, &mut tape.dz, &mut g[l.bias..l.bias + width], f)
                }
                None => T::mask_colsum(&tape.dh, h, &mut tape.dz, &mut tape.db, f),
            }
            let w = &p.weights[l.weight..l.weight + k * l.output * l.input];
            if let Some(g) = grad.as_deref_mut() {
                let gw = &mut g[l.weight..l.weight + k * l.output * l.input];
                if i == 0 {
                    // [K·out, rows] · [rows, in]
                    T::gemm(
                        &p.blas,
                        width,
                        l.input,
                        rows,
                        Mat::new(&tape.dz, width).t(),
                        Mat::new(&tape.xs[0], l.input),
                        0.0,
                        gw,
                        l.input,
                    );
                } else {
                    for m in 0..k {
                        T::gemm(
                            &p.blas,
                            l.output,
                            l.input,
                            rows,
                            Mat::new(&tape.dz[m * l.output..], width).t(),
                            Mat::new(&tape.xs[i][m * l.input..], k * l.input),
                            0.0,
                            &mut gw[m * l.output * l.input..],
                            l.input,
                        );
                    }
                }
            }
            if i == 0 {
                if let Some(dx) = dx.as_deref_mut() {
                    // Σ_m dz_m · W_m = [rows, K·out] · [K·out, in].
                    dx.resize(rows * l.input, 0.0);
                    T::gemm(
                        &p.blas,
                        rows,
                        l.input,
                        width,
                        Mat::new(&tape.dz, width),
                        Mat::new(w, l.input),
                        0.0,
                        dx,
                        l.input,
                    );
                }
            } else {
                tape.dh_next.resize(rows * k * l.input, 0.0);
                for m in 0..k {
                    T::gemm(
                        &p.blas,
                        rows,
                        l.input,
                        l.output,
                        Mat::new(&tape.dz[m * l.output..], width),
                        Mat::new(&w[m * l.output * l.input..], l.input),
                        0.0,
                        &mut tape.dh_next[m * l.input..],
                        k * l.input,
                    );
                }
                std::mem::swap(&mut tape.dh, &mut tape.dh_next);
            }
        }
    }
}
