//! Action distributions: categorical over logits and diagonal Gaussian with a
//! state-independent log-std, both as differentiable tensor ops (for the learner) and as
//! allocation-free CPU sampling over one row (for the actor).

use candle_core::{D, DType, Tensor};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::Result;

/// ½·ln(2π), the Gaussian log-density constant.
pub const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// `log π(a)` for a categorical over `logits` `[B, n]` and actions `[B]` (u8/u32/i64): `[B]`.
/// f32 logits on the CPU take the fused op of [`super::fused_categorical`].
pub fn categorical_log_prob(logits: &Tensor, actions: &Tensor) -> Result<Tensor> {
    if super::fused_categorical::applies(logits) && actions.device().is_cpu() {
        return super::fused_categorical::log_prob(logits, actions);
    }
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let idx = actions.to_dtype(DType::U32)?.unsqueeze(1)?;
    Ok(logp.gather(&idx, 1)?.squeeze(1)?)
}

/// Entropy `−Σ p log p` of a categorical over `logits` `[B, n]`: `[B]`.
pub fn categorical_entropy(logits: &Tensor) -> Result<Tensor> {
    if super::fused_categorical::applies(logits) {
        return super::fused_categorical::entropy(logits);
    }
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    Ok((logp.exp()? * &logp)?.sum(D::Minus1)?.neg()?)
}

/// `log π(a)` of a diagonal Gaussian: `mean` and `actions` `[B, d]`, `log_std` `[d]`: `[B]`.
pub fn gaussian_log_prob(mean: &Tensor, log_std: &Tensor, actions: &Tensor) -> Result<Tensor> {
    let z = actions.sub(mean)?.broadcast_mul(&log_std.neg()?.exp()?)?;
    let per_dim = (z.sqr()? * -0.5)?.broadcast_sub(log_std)?;
    let d = mean.dim(D::Minus1)? as f64;
    Ok((per_dim.sum(D::Minus1)? - d * HALF_LN_2PI)?)
}

/// Entropy of a diagonal Gaussian with `log_std` `[d]`, broadcast to `[B]`.
pub fn gaussian_entropy(log_std: &Tensor, batch: usize) -> Result<Tensor> {
    let d = log_std.dim(0)? as f64;
    let h = (log_std.sum_all()? + d * (0.5 + HALF_LN_2PI))?;
    Ok(h.broadcast_as(batch)?.contiguous()?)
}

/// Samples one categorical action from a row of logits; returns `(action, log π(action))`.
/// With `deterministic`, the arg-max instead.
pub fn sample_categorical<R: Rng + ?Sized>(logits: &[f32], rng: &mut R, deterministic: bool) -> (usize, f32) {
    /// Rows up to this many categories keep their weights on the stack (computed once);
    /// wider ones recompute them in the sampling pass.
    const STACK: usize = 32;
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut weights = [0.0f32; STACK];
    let small = logits.len() <= STACK;
    let sum: f32 = if small {
        let w = &mut weights[..logits.len()];
        for (w, &l) in w.iter_mut().zip(logits) {
            *w = (l - max).exp();
        }
        w.iter().sum()
    } else {
        logits.iter().map(|&l| (l - max).exp()).sum()
    };
    let log_z = max + sum.ln();
    let a = if deterministic {
        logits.iter().enumerate().fold(0, |best, (i, &l)| if l > logits[best] { i } else { best })
    } else {
        // Inverse-CDF sampling on the unnormalised weights.
        let mut u = rng.random::<f32>() * sum;
        let mut pick = logits.len() - 1;
        for (i, &l) in logits.iter().enumerate() {
            u -= if small { weights[i] } else { (l - max).exp() };
            if u <= 0.0 {
                pick = i;
                break;
            }
        }
        pick
    };
    (a, logits[a] - log_z)
}

/// Samples a diagonal Gaussian action into `out` from a row of means and the log-stds;
/// returns `log π(action)`. With `deterministic`, the mean.
pub fn sample_gaussian<R: Rng + ?Sized>(
    mean: &[f32],
    log_std: &[f32],
    rng: &mut R,
    deterministic: bool,
    out: &mut [f32],
) -> f32 {
    let mut logp = 0.0f64;
    for ((o, &m), &ls) in out.iter_mut().zip(mean).zip(log_std) {
        let z: f64 = if deterministic { 0.0 } else { rng.sample(StandardNormal) };
        *o = (m as f64 + (ls as f64).exp() * z) as f32;
        logp += -0.5 * z * z - ls as f64 - HALF_LN_2PI;
    }
    logp as f32
}
