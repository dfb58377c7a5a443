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
//! [`CoreState`] is what an actor carries per environment: `h` and `c`, each `[B × H]`
//! row-major, zeroed where an episode starts.

use candle_core::{Device, Tensor};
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
        let hd = self.hidden;
        let i = candle_nn::ops::sigmoid(&gates.narrow(1, 0, hd)?)?;
        let f = candle_nn::ops::sigmoid(&gates.narrow(1, hd, hd)?)?;
        let g = super::fast_tanh::tanh(&gates.narrow(1, 2 * hd, hd)?)?;
        let o = candle_nn::ops::sigmoid(&gates.narrow(1, 3 * hd, hd)?)?;
        let c2 = ((f * c)? + (i * g)?)?;
        let h2 = (o * super::fast_tanh::tanh(&c2)?)?;
        Ok((h2, c2))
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
