//! A categorical distribution's log-probability and entropy over logits as two Candle ops
//! with closed-form backward passes.
//!
//! Candle builds `log_softmax` from six graph nodes (max, subtract, exp, sum, log, subtract),
//! then a gather (the log-probability) or an exp, a product and a sum (the entropy), each
//! with its own buffer and generic backward — and the learner's losses take both from the
//! same logits on every update. These ops compute, per row of logits `z` (`[B, n]`),
//! `ℓ = z − max z − ln Σ exp(z − max z)` (the same operations as `candle_nn::ops::
//! log_softmax`) and, with `p = exp ℓ`,
//!
//! ```text
//! log π(a) = ℓ_a              ∂ log π(a) / ∂z_j = [j = a] − p_j
//! H = −Σ_k p_k ℓ_k            ∂H / ∂z_j = −p_j (ℓ_j + H)
//! ```
//!
//! (the score function of a softmax policy, Williams 1992; the entropy's gradient follows
//! from `∂ℓ_k/∂z_j = [k = j] − p_j`). The actions get no gradient. Each forward pass keeps
//! `p` (the entropy's `ℓ` too) for its backward pass, which so evaluates no exponential or
//! logarithm.
//!
//! Only f32 logits on the CPU take these ops; anything else goes through Candle's generic
//! ops ([`super::distributions`]), which give the same values up to rounding.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor};

use super::fast_tanh::{contiguous, cpu_f32, f32_of};
use crate::Result;

/// Whether `logits` can take the fused ops: `[B, n]` f32 on the CPU.
pub(crate) fn applies(logits: &Tensor) -> bool {
    logits.device().is_cpu() && logits.dtype() == candle_core::DType::F32 && logits.rank() == 2
}

/// `log π(a)` `[B]` of `actions` (`[B]`, u8/u32/i64 indices) under the categorical with
/// `logits` `[B, n]` (f32, CPU: see [`applies`]); differentiable in the logits.
pub(crate) fn log_prob(logits: &Tensor, actions: &Tensor) -> Result<Tensor> {
    Ok(logits.contiguous()?.apply_op2(&actions.contiguous()?, LogProb { probs: Mutex::new(Vec::new()) })?)
}

/// The entropy `−Σ p log p` `[B]` of the categorical with `logits` `[B, n]` (f32, CPU);
/// differentiable.
pub(crate) fn entropy(logits: &Tensor) -> Result<Tensor> {
    Ok(logits.contiguous()?.apply_op1(Entropy { saved: Mutex::new((Vec::new(), Vec::new())) })?)
}

/// `ℓ = log_softmax(z)` of one row into `out`.
#[inline]
fn log_softmax_row(z: &[f32], out: &mut [f32]) {
    let max = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f32;
    for (o, &v) in out.iter_mut().zip(z) {
        *o = v - max;
        sum += o.exp();
    }
    let ln = sum.ln();
    out.iter_mut().for_each(|o| *o -= ln);
}

/// The logits' values, rows and width.
fn logits_of<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<(&'a [f32], usize, usize)> {
    let (rows, n) = l.shape().dims2()?;
    Ok((f32_of(s, l, "logits")?, rows, n))
}

/// The action indices, each checked against the number of categories `n`.
fn actions_of(s: &CpuStorage, l: &Layout, rows: usize, n: usize) -> candle_core::Result<Vec<usize>> {
    if l.shape().elem_count() != rows || l.shape().rank() != 1 {
        candle_core::bail!("herd-categorical: actions {:?} for {rows} rows of logits", l.shape());
    }
    let index = |a: i64| match usize::try_from(a) {
        Ok(a) if a < n => Ok(a),
        _ => candle_core::bail!("herd-categorical: action {a} outside 0..{n}"),
    };
    match s {
        CpuStorage::U8(v) => contiguous(v, l)?.iter().map(|&a| index(a.into())).collect(),
        CpuStorage::U32(v) => contiguous(v, l)?.iter().map(|&a| index(a.into())).collect(),
        CpuStorage::I64(v) => contiguous(v, l)?.iter().map(|&a| index(a)).collect(),
        _ => candle_core::bail!("herd-categorical: actions must be u8, u32 or i64 indices"),
    }
}

/// The error of a lock whose holder panicked.
fn poisoned() -> candle_core::Error {
    candle_core::Error::Msg("herd-categorical: a forward pass panicked".into())
}

struct LogProb {
    /// `p` of every row, `[B × n]`.
    probs: Mutex<Vec<f32>>,
}

impl CustomOp2 for LogProb {
    fn name(&self) -> &'static str {
        "herd-categorical-log-prob"
    }

    fn cpu_fwd(
        &self,
        sz: &CpuStorage,
        lz: &Layout,
        sa: &CpuStorage,
        la: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (z, rows, n) = logits_of(sz, lz)?;
        let actions = actions_of(sa, la, rows, n)?;
        let mut probs = vec![0.0f32; rows * n];
        let mut out = Vec::with_capacity(rows);
        for ((row, p), &a) in z.chunks_exact(n.max(1)).zip(probs.chunks_exact_mut(n.max(1))).zip(&actions) {
            log_softmax_row(row, p);
            out.push(p[a]);
            p.iter_mut().for_each(|v| *v = v.exp());
        }
        *self.probs.lock().map_err(|_| poisoned())? = probs;
        Ok((CpuStorage::F32(out), Shape::from(rows)))
    }

    fn bwd(
        &self,
        logits: &Tensor,
        actions: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (rows, n) = logits.dims2()?;
        let grad = grad_res.contiguous()?;
        let (g_store, g_layout) = grad.storage_and_layout();
        let (a_store, a_layout) = actions.storage_and_layout();
        let g = cpu_f32(&g_store, g_layout, "gradient")?;
        let acts = match &*a_store {
            candle_core::Storage::Cpu(c) => actions_of(c, a_layout, rows, n)?,
            _ => candle_core::bail!("herd-categorical: actions are not on the CPU"),
        };
        let probs = self.probs.lock().map_err(|_| poisoned())?;
        if probs.len() != rows * n {
            candle_core::bail!("herd-categorical: backward without its forward pass");
        }
        let mut dz = vec![0.0f32; rows * n];
        for (((p, d), &a), &g) in
            probs.chunks_exact(n.max(1)).zip(dz.chunks_exact_mut(n.max(1))).zip(&acts).zip(g)
        {
            // d ← g · ([j = a] − p_j)
            d.iter_mut().zip(p).for_each(|(v, &p)| *v = -g * p);
            d[a] += g;
        }
        Ok((Some(Tensor::from_vec(dz, (rows, n), logits.device())?), None))
    }
}

struct Entropy {
    /// `ℓ` and `p` of every row, `[B × n]` each.
    saved: Mutex<(Vec<f32>, Vec<f32>)>,
}

impl CustomOp1 for Entropy {
    fn name(&self) -> &'static str {
        "herd-categorical-entropy"
    }

    fn cpu_fwd(&self, sz: &CpuStorage, lz: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (z, rows, n) = logits_of(sz, lz)?;
        let mut ell = vec![0.0f32; rows * n];
        let mut probs = vec![0.0f32; rows * n];
        let mut out = Vec::with_capacity(rows);
        for ((row, l), p) in
            z.chunks_exact(n.max(1)).zip(ell.chunks_exact_mut(n.max(1))).zip(probs.chunks_exact_mut(n.max(1)))
        {
            log_softmax_row(row, l);
            p.iter_mut().zip(&*l).for_each(|(p, &l)| *p = l.exp());
            out.push(-p.iter().zip(&*l).map(|(&p, &l)| p * l).sum::<f32>());
        }
        *self.saved.lock().map_err(|_| poisoned())? = (ell, probs);
        Ok((CpuStorage::F32(out), Shape::from(rows)))
    }

    fn bwd(&self, logits: &Tensor, res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (rows, n) = logits.dims2()?;
        let grad = grad_res.contiguous()?;
        let (h_store, h_layout) = res.storage_and_layout();
        let (g_store, g_layout) = grad.storage_and_layout();
        let h = cpu_f32(&h_store, h_layout, "entropy")?;
        let g = cpu_f32(&g_store, g_layout, "gradient")?;
        let saved = self.saved.lock().map_err(|_| poisoned())?;
        let (ell, probs) = (&saved.0, &saved.1);
        if ell.len() != rows * n || probs.len() != rows * n {
            candle_core::bail!("herd-categorical: backward without its forward pass");
        }
        let mut dz = vec![0.0f32; rows * n];
        let w = n.max(1);
        for ((((l, p), d), &h), &g) in
            ell.chunks_exact(w).zip(probs.chunks_exact(w)).zip(dz.chunks_exact_mut(w)).zip(h).zip(g)
        {
            // d ← −g · p_j (ℓ_j + H)
            for ((d, &l), &p) in d.iter_mut().zip(l).zip(p) {
                *d = -g * p * (l + h);
            }
        }
        Ok(Some(Tensor::from_vec(dz, (rows, n), logits.device())?))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use candle_core::{D, DType, Device, Var};

    /// Candle's own ops, written out here: the independent implementation the fused ops are
    /// checked against.
    fn generic(z: &Tensor, a: &Tensor) -> (Tensor, Tensor) {
        let l = candle_nn::ops::log_softmax(z, D::Minus1).unwrap();
        let lp =
            l.gather(&a.to_dtype(DType::U32).unwrap().unsqueeze(1).unwrap(), 1).unwrap().squeeze(1).unwrap();
        let h = (l.exp().unwrap() * &l).unwrap().sum(D::Minus1).unwrap().neg().unwrap();
        (lp, h)
    }

    fn close(a: &Tensor, b: &Tensor, what: &str) {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a.len(), b.len(), "{what}");
        for (i, (p, q)) in a.iter().zip(&b).enumerate() {
            assert!((p - q).abs() <= 1e-5 * (1.0 + q.abs()), "{what}[{i}]: {p} vs {q}");
        }
    }

    /// Values and gradients (through a weighted sum of both outputs) against Candle's generic
    /// ops, for 1, 2, 3 and 18 categories, large and equal logits, and each index dtype.
    #[test]
    fn log_prob_and_entropy_match_candles_ops_and_their_gradients() {
        let dev = Device::Cpu;
        for (rows, n) in [(7usize, 1usize), (33, 2), (5, 3), (64, 18)] {
            let z: Vec<f32> = (0..rows * n)
                .map(|i| match i % 11 {
                    0 => 40.0,
                    1 => -35.0,
                    _ => ((i * 7919) % 97) as f32 / 13.0 - 3.5,
                })
                .collect();
            let acts: Vec<i64> = (0..rows).map(|r| ((r * 5) % n) as i64).collect();
            for a in [
                Tensor::from_vec(acts.clone(), rows, &dev).unwrap(),
                Tensor::from_vec(acts.iter().map(|&a| a as u32).collect::<Vec<_>>(), rows, &dev).unwrap(),
                Tensor::from_vec(acts.iter().map(|&a| a as u8).collect::<Vec<_>>(), rows, &dev).unwrap(),
            ] {
                let zv = Var::from_vec(z.clone(), (rows, n), &dev).unwrap();
                let (lp, h) = (log_prob(zv.as_tensor(), &a).unwrap(), entropy(zv.as_tensor()).unwrap());
                let (glp, gh) = generic(zv.as_tensor(), &a);
                close(&lp, &glp, "log_prob");
                close(&h, &gh, "entropy");
                let w1 =
                    Tensor::from_vec((0..rows).map(|r| r as f32 * 0.1 - 1.0).collect::<Vec<_>>(), rows, &dev)
                        .unwrap();
                let w2 = Tensor::from_vec(
                    (0..rows).map(|r| 0.7 - r as f32 * 0.03).collect::<Vec<_>>(),
                    rows,
                    &dev,
                )
                .unwrap();
                let loss = |lp: &Tensor, h: &Tensor| {
                    ((lp * &w1).unwrap() + (h * &w2).unwrap()).unwrap().sum_all().unwrap()
                };
                let gf = loss(&lp, &h).backward().unwrap();
                let gg = loss(&glp, &gh).backward().unwrap();
                close(gf.get(zv.as_tensor()).unwrap(), gg.get(zv.as_tensor()).unwrap(), "d logits");
            }
        }
    }

    /// Invariants: the log-probabilities of all actions sum (as probabilities) to 1, the
    /// entropy of equal logits is ln n, and an action outside the categories is an error.
    #[test]
    fn invariants_and_bad_actions() {
        let dev = Device::Cpu;
        let z = Tensor::from_vec(vec![0.3f32, -1.2, 2.0, 0.0, 0.0, 0.0], (2, 3), &dev).unwrap();
        let mut total = [0.0f64; 2];
        for a in 0..3u32 {
            let lp = log_prob(&z, &Tensor::from_vec(vec![a; 2], 2, &dev).unwrap())
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            total.iter_mut().zip(&lp).for_each(|(t, &l)| *t += (l as f64).exp());
        }
        assert!(total.iter().all(|t| (t - 1.0).abs() < 1e-6), "{total:?}");
        let h = entropy(&z).unwrap().to_vec1::<f32>().unwrap();
        assert!((h[1] as f64 - 3f64.ln()).abs() < 1e-6, "{h:?}");
        for bad in [vec![0i64, 3], vec![-1, 0]] {
            let e = log_prob(&z, &Tensor::from_vec(bad, 2, &dev).unwrap()).unwrap_err().to_string();
            assert!(e.contains("outside 0..3"), "{e}");
        }
    }
}
