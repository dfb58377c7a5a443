//! A policy's separate actor and critic MLPs as one Candle op, forward and backward.
//!
//! CleanRL's actor-critic is two networks of the same depth over the same observations. As
//! per-layer ops ([`super::fused_linear`]) a train step of the 64 × 64 pair is twelve graph
//! nodes, each hidden layer's input gradient a `[B, 64]` tensor that Candle's backward
//! accumulates into a zeroed buffer (`GradStore::or_insert` then an add), each with its own
//! allocations. This op runs both networks layer by layer as one block-diagonal product:
//!
//! - the first layer reads the shared input once, both weight matrices stacked
//!   (`[x·Wᵃᵀ | x·Wᶜᵀ] = x·[Wᵃ; Wᶜ]ᵀ`);
//! - each later layer is the two diagonal blocks, each half of the activations times its
//!   own network's weights (the zero blocks are never computed);
//! - the output is `[B, k + 1]`: the actor's `k` head values, then the critic's value.
//!
//! The backward pass is the dense layer's (Goodfellow et al. 2016, *Deep Learning*, §6.5),
//! block by block: with `g'` the gradient times the activation's derivative,
//! `∂W = g'ᵀ·h`, `∂b = Σ_rows g'`, `∂h = g'·W`, the last through every layer but the first
//! (and into the input only when it carries a gradient: a convolutional torso's features).
//! The forward keeps each hidden layer's activations for it, so nothing is recomputed.
//!
//! The op takes the parameters as two flat tensors, every weight (then every bias) in layer
//! order, the actor's before the critic's, concatenated by Candle (`Tensor::cat`, whose
//! backward hands each parameter its slice of the gradient): the parameters stay the
//! policy's own named variables, so files, optimiser state and weight broadcasts are as
//! before. Only f32 on the CPU takes this path ([`applies`]); anything else runs the two
//! networks layer by layer, which gives the same values up to rounding.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor};

use super::fast_tanh::{cpu_f32, f32_of};
use super::matmul::{View, matmul, repeat_rows};
use super::mlp::{Activation, Mlp};
use crate::{HerdError, Result};

/// Whether `x`, `actor` and `critic` can take the fused op: f32 on the CPU, a 2-D input, two
/// networks of the same depth over the same input width, linear last layers.
pub(crate) fn applies(x: &Tensor, actor: &Mlp, critic: &Mlp) -> bool {
    let (a, c) = (actor.layers(), critic.layers());
    x.device().is_cpu()
        && x.dtype() == DType::F32
        && x.rank() == 2
        && !a.is_empty()
        && a.len() == c.len()
        && !actor.activate_last()
        && !critic.activate_last()
        && actor.activation() == critic.activation()
        && a.iter().chain(c).all(|l| l.weight().dtype() == DType::F32 && l.bias().is_some())
}

/// `[actor(x) | critic(x)]`, `[B, k + v]` for `x` `[B, in]` (see the module doc). Call only
/// where [`applies`] holds.
pub(crate) fn forward(x: &Tensor, actor: &Mlp, critic: &Mlp) -> Result<Tensor> {
    let mut shapes = Vec::with_capacity(actor.layers().len());
    let (mut weights, mut biases) = (Vec::new(), Vec::new());
    for (a, c) in actor.layers().iter().zip(critic.layers()) {
        let (oa, ia) = a.weight().dims2()?;
        let (oc, ic) = c.weight().dims2()?;
        shapes.push(LayerShape { ia, ic, oa, oc });
        for l in [a, c] {
            weights.push(l.weight().flatten_all()?);
            let b =
                l.bias().ok_or_else(|| HerdError::shape("fused_pair::forward", "a layer without a bias"))?;
            biases.push(b.clone());
        }
    }
    let op = FusedPair { shapes, act: actor.activation(), saved: Mutex::new(Vec::new()) };
    op.check(x.dim(1)?)?;
    let w = Tensor::cat(&weights, 0)?;
    let b = Tensor::cat(&biases, 0)?;
    Ok(x.contiguous()?.apply_op3(&w, &b, op)?)
}

/// One layer of the pair: the actor's and the critic's input and output widths.
#[derive(Debug, Clone, Copy)]
struct LayerShape {
    ia: usize,
    ic: usize,
    oa: usize,
    oc: usize,
}

impl LayerShape {
    fn out(&self) -> usize {
        self.oa + self.oc
    }
}

struct FusedPair {
    shapes: Vec<LayerShape>,
    act: Activation,
    /// Each hidden layer's activations `[B, oa + oc]`, written by the forward pass for the
    /// backward one.
    saved: Mutex<Vec<Vec<f32>>>,
}

impl FusedPair {
    /// The widths chain: the first layer reads `input` features in both networks, each later
    /// layer its own network's previous width.
    fn check(&self, input: usize) -> Result<()> {
        let mut prev: Option<LayerShape> = None;
        for s in &self.shapes {
            let fits = match prev {
                None => s.ia == input && s.ic == input,
                Some(p) => s.ia == p.oa && s.ic == p.oc,
            };
            if !fits {
                return Err(HerdError::shape(
                    "fused_pair",
                    format!("layer widths do not chain: {:?}", self.shapes),
                ));
            }
            prev = Some(*s);
        }
        Ok(())
    }

    /// Offsets of layer `l`'s actor weights, critic weights, actor bias and critic bias in
    /// the flat parameter tensors.
    fn offsets(&self) -> Vec<(usize, usize, usize, usize)> {
        let (mut w, mut b) = (0, 0);
        self.shapes
            .iter()
            .map(|s| {
                let o = (w, w + s.oa * s.ia, b, b + s.oa);
                w += s.oa * s.ia + s.oc * s.ic;
                b += s.out();
                o
            })
            .collect()
    }
}

/// The two diagonal blocks of one layer, `dst[:, ..oa] (+)= lhs_a · rhs_a` and
/// `dst[:, oa..] (+)= lhs_c · rhs_c`, the halves `(lhs, rhs)` given as views and shapes.
struct Blocks<'a> {
    rows: usize,
    dst_rs: usize,
    actor: (usize, usize, View<'a>, View<'a>),
    critic: (usize, usize, View<'a>, View<'a>),
}

impl Blocks<'_> {
    /// Runs both products; `split` is where the critic's columns start in `dst`.
    fn run(&self, dst: &mut [f32], split: usize, accumulate: bool) {
        let (n, k, l, r) = self.actor;
        matmul((self.rows, n, k), dst, (self.dst_rs, 1), accumulate, l, r);
        let (n, k, l, r) = self.critic;
        matmul((self.rows, n, k), &mut dst[split..], (self.dst_rs, 1), accumulate, l, r);
    }
}

/// The columns from `from` on of a row-major buffer with row stride `rs`, as a view.
fn cols(data: &[f32], from: usize, rs: usize) -> View<'_> {
    View { data: &data[from..], rs, cs: 1 }
}

impl CustomOp3 for FusedPair {
    fn name(&self) -> &'static str {
        "herd-fused-pair"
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
        let (x, w, b) = (f32_of(sx, lx, "x")?, f32_of(sw, lw, "weights")?, f32_of(sb, lb, "biases")?);
        let (rows, input) = lx.shape().dims2()?;
        self.check(input).map_err(candle_core::Error::wrap)?;
        let offsets = self.offsets();
        let last = self.shapes.len() - 1;
        let mut saved = Vec::with_capacity(last);
        let mut y = Vec::new();
        for (l, (s, &(wa, wc, ba, bc))) in self.shapes.iter().zip(&offsets).enumerate() {
            let out = s.out();
            let bias: Vec<f32> = b[ba..ba + s.oa].iter().chain(&b[bc..bc + s.oc]).copied().collect();
            y = repeat_rows(&bias, rows);
            if l == 0 {
                // Both networks read x: one product with the stacked weights [Wᵃ; Wᶜ].
                let stacked = View::transposed(&w[wa..wc + s.oc * s.ic], input);
                matmul((rows, out, input), &mut y, (out, 1), true, View::rows(x, input), stacked);
            } else {
                let h: &Vec<f32> = &saved[l - 1];
                let prev = s.ia + s.ic;
                Blocks {
                    rows,
                    dst_rs: out,
                    actor: (s.oa, s.ia, cols(h, 0, prev), View::transposed(&w[wa..wa + s.oa * s.ia], s.ia)),
                    critic: (
                        s.oc,
                        s.ic,
                        cols(h, s.ia, prev),
                        View::transposed(&w[wc..wc + s.oc * s.ic], s.ic),
                    ),
                }
                .run(&mut y, s.oa, true);
            }
            if l < last {
                self.act.apply_in_place(&mut y);
                saved.push(std::mem::take(&mut y));
            }
        }
        let out = self.shapes[last].out();
        *self.saved.lock().map_err(|_| candle_core::Error::Msg("herd-fused-pair: poisoned".into()))? = saved;
        Ok((CpuStorage::F32(y), Shape::from((rows, out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (rows, input) = x.dims2()?;
        let dev = x.device();
        let grad = grad_res.contiguous()?;
        let (g_store, g_layout) = grad.storage_and_layout();
        let (x_store, x_layout) = x.storage_and_layout();
        let (w_store, w_layout) = w.storage_and_layout();
        let g = cpu_f32(&g_store, g_layout, "gradient")?;
        let (xv, wv) = (cpu_f32(&x_store, x_layout, "x")?, cpu_f32(&w_store, w_layout, "weights")?);
        let saved =
            self.saved.lock().map_err(|_| candle_core::Error::Msg("herd-fused-pair: poisoned".into()))?;
        if saved.len() + 1 != self.shapes.len() {
            candle_core::bail!("herd-fused-pair: backward without its forward pass's activations");
        }
        let offsets = self.offsets();
        let mut dw = vec![0.0f32; w.elem_count()];
        let mut db = vec![0.0f32; b.elem_count()];
        // The gradient at the current layer's output, times its activation's derivative.
        let mut gp = g.to_vec();
        let mut dx = None;
        for l in (0..self.shapes.len()).rev() {
            let s = self.shapes[l];
            let (wa, wc, ba, bc) = offsets[l];
            let out = s.out();
            if l + 1 < self.shapes.len() {
                self.act.grad_in_place(&mut gp, &saved[l]);
            }
            for row in gp.chunks_exact(out) {
                db[ba..ba + s.oa].iter_mut().zip(&row[..s.oa]).for_each(|(d, &v)| *d += v);
                db[bc..bc + s.oc].iter_mut().zip(&row[s.oa..]).for_each(|(d, &v)| *d += v);
            }
            // g'ᵀ of one network: [o, r] at r·out + o, from its first column.
            let gt = |from: usize| View { data: &gp[from..], rs: 1, cs: out };
            if l == 0 {
                // ∂[Wᵃ; Wᶜ] = g'ᵀ·x, one product; ∂x = g'·[Wᵃ; Wᶜ] when x needs it.
                let end = wc + s.oc * s.ic;
                matmul((out, input, rows), &mut dw[wa..end], (input, 1), false, gt(0), View::rows(xv, input));
                if x.track_op() {
                    let mut d = vec![0.0f32; rows * input];
                    let stacked = View::rows(&wv[wa..end], input);
                    matmul((rows, input, out), &mut d, (input, 1), false, View::rows(&gp, out), stacked);
                    dx = Some(Tensor::from_vec(d, (rows, input), dev)?);
                }
                break;
            }
            let h = &saved[l - 1];
            let prev = s.ia + s.ic;
            matmul(
                (s.oa, s.ia, rows),
                &mut dw[wa..wa + s.oa * s.ia],
                (s.ia, 1),
                false,
                gt(0),
                cols(h, 0, prev),
            );
            matmul(
                (s.oc, s.ic, rows),
                &mut dw[wc..wc + s.oc * s.ic],
                (s.ic, 1),
                false,
                gt(s.oa),
                cols(h, s.ia, prev),
            );
            // ∂h of the layer below, both halves: g'ᵃ·Wᵃ | g'ᶜ·Wᶜ.
            let mut dh = vec![0.0f32; rows * prev];
            Blocks {
                rows,
                dst_rs: prev,
                actor: (s.ia, s.oa, cols(&gp, 0, out), View::rows(&wv[wa..wa + s.oa * s.ia], s.ia)),
                critic: (s.ic, s.oc, cols(&gp, s.oa, out), View::rows(&wv[wc..wc + s.oc * s.ic], s.ic)),
            }
            .run(&mut dh, s.ia, false);
            gp = dh;
        }
        Ok((
            dx,
            Some(Tensor::from_vec(dw, w.elem_count(), dev)?),
            Some(Tensor::from_vec(db, b.elem_count(), dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use candle_core::{Device, Var};
    use rand::SeedableRng;

    use super::*;
    use crate::policy::mlp::MlpInit;
    use crate::policy::params::ParamStore;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        crate::policy::matmul::tests::values(n, seed).into_iter().map(|v| v * 0.8).collect()
    }

    /// Candle's own generic ops (matmul, broadcast add, tanh/relu) over the same parameters:
    /// the reference the fused op is checked against.
    fn generic(x: &Tensor, mlp: &Mlp) -> Tensor {
        let n = mlp.layers().len();
        let mut h = x.clone();
        for (i, l) in mlp.layers().iter().enumerate() {
            h = h.matmul(&l.weight().t().unwrap()).unwrap().broadcast_add(l.bias().unwrap()).unwrap();
            if i + 1 < n {
                h = match mlp.activation() {
                    Activation::Tanh => h.tanh().unwrap(),
                    Activation::Relu => h.relu().unwrap(),
                };
            }
        }
        h
    }

    /// Output and every gradient (each parameter's and the input's) against Candle's generic
    /// ops, for depths 1–3, widths the matmul loops and gemm take, both activations, and
    /// heads of one to three outputs.
    #[test]
    fn matches_candles_generic_ops_and_their_gradients() {
        let cases: [(&[usize], usize, usize, Activation); 6] = [
            (&[4, 64, 64], 2, 1, Activation::Tanh),
            (&[3, 5], 3, 1, Activation::Tanh),
            (&[6], 2, 1, Activation::Tanh),
            (&[10, 33, 9, 17], 1, 2, Activation::Relu),
            (&[2, 40, 40], 4, 1, Activation::Relu),
            (&[64, 64], 6, 1, Activation::Tanh),
        ];
        for (case, &(sizes, k, v, act)) in cases.iter().enumerate() {
            for (rows, track_x) in [(1usize, false), (37, true), (256, false)] {
                let dev = Device::Cpu;
                let mut params = ParamStore::new();
                let mut rng = rand::rngs::StdRng::seed_from_u64(case as u64);
                let mlp = |params: &mut ParamStore, rng: &mut rand::rngs::StdRng, prefix, out| {
                    let mut s = sizes.to_vec();
                    s.push(out);
                    let init = MlpInit {
                        prefix,
                        sizes: &s,
                        activation: act,
                        hidden_gain: 1.4,
                        out_gain: 1.0,
                        activate_last: false,
                    };
                    Mlp::new(params, init, rng).unwrap()
                };
                let actor = mlp(&mut params, &mut rng, "actor", k);
                let critic = mlp(&mut params, &mut rng, "critic", v);
                // Non-zero biases, so that their gradients and offsets are exercised.
                for (i, (_, var)) in params.iter().enumerate() {
                    if var.rank() == 1 {
                        var.set(
                            &Tensor::from_vec(
                                values(var.elem_count(), 50 + i as u32),
                                var.elem_count(),
                                &dev,
                            )
                            .unwrap(),
                        )
                        .unwrap();
                    }
                }
                let input = values(rows * sizes[0], 1);
                let xv = Var::from_vec(input.clone(), (rows, sizes[0]), &dev).unwrap();
                let x = if track_x {
                    xv.as_tensor().clone()
                } else {
                    Tensor::from_vec(input, (rows, sizes[0]), &dev).unwrap()
                };
                assert!(applies(&x, &actor, &critic));
                let fused = forward(&x, &actor, &critic).unwrap();
                let reference = Tensor::cat(&[generic(&x, &actor), generic(&x, &critic)], 1).unwrap();
                let upstream = Tensor::from_vec(values(rows * (k + v), 4), (rows, k + v), &dev).unwrap();
                let close = |a: &Tensor, b: &Tensor, what: &str| {
                    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    assert_eq!(a.len(), b.len(), "case {case} rows {rows} {what}");
                    for (i, (p, q)) in a.iter().zip(&b).enumerate() {
                        assert!(
                            (p - q).abs() <= 3e-5 * (1.0 + q.abs()),
                            "case {case} rows {rows} {what}[{i}]: {p} vs {q}"
                        );
                    }
                };
                close(&fused, &reference, "output");
                let gf = (&fused * &upstream).unwrap().sum_all().unwrap().backward().unwrap();
                let gg = (&reference * &upstream).unwrap().sum_all().unwrap().backward().unwrap();
                for (name, var) in params.iter() {
                    let (a, b) = (gf.get(var.as_tensor()), gg.get(var.as_tensor()));
                    close(a.unwrap(), b.unwrap(), name);
                }
                if track_x {
                    close(gf.get(xv.as_tensor()).unwrap(), gg.get(xv.as_tensor()).unwrap(), "dx");
                } else {
                    assert!(gf.get(xv.as_tensor()).is_none());
                }
            }
        }
    }
}
