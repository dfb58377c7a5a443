//! A 2-D convolution over channels-last (`[N, H, W, C]`) activations as one Candle op, forward
//! and backward, with an optional ReLU on its input and on its output.
//!
//! The maths is the convolution as a matrix product (Chellapilla, Puri & Simard 2006, "High
//! Performance Convolutional Neural Networks for Document Processing"; cuDNN's and Caffe's
//! "im2col"): every output position's receptive field, `K = k·k·C_in` values, is one row of a
//! matrix `cols`, and with the filters packed as `W_p [K, C_out]`
//!
//! ```text
//! y = cols · W_p + b        ∂W_p = colsᵀ · g'        ∂b = Σ_rows g'        ∂cols = g' · W_pᵀ
//! ```
//!
//! where `g' = g ⊙ 1[y > 0]` when the output is ReLU-activated, and `∂x` is `∂cols` added back
//! onto the positions the fields were read from (col2im), times `1[x > 0]` when the input was
//! read through a ReLU. In channels-last layout the rows of `y = cols · W_p` are the output's
//! own rows (no transpose), a field's `k` neighbouring pixels are `k·C_in` contiguous values
//! (one copy), and the products are tall and skinny, the shape `gemm` tiles well.
//!
//! The rows are processed in chunks of about [`CHUNK_FLOATS`] values of `cols`, so that a
//! chunk's fields stay in the cache between their gather and their product, in a scratch
//! buffer each thread keeps ([`scratch`]): no allocation per chunk. Whole images form the
//! groups of rows that threads share (`RAYON_NUM_THREADS`, [`super::matmul_threads`]): each
//! group writes its own output rows and, in the backward pass, its own images' `∂x` and its own
//! partial `∂W`, and the partials are summed in group order, so the result is the same bits on
//! any number of threads.
//!
//! The filters are kept in PyTorch's `[C_out, C_in, k, k]` (herd's policy files are that
//! layout); the op packs them into `W_p`'s `(ky, kx, c_in)` rows on each call, `k·k·C_in·C_out`
//! moves (37 k for the Nature CNN's largest layer), and unpacks `∂W_p` the same way.
//!
//! Off the CPU (or in f64) the same function runs Candle's own `conv2d` between two
//! permutes, which is also what the tests check the op against.

use std::borrow::Cow;
use std::cell::RefCell;

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use super::fast_tanh::{cpu_f32, f32_of};
use super::matmul::{View, matmul_one_thread, repeat_rows};
use crate::Result;

/// How many values of `cols` one chunk of rows gathers before its product (256 KiB: the
/// fields, their product's output rows and the packed filters stay in a core's L2).
const CHUNK_FLOATS: usize = 1 << 16;

/// Output rows (positions) one thread takes at a time at least, in whole images.
const GROUP_ROWS: usize = 2048;

/// A convolution's hyper-parameters; the channel counts come from its tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2dParams {
    /// Step between receptive fields.
    pub stride: usize,
    /// Zeros on each side of the input.
    pub padding: usize,
    /// The input is read through a ReLU (`conv(relu(x))`; the gradient is masked by `x > 0`).
    pub relu_input: bool,
    /// The output is ReLU-activated (`relu(conv(x))`).
    pub relu_output: bool,
}

/// `relu?(conv(relu?(x), w) + b)` for `x` `[N, H, W, C_in]`, `w` `[C_out, C_in, k, k]` and `b`
/// `[C_out]`: `[N, OH, OW, C_out]`, differentiable in all three.
pub fn conv2d_nhwc(x: &Tensor, w: &Tensor, b: &Tensor, p: Conv2dParams) -> Result<Tensor> {
    let fused = x.device().is_cpu()
        && [x.dtype(), w.dtype(), b.dtype()].iter().all(|&d| d == DType::F32)
        && x.rank() == 4;
    if fused {
        return Ok(x.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, ConvOp(p))?);
    }
    generic(x, w, b, p)
}

/// The same function from Candle's generic ops (`conv2d` in `[N, C, H, W]`).
pub fn generic(x: &Tensor, w: &Tensor, b: &Tensor, p: Conv2dParams) -> Result<Tensor> {
    let x = if p.relu_input { x.relu()? } else { x.clone() };
    let cout = w.dim(0)?;
    let y = x.permute((0, 3, 1, 2))?.conv2d(w, p.padding, p.stride, 1, 1)?;
    let y = y.broadcast_add(&b.reshape((1, cout, 1, 1))?)?.permute((0, 2, 3, 1))?;
    Ok(if p.relu_output { y.relu()? } else { y })
}

/// The shapes of one call.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    n: usize,
    h: usize,
    w: usize,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    oh: usize,
    ow: usize,
}

impl Geometry {
    fn new(x: &Layout, w: &Layout, b: &Layout, p: Conv2dParams) -> candle_core::Result<Self> {
        let (n, h, wd, cin) = x.shape().dims4()?;
        let (cout, wcin, k, k2) = w.shape().dims4()?;
        let fits = wcin == cin && k == k2 && k > 0 && p.stride > 0 && b.shape().dims() == [cout];
        let (hp, wp) = (h + 2 * p.padding, wd + 2 * p.padding);
        if !fits || hp < k || wp < k {
            candle_core::bail!(
                "herd-conv2d: x {:?}, weight {:?}, bias {:?}, stride {}, padding {} do not fit",
                x.shape(),
                w.shape(),
                b.shape(),
                p.stride,
                p.padding
            )
        }
        let (oh, ow) = ((hp - k) / p.stride + 1, (wp - k) / p.stride + 1);
        Ok(Self { n, h, w: wd, cin, cout, k, stride: p.stride, pad: p.padding, oh, ow })
    }

    /// `relu?(im2col(relu?(x)) · W_p + b)`: `[N, OH, OW, C_out]` for `x` `[N, H, W, C_in]`,
    /// in groups of whole images (on Rayon's threads where [`parallel`]), each in chunks of
    /// rows gathered into this thread's scratch buffer, then one product.
    fn forward(
        &self,
        x: &[f32],
        wp: &[f32],
        bias: Option<&[f32]>,
        relu_input: bool,
        relu_output: bool,
    ) -> Vec<f32> {
        let (positions, depth, chunk) = (self.positions(), self.depth(), self.chunk_rows());
        let gi = self.group_images();
        let rows = self.n * positions;
        let mut y = match bias {
            Some(b) => repeat_rows(b, rows),
            None => vec![0.0f32; rows * self.cout],
        };
        let groups: Vec<&mut [f32]> = y.chunks_mut(gi * positions * self.cout).collect();
        for_groups(groups, |group, out| {
            let img0 = group * gi;
            let xs = &x[img0 * self.image()..];
            scratch(chunk * depth, |cols| {
                for (c, dst) in out.chunks_mut(chunk * self.cout).enumerate() {
                    let (r0, n) = (img0 * positions + c * chunk, dst.len() / self.cout);
                    self.im2col(xs, img0, relu_input, r0, n, cols);
                    matmul_one_thread(
                        (n, self.cout, depth),
                        dst,
                        (self.cout, 1),
                        true,
                        View::rows(&cols[..n * depth], depth),
                        View::rows(wp, self.cout),
                    );
                }
            });
            if relu_output {
                out.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        });
        y
    }

    /// For a stride-1 convolution whose padding is at most `k − 1`: the convolution whose
    /// forward pass is this one's input gradient, `∂x = conv(g', flip(W)ᵀ)` with padding
    /// `k − 1 − p` (the transposed convolution; Dumoulin & Visin 2016, "A guide to convolution
    /// arithmetic for deep learning", §4.1), and its packed filters
    /// `W'_p[(ky, kx, c_out), c_in] = W[c_out, c_in, k−1−ky, k−1−kx]`.
    fn transposed(&self, w: &[f32]) -> Option<(Self, Vec<f32>)> {
        if self.stride != 1 || self.pad + 1 > self.k {
            return None;
        }
        let t = Self {
            h: self.oh,
            w: self.ow,
            cin: self.cout,
            cout: self.cin,
            pad: self.k - 1 - self.pad,
            oh: self.h,
            ow: self.w,
            ..*self
        };
        let k = self.k;
        let mut wp = vec![0.0f32; w.len()];
        for o in 0..self.cout {
            for c in 0..self.cin {
                for ky in 0..k {
                    for kx in 0..k {
                        let p = ((k - 1 - ky) * k + (k - 1 - kx)) * self.cout + o;
                        wp[p * self.cin + c] = w[((o * self.cin + c) * k + ky) * k + kx];
                    }
                }
            }
        }
        Some((t, wp))
    }

    /// Output positions of one image.
    fn positions(&self) -> usize {
        self.oh * self.ow
    }

    /// Values of one receptive field (`k·k·C_in`, the product's inner dimension).
    fn depth(&self) -> usize {
        self.k * self.k * self.cin
    }

    /// Rows of one chunk.
    fn chunk_rows(&self) -> usize {
        (CHUNK_FLOATS / self.depth()).clamp(16, 1024)
    }

    /// Images of one thread's group.
    fn group_images(&self) -> usize {
        GROUP_ROWS.div_ceil(self.positions().max(1)).clamp(1, self.n.max(1))
    }

    /// Input values of one image.
    fn image(&self) -> usize {
        self.h * self.w * self.cin
    }

    /// The receptive fields of rows `r0..r0 + rows` (of the whole batch, images one after the
    /// other), relative to `x`, which starts at image `img0`, into `cols` `[rows, K]`.
    fn im2col(&self, x: &[f32], img0: usize, relu: bool, r0: usize, rows: usize, cols: &mut [f32]) {
        let (kc, depth) = (self.k * self.cin, self.depth());
        for (i, field) in cols[..rows * depth].chunks_exact_mut(depth).enumerate() {
            let (base, iy0, ix0) = self.origin(r0 + i, img0);
            for (ky, dst) in field.chunks_exact_mut(kc).enumerate() {
                let iy = iy0 + ky as isize;
                if iy < 0 || iy >= self.h as isize {
                    dst.fill(0.0);
                    continue;
                }
                let row = base + iy as usize * self.w * self.cin;
                if ix0 >= 0 && ix0 as usize + self.k <= self.w {
                    let at = row + ix0 as usize * self.cin;
                    copy(dst, &x[at..at + kc], relu);
                    continue;
                }
                for (kx, d) in dst.chunks_exact_mut(self.cin).enumerate() {
                    let ix = ix0 + kx as isize;
                    if ix < 0 || ix >= self.w as isize {
                        d.fill(0.0);
                    } else {
                        let at = row + ix as usize * self.cin;
                        copy(d, &x[at..at + self.cin], relu);
                    }
                }
            }
        }
    }

    /// Adds `cols` `[rows, K]`, the gradients of rows `r0..r0 + rows`' fields, onto the
    /// input positions they were read from, in `dx`, which starts at image `img0`.
    fn col2im(&self, cols: &[f32], img0: usize, r0: usize, rows: usize, dx: &mut [f32]) {
        let (kc, depth) = (self.k * self.cin, self.depth());
        for (i, field) in cols[..rows * depth].chunks_exact(depth).enumerate() {
            let (base, iy0, ix0) = self.origin(r0 + i, img0);
            for (ky, src) in field.chunks_exact(kc).enumerate() {
                let iy = iy0 + ky as isize;
                if iy < 0 || iy >= self.h as isize {
                    continue;
                }
                let row = base + iy as usize * self.w * self.cin;
                if ix0 >= 0 && ix0 as usize + self.k <= self.w {
                    let at = row + ix0 as usize * self.cin;
                    add(&mut dx[at..at + kc], src);
                    continue;
                }
                for (kx, s) in src.chunks_exact(self.cin).enumerate() {
                    let ix = ix0 + kx as isize;
                    if ix >= 0 && ix < self.w as isize {
                        let at = row + ix as usize * self.cin;
                        add(&mut dx[at..at + self.cin], s);
                    }
                }
            }
        }
    }

    /// Where row `r`'s field starts: its image's first value relative to image `img0`, and the
    /// field's top-left corner (negative inside the padding).
    fn origin(&self, r: usize, img0: usize) -> (usize, isize, isize) {
        let (img, pos) = (r / self.positions(), r % self.positions());
        let (oy, ox) = (pos / self.ow, pos % self.ow);
        (
            (img - img0) * self.image(),
            (oy * self.stride) as isize - self.pad as isize,
            (ox * self.stride) as isize - self.pad as isize,
        )
    }

    /// `W_p [K, C_out]` (rows in `(ky, kx, c_in)` order) from `[C_out, C_in, k, k]`.
    fn pack(&self, w: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; w.len()];
        for o in 0..self.cout {
            for c in 0..self.cin {
                for ky in 0..self.k {
                    for kx in 0..self.k {
                        let p = (ky * self.k + kx) * self.cin + c;
                        out[p * self.cout + o] = w[((o * self.cin + c) * self.k + ky) * self.k + kx];
                    }
                }
            }
        }
        out
    }

    /// [`Self::pack`]'s inverse.
    fn unpack(&self, wp: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; wp.len()];
        for o in 0..self.cout {
            for c in 0..self.cin {
                for ky in 0..self.k {
                    for kx in 0..self.k {
                        let p = (ky * self.k + kx) * self.cin + c;
                        out[((o * self.cin + c) * self.k + ky) * self.k + kx] = wp[p * self.cout + o];
                    }
                }
            }
        }
        out
    }
}

fn copy(dst: &mut [f32], src: &[f32], relu: bool) {
    if relu {
        dst.iter_mut().zip(src).for_each(|(d, &s)| *d = s.max(0.0));
    } else {
        dst.copy_from_slice(src);
    }
}

fn add(dst: &mut [f32], src: &[f32]) {
    dst.iter_mut().zip(src).for_each(|(d, &s)| *d += s);
}

thread_local! {
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on this thread's scratch buffer of at least `len` values (kept between calls;
/// a nested call gets a buffer of its own).
fn scratch<T>(len: usize, f: impl FnOnce(&mut [f32]) -> T) -> T {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, 0.0);
            }
            f(&mut buf[..len])
        }
        Err(_) => f(&mut vec![0.0; len]),
    })
}

/// Whether the groups go to Rayon's threads: more than one thread configured, and more than
/// one group.
fn parallel(groups: usize) -> bool {
    groups > 1 && super::matmul_threads() > 1
}

/// Runs `f(group, item)` for every group, on Rayon's threads where [`parallel`].
fn for_groups<I: Send, F: Fn(usize, I) + Sync>(items: Vec<I>, f: F) {
    if parallel(items.len()) {
        items.into_par_iter().enumerate().for_each(|(g, it)| f(g, it));
    } else {
        items.into_iter().enumerate().for_each(|(g, it)| f(g, it));
    }
}

struct ConvOp(Conv2dParams);

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        "herd-conv2d"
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
        let g = Geometry::new(lx, lw, lb, self.0)?;
        let (x, w, b) = (f32_of(sx, lx, "x")?, f32_of(sw, lw, "weight")?, f32_of(sb, lb, "bias")?);
        let y = g.forward(x, &g.pack(w), Some(b), self.0.relu_input, self.0.relu_output);
        Ok((CpuStorage::F32(y), Shape::from_dims(&[g.n, g.oh, g.ow, g.cout])))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (x, w, b) = (x.contiguous()?, w.contiguous()?, b.contiguous()?);
        let g = Geometry::new(x.layout(), w.layout(), b.layout(), self.0)?;
        let grad = grad_res.contiguous()?;
        let (g_store, g_layout) = grad.storage_and_layout();
        let (y_store, y_layout) = res.storage_and_layout();
        let (x_store, x_layout) = x.storage_and_layout();
        let (w_store, w_layout) = w.storage_and_layout();
        let gv = cpu_f32(&g_store, g_layout, "gradient")?;
        let yv = cpu_f32(&y_store, y_layout, "output")?;
        let xv = cpu_f32(&x_store, x_layout, "x")?;
        let wv = cpu_f32(&w_store, w_layout, "weight")?;
        let wp = g.pack(wv);
        let (positions, depth, chunk, gi) = (g.positions(), g.depth(), g.chunk_rows(), g.group_images());

        // g' = g ⊙ 1[y > 0] where the output is ReLU-activated.
        let gp: Cow<'_, [f32]> = if self.0.relu_output {
            Cow::Owned(gv.iter().zip(yv).map(|(&d, &y)| if y > 0.0 { d } else { 0.0 }).collect())
        } else {
            Cow::Borrowed(gv)
        };
        let mut db = vec![0.0f32; g.cout];
        for row in gp.chunks_exact(g.cout) {
            add(&mut db, row);
        }

        let want_dx = x.track_op();
        // ∂x as the forward pass of the transposed convolution where the stride is 1 (one
        // gather and one well-shaped product per chunk); else ∂cols = g'·W_pᵀ and col2im below.
        let transposed = if want_dx { g.transposed(wv) } else { None };
        let mut dx = match &transposed {
            Some((t, tp)) => t.forward(&gp, tp, None, false, false),
            None if want_dx => vec![0.0f32; xv.len()],
            None => Vec::new(),
        };
        let col2im = want_dx && transposed.is_none();
        let groups = gp.chunks(gi * positions * g.cout).count();
        let mut partials = vec![0.0f32; groups * depth * g.cout];
        let dx_parts: Vec<Option<&mut [f32]>> = if want_dx {
            dx.chunks_mut(gi * g.image()).map(Some).collect()
        } else {
            (0..groups).map(|_| None).collect()
        };
        let work: Vec<_> = partials.chunks_mut(depth * g.cout).zip(dx_parts).collect();
        for_groups(work, |group, (dw, mut dxg)| {
            let img0 = group * gi;
            let grads = &gp[img0 * positions * g.cout..((img0 + gi).min(g.n)) * positions * g.cout];
            let xs = &xv[img0 * g.image()..];
            scratch(2 * chunk * depth, |buf| {
                let (cols, dcols) = buf.split_at_mut(chunk * depth);
                for (c, gc) in grads.chunks(chunk * g.cout).enumerate() {
                    let (r0, n) = (img0 * positions + c * chunk, gc.len() / g.cout);
                    g.im2col(xs, img0, self.0.relu_input, r0, n, cols);
                    // ∂W_p [K, C_out] += colsᵀ · g'.
                    matmul_one_thread(
                        (depth, g.cout, n),
                        dw,
                        (g.cout, 1),
                        c > 0,
                        View::transposed(&cols[..n * depth], depth),
                        View::rows(gc, g.cout),
                    );
                    if let (Some(dxg), true) = (dxg.as_deref_mut(), col2im) {
                        // ∂cols [n, K] = g' · W_pᵀ, added back onto the fields' pixels.
                        matmul_one_thread(
                            (n, depth, g.cout),
                            dcols,
                            (depth, 1),
                            false,
                            View::rows(gc, g.cout),
                            View::transposed(&wp, g.cout),
                        );
                        g.col2im(dcols, img0, r0, n, dxg);
                    }
                }
            });
            if let (Some(dxg), true) = (dxg, self.0.relu_input) {
                let xg = &xs[..dxg.len()];
                dxg.iter_mut().zip(xg).for_each(|(d, &v)| {
                    if v <= 0.0 {
                        *d = 0.0
                    }
                });
            }
        });
        // The groups' partial ∂W_p summed in group order: the same bits on any thread count.
        let (first, rest) = partials.split_at_mut(depth * g.cout);
        for part in rest.chunks_exact(depth * g.cout) {
            add(first, part);
        }
        let dw = g.unpack(first);
        let dev = x.device();
        Ok((
            if want_dx { Some(Tensor::from_vec(dx, x.shape(), dev)?) } else { None },
            Some(Tensor::from_vec(dw, w.shape(), dev)?),
            Some(Tensor::from_vec(db, g.cout, dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use candle_core::{Device, Var};

    /// Values in (−1, 1), never exactly 0 (where Candle's ReLU passes a gradient and
    /// PyTorch's, which the op follows, does not).
    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let v = ((i as u32).wrapping_mul(2_654_435_761) ^ seed.wrapping_mul(40_503)) % 1000;
                v as f32 / 500.0 - 0.999
            })
            .collect()
    }

    /// The op against Candle's own `conv2d` (between permutes), forward and every gradient,
    /// over every geometry the torsos use and some they do not (padding with stride, a field
    /// wider than the image's rest, chunks that end inside an image, one thread group and many).
    #[test]
    fn matches_candles_conv2d_and_its_gradients() {
        // (n, h, w, cin, cout, k, stride, pad)
        let shapes = [
            (2, 10, 10, 4, 16, 3, 1, 0),
            (3, 36, 36, 2, 32, 8, 4, 0),
            (2, 8, 8, 32, 64, 4, 2, 0),
            (2, 7, 7, 64, 64, 3, 1, 0),
            (2, 13, 11, 3, 16, 3, 1, 1),
            // (H + 2p − k) a multiple of the stride: Candle's own conv2d backward fails
            // otherwise (its transposed convolution comes out one short); the PyTorch cases
            // (`tests/conv_layers.rs`) have odd sides with a stride.
            (1, 5, 7, 16, 32, 3, 2, 1),
            (40, 6, 6, 8, 8, 3, 1, 1),
            (1, 3, 3, 1, 1, 3, 1, 2),
        ];
        for (n, h, w, cin, cout, k, stride, padding) in shapes {
            for (relu_input, relu_output) in [(false, false), (true, false), (false, true), (true, true)] {
                let p = Conv2dParams { stride, padding, relu_input, relu_output };
                let dev = Device::Cpu;
                let x = Var::from_vec(values(n * h * w * cin, 1), (n, h, w, cin), &dev).unwrap();
                let wt = Var::from_vec(values(cout * cin * k * k, 2), (cout, cin, k, k), &dev).unwrap();
                let b = Var::from_vec(values(cout, 3), cout, &dev).unwrap();
                let ours = conv2d_nhwc(x.as_tensor(), wt.as_tensor(), b.as_tensor(), p).unwrap();
                let theirs = generic(x.as_tensor(), wt.as_tensor(), b.as_tensor(), p).unwrap();
                assert_eq!(ours.dims(), theirs.dims());
                let up = Tensor::from_vec(values(ours.elem_count(), 4), ours.shape(), &dev).unwrap();
                let ga = (&ours * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let gb = (&theirs * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let close = |a: &Tensor, b: &Tensor, what: &str| {
                    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    assert_eq!(a.len(), b.len());
                    for (i, (p, q)) in a.iter().zip(&b).enumerate() {
                        assert!(
                            (p - q).abs() <= 2e-4 * (1.0 + q.abs()),
                            "{what}[{i}] {p} vs {q}: {:?}",
                            (n, h, w, cin, cout, k, stride, padding, relu_input, relu_output)
                        );
                    }
                };
                close(&ours, &theirs, "output");
                for (v, what) in [(&x, "dx"), (&wt, "dw"), (&b, "db")] {
                    close(ga.get(v.as_tensor()).unwrap(), gb.get(v.as_tensor()).unwrap(), what);
                }
            }
        }
    }

    /// The same values and gradients, bit for bit, on one thread and on two.
    #[test]
    fn threads_do_not_change_the_bits() {
        let (n, h, w, cin, cout) = (9, 21, 21, 8, 16);
        let dev = Device::Cpu;
        let x = Var::from_vec(values(n * h * w * cin, 5), (n, h, w, cin), &dev).unwrap();
        let wt = Var::from_vec(values(cout * cin * 9, 6), (cout, cin, 3, 3), &dev).unwrap();
        let b = Var::from_vec(values(cout, 7), cout, &dev).unwrap();
        let p = Conv2dParams { stride: 1, padding: 1, relu_input: true, relu_output: false };
        let run = || {
            let y = conv2d_nhwc(x.as_tensor(), wt.as_tensor(), b.as_tensor(), p).unwrap();
            let up = Tensor::from_vec(values(y.elem_count(), 8), y.shape(), &dev).unwrap();
            let g = (&y * &up).unwrap().sum_all().unwrap().backward().unwrap();
            [y, g.get(x.as_tensor()).unwrap().clone(), g.get(wt.as_tensor()).unwrap().clone()]
                .map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
        };
        let one = run();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let before = super::super::matmul_threads();
        super::super::MATMUL_THREADS.store(2, std::sync::atomic::Ordering::Relaxed);
        let two = pool.install(run);
        super::super::MATMUL_THREADS.store(before, std::sync::atomic::Ordering::Relaxed);
        assert!(one == two, "one thread and two differ");
    }
}
