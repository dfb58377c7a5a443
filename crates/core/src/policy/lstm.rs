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
//! A learner's unroll goes further: the input projection of the whole sequence (one product)
//! and all its steps, forward and backward through time, are one op (`LstmUnroll`) around
//! the same pointwise kernels.
//! σ(x) is computed as ½ + ½·tanh(x/2) with herd's vectorised tanh (absolute error < 3e-7).
//!
//! [`CoreState`] is what an actor carries per environment: `h` and `c`, each `[B × H]`
//! row-major, zeroed where an episode starts.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Device, Layout, Shape, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::fast_tanh::{cpu_f32, f32_of};
use super::fused_linear::linear;
use super::init::orthogonal;
use super::matmul::{View, matmul, repeat_rows};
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

    /// The input half of every gate, `x·W_ihᵀ + b_ih + b_hh` for `x` `[N × in]`: one product
    /// ([`linear`], herd's products, as [`LstmCell::unroll`] uses) for all the rows, before
    /// the steps that need the previous `h`.
    pub fn project_input(&self, x: &Tensor) -> Result<Tensor> {
        let bias = (&self.b_ih + &self.b_hh)?;
        linear(x, &self.w_ih, &bias, None)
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
    ///
    /// CPU f32 tensors take `LstmUnroll`, one op over all the steps; anything else takes
    /// one [`LstmCell::step`] (a few Candle ops) per time step as before, which gives the same
    /// values up to the products' rounding (its [`LstmPointwise`] is CPU f32 only too, so
    /// other devices and dtypes fail there as they did).
    pub fn unroll(&self, x: &Tensor, h0: &Tensor, c0: &Tensor, starts: &[bool]) -> Result<(Tensor, Tensor)> {
        let b = h0.dim(0)?;
        let n = x.dim(0)?;
        let state_fits = h0.dims() == [b, self.hidden] && c0.dims() == [b, self.hidden];
        if b == 0 || !n.is_multiple_of(b) || starts.len() != n || !state_fits {
            return Err(HerdError::shape(
                "LstmCell::unroll",
                format!(
                    "{n} input rows, {} start flags, h0 {:?} and c0 {:?} for H = {}",
                    starts.len(),
                    h0.dims(),
                    c0.dims(),
                    self.hidden
                ),
            ));
        }
        let f32_cpu = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
        let weights = [&self.w_ih, &self.w_hh, &self.b_ih, &self.b_hh];
        if !(f32_cpu(x) && x.rank() == 2 && weights.iter().all(|w| f32_cpu(w)) && f32_cpu(h0) && f32_cpu(c0))
        {
            return self.unroll_per_step(&self.project_input(x)?, h0, c0, starts);
        }
        // Packed as the op takes them: [W_ih | W_hh] and (b_ih + b_hh, h0, c0).
        let w = Tensor::cat(&[&self.w_ih, &self.w_hh], 1)?;
        let bias = (&self.b_ih + &self.b_hh)?;
        let packed = Tensor::cat(&[&bias, &h0.flatten_all()?, &c0.flatten_all()?], 0)?;
        let op = LstmUnroll { batch: b, starts: starts.to_vec(), gates: Mutex::new(Vec::new()) };
        let out = x.contiguous()?.apply_op3(&w, &packed, op)?;
        Ok((out.get(0)?, out.get(1)?))
    }

    /// [`LstmCell::unroll`] from the projected inputs `xp` `[S·B × 4H]`, one [`LstmCell::step`]
    /// (a handful of Candle ops) per time step: the path of devices and dtypes that
    /// [`LstmUnroll`] does not take.
    fn unroll_per_step(
        &self,
        xp: &Tensor,
        h0: &Tensor,
        c0: &Tensor,
        starts: &[bool],
    ) -> Result<(Tensor, Tensor)> {
        let b = h0.dim(0)?;
        let s_len = xp.dim(0)? / b;
        let dev = h0.device();
        let (mut h, mut c) = (h0.clone(), c0.clone());
        let (mut hs, mut cs) = (Vec::with_capacity(s_len), Vec::with_capacity(s_len));
        for s in 0..s_len {
            let row = &starts[s * b..(s + 1) * b];
            if row.iter().any(|&x| x) {
                let keep: Vec<f32> = row.iter().map(|&st| if st { 0.0 } else { 1.0 }).collect();
                let keep = Tensor::from_vec(keep, (b, 1), dev)?.to_dtype(h.dtype())?;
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

/// A whole unroll as one Candle op, the input projection included: inputs `x` `[N × in]`
/// (all `N = S·B` rows, time-major), `W = [W_ih | W_hh]` `[4H × (in + H)]` and the packed
/// `(b_ih + b_hh, h0, c0)` `[4H + 2·B·H]`; output `[2 × N × H]`, every step's `h` then every
/// step's `c`, time-major as the input.
///
/// The forward pass projects every row at once, `xp = x·W_ihᵀ + b` (one product), then runs,
/// for each step `s`, with the state `(h, c)` zeroed in the rows `j` where `starts[s·B + j]`,
///
/// ```text
/// a_s = xp_s + h_{s-1}·W_hhᵀ              (one [B × H]·[H × 4H] product)
/// (h_s, c_s) = pointwise(a_s, c_{s-1})    (the kernel of LstmPointwise)
/// ```
///
/// and keeps the pre-activations `a` `[N × 4H]` for the backward pass, which is
/// backpropagation through time (Werbos 1990) truncated at the sequence's start, backwards
/// from the last step with the carried gradients `δh`, `δc` of the state after step `s`:
///
/// ```text
/// (δa_s, δc_{s-1}) = pointwise_bwd(a_s, c_{s-1}, c_s, ∂h_s + δh, ∂c_s + δc)
/// δh_{s-1} = δa_s·W_hh,   both zeroed in the rows where step s started an episode
/// ∂W_ih = δaᵀ·x   ∂W_hh = Σ_s δa_sᵀ·h_{s-1} = δaᵀ·H_prev   ∂b = Σ_rows δa   ∂x = δa·W_ih
/// ∂h0, ∂c0 = δh_{-1}, δc_{-1}
/// ```
///
/// where `H_prev` stacks each step's (reset) previous `h`. Taking `x` rather than the
/// projected `xp` keeps the `[N × 4H]` projection and its gradient out of Candle's graph
/// (each would be an allocation, and the gradient a zero fill and an add, per train step).
/// The products are [`super::matmul`]'s; every buffer is one per sequence or one per step's
/// batch, not one per step.
#[derive(Debug)]
struct LstmUnroll {
    /// Sequences B.
    batch: usize,
    /// `[N]`: whether row `s·B + j` starts an episode (its previous state counts as zero).
    starts: Vec<bool>,
    /// The forward pass's gate pre-activations `a` `[N × 4H]`, for the backward pass.
    gates: Mutex<Vec<f32>>,
}

/// The sizes of an [`LstmUnroll`]: rows N, sequences B, input features, units H.
#[derive(Debug, Clone, Copy)]
struct UnrollDims {
    n: usize,
    b: usize,
    input: usize,
    hd: usize,
}

impl UnrollDims {
    /// Gates per row, 4H.
    fn g4(&self) -> usize {
        4 * self.hd
    }

    /// Columns of `[W_ih | W_hh]`, in + H.
    fn wc(&self) -> usize {
        self.input + self.hd
    }
}

impl LstmUnroll {
    /// The sizes, from the three inputs' shapes checked against each other and the flags.
    fn dims(&self, x: &Shape, w: &Shape, packed: &Shape) -> candle_core::Result<UnrollDims> {
        let (n, input) = x.dims2()?;
        let (g4, wc) = w.dims2()?;
        let len = packed.dims1()?;
        let b = self.batch;
        let hd = wc.saturating_sub(input);
        if g4 != 4 * hd || len != g4 + 2 * b * hd || b == 0 || n % b != 0 || self.starts.len() != n {
            candle_core::bail!(
                "herd-lstm-unroll: x {x:?}, [weight_ih | weight_hh] {w:?}, packed bias and state \
                 {packed:?}, {b} sequences and {} start flags do not fit",
                self.starts.len()
            );
        }
        Ok(UnrollDims { n, b, input, hd })
    }
}

/// `W_ihᵀ` `[in × 4H]` inside the row-major `[W_ih | W_hh]` of `d.wc()` columns.
fn w_ih_t<'a>(w: &'a [f32], d: &UnrollDims) -> View<'a> {
    View { data: w, rs: 1, cs: d.wc() }
}

/// `W_hh` `[4H × H]` inside `[W_ih | W_hh]`, or its transpose.
fn w_hh_view<'a>(w: &'a [f32], d: &UnrollDims, transposed: bool) -> View<'a> {
    let (rs, cs) = if transposed { (1, d.wc()) } else { (d.wc(), 1) };
    View { data: &w[d.input..], rs, cs }
}

/// `prev`, a `[B × H]` state, as step `s` sees it: itself where no row of `starts` (that
/// step's flags) is set, else copied into `scratch` with those rows zeroed.
fn reset_rows<'a>(starts: &[bool], prev: &'a [f32], scratch: &'a mut [f32], hd: usize) -> &'a [f32] {
    if !starts.iter().any(|&st| st) {
        return prev;
    }
    scratch.copy_from_slice(prev);
    zero_rows(starts, scratch, hd);
    scratch
}

/// Zeroes the rows `j` of the `[B × H]` block `m` where `starts[j]`.
fn zero_rows(starts: &[bool], m: &mut [f32], hd: usize) {
    for (row, _) in m.chunks_exact_mut(hd).zip(starts).filter(|(_, st)| **st) {
        row.fill(0.0);
    }
}

impl CustomOp3 for LstmUnroll {
    fn name(&self) -> &'static str {
        "herd-lstm-unroll"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sp: &CpuStorage,
        lp: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = self.dims(lx.shape(), lw.shape(), lp.shape())?;
        let (x, w, packed) =
            (f32_of(sx, lx, "x")?, f32_of(sw, lw, "weights")?, f32_of(sp, lp, "bias and state")?);
        let UnrollDims { n, b, input, hd } = d;
        let (g4, bh) = (d.g4(), b * hd);
        let (bias, s0) = packed.split_at(g4);
        // xp[N×4H] = b + x·W_ihᵀ, the pre-activations before the recurrent half.
        let mut gates = repeat_rows(bias, n);
        matmul((n, g4, input), &mut gates, (g4, 1), true, View::rows(x, input), w_ih_t(w, &d));
        let w_hh_t = w_hh_view(w, &d, true);
        let mut out = vec![0.0f32; 2 * n * hd];
        let (h_all, c_all) = out.split_at_mut(n * hd);
        let mut scratch = vec![0.0f32; 2 * bh];
        let (h_scratch, c_scratch) = scratch.split_at_mut(bh);
        for s in 0..n / b {
            let starts = &self.starts[s * b..(s + 1) * b];
            let (h_done, h_rest) = h_all.split_at_mut(s * bh);
            let (c_done, c_rest) = c_all.split_at_mut(s * bh);
            let (h_prev, c_prev) = match s {
                0 => (&s0[..bh], &s0[bh..]),
                _ => (&h_done[(s - 1) * bh..], &c_done[(s - 1) * bh..]),
            };
            let h_prev = reset_rows(starts, h_prev, h_scratch, hd);
            let c_prev = reset_rows(starts, c_prev, c_scratch, hd);
            let a = &mut gates[s * b * g4..(s + 1) * b * g4];
            // a_s[B×4H] += h_{s-1}·W_hhᵀ.
            matmul((b, g4, hd), a, (g4, 1), true, View::rows(h_prev, hd), w_hh_t);
            fwd_rows(a, c_prev, &mut h_rest[..bh], &mut c_rest[..bh], hd);
        }
        match self.gates.lock() {
            Ok(mut kept) => *kept = gates,
            Err(_) => candle_core::bail!("herd-lstm-unroll: the kept pre-activations are poisoned"),
        }
        Ok((CpuStorage::F32(out), Shape::from_dims(&[2, n, hd])))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        packed: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.dims(x.shape(), w.shape(), packed.shape())?;
        let UnrollDims { n, b, input, hd } = d;
        let (g4, wc, bh) = (d.g4(), d.wc(), b * hd);
        let grad = grad_res.contiguous()?;
        let (x_store, x_layout) = x.storage_and_layout();
        let (w_store, w_layout) = w.storage_and_layout();
        let (p_store, p_layout) = packed.storage_and_layout();
        let (r_store, r_layout) = res.storage_and_layout();
        let (g_store, g_layout) = grad.storage_and_layout();
        let xv = cpu_f32(&x_store, x_layout, "x")?;
        let wv = cpu_f32(&w_store, w_layout, "weights")?;
        let s0 = &cpu_f32(&p_store, p_layout, "bias and state")?[g4..];
        let (h_all, c_all) = cpu_f32(&r_store, r_layout, "output")?.split_at(n * hd);
        let (dh_out, dc_out) = cpu_f32(&g_store, g_layout, "gradient")?.split_at(n * hd);
        let Ok(gates) = self.gates.lock() else {
            candle_core::bail!("herd-lstm-unroll: the kept pre-activations are poisoned");
        };
        if gates.len() != n * g4 {
            candle_core::bail!("herd-lstm-unroll: backward before forward");
        }
        let need_state = packed.track_op();
        let w_hh = w_hh_view(wv, &d, false);
        let mut dg = vec![0.0f32; n * g4];
        // δh, δc of the state after the step being processed, then of the state before it.
        let mut carry = vec![0.0f32; 3 * bh];
        let (dh, rest) = carry.split_at_mut(bh);
        let (mut dc, mut dc_prev) = rest.split_at_mut(bh);
        let mut c_scratch = vec![0.0f32; bh];
        for s in (0..n / b).rev() {
            let starts = &self.starts[s * b..(s + 1) * b];
            let rows = s * bh..(s + 1) * bh;
            dh.iter_mut().zip(&dh_out[rows.clone()]).for_each(|(d, &g)| *d += g);
            dc.iter_mut().zip(&dc_out[rows.clone()]).for_each(|(d, &g)| *d += g);
            let c_prev = match s {
                0 => &s0[bh..],
                _ => &c_all[(s - 1) * bh..s * bh],
            };
            let c_prev = reset_rows(starts, c_prev, &mut c_scratch, hd);
            let gate_rows = s * b * g4..(s + 1) * b * g4;
            let da = &mut dg[gate_rows.clone()];
            bwd_rows(&gates[gate_rows], c_prev, &c_all[rows], dh, dc, da, dc_prev, hd);
            std::mem::swap(&mut dc, &mut dc_prev);
            if s > 0 || need_state {
                // δh_{s-1}[B×H] = δa_s[B×4H] · W_hh[4H×H].
                matmul((b, hd, g4), dh, (hd, 1), false, View::rows(da, g4), w_hh);
                zero_rows(starts, dh, hd);
                zero_rows(starts, dc, hd);
            }
        }
        let dw = if w.track_op() {
            // ∂[W_ih | W_hh][4H × (in+H)] = δaᵀ·[x | H_prev], one block of columns at a time:
            // δaᵀ[q, r] = δa[r, q] at r·4H + q.
            let mut dw = vec![0.0f32; g4 * wc];
            let da_t = View::transposed(&dg, g4);
            matmul((g4, input, n), &mut dw, (wc, 1), false, da_t, View::rows(xv, input));
            // H_prev[N×H]: h0, then every step's h but the last, zeroed where a step starts.
            let mut h_prev = Vec::with_capacity(n * hd);
            h_prev.extend_from_slice(&s0[..bh]);
            h_prev.extend_from_slice(&h_all[..(n - b) * hd]);
            zero_rows(&self.starts, &mut h_prev, hd);
            matmul((g4, hd, n), &mut dw[input..], (wc, 1), false, da_t, View::rows(&h_prev, hd));
            Some(Tensor::from_vec(dw, (g4, wc), w.device())?)
        } else {
            None
        };
        let dpacked = if need_state {
            let mut dp = vec![0.0f32; g4];
            for row in dg.chunks_exact(g4) {
                dp.iter_mut().zip(row).for_each(|(d, &v)| *d += v);
            }
            dp.extend_from_slice(dh);
            dp.extend_from_slice(dc);
            Some(Tensor::from_vec(dp, g4 + 2 * bh, packed.device())?)
        } else {
            None
        };
        let dx = if x.track_op() {
            // ∂x[N×in] = δa[N×4H] · W_ih[4H×in], W_ih the first `in` columns of W.
            let mut dx = vec![0.0f32; n * input];
            let w_ih = View { data: wv, rs: wc, cs: 1 };
            matmul((n, input, g4), &mut dx, (input, 1), false, View::rows(&dg, g4), w_ih);
            Some(Tensor::from_vec(dx, (n, input), x.device())?)
        } else {
            None
        };
        Ok((dx, dw, dpacked))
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
        fwd_rows(g, c, h_out, c_out, hd);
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
        bwd_rows(&g, &c0, c2, dh, dc_in, &mut dg, &mut dc, hd);
        let dev = c.device();
        Ok((Some(Tensor::from_vec(dg, (b, 4 * hd), dev)?), Some(Tensor::from_vec(dc, (b, hd), dev)?)))
    }
}

/// [`pointwise_fwd`] compiled for AVX2 and FMA where the CPU has them ([`wide`]).
fn fwd_rows(g: &[f32], c: &[f32], h_out: &mut [f32], c_out: &mut [f32], hd: usize) {
    #[cfg(target_arch = "x86_64")]
    if super::fast_tanh::has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA, checked just above.
        unsafe { wide::pointwise_fwd(g, c, h_out, c_out, hd) };
        return;
    }
    pointwise_fwd(g, c, h_out, c_out, hd);
}

/// [`pointwise_bwd`] compiled for AVX2 and FMA where the CPU has them ([`wide`]).
#[allow(clippy::too_many_arguments)]
fn bwd_rows(
    g: &[f32],
    c0: &[f32],
    c2: &[f32],
    dh: &[f32],
    dc_in: &[f32],
    dg: &mut [f32],
    dc: &mut [f32],
    hd: usize,
) {
    #[cfg(target_arch = "x86_64")]
    if super::fast_tanh::has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA, checked just above.
        unsafe { wide::pointwise_bwd(g, c0, c2, dh, dc_in, dg, dc, hd) };
        return;
    }
    pointwise_bwd(g, c0, c2, dh, dc_in, dg, dc, hd);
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    use candle_core::Var;

    /// How far the fused unroll may be from the per-step one, relative to `1 + |value|`: the
    /// pointwise kernels are the same, the products sum in another order.
    const TOL: f32 = 2e-5;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                (((i as u32).wrapping_mul(2_654_435_761) ^ seed.wrapping_mul(40_503)) % 1000) as f32 / 500.0
                    - 1.0
            })
            .map(|v| v * 0.6)
            .collect()
    }

    fn flat(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    fn assert_close(got: &[f32], want: &[f32], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}: lengths");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() <= TOL * (1.0 + w.abs()), "{what}[{i}]: fused {g}, per step {w}");
        }
    }

    /// The fused unroll against one [`LstmCell::step`] per time step (Candle's ops and the
    /// same pointwise kernel): every step's `h` and `c`, and the gradients of a weighted sum
    /// of both with respect to the inputs, the four weights and the initial state. The shapes
    /// cover one sequence, a width that is not a multiple of the vector width, episodes that
    /// start at step 0, in the middle, in every sequence at once, and a single step.
    #[test]
    fn fused_unroll_matches_the_per_step_path_and_its_gradients() {
        /// B sequences of S steps, H units, `input` features; episodes start at the
        /// (step, sequence) pairs `starts`.
        struct Case {
            b: usize,
            hd: usize,
            input: usize,
            steps: usize,
            starts: &'static [(usize, usize)],
        }
        let cases = [
            Case { b: 3, hd: 5, input: 4, steps: 4, starts: &[(2, 1)] },
            Case { b: 1, hd: 3, input: 2, steps: 5, starts: &[(0, 0), (3, 0)] },
            Case { b: 4, hd: 8, input: 3, steps: 3, starts: &[] },
            Case { b: 2, hd: 12, input: 6, steps: 6, starts: &[(1, 0), (1, 1), (4, 1), (5, 0)] },
            Case { b: 5, hd: 9, input: 1, steps: 1, starts: &[(0, 2), (0, 4)] },
            Case { b: 16, hd: 64, input: 4, steps: 7, starts: &[(0, 3), (2, 0), (2, 15), (6, 7)] },
        ];
        let dev = Device::Cpu;
        for (ci, &Case { b, hd, input, steps, starts: start_at }) in cases.iter().enumerate() {
            let n = steps * b;
            let mut starts = vec![false; n];
            for &(s, j) in start_at {
                starts[s * b + j] = true;
            }
            let var = |len: usize, shape: &[usize], seed: u32| {
                Var::from_vec(values(len, seed), shape, &dev).unwrap()
            };
            let w_ih = var(4 * hd * input, &[4 * hd, input], 1);
            let w_hh = var(4 * hd * hd, &[4 * hd, hd], 2);
            let b_ih = var(4 * hd, &[4 * hd], 3);
            let b_hh = var(4 * hd, &[4 * hd], 4);
            let x = var(n * input, &[n, input], 5);
            let h0 = var(b * hd, &[b, hd], 6);
            let c0 = var(b * hd, &[b, hd], 7);
            let g_h = Tensor::from_vec(values(n * hd, 8), (n, hd), &dev).unwrap();
            let g_c = Tensor::from_vec(values(n * hd, 9), (n, hd), &dev).unwrap();
            let cell = LstmCell::from_tensors(
                w_ih.as_tensor().clone(),
                w_hh.as_tensor().clone(),
                b_ih.as_tensor().clone(),
                b_hh.as_tensor().clone(),
            )
            .unwrap();
            let fused = cell.unroll(x.as_tensor(), h0.as_tensor(), c0.as_tensor(), &starts).unwrap();
            let xp = cell.project_input(x.as_tensor()).unwrap();
            let per_step = cell.unroll_per_step(&xp, h0.as_tensor(), c0.as_tensor(), &starts).unwrap();
            assert_close(&flat(&fused.0), &flat(&per_step.0), &format!("case {ci} h"));
            assert_close(&flat(&fused.1), &flat(&per_step.1), &format!("case {ci} c"));
            let loss = |(h, c): &(Tensor, Tensor)| {
                ((h * &g_h).unwrap().sum_all().unwrap() + (c * &g_c).unwrap().sum_all().unwrap()).unwrap()
            };
            let (lf, lp) = (loss(&fused), loss(&per_step));
            let (gf, gp) = (lf.backward().unwrap(), lp.backward().unwrap());
            // A second backward pass through the same graph reads the same kept gates.
            let gf2 = lf.backward().unwrap();
            for (v, name) in [
                (&x, "x"),
                (&w_ih, "w_ih"),
                (&w_hh, "w_hh"),
                (&b_ih, "b_ih"),
                (&b_hh, "b_hh"),
                (&h0, "h0"),
                (&c0, "c0"),
            ] {
                let f = flat(gf.get(v.as_tensor()).unwrap());
                assert_close(&f, &flat(gp.get(v.as_tensor()).unwrap()), &format!("case {ci} grad {name}"));
                assert_eq!(f, flat(gf2.get(v.as_tensor()).unwrap()), "case {ci} grad {name}, twice");
            }
        }
    }

    /// A reset row passes no gradient to the state before it: with every sequence starting an
    /// episode at step 0, the initial state gets a zero gradient and changes nothing.
    #[test]
    fn a_start_at_step_zero_cuts_the_initial_state_off() {
        let (b, hd, input, steps) = (3, 4, 2, 3);
        let dev = Device::Cpu;
        let n = steps * b;
        let starts: Vec<bool> = (0..n).map(|i| i < b).collect();
        let t = |len: usize, shape: &[usize], seed: u32| {
            Tensor::from_vec(values(len, seed), shape, &dev).unwrap()
        };
        let cell = LstmCell::from_tensors(
            t(4 * hd * input, &[4 * hd, input], 1),
            t(4 * hd * hd, &[4 * hd, hd], 2),
            t(4 * hd, &[4 * hd], 3),
            t(4 * hd, &[4 * hd], 4),
        )
        .unwrap();
        let x = t(n * input, &[n, input], 5);
        let h0 = Var::from_vec(values(b * hd, 6), (b, hd), &dev).unwrap();
        let c0 = Var::from_vec(values(b * hd, 7), (b, hd), &dev).unwrap();
        let (h, c) = cell.unroll(&x, h0.as_tensor(), c0.as_tensor(), &starts).unwrap();
        let zeros = Tensor::zeros((b, hd), DType::F32, &dev).unwrap();
        let (hz, cz) = cell.unroll(&x, &zeros, &zeros, &starts).unwrap();
        assert_eq!(flat(&h), flat(&hz));
        assert_eq!(flat(&c), flat(&cz));
        let grads = (h.sum_all().unwrap() + c.sum_all().unwrap()).unwrap().backward().unwrap();
        for v in [&h0, &c0] {
            assert!(flat(grads.get(v.as_tensor()).unwrap()).iter().all(|&g| g == 0.0));
        }
        // With constant weights and inputs, only the state's gradient is asked for.
        assert!(grads.get(&x).is_none());
    }

    /// Shapes that do not fit are a typed error naming the operation.
    #[test]
    fn unroll_rejects_a_state_of_the_wrong_width() {
        let dev = Device::Cpu;
        let t = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &dev).unwrap();
        let cell = LstmCell::from_tensors(t(&[8, 3]), t(&[8, 2]), t(&[8]), t(&[8])).unwrap();
        let err = cell.unroll(&t(&[4, 3]), &t(&[2, 3]), &t(&[2, 3]), &[false; 4]).unwrap_err();
        assert!(err.to_string().contains("LstmCell::unroll"), "{err}");
        assert!(cell.unroll(&t(&[4, 3]), &t(&[2, 2]), &t(&[2, 2]), &[false; 3]).is_err());
    }
}
