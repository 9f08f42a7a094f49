//! bf16 products on AVX-512 BF16 (`vdpbf16ps`), for the CPUs that have it without AMX.
//!
//! MKL's `cblas_gemm_bf16bf16f32` takes AMX on an Intel Xeon (2.5–3× its f32 product
//! there), but on an AMD EPYC with AVX-512 BF16 it is no faster than MKL's `sgemm` and
//! does not gain from a second thread (docs/benchmarks.md, issue 34): its AMD path does
//! not use the bf16 dot-product instruction. This is that product, written for the
//! shapes the learner multiplies (rows × 256 · 256 × 256, inputs of a few dozen):
//! `c[m×n] = a[m×k] · b[k×n] + beta · c`, bf16 operands, f32 accumulation and output.
//!
//! How: `k` is taken in pairs (`vdpbf16ps` multiplies two bf16 pairs per f32 lane and adds
//! both products to the lane). `b` is packed once per block of [`KC`] pairs into panels of
//! [`NR`] = 32 columns, each pair of rows interleaved (`[pair][column][2]`: one 64-byte
//! load per 16 columns); `a` is read in place when it is row-major with whole pairs (one
//! 32-bit broadcast per row and pair), else packed as `[pair][row]` pairs. A micro-kernel
//! keeps an [`MR`] × 32 block of `c` in 24 registers over the whole block of `k`.
//!
//! Every element of `c` is summed in the same order (pairs in order, blocks of [`KC`]
//! pairs in order) whatever `m` is: splitting the rows over threads does not change a bit.
//! `vdpbf16ps` treats subnormal inputs and results as zero (MKL's product does not), so
//! values below 1.2e-38 are where the two differ beyond the order of the sums.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;
use std::cell::RefCell;

use crate::blas::Mat;
use crate::kernels::Bf16;

/// Rows of `c` a micro-kernel call computes.
const MR: usize = 12;
/// Columns of `c` a micro-kernel call computes (two 16-lane registers).
const NR: usize = 32;
/// Pairs of `k` per packed block of `b` (`KC` · 32 · 4 bytes = 32 KiB per panel).
const KC: usize = 256;

/// True when this CPU runs [`gemm`]: AVX-512 F, BW and BF16.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

thread_local! {
    /// Packing buffers of this thread (`a`, `b`), kept between calls.
    static SCRATCH: RefCell<(Vec<u16>, Vec<u16>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// `c[m×n] (ldc) = a[m×k] · b[k×n] + beta · c`. The operands' bounds are the caller's
/// (`blas::check`); call only where [`available`] is true.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    m: usize,
    n: usize,
    k: usize,
    a: Mat<'_, Bf16>,
    b: Mat<'_, Bf16>,
    beta: f32,
    c: &mut [f32],
    ldc: usize,
) {
    assert!(
        available(),
        "invariant: dpbf16::gemm only where available()"
    );
    #[cfg(target_arch = "x86_64")]
    SCRATCH.with(|s| {
        let (pa, pb) = &mut *s.borrow_mut();
        // SAFETY: the CPU has the features (asserted above); the caller checked that the
        // operands span their matrices.
        unsafe { gemm_avx512(pa, pb, m, n, k, a, b, beta, c, ldc) }
    });
}

/// The bits of `op` as u16.
fn bits<'a>(op: &Mat<'a, Bf16>) -> &'a [u16] {
    // SAFETY: `Bf16` is a transparent u16.
    unsafe { std::slice::from_raw_parts(op.data.as_ptr() as *const u16, op.data.len()) }
}

/// `out[2j] = r0[j]`, `out[2j + 1] = r1[j]` (0 without `r1`) for `j < len`.
///
/// # Safety
/// AVX-512 F and BW; `r0`, `r1` readable for `len` elements, `out` writable for `2 len`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn interleave(r0: *const u16, r1: Option<*const u16>, len: usize, out: *mut u16) {
    #[rustfmt::skip]
    let lo = _mm512_set_epi16(
        47, 15, 46, 14, 45, 13, 44, 12, 43, 11, 42, 10, 41, 9, 40, 8,
        39, 7, 38, 6, 37, 5, 36, 4, 35, 3, 34, 2, 33, 1, 32, 0,
    );
    #[rustfmt::skip]
    let hi = _mm512_set_epi16(
        63, 31, 62, 30, 61, 29, 60, 28, 59, 27, 58, 26, 57, 25, 56, 24,
        55, 23, 54, 22, 53, 21, 52, 20, 51, 19, 50, 18, 49, 17, 48, 16,
    );
    let mut j = 0;
    // SAFETY (the whole body): reads stay below `len` elements of each row, writes below
    // `2 len` of `out`, as the caller guarantees.
    unsafe {
        while j + 32 <= len {
            let x = _mm512_loadu_si512(r0.add(j) as *const _);
            let y = match r1 {
                Some(r1) => _mm512_loadu_si512(r1.add(j) as *const _),
                None => _mm512_setzero_si512(),
            };
            _mm512_storeu_si512(
                out.add(2 * j) as *mut _,
                _mm512_permutex2var_epi16(x, lo, y),
            );
            _mm512_storeu_si512(
                out.add(2 * j + 32) as *mut _,
                _mm512_permutex2var_epi16(x, hi, y),
            );
            j += 32;
        }
        while j < len {
            *out.add(2 * j) = *r0.add(j);
            *out.add(2 * j + 1) = r1.map_or(0, |r| *r.add(j));
            j += 1;
        }
    }
}

/// `R` rows × up to 32 columns of `c` over `kp` pairs: `a`'s pair of row `r`, pair `p`
/// at byte `r · ars + p · aps`; `b` one packed panel (`[kp][32][2]`).
///
/// # Safety
/// AVX-512 F and BF16; `a` readable at every such offset (4 bytes), `b` for `64 kp`
/// elements, `c` writable for `R` rows `ldc` apart and `ncols ≤ 32` columns.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro<const R: usize>(
    kp: usize,
    a: *const u8,
    ars: usize,
    aps: usize,
    b: *const u16,
    c: *mut f32,
    ldc: usize,
    ncols: usize,
    beta: f32,
) {
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    // SAFETY (the whole body): every access is inside the ranges the caller guarantees;
    // the vectors are reinterpreted between same-sized register types.
    unsafe {
        for p in 0..kp {
            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(p * 64) as *const _));
            let b1: __m512bh =
                std::mem::transmute(_mm512_loadu_si512(b.add(p * 64 + 32) as *const _));
            let ap = a.add(p * aps);
            for (r, acc) in acc.iter_mut().enumerate() {
                let pair = (ap.add(r * ars) as *const i32).read_unaligned();
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
            }
        }
        let mask = |from: usize| -> __mmask16 {
            match ncols.saturating_sub(from) {
                0 => 0,
                w if w >= 16 => 0xffff,
                w => ((1u32 << w) - 1) as u16,
            }
        };
        let masks = [mask(0), mask(16)];
        let vbeta = _mm512_set1_ps(beta);
        for (r, acc) in acc.iter().enumerate() {
            let row = c.add(r * ldc);
            for h in 0..2 {
                if masks[h] == 0 {
                    continue;
                }
                let mut v = acc[h];
                if beta != 0.0 {
                    let old = _mm512_maskz_loadu_ps(masks[h], row.add(16 * h));
                    v = _mm512_fmadd_ps(vbeta, old, v);
                }
                _mm512_mask_storeu_ps(row.add(16 * h), masks[h], v);
            }
        }
    }
}

/// [`micro`] for `r ≤ MR` rows.
///
/// # Safety
/// As [`micro`].
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro_rows(
    r: usize,
    kp: usize,
    a: *const u8,
    ars: usize,
    aps: usize,
    b: *const u16,
    c: *mut f32,
    ldc: usize,
    ncols: usize,
    beta: f32,
) {
    macro_rules! rows {
        ($($n:literal)*) => {
            match r {
                // SAFETY: the caller's guarantees, passed on.
                $($n => unsafe { micro::<$n>(kp, a, ars, aps, b, c, ldc, ncols, beta) },)*
                _ => unreachable!("invariant: 1 ≤ r ≤ MR"),
            }
        };
    }
    rows!(1 2 3 4 5 6 7 8 9 10 11 12)
}

/// The product (see [`gemm`]).
///
/// # Safety
/// AVX-512 F, BW and BF16; the operands span their matrices.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_avx512(
    pa: &mut Vec<u16>,
    pb: &mut Vec<u16>,
    m: usize,
    n: usize,
    k: usize,
    a: Mat<'_, Bf16>,
    b: Mat<'_, Bf16>,
    beta: f32,
    c: &mut [f32],
    ldc: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    let (ad, bd) = (bits(&a), bits(&b));
    // a(r, l) and b(l, j) of the logical (untransposed) matrices.
    let a_at = |r: usize, l: usize| {
        if a.trans {
            ad[l * a.ld + r]
        } else {
            ad[r * a.ld + l]
        }
    };
    let pairs = k.div_ceil(2);
    let panels = n.div_ceil(NR);
    if pairs == 0 {
        // An empty sum: c = beta · c.
        for i in 0..m {
            for v in &mut c[i * ldc..i * ldc + n] {
                *v = if beta == 0.0 { 0.0 } else { beta * *v };
            }
        }
        return;
    }
    let mut p0 = 0;
    while p0 < pairs {
        let kp = KC.min(pairs - p0);
        let k0 = 2 * p0;
        // The last pair of an odd k has one element; its partner is 0.
        let half_last = k % 2 == 1 && p0 + kp == pairs;
        pb.clear();
        pb.resize(panels * kp * NR * 2, 0);
        for panel in 0..panels {
            let j0 = panel * NR;
            let w = NR.min(n - j0);
            let dst = &mut pb[panel * kp * NR * 2..(panel + 1) * kp * NR * 2];
            if !b.trans {
                // b's rows are rows of k: interleave rows l and l + 1 over the panel.
                for p in 0..kp {
                    let l = k0 + 2 * p;
                    let r0 = bd[l * b.ld + j0..][..w].as_ptr();
                    let r1 = (l + 1 < k).then(|| bd[(l + 1) * b.ld + j0..][..w].as_ptr());
                    // SAFETY: both rows have `w` elements (sliced above), the panel row
                    // 64 ≥ 2w; the CPU has the features (this function's contract).
                    unsafe { interleave(r0, r1, w, dst[p * NR * 2..].as_mut_ptr()) };
                }
            } else {
                // b stored n × k: a pair is one 32-bit word, gathered 16 columns at once
                // (with 32-bit indices: every element's index must fit one).
                assert!(
                    (n - 1) * b.ld + k <= i32::MAX as usize,
                    "invariant: b indexable by i32"
                );
                let whole = if half_last { kp - 1 } else { kp };
                for c0 in (0..w).step_by(16) {
                    let cols = (w - c0).min(16);
                    let mask: __mmask16 = if cols == 16 {
                        0xffff
                    } else {
                        ((1u32 << cols) - 1) as u16
                    };
                    let last_start = (j0 + c0 + cols - 1) * b.ld + k0 + 2 * whole;
                    // Every gathered word lies inside the data (checked once per strip).
                    assert!(
                        whole == 0 || last_start <= bd.len(),
                        "invariant: gathered pairs lie inside b"
                    );
                    let lane =
                        _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
                    let first = _mm512_add_epi32(lane, _mm512_set1_epi32((j0 + c0) as i32));
                    let rows = _mm512_mullo_epi32(first, _mm512_set1_epi32(b.ld as i32));
                    let rows = _mm512_maskz_mov_epi32(mask, rows);
                    for p in 0..whole {
                        let idx = _mm512_add_epi32(rows, _mm512_set1_epi32((k0 + 2 * p) as i32));
                        // SAFETY: the masked lanes read the words (column j, pair p) of
                        // b, inside its data (asserted above); scale 2 = u16 indices.
                        let v = unsafe {
                            _mm512_mask_i32gather_epi32::<2>(
                                _mm512_setzero_si512(),
                                mask,
                                idx,
                                bd.as_ptr() as *const _,
                            )
                        };
                        // SAFETY: 16 words = 32 elements of the panel row from 2 c0.
                        unsafe {
                            _mm512_storeu_si512(
                                dst[p * NR * 2 + 2 * c0..][..32].as_mut_ptr() as *mut _,
                                v,
                            )
                        };
                    }
                }
                if half_last {
                    let p = kp - 1;
                    for j in 0..w {
                        dst[p * NR * 2 + 2 * j] = bd[(j0 + j) * b.ld + k0 + 2 * p];
                    }
                }
            }
        }
        // a in place when row-major with whole pairs, else packed as [pair][row].
        let (base, ars, aps) = if !a.trans && k.is_multiple_of(2) {
            (ad[k0..].as_ptr() as *const u8, a.ld * 2, 4)
        } else {
            let mp = m.div_ceil(MR) * MR;
            pa.clear();
            pa.resize(kp * mp * 2, 0);
            if a.trans {
                // a stored k × m: interleave its rows l and l + 1 over the rows of c.
                for p in 0..kp {
                    let l = k0 + 2 * p;
                    let r0 = ad[l * a.ld..][..m].as_ptr();
                    let r1 = (l + 1 < k).then(|| ad[(l + 1) * a.ld..][..m].as_ptr());
                    // SAFETY: as for b above; the packed row has 2 mp ≥ 2m elements.
                    unsafe { interleave(r0, r1, m, pa[p * mp * 2..].as_mut_ptr()) };
                }
            } else {
                for r in 0..m {
                    for p in 0..kp {
                        let l = k0 + 2 * p;
                        pa[(p * mp + r) * 2] = a_at(r, l);
                        pa[(p * mp + r) * 2 + 1] = if l + 1 < k { a_at(r, l + 1) } else { 0 };
                    }
                }
            }
            (pa.as_ptr() as *const u8, 4, mp * 4)
        };
        let beta_here = if p0 == 0 { beta } else { 1.0 };
        for i0 in (0..m).step_by(MR) {
            let r = MR.min(m - i0);
            for panel in 0..panels {
                let j0 = panel * NR;
                let ncols = NR.min(n - j0);
                // The block of c this call writes: rows i0..i0 + r, columns j0..j0 + ncols.
                let c_block = &mut c[i0 * ldc + j0..(i0 + r - 1) * ldc + j0 + ncols];
                // SAFETY: a's pairs of rows i0.. lie in its data (in place: the caller's
                // bounds; packed: mp ≥ i0 + r rows); the panel has 64 kp elements; the
                // block of c is sliced above.
                unsafe {
                    micro_rows(
                        r,
                        kp,
                        base.add(i0 * ars),
                        ars,
                        aps,
                        pb[panel * kp * NR * 2..].as_ptr(),
                        c_block.as_mut_ptr(),
                        ldc,
                        ncols,
                        beta_here,
                    )
                };
            }
        }
        p0 += kp;
    }
}
