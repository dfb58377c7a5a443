//! A multilayer perceptron built from candle-nn `Linear` layers with orthogonal init.

use candle_core::Tensor;
use candle_nn::Linear;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::fused_linear;
use super::init::orthogonal;
use super::params::ParamStore;
use crate::{HerdError, Result};

/// Hidden-layer nonlinearity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// CleanRL's and SB3's default for PPO on classic control.
    #[default]
    Tanh,
    /// The usual choice for Q-networks.
    Relu,
}

impl Activation {
    /// The nonlinearity of every element in place (the fused ops' forward passes).
    pub(crate) fn apply_in_place(self, y: &mut [f32]) {
        match self {
            Activation::Tanh => super::fast_tanh::tanh_in_place(y),
            Activation::Relu => y.iter_mut().for_each(|v| *v = v.max(0.0)),
        }
    }

    /// `g ← g ⊙ act'` in place, the derivative read from the activation's output `y`:
    /// tanh' = 1 − y², relu' = [y > 0] (the fused ops' backward passes).
    pub(crate) fn grad_in_place(self, g: &mut [f32], y: &[f32]) {
        match self {
            Activation::Tanh => super::fast_tanh::tanh_grad_in_place(g, y),
            Activation::Relu => g.iter_mut().zip(y).for_each(|(g, &y)| {
                if y <= 0.0 {
                    *g = 0.0
                }
            }),
        }
    }

    pub(crate) fn apply(self, x: &Tensor) -> Result<Tensor> {
        Ok(match self {
            Activation::Tanh => super::fast_tanh::tanh(x)?,
            Activation::Relu => x.relu()?,
        })
    }
}

/// `sizes[0] → sizes[1] → … → sizes[k]`, the nonlinearity after every layer but (unless
/// `activate_last`) the last.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
    activation: Activation,
    activate_last: bool,
}

/// How to build one [`Mlp`].
#[derive(Debug, Clone, Copy)]
pub struct MlpInit<'a> {
    /// Parameter name prefix: layer `i` is `{prefix}.{i}.weight` / `.bias`.
    pub prefix: &'a str,
    /// Layer widths, input first.
    pub sizes: &'a [usize],
    /// Nonlinearity.
    pub activation: Activation,
    /// Orthogonal gain of all but the last layer (CleanRL: √2).
    pub hidden_gain: f64,
    /// Orthogonal gain of the last layer (CleanRL: 0.01 for a policy, 1 for a value).
    pub out_gain: f64,
    /// Apply the nonlinearity after the last layer too (for a shared torso).
    pub activate_last: bool,
}

impl Mlp {
    /// Creates the layers, registering their parameters in `params`; biases start at 0.
    pub fn new<R: Rng + ?Sized>(params: &mut ParamStore, init: MlpInit<'_>, rng: &mut R) -> Result<Self> {
        let mut layers = Vec::with_capacity(init.sizes.len().saturating_sub(1));
        let last = init.sizes.len().saturating_sub(2);
        for (i, w) in init.sizes.windows(2).enumerate() {
            let (fan_in, fan_out) = (w[0], w[1]);
            let gain = if i == last { init.out_gain } else { init.hidden_gain };
            let weight = params.add(
                format!("{}.{i}.weight", init.prefix),
                orthogonal(rng, fan_out, fan_in, gain),
                &[fan_out, fan_in],
            )?;
            let bias = params.add(format!("{}.{i}.bias", init.prefix), vec![0.0; fan_out], &[fan_out])?;
            layers.push(Linear::new(weight, Some(bias)));
        }
        Ok(Self { layers, activation: init.activation, activate_last: init.activate_last })
    }

    /// The layers, input first.
    pub(crate) fn layers(&self) -> &[Linear] {
        &self.layers
    }

    /// The nonlinearity between layers.
    pub(crate) fn activation(&self) -> Activation {
        self.activation
    }

    /// Whether the last layer is activated too.
    pub(crate) fn activate_last(&self) -> bool {
        self.activate_last
    }

    /// Applies the network to a `[batch × in]` tensor.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        let n = self.layers.len();
        for (i, layer) in self.layers.iter().enumerate() {
            let act = (i + 1 < n || self.activate_last).then_some(self.activation);
            // One op per layer: matmul, bias and activation fused (forward and backward).
            let bias =
                layer.bias().ok_or_else(|| HerdError::shape("Mlp::forward", "a layer without a bias"))?;
            h = fused_linear::linear(&h, layer.weight(), bias, act)?;
        }
        Ok(h)
    }
}
