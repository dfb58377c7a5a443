//! Candle policies: the actor-critic MLP ([`ActorCritic`], optionally with an LSTM core,
//! [`lstm`]) for IMPALA and PPO, the Q-network
//! ([`QNetwork`]) for the DQN family, SAC's squashed Gaussian ([`squashed_gaussian`]) and twin critic
//! ([`twin_q`]), their distributions, initialisation and file format.

pub mod actor_critic;
pub mod architecture;
pub mod behaviour;
pub mod conv;
pub mod conv2d;
pub mod distributions;
pub mod exploration;
pub mod fast_tanh;
pub mod fused_categorical;
pub mod fused_linear;
pub(crate) mod fused_pair;
pub mod init;
pub mod lstm;
pub(crate) mod matmul;
pub mod max_pool;
pub mod mlp;
pub mod params;
pub mod qnet;
pub(crate) mod scratch;
pub mod squashed_gaussian;
pub mod twin_q;

pub use actor_critic::{ActBatch, ActorCritic, PolicyOutput, PolicySpec, SequenceOutput};
pub use architecture::PolicyArchitecture;
pub use behaviour::{Behaviour, random_actions};
pub use conv::{ConvEncoder, ConvKind, ConvSpec, ImageLayout};
pub use exploration::Exploration;
pub use lstm::{CoreState, LstmCell, RecurrentKind, RecurrentSpec};
pub use mlp::{Activation, Mlp, MlpInit};
pub use params::{FileHeader, ParamStore};
pub use qnet::{QNetSpec, QNetwork};
pub use squashed_gaussian::{SquashedGaussianActor, SquashedGaussianOutput, SquashedGaussianSpec};
pub use twin_q::{TWIN_Q_FORMAT, TWIN_Q_FORMAT_VERSION, TwinQ, TwinQSpec};

use candle_core::{DType, Device, Storage, Tensor};
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::{HerdError, Result};

/// Runs `f` on the f32 contents of a tensor: in place for a CPU tensor (after making it
/// contiguous, which is free when it already is), else after copying it to the host.
pub fn with_f32_slice<T>(t: &Tensor, f: impl FnOnce(&[f32]) -> T) -> Result<T> {
    let t = if t.device().is_cpu() { t.clone() } else { t.to_device(&Device::Cpu)? };
    let t = if t.dtype() == DType::F32 { t.contiguous()? } else { t.to_dtype(DType::F32)?.contiguous()? };
    let (storage, layout) = t.storage_and_layout();
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| HerdError::shape("with_f32_slice", format!("non-contiguous layout {layout:?}")))?;
    match &*storage {
        Storage::Cpu(cpu) => Ok(f(&cpu.as_slice::<f32>()?[start..end])),
        _ => Err(HerdError::shape("with_f32_slice", "tensor is not on the CPU")),
    }
}

/// `t` as f32: itself when it already is (a cheap clone of the handle), else converted (byte
/// observations become their values 0..=255; the networks scale them where they are told to).
pub fn as_f32(t: &Tensor) -> Result<Tensor> {
    Ok(if t.dtype() == DType::F32 { t.clone() } else { t.to_dtype(DType::F32)? })
}

/// Sets the number of threads Candle's CPU matrix multiplications use (it reads
/// `RAYON_NUM_THREADS` on every call). Small networks are fastest on one thread: measured
/// here, a batch-1 forward takes ~5 µs on one thread and ~75 µs when it may use two.
///
/// # Safety
/// It changes the process environment: call it at the start of `main`, before any other
/// thread exists (no other thread may read or write the environment concurrently).
pub unsafe fn set_matmul_threads(n: usize) {
    // SAFETY: upheld by the caller, as documented above.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", n.max(1).to_string()) }
    MATMUL_THREADS.store(n.max(1), Ordering::Relaxed);
}

/// The thread count herd's own fused layers use ([`fused_linear`]): what
/// [`set_matmul_threads`] set, else Candle's reading of the environment, read once (Candle
/// reads it on every matmul, a `getenv` that cost ~2 % of a small forward pass).
pub fn matmul_threads() -> usize {
    match MATMUL_THREADS.load(Ordering::Relaxed) {
        0 => {
            let n = candle_core::utils::get_num_threads().max(1);
            MATMUL_THREADS.store(n, Ordering::Relaxed);
            n
        }
        n => n,
    }
}

static MATMUL_THREADS: AtomicUsize = AtomicUsize::new(0);

/// Runs `f` with herd's own kernels splitting their work over `threads` threads (a pool of
/// its own, and [`matmul_threads`] = `threads` for the process): the convolutions' groups of
/// images ([`conv2d`]) and the products large enough to split (`gemm` splits rows and columns,
/// never a sum, so neither changes a bit). `threads ≤ 1` runs `f` as it is. For the learner's
/// trainer thread (`learner.threads`) on a machine with cores to spare beside its actors;
/// Candle's own generic ops keep `RAYON_NUM_THREADS`.
pub fn with_kernel_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> Result<T> {
    if threads <= 1 {
        return Ok(f());
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("herd-kernel-{i}"))
        .build()
        .map_err(|e| HerdError::shape("with_kernel_threads", format!("a pool of {threads} threads: {e}")))?;
    MATMUL_THREADS.store(threads, Ordering::Relaxed);
    Ok(pool.install(f))
}
