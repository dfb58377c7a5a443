//! Convolutional torsos for image observations, shared by the actor-critic and the Q-network:
//!
//! - [`ConvKind::Minatar`]: the MinAtar network (Young & Tian 2019, "MinAtar: An Atari-Inspired
//!   Testbed for Thorough and Reproducible Reinforcement Learning Experiments", section 4): one
//!   3×3 convolution with 16 channels, stride 1, no padding, then ReLU. The paper's 128-unit
//!   layer is the policy's `hidden = [128]` after it.
//! - [`ConvKind::Nature`]: the Nature DQN CNN (Mnih et al. 2015, "Human-level control through
//!   deep reinforcement learning", Methods): 32 8×8 filters stride 4, 64 4×4 stride 2, 64 3×3
//!   stride 1, each followed by ReLU; the paper's 512-unit layer is `hidden = [512]`.
//! - [`ConvKind::ImpalaResnet`]: the IMPALA deep torso (Espeholt et al. 2018, "IMPALA: Scalable
//!   Distributed Deep-RL with Importance Weighted Actor-Learner Architectures", figure 3, right):
//!   three stages of 16, 32 and 32 channels, each a 3×3 convolution (padding 1), a 3×3 max-pool
//!   with stride 2 (padding 1) and two residual blocks `x + conv(relu(conv(relu(x))))`; then ReLU.
//!   The paper's 256-unit layer is `hidden = [256]`. The layer order is CleanRL's
//!   `ppo_procgen.py` `ConvSequence`/`ResidualBlock`, which `reference/make_conv.py` runs.
//!
//! The torso reads rows of the flattened observation as laid out by the environment
//! ([`ImageLayout`]: MinAtar and Gymnasium's Atari frames are height × width × channels, a
//! frame stack channels × height × width), turns them into channels-last `[B, H, W, C]` f32
//! multiplied by [`ConvSpec::scale`] (1/255 for byte frames) in one pass, and works
//! channels-last from there: every convolution is [`super::conv2d`]'s fused op (im2col into
//! one product per chunk of rows, forward and backward, with the ReLU before or after it read
//! or applied in the same pass), the padded, overlapping max-pool is [`MaxPool2d`]'s. It
//! returns `[B, features]`, flattened channel-major as PyTorch's `nn.Flatten` does on
//! `[B, C, H, W]`, so the MLP after it and the policy files are those of the PyTorch layout.
//!
//! Weights are orthogonal with gain √2 over each filter bank viewed as `[out, in·k·k]`, biases
//! zero (CleanRL's `layer_init`).

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::conv2d::{Conv2dParams, ImageRows, conv2d_nhwc, conv2d_observations};
use super::init::orthogonal;
pub use super::max_pool::MaxPool2d;
use super::params::ParamStore;
use crate::{HerdError, Result};

/// Which convolutional torso (`policy.conv.kind` in a config).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConvKind {
    /// One 3×3 convolution, 16 channels (Young & Tian 2019).
    Minatar,
    /// The Nature DQN CNN (Mnih et al. 2015).
    Nature,
    /// IMPALA's 15-layer residual torso (Espeholt et al. 2018).
    ImpalaResnet,
}

impl ConvKind {
    /// The config and wire name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Minatar => "minatar",
            Self::Nature => "nature",
            Self::ImpalaResnet => "impala_resnet",
        }
    }
}

/// How an image observation is laid out in its flattened row.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ImageLayout {
    /// Height × width × channels (MinAtar, Gymnasium's Atari frames).
    #[default]
    Hwc,
    /// Channels × height × width (a frame stack of grey frames).
    Chw,
}

fn one() -> f32 {
    1.0
}

fn is_one(x: &f32) -> bool {
    *x == 1.0
}

/// A convolutional torso: which network, and the observations it reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvSpec {
    /// Which network.
    pub kind: ConvKind,
    /// The observation's shape as laid out: `[H, W, C]` for [`ImageLayout::Hwc`], `[C, H, W]`
    /// for [`ImageLayout::Chw`]; a two-dimensional `[H, W]` is one channel.
    pub shape: Vec<usize>,
    /// The layout of `shape`.
    #[serde(default)]
    pub layout: ImageLayout,
    /// Every observation component is multiplied by this before the first layer (1/255 for byte
    /// frames, 1 for MinAtar's 0/1 planes).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub scale: f32,
}

/// One convolution's geometry: `(out_channels, kernel, stride, padding)`.
type Geometry = (usize, usize, usize, usize);

const NATURE: [Geometry; 3] = [(32, 8, 4, 0), (64, 4, 2, 0), (64, 3, 1, 0)];
const IMPALA_CHANNELS: [usize; 3] = [16, 32, 32];

fn out_size(input: usize, (_, k, s, p): Geometry) -> Option<usize> {
    (input + 2 * p).checked_sub(k).map(|d| d / s + 1)
}

impl ConvSpec {
    /// `(C, H, W)` of one observation.
    pub fn chw(&self) -> Result<(usize, usize, usize)> {
        let s = &self.shape;
        match (s.len(), self.layout) {
            (2, _) => Ok((1, s[0], s[1])),
            (3, ImageLayout::Hwc) => Ok((s[2], s[0], s[1])),
            (3, ImageLayout::Chw) => Ok((s[0], s[1], s[2])),
            _ => Err(self.invalid("shape", format!("{s:?}"), "[H, W], [H, W, C] or [C, H, W]")),
        }
    }

    /// Components of one observation.
    pub fn obs_dim(&self) -> usize {
        self.shape.iter().product()
    }

    fn invalid(&self, name: &'static str, value: String, allowed: &'static str) -> HerdError {
        HerdError::InvalidParameter { op: "ConvSpec", name, value, allowed }
    }

    /// Width of the torso's output (channels × height × width of its last feature map).
    pub fn features(&self) -> Result<usize> {
        let (c, h, w) = self.chw()?;
        if c == 0 || h == 0 || w == 0 {
            return Err(self.invalid("shape", format!("{:?}", self.shape), "no zero dimension"));
        }
        let too_small = |allowed| self.invalid("shape", format!("{:?}", self.shape), allowed);
        match self.kind {
            ConvKind::Minatar => {
                let g = (16, 3, 1, 0);
                match (out_size(h, g), out_size(w, g)) {
                    (Some(oh), Some(ow)) => Ok(16 * oh * ow),
                    _ => Err(too_small("images of at least 3×3 for the MinAtar network")),
                }
            }
            ConvKind::Nature => {
                let (mut oh, mut ow) = (Some(h), Some(w));
                for g in NATURE {
                    oh = oh.and_then(|x| out_size(x, g));
                    ow = ow.and_then(|x| out_size(x, g));
                }
                match (oh, ow) {
                    (Some(oh), Some(ow)) => Ok(64 * oh * ow),
                    _ => Err(too_small("images of at least 36×36 for the Nature CNN")),
                }
            }
            ConvKind::ImpalaResnet => {
                let (mut oh, mut ow) = (h, w);
                for _ in IMPALA_CHANNELS {
                    // The max-pool 3×3, stride 2, padding 1 halves rounding up.
                    oh = oh.div_ceil(2);
                    ow = ow.div_ceil(2);
                }
                Ok(IMPALA_CHANNELS[2] * oh * ow)
            }
        }
    }

    /// Multiply-adds of the torso's convolutions for one observation (a FLOP count is twice
    /// this): what `herd bench policy` divides its times by.
    pub fn macs(&self) -> Result<usize> {
        self.features()?;
        let (mut cin, mut h, mut w) = self.chw()?;
        // One convolution at the current size: its multiply-adds; moves to its output.
        let conv = |cin: &mut usize, h: &mut usize, w: &mut usize, g: Geometry| -> usize {
            let (oh, ow) = (out_size(*h, g).unwrap_or(0), out_size(*w, g).unwrap_or(0));
            let macs = oh * ow * g.0 * *cin * g.1 * g.1;
            (*cin, *h, *w) = (g.0, oh, ow);
            macs
        };
        Ok(match self.kind {
            ConvKind::Minatar => conv(&mut cin, &mut h, &mut w, (16, 3, 1, 0)),
            ConvKind::Nature => NATURE.into_iter().map(|g| conv(&mut cin, &mut h, &mut w, g)).sum(),
            ConvKind::ImpalaResnet => {
                let mut total = 0;
                for c in IMPALA_CHANNELS {
                    total += conv(&mut cin, &mut h, &mut w, (c, 3, 1, 1));
                    (h, w) = (h.div_ceil(2), w.div_ceil(2));
                    for _ in 0..4 {
                        total += conv(&mut cin, &mut h, &mut w, (c, 3, 1, 1));
                    }
                }
                total
            }
        })
    }

    /// Checks the spec against an observation length.
    pub fn validate(&self, obs_dim: usize) -> Result<()> {
        self.features()?;
        if self.obs_dim() != obs_dim {
            return Err(self.invalid(
                "shape",
                format!("{:?} ({} components)", self.shape, self.obs_dim()),
                "as many components as the observation",
            ));
        }
        if !(self.scale.is_finite() && self.scale > 0.0) {
            return Err(self.invalid("scale", self.scale.to_string(), "a positive finite number"));
        }
        Ok(())
    }
}

/// One convolution layer (weights `[out, in, k, k]`, bias `[out]`) over channels-last
/// activations ([`super::conv2d`]).
#[derive(Debug, Clone)]
struct Conv {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    padding: usize,
}

impl Conv {
    fn new<R: Rng + ?Sized>(
        params: &mut ParamStore,
        name: &str,
        cin: usize,
        (cout, k, stride, padding): Geometry,
        rng: &mut R,
    ) -> Result<Self> {
        let fan_in = cin * k * k;
        let weight = params.add(
            format!("{name}.weight"),
            orthogonal(rng, cout, fan_in, std::f64::consts::SQRT_2),
            &[cout, cin, k, k],
        )?;
        let bias = params.add(format!("{name}.bias"), vec![0.0; cout], &[cout])?;
        Ok(Self { weight, bias, stride, padding })
    }

    /// `relu?(conv(relu?(x)) + b)` on `[B, H, W, C]`.
    fn forward(&self, x: &Tensor, relu_input: bool, relu_output: bool) -> Result<Tensor> {
        let p = Conv2dParams { stride: self.stride, padding: self.padding, relu_input, relu_output };
        conv2d_nhwc(x, &self.weight, &self.bias, p)
    }

    /// `relu?(conv(x) + b)` of observation rows `[B, C·H·W]` holding images as `rows` says:
    /// `[B, OH, OW, C_out]`.
    fn forward_rows(&self, obs: &Tensor, rows: ImageRows, relu_output: bool) -> Result<Tensor> {
        let p = Conv2dParams { stride: self.stride, padding: self.padding, relu_input: false, relu_output };
        conv2d_observations(obs, rows, &self.weight, &self.bias, p)
    }
}

/// `[B, H, W, C]` → `[B, C·H·W]`, channel-major as PyTorch's `nn.Flatten` of `[B, C, H, W]`,
/// optionally through a ReLU (IMPALA's last one): one transpose per image, where Candle's
/// permute-then-copy walks the strided view element by element (12 % of a MinAtar forward
/// pass in the profile). Its backward pass is the transpose back (masked by `y > 0` with the
/// ReLU).
#[derive(Debug, Clone, Copy)]
struct ChannelMajor {
    relu: bool,
}

impl ChannelMajor {
    fn forward(self, x: &Tensor) -> Result<Tensor> {
        if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
            return Ok(x.contiguous()?.apply_op1(self)?);
        }
        let (b, h, w, c) = x.dims4()?;
        let y = x.permute((0, 3, 1, 2))?.contiguous()?.reshape((b, c * h * w))?;
        Ok(if self.relu { y.relu()? } else { y })
    }
}

/// `dst[c·P + p] = src[p·C + c]` for every image: `P` pixels of `C` channels.
fn transpose_images(src: &[f32], dst: &mut [f32], p: usize, c: usize, relu: bool) {
    for (s, d) in src.chunks_exact(p * c).zip(dst.chunks_exact_mut(p * c)) {
        for (i, px) in s.chunks_exact(c).enumerate() {
            for (ch, &v) in px.iter().enumerate() {
                d[ch * p + i] = if relu { v.max(0.0) } else { v };
            }
        }
    }
}

impl CustomOp1 for ChannelMajor {
    fn name(&self) -> &'static str {
        "herd-channel-major"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(x) = storage else { candle_core::bail!("herd-channel-major: only f32") };
        let x = super::fast_tanh::contiguous(x, layout)?;
        let (b, h, w, c) = layout.shape().dims4()?;
        let mut y = vec![0.0f32; x.len()];
        transpose_images(x, &mut y, h * w, c, self.relu);
        Ok((CpuStorage::F32(y), Shape::from_dims(&[b, c * h * w])))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (_, h, w, c) = arg.dims4()?;
        let grad = grad_res.contiguous()?;
        let (gs, gl) = grad.storage_and_layout();
        let g = super::fast_tanh::cpu_f32(&gs, gl, "gradient")?;
        let mut dx = vec![0.0f32; g.len()];
        let p = h * w;
        // The inverse transpose: image rows of C channel planes of P pixels back to P × C.
        let masked: Vec<f32>;
        let g = if self.relu {
            let (ys, yl) = res.storage_and_layout();
            let y = super::fast_tanh::cpu_f32(&ys, yl, "output")?;
            masked = g.iter().zip(y).map(|(&d, &y)| if y > 0.0 { d } else { 0.0 }).collect();
            &masked[..]
        } else {
            g
        };
        transpose_images(g, &mut dx, c, p, false);
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// IMPALA's residual block: `x + conv₁(relu(conv₀(relu(x))))`.
#[derive(Debug, Clone)]
struct Residual {
    conv0: Conv,
    conv1: Conv,
}

impl Residual {
    /// The block on `[B, H, W, C]`, each ReLU read by the convolution after it.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv0.forward(x, true, false)?;
        let y = self.conv1.forward(&y, true, false)?;
        Ok((x + y)?)
    }
}

/// One IMPALA stage: convolution, max-pool, two residual blocks.
#[derive(Debug, Clone)]
struct Stage {
    conv: Conv,
    res0: Residual,
    res1: Residual,
}

#[derive(Debug, Clone)]
enum Layers {
    /// Convolutions each followed by ReLU (MinAtar, Nature).
    Plain(Vec<Conv>),
    /// IMPALA's stages, then ReLU.
    Impala(Vec<Stage>),
}

/// A convolutional torso built from a [`ConvSpec`].
#[derive(Debug, Clone)]
pub struct ConvEncoder {
    spec: ConvSpec,
    features: usize,
    layers: Layers,
    /// How the observation rows hold the image the first convolution reads.
    input: ImageRows,
}

impl ConvEncoder {
    /// Creates the layers, registering their parameters in `params` under `prefix`
    /// (`{prefix}.0.weight`, …; IMPALA: `{prefix}.{stage}.conv`, `.res0.conv0`, …).
    pub fn new<R: Rng + ?Sized>(
        params: &mut ParamStore,
        prefix: &str,
        spec: &ConvSpec,
        rng: &mut R,
    ) -> Result<Self> {
        spec.validate(spec.obs_dim())?;
        let chw = spec.chw()?;
        let features = spec.features()?;
        let layers = match spec.kind {
            ConvKind::Minatar => {
                Layers::Plain(vec![Conv::new(params, &format!("{prefix}.0"), chw.0, (16, 3, 1, 0), rng)?])
            }
            ConvKind::Nature => {
                let mut cin = chw.0;
                let mut convs = Vec::new();
                for (i, g) in NATURE.into_iter().enumerate() {
                    convs.push(Conv::new(params, &format!("{prefix}.{i}"), cin, g, rng)?);
                    cin = g.0;
                }
                Layers::Plain(convs)
            }
            ConvKind::ImpalaResnet => {
                let mut cin = chw.0;
                let mut stages = Vec::new();
                for (i, c) in IMPALA_CHANNELS.into_iter().enumerate() {
                    let p = format!("{prefix}.{i}");
                    let g = (c, 3, 1, 1);
                    let conv = Conv::new(params, &format!("{p}.conv"), cin, g, rng)?;
                    let mut block = |name: &str| -> Result<Residual> {
                        Ok(Residual {
                            conv0: Conv::new(params, &format!("{p}.{name}.conv0"), c, g, rng)?,
                            conv1: Conv::new(params, &format!("{p}.{name}.conv1"), c, g, rng)?,
                        })
                    };
                    let (res0, res1) = (block("res0")?, block("res1")?);
                    stages.push(Stage { conv, res0, res1 });
                    cin = c;
                }
                Layers::Impala(stages)
            }
        };
        let planar = spec.shape.len() == 3 && spec.layout == ImageLayout::Chw;
        let input = ImageRows { chw, planar, scale: spec.scale };
        Ok(Self { spec: spec.clone(), features, layers, input })
    }

    /// Width of the output.
    pub fn features(&self) -> usize {
        self.features
    }

    /// The spec it was built from.
    pub fn spec(&self) -> &ConvSpec {
        &self.spec
    }

    /// `[B, features]` (ReLU-activated) for observations `[B, obs_dim]` as laid out, f32 or
    /// bytes (converted to f32 here, then scaled).
    pub fn forward(&self, obs: &Tensor) -> Result<Tensor> {
        let b = obs.dim(0)?;
        // The first convolution reads the rows as laid out (HWC or CHW, f32 or bytes, scaled).
        let y = match &self.layers {
            Layers::Plain(convs) => {
                let mut y = obs.clone();
                for (i, conv) in convs.iter().enumerate() {
                    y = if i == 0 {
                        conv.forward_rows(&y, self.input, true)?
                    } else {
                        conv.forward(&y, false, true)?
                    };
                }
                ChannelMajor { relu: false }.forward(&y)?
            }
            Layers::Impala(stages) => {
                let mut y = obs.clone();
                for (i, s) in stages.iter().enumerate() {
                    let c = if i == 0 {
                        s.conv.forward_rows(&y, self.input, false)?
                    } else {
                        s.conv.forward(&y, false, false)?
                    };
                    y = MaxPool2d::IMPALA.forward(&c)?;
                    y = s.res1.forward(&s.res0.forward(&y)?)?;
                }
                ChannelMajor { relu: true }.forward(&y)?
            }
        };
        // Channel-major, as PyTorch's `nn.Flatten` of `[B, C, H, W]` (the MLP's input order).
        Ok(y.reshape((b, self.features))?)
    }
}
