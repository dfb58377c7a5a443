//! A max-pool over channels-last (`[N, H, W, C]`) activations with a square window, a stride
//! and padding whose −∞ border never wins: PyTorch's `nn.MaxPool2d` (`ceil_mode=False`), the
//! pool of IMPALA's residual torso. Candle has no backward pass for an overlapping window;
//! this op has both passes.
//!
//! Each output pixel's `C` channels are one contiguous run, and so is each input pixel's: the
//! forward pass takes the maximum of the window's runs channel by channel and keeps where each
//! came from (its window's first maximum in row-major order, as PyTorch's CPU kernel keeps; a
//! NaN counts as a maximum), and the backward pass adds each output's gradient there, one
//! scatter. Each application of the op keeps its own indices (`PoolOp`), as PyTorch's
//! autograd saves them.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};

use super::fast_tanh::{contiguous, cpu_f32};
use crate::Result;

/// The pool's window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MaxPool2d {
    /// Window side.
    pub kernel: usize,
    /// Step between windows.
    pub stride: usize,
    /// Implicit −∞ border on each side.
    pub padding: usize,
}

impl MaxPool2d {
    /// IMPALA's pool: 3×3, stride 2, padding 1.
    pub const IMPALA: Self = Self { kernel: 3, stride: 2, padding: 1 };

    /// The pool of `x` `[N, H, W, C]`: `[N, OH, OW, C]`. On the CPU in f32 this op; elsewhere
    /// [`Self::generic`].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
            return Ok(x.contiguous()?.apply_op1(PoolOp { pool: *self, argmax: Mutex::new(Vec::new()) })?);
        }
        self.generic(x)
    }

    /// The same pool from Candle's generic ops, for any device: the input padded with −∞, its
    /// `k·k` strided views (a reshape by the stride) and their elementwise maximum. Its
    /// gradient splits ties between the tied inputs (Candle's `maximum`) where the op picks
    /// the first; the two agree wherever a window's maximum is unique.
    pub fn generic(&self, x: &Tensor) -> Result<Tensor> {
        let (n, h, w, c) = x.dims4()?;
        let (oh, ow) = self.out_dims(h, w)?;
        let (k, s, p) = (self.kernel, self.stride, self.padding);
        // Rows 0..(oh - 1)·s + k of the padded input, rounded up to whole strides (+ one more
        // stride so that every view is a whole block), filled with −∞ beyond the image.
        let hp = ((oh - 1) * s + k).div_ceil(s) * s + s;
        let wp = ((ow - 1) * s + k).div_ceil(s) * s + s;
        let pad = |t: Tensor, dim: usize, before: usize, total: usize| -> Result<Tensor> {
            let len = t.dim(dim)?;
            let mut dims = t.dims().to_vec();
            let mut parts = Vec::new();
            if before > 0 {
                dims[dim] = before;
                parts.push(Tensor::full(f32::NEG_INFINITY, dims.clone(), t.device())?.to_dtype(t.dtype())?);
            }
            let keep = len.min(total - before);
            parts.push(t.narrow(dim, 0, keep)?);
            if total > before + keep {
                dims[dim] = total - before - keep;
                parts.push(Tensor::full(f32::NEG_INFINITY, dims, t.device())?.to_dtype(t.dtype())?);
            }
            Ok(Tensor::cat(&parts, dim)?)
        };
        let xp = pad(pad(x.clone(), 1, p, hp)?, 2, p, wp)?;
        // [N, hp/s, s, wp/s, s, C]: padded row ky + s·oy is block oy + ky / s, phase ky % s.
        let blocks = xp.reshape((n, hp / s, s, wp / s, s, c))?;
        let mut out: Option<Tensor> = None;
        for ky in 0..k {
            for kx in 0..k {
                let v = blocks
                    .narrow(1, ky / s, oh)?
                    .narrow(2, ky % s, 1)?
                    .narrow(3, kx / s, ow)?
                    .narrow(4, kx % s, 1)?
                    .reshape((n, oh, ow, c))?;
                out = Some(match out {
                    None => v,
                    Some(m) => m.maximum(&v)?,
                });
            }
        }
        out.ok_or_else(|| crate::HerdError::shape("MaxPool2d", "an empty window"))
    }

    fn out_dims(&self, h: usize, w: usize) -> candle_core::Result<(usize, usize)> {
        let (k, s, p) = (self.kernel, self.stride, self.padding);
        if k == 0 || s == 0 || 2 * p > k || h + 2 * p < k || w + 2 * p < k {
            candle_core::bail!("herd-max-pool2d: window {k}, stride {s}, padding {p} on {h}×{w}")
        }
        Ok(((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1))
    }

    /// Calls `f(output pixel, input pixel)` for each output pixel (row-major over
    /// `[N, OH, OW]`) and each input pixel of its window, in the window's row-major order
    /// (pixel indices over `[N, H, W]`).
    fn windows(
        &self,
        (n, h, w): (usize, usize, usize),
        mut f: impl FnMut(usize, usize, bool),
    ) -> candle_core::Result<()> {
        let (oh, ow) = self.out_dims(h, w)?;
        for img in 0..n {
            for oy in 0..oh {
                let y0 = (oy * self.stride) as isize - self.padding as isize;
                for ox in 0..ow {
                    let x0 = (ox * self.stride) as isize - self.padding as isize;
                    let out = (img * oh + oy) * ow + ox;
                    let mut first = true;
                    for y in y0.max(0)..(y0 + self.kernel as isize).min(h as isize) {
                        for x in x0.max(0)..(x0 + self.kernel as isize).min(w as isize) {
                            f(out, (img * h + y as usize) * w + x as usize, first);
                            first = false;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

/// One application of a [`MaxPool2d`]: the flat input index of every output value's maximum,
/// written by the forward pass, read by the backward pass.
struct PoolOp {
    pool: MaxPool2d,
    argmax: Mutex<Vec<u32>>,
}

impl CustomOp1 for PoolOp {
    fn name(&self) -> &'static str {
        "herd-max-pool2d"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(x) = storage else {
            candle_core::bail!("herd-max-pool2d: only f32 is supported")
        };
        let x = contiguous(x, layout)?;
        let (n, h, w, c) = layout.shape().dims4()?;
        let (oh, ow) = self.pool.out_dims(h, w)?;
        if x.len() > u32::MAX as usize {
            candle_core::bail!("herd-max-pool2d: {} values are more than its indices count", x.len())
        }
        let mut out = vec![0.0f32; n * oh * ow * c];
        let mut at = vec![0u32; out.len()];
        self.pool.windows((n, h, w), |o, i, first| {
            let (best, from) = (&mut out[o * c..(o + 1) * c], &mut at[o * c..(o + 1) * c]);
            let src = &x[i * c..(i + 1) * c];
            let base = (i * c) as u32;
            if first {
                best.copy_from_slice(src);
                from.iter_mut().enumerate().for_each(|(ch, f)| *f = base + ch as u32);
            } else {
                // Strictly greater keeps the first maximum; a NaN replaces anything but a NaN.
                for (ch, ((b, f), &s)) in best.iter_mut().zip(from.iter_mut()).zip(src).enumerate() {
                    if s > *b || (s.is_nan() && !b.is_nan()) {
                        *b = s;
                        *f = base + ch as u32;
                    }
                }
            }
        })?;
        *self.argmax.lock().map_err(|_| candle_core::Error::Msg("herd-max-pool2d: poisoned".into()))? = at;
        Ok((CpuStorage::F32(out), Shape::from_dims(&[n, oh, ow, c])))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let dims = arg.dims4()?;
        let grad = grad_res.contiguous()?;
        let (gs, gl) = grad.storage_and_layout();
        let g = cpu_f32(&gs, gl, "gradient")?;
        let at =
            self.argmax.lock().map_err(|_| candle_core::Error::Msg("herd-max-pool2d: poisoned".into()))?;
        if at.len() != g.len() {
            candle_core::bail!("herd-max-pool2d: a gradient of {} for {} outputs", g.len(), at.len())
        }
        let mut dx = vec![0.0f32; arg.elem_count()];
        for (&i, &gi) in at.iter().zip(g) {
            dx[i as usize] += gi;
        }
        Ok(Some(Tensor::from_vec(dx, dims, arg.device())?))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use candle_core::{Device, Var};

    /// The op against its generic form (Candle's `maximum` over strided views), values and
    /// gradients, on inputs without ties (odd and even sides, one pixel, several channels),
    /// and the first maximum taking a tie's whole gradient.
    #[test]
    fn matches_the_generic_pool_and_routes_ties_to_the_first() {
        for (n, h, w, c) in [(2, 9, 8, 3), (1, 1, 1, 2), (3, 4, 7, 16), (1, 84, 84, 1)] {
            for pool in [MaxPool2d::IMPALA, MaxPool2d { kernel: 2, stride: 2, padding: 0 }] {
                if h + 2 * pool.padding < pool.kernel || w + 2 * pool.padding < pool.kernel {
                    continue;
                }
                let len = n * h * w * c;
                // A permutation of 0..len: no ties.
                let vals: Vec<f32> = (0..len).map(|i| ((i * 7919) % len) as f32 / len as f32 - 0.5).collect();
                let x = Var::from_vec(vals, (n, h, w, c), &Device::Cpu).unwrap();
                let a = pool.forward(x.as_tensor()).unwrap();
                let b = pool.generic(x.as_tensor()).unwrap();
                let up = Tensor::from_vec(
                    (0..a.elem_count()).map(|i| i as f32 * 0.1 - 1.0).collect::<Vec<f32>>(),
                    a.shape(),
                    &Device::Cpu,
                )
                .unwrap();
                let ga = (&a * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let gb = (&b * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert_eq!(v(&a), v(&b), "{pool:?} on {:?}", (n, h, w, c));
                assert_eq!(
                    v(ga.get(x.as_tensor()).unwrap()),
                    v(gb.get(x.as_tensor()).unwrap()),
                    "{pool:?} on {:?}",
                    (n, h, w, c)
                );
            }
        }
        // All equal: each output's gradient goes to its window's first pixel only.
        let x = Var::from_vec(vec![1.0f32; 16], (1, 4, 4, 1), &Device::Cpu).unwrap();
        let y = MaxPool2d::IMPALA.forward(x.as_tensor()).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let dx = g.get(x.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // Windows start at (-1,-1), (-1,1), (1,-1), (1,1): first pixels (0,0), (0,1), (1,0), (1,1).
        let mut want = vec![0.0f32; 16];
        for i in [0, 1, 4, 5] {
            want[i] = 1.0;
        }
        assert_eq!(dx, want);
    }
}
