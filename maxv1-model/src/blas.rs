//! The large f32 products, and under autodiff their gradients', through a system BLAS's
//! `cblas_sgemm`, opened at run time.
//!
//! The `gemm` crate behind burn-flex reaches ~134 GFLOP/s on 2 AVX-512 cores where OpenBLAS's
//! SkylakeX sgemm reaches 212; on 2 AVX2 Zen cores the two are closer (`benches/sgemm.rs`: 127-165
//! against OpenBLAS 0.3.21's 163-172, depending on the shape). The prefill of a 3B model is about
//! two thirds matmul, its LoRA training step four fifths. The library is opened with `dlopen` when
//! the environment variable [`ENV`] names it (`MAXV1_BLAS=libopenblas.so.0`, or a path), so the
//! default build stays pure Rust, links nothing and needs no system package, and a build without
//! the library behaves exactly as before. The first device made
//! ([`crate::device::Backend::device`]) opens it, and an unloadable name is an error there, not a
//! silent fallback.
//!
//! Products on flex in f32 with at least [`MIN_FLOPS`] multiply-adds and more than one row go
//! this way: inference's (prefill, the vision tower, waypoint decoding) and, under autodiff,
//! training's, whose backward then computes both gradients of the product (`g W^T` for the
//! input, `x^T g` for the weight) through the library too (`ProductBackward`). A decode
//! step's single row stays with the row blocks of `layers::project`. The values differ from
//! flex's by float summation order.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::tensor::{DType, Tensor, TensorData};

use crate::device::flex_kernels;
use crate::error::{ModelError, Result};

/// The environment variable naming the shared library (a soname the loader finds, or a path).
pub const ENV: &str = "MAXV1_BLAS";

/// The smallest product (`M x K x N` multiply-adds) handed to the BLAS, ~60 us of work at these
/// rates; smaller ones stay on flex, where they need no bias copy and no call into another
/// library (a threshold chosen, not tuned).
pub const MIN_FLOPS: usize = 1 << 22;

/// `cblas_sgemm(order, trans_a, trans_b, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc)`.
type Sgemm =
    unsafe extern "C" fn(i32, i32, i32, i32, i32, i32, f32, *const f32, i32, *const f32, i32, f32, *mut f32, i32);

/// Rows of the output one call computes (see [`Blas::plain_product`]): each call packs the whole
/// weight again, ~1.6 % of the work of a 3B decoder MLP over 128 rows. Blocks of equal size in
/// an even number (a 625-row product as 6 x 105 rather than 4 x 128 + 113) measured slower on the
/// 3B's LoRA step (docs/benchmarks.md), so the last block is the short one.
const BLOCK_ROWS: usize = 128;

/// CBLAS's enumerations (`cblas.h`).
const ROW_MAJOR: i32 = 101;
const NO_TRANS: i32 = 111;
const TRANS: i32 = 112;

/// An opened BLAS: the library stays loaded for the process's life.
pub struct Blas {
    /// The name it was opened by (what [`ENV`] said).
    pub name: String,
    sgemm: Sgemm,
    calls: AtomicUsize,
    _library: libloading::Library,
}

static OPENED: OnceLock<Blas> = OnceLock::new();

/// Opens the library [`ENV`] names, once per process; `None` where the variable is unset or
/// empty. The error names the variable, the library and what the loader said.
pub fn from_env() -> Result<Option<&'static Blas>> {
    match std::env::var(ENV).unwrap_or_default() {
        name if name.is_empty() => Ok(opened()),
        name => open(&name).map(Some),
    }
}

/// Opens the BLAS `name` (a soname or a path) for the inference products of this process, once:
/// asking again for the same name returns it, for another name is an error.
pub fn open(name: &str) -> Result<&'static Blas> {
    let failed = |what: String| ModelError::Backend(format!("{ENV}={name}: {what}"));
    let blas = match OPENED.get() {
        Some(blas) => blas,
        // Two threads loading at once: the first stored wins, the other's copy is dropped.
        None => {
            let loaded = load(name).map_err(failed)?;
            tracing::info!("inference's f32 products of {MIN_FLOPS}+ multiply-adds go through {name}");
            OPENED.get_or_init(|| loaded)
        }
    };
    if blas.name != name {
        return Err(failed(format!("this process already uses {}", blas.name)));
    }
    Ok(blas)
}

/// The library opened by [`open`] or [`from_env`], if any.
pub fn opened() -> Option<&'static Blas> {
    OPENED.get()
}

fn load(name: &str) -> std::result::Result<Blas, String> {
    // SAFETY: opening a shared library runs its initialisers; a BLAS's only set up its threads.
    let library = unsafe { libloading::Library::new(name) }.map_err(|e| format!("cannot open it: {e}"))?;
    // SAFETY: `cblas_sgemm` has this signature in every CBLAS (`cblas.h`, 32-bit integers).
    let sgemm = unsafe { library.get::<Sgemm>(b"cblas_sgemm\0") }
        .map(|f| *f)
        .map_err(|e| format!("it has no cblas_sgemm: {e}"))?;
    // One thread inside the library: the products are cut by rows over rayon's workers instead
    // (`Blas::product`), so two thread pools never spin against each other on the same cores
    // (measured: 14 % of a prefill in `sched_yield` and the scheduler with OpenBLAS's own threads).
    // SAFETY: `openblas_set_num_threads(int)` (`cblas.h` of OpenBLAS); other BLAS libraries lack it.
    if let Ok(set_threads) = unsafe { library.get::<unsafe extern "C" fn(i32)>(b"openblas_set_num_threads\0") } {
        unsafe { set_threads(1) };
    }
    Ok(Blas { name: name.to_string(), sgemm, calls: AtomicUsize::new(0), _library: library })
}

/// The open BLAS, where there is one and an `M x K x N` product of flex f32 tensors
/// ([`crate::product::for_product`]) qualifies for it (see the module docs).
pub(crate) fn for_blas(m: usize, k: usize, n: usize) -> Option<&'static Blas> {
    opened().filter(|_| sizes_fit([m, k, n]) && m.saturating_mul(k).saturating_mul(n) >= MIN_FLOPS)
}

/// Every size of a product from 1 to CBLAS's `i32` bound.
fn sizes_fit(dims: [usize; 3]) -> bool {
    dims.iter().all(|&d| d > 0 && i32::try_from(d).is_ok())
}

/// A 2-D f32 operand in flex's storage: its values from `offset` with `lead` between rows,
/// transposed (`trans`) where its columns are the contiguous direction.
struct Operand {
    tensor: FlexTensor,
    offset: usize,
    lead: i32,
    trans: i32,
}

impl Operand {
    fn of(t: Tensor<2>) -> Operand {
        let tensor = t
            .try_into_primitive::<Flex>()
            .expect("a flex tensor without autodiff (checked by `for_product` / `matmul`)");
        let (rows, cols, s0, s1) = tensor.layout().as_2d_strides().expect("a 2-D tensor");
        let offset = tensor.layout().start_offset();
        let stored = tensor.storage::<f32>().len();
        // Rows (or, transposed, columns) `lead` apart, every value inside the storage.
        let strided = |lead: isize, outer: usize, inner: usize| {
            let lead = usize::try_from(lead).ok().filter(|&l| l >= inner.max(1))?;
            let end = offset + (outer.max(1) - 1) * lead + inner;
            (end <= stored).then_some(i32::try_from(lead).ok()).flatten()
        };
        let by_rows = if s1 == 1 { strided(s0, rows, cols) } else { None };
        let by_cols = if s0 == 1 { strided(s1, cols, rows) } else { None };
        match (by_rows, by_cols) {
            (Some(lead), _) => Operand { tensor, offset, lead, trans: NO_TRANS },
            (None, Some(lead)) => Operand { tensor, offset, lead, trans: TRANS },
            (None, None) => {
                let tensor = tensor.to_contiguous();
                let offset = tensor.layout().start_offset();
                Operand { tensor, offset, lead: cols.max(1) as i32, trans: NO_TRANS }
            }
        }
    }

    fn values(&self) -> &[f32] {
        &self.tensor.storage::<f32>()[self.offset..]
    }
}

impl Blas {
    /// `x [M, K] W [K, N] (+ b [N])` through the library, for f32 tensors on flex (any strides),
    /// under autodiff (without Burn's checkpointing) or not; the error names the operand and the
    /// bound it broke.
    pub fn matmul(&'static self, x: Tensor<2>, w: Tensor<2>, bias: Option<Tensor<1>>) -> Result<Tensor<2>> {
        let ([m, k], [kw, n]) = (x.dims(), w.dims());
        let bad = |what: String| Err(ModelError::Backend(format!("{ENV} product: {what}")));
        if k != kw || bias.as_ref().is_some_and(|b| b.dims() != [n]) {
            let b = bias.as_ref().map(|b| format!(" + [{}]", b.dims()[0])).unwrap_or_default();
            return bad(format!("[{m}, {k}] x [{kw}, {n}]{b}: the shapes do not chain"));
        }
        let tensors = [("x", x.dtype(), x.device()), ("w", w.dtype(), w.device())];
        let autodiff = x.device().is_autodiff();
        for (name, dtype, device) in tensors.into_iter().chain(bias.as_ref().map(|b| ("bias", b.dtype(), b.device()))) {
            if dtype != DType::F32 || !flex_kernels(&device) {
                let what = "f32 on flex only, without Burn's gradient checkpointing";
                return bad(format!("{name} is {dtype:?} on {device:?}; {what}"));
            }
            if device.is_autodiff() != autodiff {
                return bad(format!("x is {}under autodiff and {name} is not", if autodiff { "" } else { "not " }));
            }
        }
        if !sizes_fit([m, k, n]) {
            return bad(format!("[{m}, {k}] x [{k}, {n}]: every size from 1 to {}", i32::MAX));
        }
        Ok(crate::product::Engine::Library(self).product(x, w, bias))
    }

    /// How many products this library has computed in this process.
    pub fn products(&self) -> usize {
        self.calls.load(Ordering::Relaxed)
    }

    /// `x [M, K] W [K, N] (+ b [N])`, f32 on flex without autodiff. The bias is written into the
    /// output first and the product added onto it (`beta = 1`), so it costs no pass of its own.
    pub(crate) fn plain_product(&self, x: Tensor<2>, w: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<2> {
        let ([m, k], [_, n]) = (x.dims(), w.dims());
        let device = x.device();
        self.calls.fetch_add(1, Ordering::Relaxed);
        let (a, b) = (Operand::of(x), Operand::of(w));
        let (mut out, beta) = match bias {
            Some(bias) => {
                let row: Vec<f32> = bias.into_data().convert::<f32>().try_into_vec().expect("f32 bias");
                (row.repeat(m), 1.0)
            }
            None => (vec![0.0f32; m * n], 0.0),
        };
        // Blocks of whole rows over rayon's workers. A row's values depend on where its block
        // starts and ends (OpenBLAS 0.3.21: one block per worker gave other values on 1 and 3
        // threads), so the cut is fixed by the shape, not the thread count.
        let rows = BLOCK_ROWS;
        out.par_chunks_mut(rows * n).enumerate().for_each(|(i, block)| {
            let first = i * rows;
            let a_first = if a.trans == NO_TRANS { first * a.lead as usize } else { first };
            // SAFETY: both operands hold their rows at `lead` apart from `offset` (flex's layout,
            // checked in `Operand::of`), `block` holds its rows of `n` values, every size fits an
            // i32 (`for_product`).
            unsafe {
                (self.sgemm)(
                    ROW_MAJOR,
                    a.trans,
                    b.trans,
                    (block.len() / n) as i32,
                    n as i32,
                    k as i32,
                    1.0,
                    a.values()[a_first..].as_ptr(),
                    a.lead,
                    b.values().as_ptr(),
                    b.lead,
                    beta,
                    block.as_mut_ptr(),
                    n as i32,
                )
            }
        });
        Tensor::from_data(TensorData::new(out, [m, n]), &device)
    }
}

#[cfg(test)]
mod tests {
    // Loading without storing: the process's BLAS (none in this test binary) is left alone.
    #[test]
    fn a_library_without_cblas_sgemm_is_refused() {
        let e = super::load("libm.so.6").err().unwrap();
        assert!(e.starts_with("it has no cblas_sgemm"), "{e}");
        let e = super::load("libmaxv1-no-such-blas.so").err().unwrap();
        assert!(e.starts_with("cannot open it"), "{e}");
    }
}
