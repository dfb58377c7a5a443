//! An LSTM core (Hochreiter & Schmidhuber 1997, with the forget gate of Gers et al. 2000) in
//! PyTorch's `LSTMCell` conventions, so that its weights mean what PyTorch's do:
//!
//! ```text
//! [i, f, g, o] = x·W_ihᵀ + b_ih + h·W_hhᵀ + b_hh        (gate order i, f, g, o; W_ih [4H × in])
//! c' = σ(f) ⊙ c + σ(i) ⊙ tanh(g)
//! h' = σ(o) ⊙ tanh(c')
//! ```
//!
//! IMPALA's agents put one between the torso and the heads (Espeholt et al. 2018, fig. 3).
//! Weights start orthogonal with gain 1 and biases at 0, as CleanRL's `ppo_atari_lstm.py` does.
//!
//! The gates' nonlinearities and the state update run as one fused Candle op
//! ([`LstmPointwise`], forward and backward each one loop over the batch) after the two
//! matmuls: Candle's per-op overhead, not arithmetic, is what a step of a small LSTM costs.
//! σ(x) is computed as ½ + ½·tanh(x/2) with herd's vectorised tanh (absolute error < 3e-7).
//!
//! [`CoreState`] is what an actor carries per environment: `h` and `c`, each `[B × H]`
//! row-major, zeroed where an episode starts.

use candle_core::{CpuStorage, CustomOp2, Device, Layout, Shape, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::init::orthogonal;
use super::params::ParamStore;
use crate::{HerdError, Result};

/// The recurrent core of a policy (`policy.recurrent` in a config).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecurrentSpec {
    /// The core's kind; `lstm` is the one there is.
    pub kind: RecurrentKind,
    /// Width H of `h` and `c`.
    pub hidden: usize,
}

/// Kinds of recurrent core.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RecurrentKind {
    /// Long short-term memory, PyTorch's gate order.
    Lstm,
}

/// One environment batch's recurrent state: `h` and `c`, each `[B × H]` row-major.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CoreState {
    /// Environments B.
    pub b: usize,
    /// Width H.
    pub hidden: usize,
    /// `[B × H]` hidden state.
    pub h: Vec<f32>,
    /// `[B × H]` cell state.
    pub c: Vec<f32>,
}

impl CoreState {
    /// The zero state of `b` environments (what every episode starts from).
    pub fn zeros(b: usize, hidden: usize) -> Self {
        Self { b, hidden, h: vec![0.0; b * hidden], c: vec![0.0; b * hidden] }
    }

    /// Zeroes the state of every environment whose episode ended (`terminated` or
    /// `truncated`): its next observation starts a new one.
    pub fn reset_finished(&mut self, terminated: &[bool], truncated: &[bool]) {
        let hd = self.hidden;
        for (i, (&te, &tr)) in terminated.iter().zip(truncated).enumerate().take(self.b) {
            if te || tr {
                self.h[i * hd..(i + 1) * hd].fill(0.0);
                self.c[i * hd..(i + 1) * hd].fill(0.0);
            }
        }
    }

    /// The state of the environments `cols`, in that order.
    pub fn select(&self, cols: impl ExactSizeIterator<Item = usize>) -> Self {
        let hd = self.hidden;
        let mut out = Self { b: cols.len(), hidden: hd, h: Vec::new(), c: Vec::new() };
        for j in cols {
            out.h.extend_from_slice(&self.h[j * hd..(j + 1) * hd]);
            out.c.extend_from_slice(&self.c[j * hd..(j + 1) * hd]);
        }
        out
    }

    /// The state as one `[2 × B × H]` block (`h` then `c`), its wire and rollout form.
    pub fn write_flat(&self, out: &mut Vec<f32>) {
        out.clear();
        out.extend_from_slice(&self.h);
        out.extend_from_slice(&self.c);
    }

    /// Sets the state from a `[2 × B × H]` block written by [`CoreState::write_flat`].
    pub fn read_flat(&mut self, flat: &[f32]) -> Result<()> {
        let n = self.b * self.hidden;
        if flat.len() != 2 * n {
            return Err(HerdError::shape(
                "CoreState::read_flat",
                format!("{} values for 2 × {} × {}", flat.len(), self.b, self.hidden),
            ));
        }
        self.h.copy_from_slice(&flat[..n]);
        self.c.copy_from_slice(&flat[n..]);
        Ok(())
    }
}

/// An LSTM cell's parameters.
#[derive(Debug, Clone)]
pub struct LstmCell {
    /// `[4H × in]`.
    w_ih: Tensor,
    /// `[4H × H]`.
    w_hh: Tensor,
    /// `[4H]`.
    b_ih: Tensor,
    /// `[4H]`.
    b_hh: Tensor,
    hidden: usize,
}

impl LstmCell {
    /// A cell from `input` to `hidden` units, registered in `params` as `{prefix}.weight_ih`,
    /// `.weight_hh`, `.bias_ih`, `.bias_hh` (PyTorch's names and shapes).
    pub fn new<R: Rng + ?Sized>(
        params: &mut ParamStore,
        prefix: &str,
        input: usize,
        hidden: usize,
        rng: &mut R,
    ) -> Result<Self> {
        let g = 4 * hidden;
        let w_ih = params.add(format!("{prefix}.weight_ih"), orthogonal(rng, g, input, 1.0), &[g, input])?;
        let w_hh =
            params.add(format!("{prefix}.weight_hh"), orthogonal(rng, g, hidden, 1.0), &[g, hidden])?;
        let b_ih = params.add(format!("{prefix}.bias_ih"), vec![0.0; g], &[g])?;
        let b_hh = params.add(format!("{prefix}.bias_hh"), vec![0.0; g], &[g])?;
        Ok(Self { w_ih, w_hh, b_ih, b_hh, hidden })
    }

    /// A cell of the given weights, PyTorch's shapes: `w_ih` `[4H × in]`, `w_hh` `[4H × H]`,
    /// `b_ih` and `b_hh` `[4H]` (trainable when they are [`candle_core::Var`]s' tensors).
    pub fn from_tensors(w_ih: Tensor, w_hh: Tensor, b_ih: Tensor, b_hh: Tensor) -> Result<Self> {
        let (g, hidden) = w_hh.dims2()?;
        if g != 4 * hidden || w_ih.dim(0)? != g || b_ih.dims1()? != g || b_hh.dims1()? != g {
            return Err(HerdError::shape(
                "LstmCell::from_tensors",
                format!(
                    "weight_ih {:?}, weight_hh {:?}, biases {:?} and {:?}",
                    w_ih.dims(),
                    w_hh.dims(),
                    b_ih.dims(),
                    b_hh.dims()
                ),
            ));
        }
        Ok(Self { w_ih, w_hh, b_ih, b_hh, hidden })
    }

    /// Width H.
    pub fn hidden(&self) -> usize {
        self.hidden
    }

    /// The input half of every gate, `x·W_ihᵀ + b_ih + b_hh` for `x` `[N × in]`: one matmul
    /// for a whole sequence, before the steps that need the previous `h`.
    pub fn project_input(&self, x: &Tensor) -> Result<Tensor> {
        let bias = (&self.b_ih + &self.b_hh)?;
        Ok(x.matmul(&self.w_ih.t()?)?.broadcast_add(&bias)?)
    }

    /// One step from projected inputs `xp` `[B × 4H]` and the state `h`, `c` `[B × H]`:
    /// the new `(h', c')`.
    pub fn step(&self, xp: &Tensor, h: &Tensor, c: &Tensor) -> Result<(Tensor, Tensor)> {
        let gates = (xp + h.matmul(&self.w_hh.t()?)?)?;
        let out = gates.contiguous()?.apply_op2(&c.contiguous()?, LstmPointwise)?;
        Ok((out.get(0)?, out.get(1)?))
    }

    /// One step of `x` `[B × in]` from `state`, which it advances; returns `h'` `[B × H]`.
    pub fn step_state(&self, x: &Tensor, state: &mut CoreState) -> Result<Tensor> {
        let b = x.dim(0)?;
        if state.b != b || state.hidden != self.hidden {
            return Err(HerdError::shape(
                "LstmCell::step_state",
                format!("a {} × {} state for a batch of {b} and H = {}", state.b, state.hidden, self.hidden),
            ));
        }
        let dev = Device::Cpu;
        let h = Tensor::from_slice(&state.h, (b, self.hidden), &dev)?;
        let c = Tensor::from_slice(&state.c, (b, self.hidden), &dev)?;
        let (h2, c2) = self.step(&self.project_input(x)?, &h, &c)?;
        super::with_f32_slice(&h2, |v| state.h.copy_from_slice(v))?;
        super::with_f32_slice(&c2, |v| state.c.copy_from_slice(v))?;
        Ok(h2)
    }

    /// Unrolls a time-major sequence: `x` `[S·B × in]` (row `s·B + j` is step `s` of
    /// sequence `j`), from `h0`, `c0` `[B × H]`, with the state zeroed before step `s` of
    /// sequence `j` where `starts[s·B + j]` (an episode starts there). Returns every step's
    /// `h` and `c`, each `[S·B × H]`, with gradients through the whole unroll (truncated BPTT
    /// at the sequence's ends).
    pub fn unroll(&self, x: &Tensor, h0: &Tensor, c0: &Tensor, starts: &[bool]) -> Result<(Tensor, Tensor)> {
        let b = h0.dim(0)?;
        let n = x.dim(0)?;
        if b == 0 || !n.is_multiple_of(b) || starts.len() != n {
            return Err(HerdError::shape(
                "LstmCell::unroll",
                format!("{n} input rows, {} start flags, {b} sequences", starts.len()),
            ));
        }
        let s_len = n / b;
        let xp = self.project_input(x)?;
        let dev = Device::Cpu;
        let (mut h, mut c) = (h0.clone(), c0.clone());
        let (mut hs, mut cs) = (Vec::with_capacity(s_len), Vec::with_capacity(s_len));
        for s in 0..s_len {
            let row = &starts[s * b..(s + 1) * b];
            if row.iter().any(|&x| x) {
                let keep: Vec<f32> = row.iter().map(|&st| if st { 0.0 } else { 1.0 }).collect();
                let keep = Tensor::from_vec(keep, (b, 1), &dev)?;
                h = h.broadcast_mul(&keep)?;
                c = c.broadcast_mul(&keep)?;
            }
            let (h2, c2) = self.step(&xp.narrow(0, s * b, b)?, &h, &c)?;
            hs.push(h2.clone());
            cs.push(c2.clone());
            (h, c) = (h2, c2);
        }
        Ok((Tensor::cat(&hs, 0)?, Tensor::cat(&cs, 0)?))
    }
}

/// σ(x) = ½ + ½·tanh(x/2).
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    0.5 + 0.5 * super::fast_tanh::tanh_f32(0.5 * x)
}

/// The pointwise part of an LSTM step, fused: from the gate pre-activations `[B × 4H]` (i, f,
/// g, o) and `c` `[B × H]` to `[2 × B × H]`, `h'` then `c'`. Its backward pass recomputes the
/// gates from the pre-activations.
#[derive(Debug)]
pub struct LstmPointwise;

impl CustomOp2 for LstmPointwise {
    fn name(&self) -> &'static str {
        "herd-lstm-pointwise"
    }

    fn cpu_fwd(
        &self,
        gates: &CpuStorage,
        lg: &Layout,
        c: &CpuStorage,
        lc: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, hd) = lc.shape().dims2()?;
        if lg.shape().dims2()? != (b, 4 * hd) {
            candle_core::bail!("herd-lstm-pointwise: gates {:?} for a state {:?}", lg.shape(), lc.shape());
        }
        let (CpuStorage::F32(g), CpuStorage::F32(c)) = (gates, c) else {
            candle_core::bail!("herd-lstm-pointwise: only f32 is supported");
        };
        let (g, c) = (super::fast_tanh::contiguous(g, lg)?, super::fast_tanh::contiguous(c, lc)?);
        let mut out = vec![0.0f32; 2 * b * hd];
        let (h_out, c_out) = out.split_at_mut(b * hd);
        #[cfg(target_arch = "x86_64")]
        if super::fast_tanh::has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA, checked just above.
            unsafe { wide::pointwise_fwd(g, c, h_out, c_out, hd) };
        } else {
            pointwise_fwd(g, c, h_out, c_out, hd);
        }
        #[cfg(not(target_arch = "x86_64"))]
        pointwise_fwd(g, c, h_out, c_out, hd);
        Ok((CpuStorage::F32(out), Shape::from_dims(&[2, b, hd])))
    }

    fn bwd(
        &self,
        gates: &Tensor,
        c: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, hd) = c.dims2()?;
        let (g, c0, res, grad) =
            (gates.contiguous()?, c.contiguous()?, res.contiguous()?, grad_res.contiguous()?);
        let view = |t: &Tensor| -> candle_core::Result<Vec<f32>> { t.flatten_all()?.to_vec1::<f32>() };
        let (g, c0, res, grad) = (view(&g)?, view(&c0)?, view(&res)?, view(&grad)?);
        let (c2, dh, dc_in) = (&res[b * hd..], &grad[..b * hd], &grad[b * hd..]);
        let mut dg = vec![0.0f32; b * 4 * hd];
        let mut dc = vec![0.0f32; b * hd];
        #[cfg(target_arch = "x86_64")]
        if super::fast_tanh::has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA, checked just above.
            unsafe { wide::pointwise_bwd(&g, &c0, c2, dh, dc_in, &mut dg, &mut dc, hd) };
        } else {
            pointwise_bwd(&g, &c0, c2, dh, dc_in, &mut dg, &mut dc, hd);
        }
        #[cfg(not(target_arch = "x86_64"))]
        pointwise_bwd(&g, &c0, c2, dh, dc_in, &mut dg, &mut dc, hd);
        let dev = c.device();
        Ok((Some(Tensor::from_vec(dg, (b, 4 * hd), dev)?), Some(Tensor::from_vec(dc, (b, hd), dev)?)))
    }
}

/// The forward pass of [`LstmPointwise`] over whole rows: `c' = σ(f)·c + σ(i)·tanh(g)` and
/// `h' = σ(o)·tanh(c')`. Compiled at the CPU's vector width with FMA by [`wide`] where it has
/// them (the scalar fallback gives the same bits: see [`super::fast_tanh::tanh_f32`]).
#[inline(always)]
fn pointwise_fwd(g: &[f32], c: &[f32], h_out: &mut [f32], c_out: &mut [f32], hd: usize) {
    let rows = h_out.chunks_exact_mut(hd).zip(c_out.chunks_exact_mut(hd)).zip(c.chunks_exact(hd));
    for (gr, ((hr, cr), c0)) in g.chunks_exact(4 * hd).zip(rows) {
        let (ai, rest) = gr.split_at(hd);
        let (af, rest) = rest.split_at(hd);
        let (ag, ao) = rest.split_at(hd);
        // Iterators, not indices: no bounds checks, so the loops vectorise.
        for ((((c2, &c0), &ai), &af), &ag) in cr.iter_mut().zip(c0).zip(ai).zip(af).zip(ag) {
            *c2 = sigmoid(af) * c0 + sigmoid(ai) * super::fast_tanh::tanh_f32(ag);
        }
        for ((h2, &c2), &ao) in hr.iter_mut().zip(cr.iter()).zip(ao) {
            *h2 = sigmoid(ao) * super::fast_tanh::tanh_f32(c2);
        }
    }
}

/// The backward pass of [`LstmPointwise`]: the gate and cell-state gradients from the
/// pre-activations, `c`, `c'` and the gradients of `h'` and `c'`, as [`pointwise_fwd`].
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn pointwise_bwd(
    g: &[f32],
    c0: &[f32],
    c2: &[f32],
    dh: &[f32],
    dc_in: &[f32],
    dg: &mut [f32],
    dc: &mut [f32],
    hd: usize,
) {
    for r in 0..dc.len() / hd {
        let (gr, dgr) = (&g[r * 4 * hd..(r + 1) * 4 * hd], &mut dg[r * 4 * hd..(r + 1) * 4 * hd]);
        let (ai, rest) = gr.split_at(hd);
        let (af, rest) = rest.split_at(hd);
        let (ag, ao) = rest.split_at(hd);
        let (dai, rest) = dgr.split_at_mut(hd);
        let (daf, rest) = rest.split_at_mut(hd);
        let (dag, dao) = rest.split_at_mut(hd);
        let row = r * hd..(r + 1) * hd;
        let (c0, c2, dh, dc_in, dc) =
            (&c0[row.clone()], &c2[row.clone()], &dh[row.clone()], &dc_in[row.clone()], &mut dc[row]);
        for k in 0..hd {
            let (i, f) = (sigmoid(ai[k]), sigmoid(af[k]));
            let (gg, o) = (super::fast_tanh::tanh_f32(ag[k]), sigmoid(ao[k]));
            let tc = super::fast_tanh::tanh_f32(c2[k]);
            let dc2 = dc_in[k] + dh[k] * o * (1.0 - tc * tc);
            dai[k] = dc2 * gg * i * (1.0 - i);
            daf[k] = dc2 * c0[k] * f * (1.0 - f);
            dag[k] = dc2 * i * (1.0 - gg * gg);
            dao[k] = dh[k] * tc * o * (1.0 - o);
            dc[k] = dc2 * f;
        }
    }
}

/// The pointwise passes compiled for AVX2 and FMA (the same operations, rounded the same way).
#[cfg(target_arch = "x86_64")]
mod wide {
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn pointwise_fwd(g: &[f32], c: &[f32], h_out: &mut [f32], c_out: &mut [f32], hd: usize) {
        super::pointwise_fwd(g, c, h_out, c_out, hd)
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn pointwise_bwd(
        g: &[f32],
        c0: &[f32],
        c2: &[f32],
        dh: &[f32],
        dc_in: &[f32],
        dg: &mut [f32],
        dc: &mut [f32],
        hd: usize,
    ) {
        super::pointwise_bwd(g, c0, c2, dh, dc_in, dg, dc, hd)
    }
}
