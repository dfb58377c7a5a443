//! A linear layer and its activation as one Candle op, `y = act(x·Wᵀ + b)`, with a fused
//! backward pass.
//!
//! Candle builds `Linear` + tanh from three graph nodes (a matmul, a broadcast bias add, the
//! activation), each with its own output allocation, and differentiates the bias add as a
//! reduction over a broadcast dimension — the single largest item of a train step's profile
//! of the 64×64 actor-critic. This op runs the forward as one product accumulating into
//! rows preloaded with the bias, then the activation in place; its backward takes the
//! activation's derivative `g' = g ⊙ act'(y)` once, then
//!
//! ```text
//! ∂x = g'·W        ∂W = g'ᵀ·x        ∂b = Σ_rows g'
//! ```
//!
//! as two products and one column sum (∂x is skipped when `x` carries no gradient, as an
//! observation batch does). The maths is the textbook one of a dense layer (Goodfellow et
//! al. 2016, *Deep Learning*, §6.5); the products are [`super::matmul`]'s (`gemm`, the crate Candle's own CPU matmul calls, or a loop for a skinny shape), with
//! the same threading (`RAYON_NUM_THREADS`, [`super::set_matmul_threads`]).
//!
//! Only contiguous f32 tensors on the CPU take this path; anything else (f64, a GPU device)
//! goes through Candle's generic ops, which give the same values up to rounding.

use std::borrow::Cow;

use candle_core::{CpuStorage, CustomOp3, Layout, Module, Shape, Tensor};

use super::fast_tanh::{cpu_f32, f32_of};
use super::matmul::{View, matmul, repeat_rows};
use super::mlp::Activation;
use crate::Result;

/// `act(x·Wᵀ + b)` for `x` `[B, in]`, `w` `[out, in]` and `b` `[out]`; `act` `None` is the
/// identity. Differentiable in all three inputs.
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor, act: Option<Activation>) -> Result<Tensor> {
    let fused = x.device().is_cpu()
        && x.dtype() == candle_core::DType::F32
        && w.dtype() == candle_core::DType::F32
        && b.dtype() == candle_core::DType::F32
        && x.rank() == 2;
    if !fused {
        let y = candle_nn::Linear::new(w.clone(), Some(b.clone())).forward(x)?;
        return match act {
            None => Ok(y),
            Some(a) => a.apply(&y),
        };
    }
    Ok(x.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, FusedLinear { act })?)
}

struct FusedLinear {
    act: Option<Activation>,
}

impl CustomOp3 for FusedLinear {
    fn name(&self) -> &'static str {
        "herd-fused-linear"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, w, b) = (f32_of(sx, lx, "x")?, f32_of(sw, lw, "weight")?, f32_of(sb, lb, "bias")?);
        let (rows, fan_in) = lx.shape().dims2()?;
        let (fan_out, w_in) = lw.shape().dims2()?;
        if w_in != fan_in || b.len() != fan_out {
            candle_core::bail!(
                "herd-fused-linear: x {:?}, weight {:?} and bias {:?} do not fit",
                lx.shape(),
                lw.shape(),
                lb.shape()
            );
        }
        let mut y = repeat_rows(b, rows);
        // y[B×out] += x[B×in] · Wᵀ, where Wᵀ[i, o] = W[o, i] sits at o·in + i.
        matmul(
            (rows, fan_out, fan_in),
            &mut y,
            (fan_out, 1),
            true,
            View::rows(x, fan_in),
            View::transposed(w, fan_in),
        );
        if let Some(act) = self.act {
            act.apply_in_place(&mut y);
        }
        Ok((CpuStorage::F32(y), Shape::from((rows, fan_out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, fan_in) = x.dims2()?;
        let fan_out = w.dim(0)?;
        let dev = x.device();
        let grad = grad_res.contiguous()?;
        let (g_store, g_layout) = grad.storage_and_layout();
        let (y_store, y_layout) = res.storage_and_layout();
        let (x_store, x_layout) = x.storage_and_layout();
        let (w_store, w_layout) = w.storage_and_layout();
        let g = cpu_f32(&g_store, g_layout, "gradient")?;
        let y = cpu_f32(&y_store, y_layout, "output")?;
        let (xv, wv) = (cpu_f32(&x_store, x_layout, "x")?, cpu_f32(&w_store, w_layout, "weight")?);

        // g' = g ⊙ act'(y).
        let gp: Cow<'_, [f32]> = match self.act {
            None => Cow::Borrowed(g),
            Some(act) => {
                let mut gp = g.to_vec();
                act.grad_in_place(&mut gp, y);
                Cow::Owned(gp)
            }
        };
        let mut db = vec![0.0f32; fan_out];
        for row in gp.chunks_exact(fan_out) {
            db.iter_mut().zip(row).for_each(|(d, &v)| *d += v);
        }
        // ∂W[out×in] = g'ᵀ · x: g'ᵀ[o, r] = g'[r, o] at r·out + o.
        let mut dw = vec![0.0f32; fan_out * fan_in];
        matmul(
            (fan_out, fan_in, rows),
            &mut dw,
            (fan_in, 1),
            false,
            View::transposed(&gp, fan_out),
            View::rows(xv, fan_in),
        );
        let dx = if x.track_op() {
            // ∂x[B×in] = g' · W.
            let mut dx = vec![0.0f32; rows * fan_in];
            matmul(
                (rows, fan_in, fan_out),
                &mut dx,
                (fan_in, 1),
                false,
                View::rows(&gp, fan_out),
                View::rows(wv, fan_in),
            );
            Some(Tensor::from_vec(dx, (rows, fan_in), dev)?)
        } else {
            None
        };
        Ok((
            dx,
            Some(Tensor::from_vec(dw, (fan_out, fan_in), dev)?),
            Some(Tensor::from_vec(db, fan_out, dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use candle_core::{Device, Var};

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u32).wrapping_mul(2_654_435_761) ^ seed) % 1000) as f32 / 500.0 - 1.0)
            .map(|v| v * 0.7)
            .collect()
    }

    /// The fused op against Candle's own matmul, broadcast add and activation, forward and
    /// every gradient, on shapes gemm tiles differently (a row count that is not a multiple
    /// of its block sizes).
    #[test]
    fn matches_candles_generic_ops_and_their_gradients() {
        for act in [None, Some(Activation::Tanh), Some(Activation::Relu)] {
            for (rows, fan_in, fan_out) in [(1, 4, 64), (37, 64, 64), (256, 64, 3), (5, 3, 1)] {
                let dev = Device::Cpu;
                let x = Var::from_vec(values(rows * fan_in, 1), (rows, fan_in), &dev).unwrap();
                let w = Var::from_vec(values(fan_out * fan_in, 2), (fan_out, fan_in), &dev).unwrap();
                let b = Var::from_vec(values(fan_out, 3), fan_out, &dev).unwrap();
                let upstream = Tensor::from_vec(values(rows * fan_out, 4), (rows, fan_out), &dev).unwrap();
                let fused = linear(x.as_tensor(), w.as_tensor(), b.as_tensor(), act).unwrap();
                let pre = x.as_tensor().matmul(&w.as_tensor().t().unwrap()).unwrap();
                let pre = pre.broadcast_add(b.as_tensor()).unwrap();
                let generic = match act {
                    None => pre,
                    Some(Activation::Tanh) => pre.tanh().unwrap(),
                    Some(Activation::Relu) => pre.relu().unwrap(),
                };
                let close = |a: &Tensor, b: &Tensor, what: &str| {
                    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    assert_eq!(a.len(), b.len());
                    for (i, (p, q)) in a.iter().zip(&b).enumerate() {
                        assert!(
                            (p - q).abs() <= 2e-5 * (1.0 + q.abs()),
                            "{act:?} {rows}×{fan_in}→{fan_out} {what}[{i}]: {p} vs {q}"
                        );
                    }
                };
                close(&fused, &generic, "y");
                let gf = (&fused * &upstream).unwrap().sum_all().unwrap().backward().unwrap();
                let gg = (&generic * &upstream).unwrap().sum_all().unwrap().backward().unwrap();
                for (v, what) in [(&x, "dx"), (&w, "dW"), (&b, "db")] {
                    close(gf.get(v.as_tensor()).unwrap(), gg.get(v.as_tensor()).unwrap(), what);
                }
            }
        }
    }

    /// A constant input gets no gradient computed, and the weight's gradient is unchanged.
    #[test]
    fn skips_the_input_gradient_of_a_constant() {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(values(12, 1), (3, 4), &dev).unwrap();
        let w = Var::from_vec(values(8, 2), (2, 4), &dev).unwrap();
        let b = Var::from_vec(values(2, 3), 2, &dev).unwrap();
        let y = linear(&x, w.as_tensor(), b.as_tensor(), Some(Activation::Tanh)).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(&x).is_none());
        assert_eq!(g.get(b.as_tensor()).unwrap().dims(), [2]);
    }

    /// f64 takes Candle's generic path and still agrees.
    #[test]
    fn other_dtypes_fall_back_to_generic_ops() {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(vec![0.5f64, -1.0, 2.0], (1, 3), &dev).unwrap();
        let w = Tensor::from_vec(vec![1.0f64, 2.0, 3.0, -1.0, 0.0, 1.0], (2, 3), &dev).unwrap();
        let b = Tensor::from_vec(vec![0.25f64, -0.5], 2, &dev).unwrap();
        let y = linear(&x, &w, &b, None).unwrap().to_vec2::<f64>().unwrap();
        assert_eq!(y, vec![vec![0.5 - 2.0 + 6.0 + 0.25, -0.5 + 2.0 - 0.5]]);
    }
}
