//! Matrix products straight from the BLAS inside libtorch (Intel MKL in the x86-64
//! torch wheels): `sgemm` for f32 and `cblas_gemm_bf16bf16f32` (bf16 inputs, f32
//! accumulation and output; AMX where the CPU has it) for bf16. Going through libtorch
//! costs 20–40 µs of dispatch and oneDNN set-up per product, as much as a 256×256×256
//! bf16 product itself; a direct call costs about a microsecond.
//!
//! The symbols are looked up at run time ([`Blas::get`]); a libtorch without them (a
//! build without MKL) simply has no fast CPU path and the agent trains through
//! autograd instead. All matrices are row-major.
//!
//! bf16 products take MKL's where the CPU has AMX, and delayrl's own
//! ([`crate::dpbf16`], `vdpbf16ps`) where it has AVX-512 BF16 without AMX: MKL's bf16
//! product on such a CPU (an AMD EPYC) is no faster than its f32 one ([`Bf16Product`]).

use std::sync::OnceLock;

type SgemmFn = unsafe extern "C" fn(
    *const u8,
    *const u8,
    *const i32,
    *const i32,
    *const i32,
    *const f32,
    *const f32,
    *const i32,
    *const f32,
    *const i32,
    *const f32,
    *mut f32,
    *const i32,
);
type GemmBf16Fn = unsafe extern "C" fn(
    i32,
    i32,
    i32,
    i32,
    i32,
    i32,
    f32,
    *const u16,
    i32,
    *const u16,
    i32,
    f32,
    *mut f32,
    i32,
);

const ROW_MAJOR: i32 = 101;
const NO_TRANS: i32 = 111;
const TRANS: i32 = 112;

type SetThreadsFn = unsafe extern "C" fn(i32) -> i32;

/// The two products, resolved once.
#[derive(Debug, Clone, Copy)]
pub struct Blas {
    sgemm: SgemmFn,
    gemm_bf16: GemmBf16Fn,
    set_local_threads: Option<SetThreadsFn>,
    /// Whose bf16 product runs.
    pub bf16: Bf16Product,
}

/// Which code computes the bf16 products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16Product {
    /// MKL's `cblas_gemm_bf16bf16f32` (AMX on an Intel Xeon).
    Mkl,
    /// delayrl's AVX-512 BF16 product ([`crate::dpbf16`]).
    Dpbf16,
}

impl Bf16Product {
    /// The product for this CPU: [`Bf16Product::Dpbf16`] where it has AVX-512 BF16 but
    /// no AMX, else MKL's. `DELAYRL_BF16_PRODUCT=mkl` (or `dpbf16`) overrides it, for
    /// benchmarks that set the two side by side; `dpbf16` without the CPU feature is MKL.
    pub fn for_this_cpu() -> Self {
        let own = crate::dpbf16::available();
        match std::env::var("DELAYRL_BF16_PRODUCT").as_deref() {
            Ok("mkl") => Bf16Product::Mkl,
            Ok("dpbf16") if own => Bf16Product::Dpbf16,
            _ if own && !has_amx_bf16() => Bf16Product::Dpbf16,
            _ => Bf16Product::Mkl,
        }
    }
}

/// True when `/proc/cpuinfo` lists `amx_bf16`: MKL's bf16 product runs on AMX.
pub fn has_amx_bf16() -> bool {
    std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|info| {
        info.lines()
            .find(|l| l.starts_with("flags"))
            .is_some_and(|l| l.split_whitespace().any(|f| f == "amx_bf16"))
    })
}

fn lookup(name: &std::ffi::CStr) -> Option<*mut libc::c_void> {
    // SAFETY: dlsym with RTLD_DEFAULT searches the loaded objects for a symbol name.
    let p = unsafe { libc::dlsym(libc::RTLD_DEFAULT, name.as_ptr()) };
    (!p.is_null()).then_some(p)
}

impl Blas {
    /// The products, when the loaded libtorch exports them.
    pub fn get() -> Option<Blas> {
        static BLAS: OnceLock<Option<Blas>> = OnceLock::new();
        *BLAS.get_or_init(|| {
            // Make sure libtorch_cpu is loaded (it is linked, but be explicit).
            let _ = tch::Tensor::zeros([1], (tch::Kind::Float, tch::Device::Cpu));
            let s = lookup(c"sgemm_")?;
            let b = lookup(c"cblas_gemm_bf16bf16f32")?;
            // The C entry (by value); the lower-case names are the Fortran one (by pointer).
            let t = lookup(c"MKL_Set_Num_Threads_Local");
            // SAFETY: MKL's documented signatures (LP64 integers), as declared above.
            Some(unsafe {
                Blas {
                    sgemm: std::mem::transmute::<*mut libc::c_void, SgemmFn>(s),
                    gemm_bf16: std::mem::transmute::<*mut libc::c_void, GemmBf16Fn>(b),
                    set_local_threads: t
                        .map(|t| std::mem::transmute::<*mut libc::c_void, SetThreadsFn>(t)),
                    bf16: Bf16Product::for_this_cpu(),
                }
            })
        })
    }
}

impl Blas {
    /// Makes MKL's products called from this thread run on this thread alone. MKL's
    /// thread count is per calling thread (`mkl_set_num_threads_local`, what libtorch's
    /// `set_num_threads` sets on its own thread): a thread of the learner's pool would
    /// otherwise start an OpenMP team for every product, one thread per core, on cores
    /// the other pool threads are busy on.
    pub fn one_thread_here(&self) {
        if let Some(set) = self.set_local_threads {
            // SAFETY: MKL's `int mkl_set_num_threads_local(int)`; it changes only the
            // calling thread's setting.
            unsafe {
                set(1);
            }
        }
    }
}

/// A row-major matrix operand: the slice starts at its first element; `ld` is the
/// distance between rows; `trans` reads it transposed.
#[derive(Debug, Clone, Copy)]
pub struct Mat<'a, T> {
    /// The elements, from the first.
    pub data: &'a [T],
    /// Elements between the starts of two rows.
    pub ld: usize,
    /// Read transposed.
    pub trans: bool,
}

impl<'a, T> Mat<'a, T> {
    /// `data` as rows `ld` elements apart.
    pub fn new(data: &'a [T], ld: usize) -> Self {
        Self {
            data,
            ld,
            trans: false,
        }
    }

    /// The same operand, transposed.
    pub fn t(self) -> Self {
        Self {
            trans: !self.trans,
            ..self
        }
    }

    /// Elements the operand spans as an `rows × cols` matrix (after `trans`).
    fn span(&self, rows: usize, cols: usize) -> usize {
        let (r, c) = if self.trans {
            (cols, rows)
        } else {
            (rows, cols)
        };
        if r == 0 { 0 } else { (r - 1) * self.ld + c }
    }
}

/// An element type the products take: `f32` or bf16 bits.
pub trait GemmElem: crate::kernels::Elem {
    /// `c[m×n] (ldc) = a[m×k] · b[k×n] + beta · c`.
    #[allow(clippy::too_many_arguments)]
    fn gemm(
        blas: &Blas,
        m: usize,
        n: usize,
        k: usize,
        a: Mat<'_, Self>,
        b: Mat<'_, Self>,
        beta: f32,
        c: &mut [f32],
        ldc: usize,
    );
}

fn check<T>(m: usize, n: usize, k: usize, a: &Mat<'_, T>, b: &Mat<'_, T>, c: &[f32], ldc: usize) {
    assert!(
        a.data.len() >= a.span(m, k)
            && b.data.len() >= b.span(k, n)
            && c.len() >= if m == 0 { 0 } else { (m - 1) * ldc + n }
            && a.ld >= if a.trans { m } else { k }
            && b.ld >= if b.trans { k } else { n }
            && ldc >= n
            && m.max(n).max(k).max(a.ld).max(b.ld).max(ldc) < i32::MAX as usize,
        "invariant: gemm operands fit ({m}×{k} · {k}×{n})"
    );
}

impl GemmElem for f32 {
    fn gemm(
        blas: &Blas,
        m: usize,
        n: usize,
        k: usize,
        a: Mat<'_, f32>,
        b: Mat<'_, f32>,
        beta: f32,
        c: &mut [f32],
        ldc: usize,
    ) {
        check(m, n, k, &a, &b, c, ldc);
        if m == 0 || n == 0 {
            return;
        }
        // Row-major C = A·B is column-major Cᵀ = Bᵀ·Aᵀ: swap the operands.
        let (ta, tb) = (
            if b.trans { b"T" } else { b"N" },
            if a.trans { b"T" } else { b"N" },
        );
        let (mi, ni, ki) = (n as i32, m as i32, k as i32);
        let (lda, ldb, ldc) = (b.ld as i32, a.ld as i32, ldc as i32);
        let alpha = 1.0f32;
        // SAFETY: bounds checked above; MKL reads a and b and writes c within them.
        unsafe {
            (blas.sgemm)(
                ta.as_ptr(),
                tb.as_ptr(),
                &mi,
                &ni,
                &ki,
                &alpha,
                b.data.as_ptr(),
                &lda,
                a.data.as_ptr(),
                &ldb,
                &beta,
                c.as_mut_ptr(),
                &ldc,
            );
        }
    }
}

impl GemmElem for crate::kernels::Bf16 {
    fn gemm(
        blas: &Blas,
        m: usize,
        n: usize,
        k: usize,
        a: Mat<'_, Self>,
        b: Mat<'_, Self>,
        beta: f32,
        c: &mut [f32],
        ldc: usize,
    ) {
        check(m, n, k, &a, &b, c, ldc);
        if m == 0 || n == 0 {
            return;
        }
        if blas.bf16 == Bf16Product::Dpbf16 {
            return crate::dpbf16::gemm(m, n, k, a, b, beta, c, ldc);
        }
        let t = |x: bool| if x { TRANS } else { NO_TRANS };
        // SAFETY: bounds checked above; `Bf16` is a transparent u16 (MKL_BF16).
        unsafe {
            (blas.gemm_bf16)(
                ROW_MAJOR,
                t(a.trans),
                t(b.trans),
                m as i32,
                n as i32,
                k as i32,
                1.0,
                a.data.as_ptr() as *const u16,
                a.ld as i32,
                b.data.as_ptr() as *const u16,
                b.ld as i32,
                beta,
                c.as_mut_ptr(),
                ldc as i32,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::{Bf16, Elem};

    /// `a · b + beta · 0.5` by MKL against a naive loop over the same (rounded)
    /// values; `a`, `b` are stored with one column of padding to exercise `ld`.
    #[allow(clippy::too_many_arguments)]
    fn check_against_naive<T: GemmElem>(
        blas: &Blas,
        m: usize,
        n: usize,
        k: usize,
        ta: bool,
        tb: bool,
        a: &[T],
        b: &[T],
        beta: f32,
        tol: f32,
    ) {
        let (ac, bc) = (if ta { m } else { k }, if tb { k } else { n });
        let at = |i: usize, l: usize| {
            if ta {
                a[l * (ac + 1) + i].get()
            } else {
                a[i * (ac + 1) + l].get()
            }
        };
        let bt = |l: usize, j: usize| {
            if tb {
                b[j * (bc + 1) + l].get()
            } else {
                b[l * (bc + 1) + j].get()
            }
        };
        // c with two spare columns per row (ldc > n) that must stay untouched; under
        // beta 0, c's old values (NaN) must not be read.
        let ldc = n + 2;
        let old = if beta == 0.0 { f32::NAN } else { 0.5 };
        let mut c = vec![old; m * ldc];
        for i in 0..m {
            c[i * ldc + n..(i + 1) * ldc].fill(7.0);
        }
        T::gemm(
            blas,
            m,
            n,
            k,
            Mat {
                data: a,
                ld: ac + 1,
                trans: ta,
            },
            Mat {
                data: b,
                ld: bc + 1,
                trans: tb,
            },
            beta,
            &mut c,
            ldc,
        );
        for i in 0..m {
            for j in 0..n {
                let dot: f64 = (0..k).map(|l| at(i, l) as f64 * bt(l, j) as f64).sum();
                let want = if beta == 0.0 {
                    dot as f32
                } else {
                    dot as f32 + beta * old
                };
                let got = c[i * ldc + j];
                assert!(
                    (got - want).abs() < tol,
                    "{m}×{n}×{k} {ta} {tb} beta {beta}: [{i}, {j}] {got} vs {want}"
                );
            }
            assert!(
                c[i * ldc + n..(i + 1) * ldc].iter().all(|v| *v == 7.0),
                "row {i}'s gap"
            );
        }
    }

    #[test]
    fn products_match_a_naive_loop_in_every_transposition() {
        let Some(blas) = Blas::get() else {
            panic!("this libtorch exports no MKL gemm: the CPU fast path is off (see blas.rs)");
        };
        let mkl = Blas {
            bf16: Bf16Product::Mkl,
            ..blas
        };
        let (m, n, k) = (7usize, 5usize, 3usize);
        let val = |i: usize| ((i as f32) * 0.37).sin();
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            let (ar, ac) = if ta { (k, m) } else { (m, k) };
            let (br, bc) = if tb { (n, k) } else { (k, n) };
            let a: Vec<f32> = (0..ar * (ac + 1)).map(val).collect();
            let b: Vec<f32> = (0..br * (bc + 1)).map(|i| val(i + 100)).collect();
            check_against_naive(&blas, m, n, k, ta, tb, &a, &b, 0.0, 1e-5);
            // bf16 inputs (rounded), f32 accumulation: MKL's and (where the CPU has it)
            // delayrl's own.
            let a16: Vec<Bf16> = a.iter().map(|v| Bf16::put(*v)).collect();
            let b16: Vec<Bf16> = b.iter().map(|v| Bf16::put(*v)).collect();
            check_against_naive(&mkl, m, n, k, ta, tb, &a16, &b16, 1.0, 1e-5);
            check_against_naive(&blas, m, n, k, ta, tb, &a16, &b16, 1.0, 1e-5);
        }
    }

    /// delayrl's AVX-512 BF16 product on the shapes it must get right: a row count
    /// that is no multiple of the micro-kernel's 12, columns that are no multiple of 32,
    /// odd inner sizes (a pair with one element), in-place and packed `a`, gathered and
    /// interleaved `b`, more than one block of 256 pairs, beta 0 and 1.
    #[test]
    fn the_avx512_bf16_product_matches_a_naive_loop() {
        if !crate::dpbf16::available() {
            // Nothing to run on this CPU: the product is never chosen here (see
            // `Bf16Product::for_this_cpu`), which the next assertion checks.
            assert_ne!(Bf16Product::for_this_cpu(), Bf16Product::Dpbf16);
            return;
        }
        let Some(blas) = Blas::get() else {
            panic!("this libtorch exports no MKL gemm: the CPU fast path is off (see blas.rs)");
        };
        let own = Blas {
            bf16: Bf16Product::Dpbf16,
            ..blas
        };
        let val = |i: usize| ((i as f32) * 0.37).sin();
        // n = 50: a last panel of 18 columns (both halves masked); k = 1023 and 1025:
        // several blocks of 256 pairs ending on a half pair; k = 0: an empty sum.
        for (m, n, k) in [
            (1, 1, 1),
            (13, 33, 41),
            (12, 32, 2),
            (25, 70, 600),
            (40, 64, 256),
            (7, 50, 1023),
            (3, 300, 1025),
            (5, 9, 0),
        ] {
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let (ar, ac) = if ta { (k, m) } else { (m, k) };
                let (br, bc) = if tb { (n, k) } else { (k, n) };
                let a: Vec<Bf16> = (0..ar * (ac + 1)).map(|i| Bf16::put(val(i))).collect();
                let b: Vec<Bf16> = (0..br * (bc + 1))
                    .map(|i| Bf16::put(val(i + 100)))
                    .collect();
                // Exactly the operands' spans: the last row without its padding column.
                let (a, b) = (
                    &a[..a.len().saturating_sub(1)],
                    &b[..b.len().saturating_sub(1)],
                );
                for beta in [0.0, 1.0, 0.5] {
                    let tol = 2e-6 * k.max(1) as f32;
                    check_against_naive(&own, m, n, k, ta, tb, a, b, beta, tol);
                }
            }
        }
    }
}
