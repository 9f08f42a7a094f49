//! Fused CPU loops: over flat parameter buffers, Adam (with the bf16 refresh in the same
//! pass), the soft update and the f32 → bf16 copy (`cast_bf16`); over activations, bias + ReLU (with
//! the cast to the next layer's kind) and ReLU's backward mask + the bias gradient's
//! column sum. libtorch would run each of these as two to six separate passes over
//! memory (and its bf16 elementwise kernels convert through f32 one op at a time); one
//! pass is several times faster here.
//!
//! Each loop is compiled three times (AVX-512, AVX2, baseline) and picked at run time.
//! No float contraction happens in any of them (Rust never fuses `a * b + c`), so the
//! three give identical bits. bf16 rounding is round-to-nearest-even, as libtorch's.

/// Adam's scalars for one step (see [`super::Adam`]).
#[derive(Debug, Clone, Copy)]
pub struct AdamStep {
    /// `1 − β₁`, computed in f64 (as PyTorch passes it).
    pub one_minus_beta1: f32,
    /// `β₂`.
    pub beta2: f32,
    /// `1 − β₂`, computed in f64.
    pub one_minus_beta2: f32,
    /// `ε`.
    pub eps: f32,
    /// `lr / (1 − β₁ᵗ)`.
    pub step_size: f32,
    /// `√(1 − β₂ᵗ)`.
    pub bc2_sqrt: f32,
}

/// `f32` → `bf16` bits, round to nearest even (NaN stays a quiet NaN).
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    // Branch-free, so loops over it vectorise.
    let rounded = (b.wrapping_add(0x7FFF + ((b >> 16) & 1)) >> 16) as u16;
    let quiet_nan = ((b >> 16) | 0x0040) as u16;
    if x.is_nan() { quiet_nan } else { rounded }
}

/// `bf16` bits → `f32` (exact).
#[inline(always)]
pub fn bf16_value(h: u16) -> f32 {
    f32::from_bits(u32::from(h) << 16)
}

#[inline(always)]
fn adam_one(k: &AdamStep, p: &mut f32, g: f32, m: &mut f32, v: &mut f32) {
    // PyTorch: exp_avg.lerp_(grad, 1 − β₁) (weight < 0.5: m + w (g − m)),
    // exp_avg_sq.mul_(β₂).addcmul_(grad, grad, 1 − β₂),
    // denom = exp_avg_sq.sqrt() / √bc2 + eps, param.addcdiv_(exp_avg, denom, −step_size).
    let mm = *m + k.one_minus_beta1 * (g - *m);
    let vv = *v * k.beta2 + k.one_minus_beta2 * (g * g);
    let denom = vv.sqrt() / k.bc2_sqrt + k.eps;
    *p -= k.step_size * (mm / denom);
    *m = mm;
    *v = vv;
}

#[inline(always)]
fn adam_body<G: Elem>(
    k: &AdamStep,
    p: &mut [f32],
    g: &[G],
    m: &mut [f32],
    v: &mut [f32],
    low: Option<&mut [Bf16]>,
) {
    let n = p.len();
    let (g, m, v) = (&g[..n], &mut m[..n], &mut v[..n]);
    match low {
        Some(low) => {
            let low = &mut low[..n];
            for i in 0..n {
                adam_one(k, &mut p[i], g[i].get(), &mut m[i], &mut v[i]);
                low[i] = Bf16::put(p[i]);
            }
        }
        None => {
            for i in 0..n {
                adam_one(k, &mut p[i], g[i].get(), &mut m[i], &mut v[i]);
            }
        }
    }
}

#[inline(always)]
fn lerp_body(t: &mut [f32], s: &[f32], w: f32) {
    let s = &s[..t.len()];
    // PyTorch's lerp: weight < 0.5 ? self + w (end − self) : end − (end − self)(1 − w).
    if w < 0.5 {
        for (t, s) in t.iter_mut().zip(s) {
            *t += w * (*s - *t);
        }
    } else {
        for (t, s) in t.iter_mut().zip(s) {
            *t = *s - (*s - *t) * (1.0 - w);
        }
    }
}

/// One function compiled for AVX-512, AVX2 and the baseline, dispatched at run time.
macro_rules! multiversion {
    ($name:ident ( $($arg:ident : $ty:ty),* ) => $body:expr) => {
        #[doc = concat!("`", stringify!($body), "`, on the widest vector unit this CPU has.")]
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                fn mid($($arg: $ty),*) {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the feature (checked just above).
                    return unsafe { wide($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: as above.
                    return unsafe { mid($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

multiversion!(adam_f32(k: &AdamStep, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], low: Option<&mut [Bf16]>) => adam_body::<f32>);
multiversion!(adam_bf16(k: &AdamStep, p: &mut [f32], g: &[Bf16], m: &mut [f32], v: &mut [f32], low: Option<&mut [Bf16]>) => adam_body::<Bf16>);
multiversion!(lerp(t: &mut [f32], s: &[f32], w: f32) => lerp_body);

/// An element type of the activation kernels: `f32`, or bf16 bits.
pub trait Elem: Copy {
    /// The libtorch kind of the same bits.
    const KIND: tch::Kind;
    /// The value as f32.
    fn get(self) -> f32;
    /// `v` in this kind (see [`bf16_bits`] for the rounding).
    fn put(v: f32) -> Self;
}

impl Elem for f32 {
    const KIND: tch::Kind = tch::Kind::Float;
    #[inline(always)]
    fn get(self) -> f32 {
        self
    }
    #[inline(always)]
    fn put(v: f32) -> Self {
        v
    }
}

/// bf16 bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[repr(transparent)]
pub struct Bf16(pub u16);

impl Elem for Bf16 {
    const KIND: tch::Kind = tch::Kind::BFloat16;
    #[inline(always)]
    fn get(self) -> f32 {
        bf16_value(self.0)
    }
    #[inline(always)]
    fn put(v: f32) -> Self {
        Bf16(bf16_bits(v))
    }
}

/// `tanh(x)` as a rational function (odd degree-13 numerator over even degree-6
/// denominator, a minimax fit on `[-7.9, 7.9]`, beyond which `tanh` is ±1 in f32; the
/// form Eigen uses), exactly ±1 beyond 9: within a few ulps of the libm value, and
/// branch-free so loops over
/// it vectorise (libm's `tanhf` is a call per element).
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    let c = x.clamp(-CLAMP, CLAMP);
    let x2 = c * c;
    let mut p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    p = x2 * p + -8.604_672e-11;
    p = x2 * p + 5.122_297e-8;
    p = x2 * p + 1.485_722_4e-5;
    p = x2 * p + 6.372_619e-4;
    p = x2 * p + 4.893_524_6e-3;
    p *= c;
    let mut q = x2 * 1.198_258_4e-6 + 1.185_347_1e-4;
    q = x2 * q + 2.268_434_6e-3;
    q = x2 * q + 4.893_525e-3;
    // Tiny inputs: tanh(x) = x to f32 precision (and the ratio would lose its bits);
    // beyond 9, tanh(x) rounds to ±1 in f32 (the clamped ratio is 1 ulp below).
    let r = if x.abs() < 4e-4 { x } else { p / q };
    if x.abs() >= 9.0 {
        1.0f32.copysign(x)
    } else {
        r
    }
}

/// What sits after a layer's product and bias.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Nonlinearity {
    /// Nothing (output layers).
    Identity,
    /// `max(x, 0)`.
    Relu,
    /// `tanh(x)`.
    Tanh,
}

/// `out[r, c] = f(y[r, c] + bias[c])` over rows of `bias.len()` columns; the result in
/// the next layer's input kind.
#[inline(always)]
fn bias_act_body<O: Elem>(y: &[f32], bias: &[f32], out: &mut [O], f: Nonlinearity) {
    let cols = bias.len();
    let rows = y.len() / cols;
    for r in 0..rows {
        let yr = &y[r * cols..(r + 1) * cols];
        let or = &mut out[r * cols..(r + 1) * cols];
        match f {
            Nonlinearity::Identity => {
                for c in 0..cols {
                    or[c] = O::put(yr[c] + bias[c]);
                }
            }
            Nonlinearity::Relu => {
                for c in 0..cols {
                    or[c] = O::put((yr[c] + bias[c]).max(0.0));
                }
            }
            Nonlinearity::Tanh => {
                for c in 0..cols {
                    or[c] = O::put(tanh_f32(yr[c] + bias[c]));
                }
            }
        }
    }
}

/// The nonlinearity's backward and the bias gradient: `dz[r, c] = dh[r, c] · f′`, with
/// `f′` from the layer's output `h` (`[h > 0]` for ReLU, `1 − h²` for tanh; `h` unused
/// and may be empty for the identity), and `db[c] = Σ_r dz[r, c]` (summed in f32,
/// overwritten).
#[inline(always)]
fn mask_colsum_body<T: Elem>(dh: &[f32], h: &[T], dz: &mut [T], db: &mut [f32], f: Nonlinearity) {
    let cols = db.len();
    let rows = dh.len() / cols;
    db.fill(0.0);
    for r in 0..rows {
        let gr = &dh[r * cols..(r + 1) * cols];
        let zr = &mut dz[r * cols..(r + 1) * cols];
        match f {
            Nonlinearity::Identity => {
                for c in 0..cols {
                    zr[c] = T::put(gr[c]);
                    db[c] += gr[c];
                }
            }
            Nonlinearity::Relu => {
                let hr = &h[r * cols..(r + 1) * cols];
                for c in 0..cols {
                    let v = if hr[c].get() > 0.0 { gr[c] } else { 0.0 };
                    zr[c] = T::put(v);
                    db[c] += v;
                }
            }
            Nonlinearity::Tanh => {
                let hr = &h[r * cols..(r + 1) * cols];
                for c in 0..cols {
                    let t = hr[c].get();
                    let v = gr[c] * (1.0 - t * t);
                    zr[c] = T::put(v);
                    db[c] += v;
                }
            }
        }
    }
}

#[inline(always)]
fn cast_body<O: Elem>(src: &[f32], dst: &mut [O]) {
    let n = src.len();
    let dst = &mut dst[..n];
    for i in 0..n {
        dst[i] = O::put(src[i]);
    }
}

multiversion!(bias_act_f32(y: &[f32], bias: &[f32], out: &mut [f32], f: Nonlinearity) => bias_act_body::<f32>);
multiversion!(bias_act_bf16(y: &[f32], bias: &[f32], out: &mut [Bf16], f: Nonlinearity) => bias_act_body::<Bf16>);
multiversion!(mask_colsum_f32(dh: &[f32], h: &[f32], dz: &mut [f32], db: &mut [f32], f: Nonlinearity) => mask_colsum_body::<f32>);
multiversion!(mask_colsum_bf16(dh: &[f32], h: &[Bf16], dz: &mut [Bf16], db: &mut [f32], f: Nonlinearity) => mask_colsum_body::<Bf16>);
multiversion!(cast_bf16(src: &[f32], dst: &mut [Bf16]) => cast_body::<Bf16>);

/// An element type the activation kernels write: `f32`, or bf16 bits.
pub trait Act: Elem {
    /// See [`bias_act_body`].
    fn bias_act(y: &[f32], bias: &[f32], out: &mut [Self], f: Nonlinearity);
    /// See [`mask_colsum_body`].
    fn mask_colsum(dh: &[f32], h: &[Self], dz: &mut [Self], db: &mut [f32], f: Nonlinearity);
    /// `dst = src` in this kind.
    fn cast(src: &[f32], dst: &mut [Self]);
}

impl Act for f32 {
    fn bias_act(y: &[f32], bias: &[f32], out: &mut [Self], f: Nonlinearity) {
        bias_act_f32(y, bias, out, f);
    }
    fn mask_colsum(dh: &[f32], h: &[Self], dz: &mut [Self], db: &mut [f32], f: Nonlinearity) {
        mask_colsum_f32(dh, h, dz, db, f);
    }
    fn cast(src: &[f32], dst: &mut [Self]) {
        dst[..src.len()].copy_from_slice(src);
    }
}

impl Act for Bf16 {
    fn bias_act(y: &[f32], bias: &[f32], out: &mut [Self], f: Nonlinearity) {
        bias_act_bf16(y, bias, out, f);
    }
    fn mask_colsum(dh: &[f32], h: &[Self], dz: &mut [Self], db: &mut [f32], f: Nonlinearity) {
        mask_colsum_bf16(dh, h, dz, db, f);
    }
    fn cast(src: &[f32], dst: &mut [Self]) {
        cast_bf16(src, dst);
    }
}

fn check(t: &tch::Tensor, kind: tch::Kind, n: usize) {
    assert!(
        t.device() == tch::Device::Cpu && t.kind() == kind && t.is_contiguous() && t.numel() >= n,
        "invariant: a contiguous CPU {kind:?} tensor of ≥ {n} elements (got {:?} {:?}, {} elements)",
        t.device(),
        t.kind(),
        t.numel()
    );
}

/// The first `n` elements of a contiguous CPU tensor of `T`'s kind.
///
/// # Safety
/// No other live reference may write to the tensor's memory while the slice lives.
pub unsafe fn slice_elem<T: Elem>(t: &tch::Tensor, n: usize) -> &[T] {
    check(t, T::KIND, n);
    // SAFETY: checked above; `T` is `f32` or a `repr(transparent)` u16 of bf16 bits.
    unsafe { std::slice::from_raw_parts(t.data_ptr() as *const T, n) }
}

/// As [`slice_elem`], writable.
///
/// # Safety
/// No other live reference may read or write the tensor's memory while the slice lives.
pub unsafe fn slice_elem_mut<T: Elem>(t: &mut tch::Tensor, n: usize) -> &mut [T] {
    check(t, T::KIND, n);
    // SAFETY: as above; exclusive by the caller's contract.
    unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut T, n) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rational_tanh_is_within_a_few_ulps_of_libm() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 5e-5;
            for x in [x, x * 100.0] {
                let (got, want) = (tanh_f32(x), x.tanh());
                let err = f64::from((got - want).abs()) / f64::from(want.abs().max(1e-30));
                worst = worst.max(err);
            }
        }
        assert!(worst < 5e-7, "relative error {worst:e}");
        assert_eq!(tanh_f32(100.0), 1.0);
        assert_eq!(tanh_f32(-100.0), -1.0);
    }

    #[test]
    fn bf16_rounding_matches_libtorch() {
        let values: Vec<f32> = (0..20_000)
            .map(|i| ((i as f32) * 0.618).sin() * 10f32.powi((i % 13) - 6))
            .chain([
                0.0,
                -0.0,
                f32::INFINITY,
                f32::NEG_INFINITY,
                1.0 + 1.0 / 256.0,
                1.0 + 3.0 / 256.0,
            ])
            .collect();
        let t = tch::Tensor::from_slice(&values).to_kind(tch::Kind::BFloat16);
        // SAFETY: a fresh contiguous CPU bf16 tensor.
        let theirs = unsafe { slice_elem::<Bf16>(&t, values.len()) }.to_vec();
        let mut ours = vec![Bf16::default(); values.len()];
        cast_bf16(&values, &mut ours);
        assert_eq!(ours, theirs);
        assert!(Bf16::put(f32::NAN).get().is_nan());
        for (v, h) in values.iter().zip(&ours) {
            if v.is_finite() {
                assert!((h.get() - v).abs() <= v.abs() / 256.0);
            }
        }
    }
}
