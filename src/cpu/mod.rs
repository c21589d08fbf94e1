//! The native CPU backend: the reference that checks every WGSL kernel and the fallback that
//! trains on machines with no GPU.
//!
//! Each kernel family is a module named like its shader (`cpu::linear` ↔ `shaders/linear.wgsl`)
//! with, per kernel:
//! - a plain-loop reference generic over [`Real`] (`*_naive` where a fast path exists, else the
//!   kernel itself), instantiated at f64 by the finite-difference gradient checks;
//! - the f32 function the backend runs, with the same name as the WGSL entry point, using both
//!   cores (rayon) and, for the matmuls, a register-blocked SIMD GEMM.
//!
//! Conventions, as in the shaders: activation gradients are written (`=`), parameter gradients
//! are accumulated (`+=`). Shapes use the letters of DESIGN §1 (E, N, B = E·N, K, D, O, U).

pub mod activation;
pub mod amx;
pub mod attention;
pub mod gemm;
pub mod gru;
pub mod linear;
pub mod loss;
pub mod optim;
pub mod reduce;
pub mod rl;
pub mod rng;
pub mod simd;
pub mod softmax;
pub mod tall;
pub mod thin;

/// Scalar type of the reference kernels: f32 for the backend, f64 for gradient checks.
pub trait Real:
    num_traits::Float + std::iter::Sum + Send + Sync + std::fmt::Debug + Default + 'static
{
    /// Convert an f64 literal.
    fn lit(v: f64) -> Self {
        <Self as num_traits::NumCast>::from(v).expect("literal fits")
    }
}
impl Real for f32 {}
impl Real for f64 {}

/// Rows per rayon task for row-parallel kernels: big enough to amortise scheduling.
pub const ROW_CHUNK: usize = 256;

/// Rows per chunk of an acting forward ([`crate::engine::Backend::inference_rows`]): a
/// [rows, 128] f32 activation is 2.5 MiB, so a layer's input and output stay in the L2/L3
/// caches for the next layer; at 40 960 rows each is 20 MiB and every layer streams from memory.
pub const INFERENCE_ROWS: usize = 5120;

/// `f((i, chunk i))` over `v`'s chunks of `size`, split over rayon's threads where `par`.
pub(crate) fn each_chunk<T: Send>(
    par: bool,
    v: &mut [T],
    size: usize,
    f: impl Fn((usize, &mut [T])) + Sync + Send,
) {
    use rayon::prelude::*;
    if par {
        v.par_chunks_mut(size).enumerate().for_each(f);
    } else {
        v.chunks_mut(size).enumerate().for_each(f);
    }
}

/// Run `f` on this thread's buffer `key` (a thread-local scratch that only grows), or on a fresh
/// one where it is in use (a rayon worker waiting inside one kernel may run another's job).
pub(crate) fn scratch<T: 'static, R>(
    key: &'static std::thread::LocalKey<std::cell::RefCell<Vec<T>>>,
    f: impl FnOnce(&mut Vec<T>) -> R,
) -> R {
    key.with(|cell| match cell.try_borrow_mut() {
        Ok(mut v) => f(&mut v),
        Err(_) => f(&mut Vec::new()),
    })
}
