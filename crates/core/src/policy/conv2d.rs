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
//! read through a ReLU; for a stride-1 layer `∂x` is computed instead as the forward pass of
//! the transposed convolution (one more gather and product, no scatter). In channels-last
//! layout the rows of `y = cols · W_p` are the output's own rows (no transpose) and a field's
//! `k` neighbouring pixels are `k·C_in` contiguous values (one copy). The products run as
//! `yᵀ = W_pᵀ · colsᵀ` and `∂W_pᵀ = g'ᵀ · cols`, the orientation in which `gemm` reads both
//! operands where they lie instead of copying `cols` into its panels first.
//!
//! The first layer of a torso reads observation rows ([`conv2d_observations`]): bytes or f32,
//! planar or interleaved ([`ImageRows`]), each thread converting its own images just before
//! their fields are gathered.
//!
//! The rows are processed in chunks of about 64 k values of `cols` (`CHUNK_FLOATS`), so that a
//! chunk's fields stay in the cache between their gather and their product, in a scratch
//! buffer each thread keeps ([`super::scratch`]): no allocation per chunk. Whole images form the
//! groups of rows that threads share ([`super::matmul_threads`], `learner.threads`): each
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

use super::fast_tanh::{contiguous, cpu_f32, f32_of};
use super::matmul::{View, matmul_one_thread, repeat_rows};
use super::scratch::with_scratch;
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
        let op = ConvOp { params: p, rows: None };
        return Ok(x.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, op)?);
    }
    generic(x, w, b, p)
}

/// How observation rows hold an image: `(C, H, W)`, planar (channels × height × width, a frame
/// stack) or interleaved (height × width × channels, MinAtar, Atari frames), and the factor
/// every value is multiplied by (1/255 for byte frames).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageRows {
    /// Channels, height and width of one image.
    pub chw: (usize, usize, usize),
    /// Channels × height × width (else height × width × channels).
    pub planar: bool,
    /// Every value is multiplied by this.
    pub scale: f32,
}

impl ImageRows {
    /// Values of one image.
    fn len(&self) -> usize {
        self.chw.0 * self.chw.1 * self.chw.2
    }

    /// Images `first..first + count` of `rows` as channels-last f32 times the scale, into `dst`.
    fn convert<T: Copy>(
        &self,
        rows: &[T],
        to_f32: impl Fn(T) -> f32,
        first: usize,
        count: usize,
        dst: &mut [f32],
    ) {
        let (c, h, w) = self.chw;
        let (len, s) = (self.len(), self.scale);
        let src = &rows[first * len..(first + count) * len];
        if !self.planar {
            dst.iter_mut().zip(src).for_each(|(d, &v)| *d = to_f32(v) * s);
            return;
        }
        for (img, out) in src.chunks_exact(len).zip(dst.chunks_exact_mut(len)) {
            for (i, px) in out.chunks_exact_mut(c).enumerate().take(h * w) {
                for (ch, d) in px.iter_mut().enumerate() {
                    *d = to_f32(img[ch * h * w + i]) * s;
                }
            }
        }
    }

    /// `[B, H, W, C]` f32 of rows `[B, C·H·W]` from Candle's generic ops (any device).
    pub fn generic(&self, obs: &Tensor) -> Result<Tensor> {
        let (c, h, w) = self.chw;
        let b = obs.dim(0)?;
        let x = super::as_f32(obs)?.affine(f64::from(self.scale), 0.0)?;
        Ok(if self.planar {
            x.reshape((b, c, h, w))?.permute((0, 2, 3, 1))?.contiguous()?
        } else {
            x.reshape((b, h, w, c))?
        })
    }
}

/// A network's first convolution, straight from observation rows `[B, C·H·W]` (f32 or
/// bytes, laid out as `rows` says): [`conv2d_nhwc`] of the rows as channels-last f32, where
/// each thread converts only its own group of images, into a buffer it keeps, just before
/// their fields are gathered (no batch-sized f32 copy of the observations). No gradient flows
/// into the observations.
pub fn conv2d_observations(
    obs: &Tensor,
    rows: ImageRows,
    w: &Tensor,
    b: &Tensor,
    p: Conv2dParams,
) -> Result<Tensor> {
    let fused = obs.device().is_cpu()
        && matches!(obs.dtype(), DType::F32 | DType::U8)
        && [w.dtype(), b.dtype()].iter().all(|&d| d == DType::F32)
        && obs.rank() == 2;
    if fused {
        let op = ConvOp { params: p, rows: Some(rows) };
        return Ok(obs.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, op)?);
    }
    generic(&rows.generic(obs)?.detach(), w, b, p)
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
    /// The geometry of an input of `x`'s shape, or of rows of images as `rows` says.
    fn new(
        x: &Layout,
        rows: Option<ImageRows>,
        w: &Layout,
        b: &Layout,
        p: Conv2dParams,
    ) -> candle_core::Result<Self> {
        let (n, h, wd, cin) = match rows {
            None => x.shape().dims4()?,
            Some(r) => {
                let (n, len) = x.shape().dims2()?;
                if len != r.len() {
                    candle_core::bail!("herd-conv2d: rows of {len}, images of {:?} hold {}", r.chw, r.len())
                }
                (n, r.chw.1, r.chw.2, r.chw.0)
            }
        };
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
        x: Input<'_>,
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
            let images = out.len() / (positions * self.cout);
            x.with_images(self, img0, images, |xs| {
                with_scratch(&COLS, chunk * depth, |cols| {
                    for (c, dst) in out.chunks_mut(chunk * self.cout).enumerate() {
                        let (r0, n) = (img0 * positions + c * chunk, dst.len() / self.cout);
                        self.im2col(xs, img0, relu_input, r0, n, cols);
                        // yᵀ [C_out, n] += W_pᵀ · colsᵀ, written into y's rows: gemm reads both
                        // operands as they lie (W_pᵀ unit-stride down its columns, each field
                        // contiguous), where `cols · W_p` had it copy `cols` element by element
                        // into its panels first (most of a small batch's time).
                        matmul_one_thread(
                            (self.cout, n, depth),
                            dst,
                            (1, self.cout),
                            true,
                            View::transposed(wp, self.cout),
                            View::transposed(&cols[..n * depth], depth),
                        );
                    }
                })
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

    /// Calls `f(i_p, i_w)` for every filter value: its index in `W_p [K, C_out]` (rows in
    /// `(ky, kx, c_in)` order) and in PyTorch's `[C_out, C_in, k, k]` (in that order, so `i_w`
    /// counts up; nested loops, no division per value: the act of a batch of one repacks its
    /// filters on every call).
    fn for_each_filter_place(&self, mut f: impl FnMut(usize, usize)) {
        let (k, cin, cout) = (self.k, self.cin, self.cout);
        let mut iw = 0;
        for o in 0..cout {
            for c in 0..cin {
                for ky in 0..k {
                    for kx in 0..k {
                        f(((ky * k + kx) * cin + c) * cout + o, iw);
                        iw += 1;
                    }
                }
            }
        }
    }

    /// `W_p` from `[C_out, C_in, k, k]`.
    fn pack(&self, w: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; w.len()];
        self.for_each_filter_place(|ip, iw| out[ip] = w[iw]);
        out
    }

    /// [`Self::pack`]'s inverse.
    fn unpack(&self, wp: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; wp.len()];
        self.for_each_filter_place(|ip, iw| out[iw] = wp[ip]);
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
    /// Receptive fields (and their gradients) of one chunk of rows.
    static COLS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// One group's images converted from observation rows.
    static IMAGES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// What a convolution reads: channels-last activations, or observation rows.
#[derive(Clone, Copy)]
enum Input<'a> {
    /// `[N, H, W, C]` f32.
    Nhwc(&'a [f32]),
    /// Rows of f32 images.
    F32Rows(&'a [f32], ImageRows),
    /// Rows of byte images.
    U8Rows(&'a [u8], ImageRows),
}

impl<'a> Input<'a> {
    /// The op's input storage: observation rows when `rows` says how they hold images.
    fn of(s: &'a CpuStorage, l: &Layout, rows: Option<ImageRows>) -> candle_core::Result<Self> {
        Ok(match (rows, s) {
            (None, _) => Self::Nhwc(f32_of(s, l, "x")?),
            (Some(r), CpuStorage::F32(v)) => Self::F32Rows(contiguous(v, l)?, r),
            (Some(r), CpuStorage::U8(v)) => Self::U8Rows(contiguous(v, l)?, r),
            (Some(_), _) => candle_core::bail!("herd-conv2d: observations are f32 or u8"),
        })
    }

    /// Runs `f` on images `img0..img0 + count` as channels-last f32: a slice of the
    /// activations from image `img0` on, or the rows converted into this thread's buffer.
    fn with_images<T>(self, g: &Geometry, img0: usize, count: usize, f: impl FnOnce(&[f32]) -> T) -> T {
        let len = count * g.image();
        match self {
            Self::Nhwc(x) => f(&x[img0 * g.image()..]),
            Self::F32Rows(x, r) => with_scratch(&IMAGES, len, |buf| {
                r.convert(x, |v| v, img0, count, buf);
                f(buf)
            }),
            Self::U8Rows(x, r) => with_scratch(&IMAGES, len, |buf| {
                r.convert(x, f32::from, img0, count, buf);
                f(buf)
            }),
        }
    }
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

/// The convolution op: its hyper-parameters, and how its input holds images where it reads
/// observation rows.
struct ConvOp {
    params: Conv2dParams,
    rows: Option<ImageRows>,
}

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
        let p = self.params;
        let g = Geometry::new(lx, self.rows, lw, lb, p)?;
        let x = Input::of(sx, lx, self.rows)?;
        let (w, b) = (f32_of(sw, lw, "weight")?, f32_of(sb, lb, "bias")?);
        let y = g.forward(x, &g.pack(w), Some(b), p.relu_input, p.relu_output);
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
        let p = self.params;
        let g = Geometry::new(x.layout(), self.rows, w.layout(), b.layout(), p)?;
        let grad = grad_res.contiguous()?;
        let (g_store, g_layout) = grad.storage_and_layout();
        let (y_store, y_layout) = res.storage_and_layout();
        let (x_store, x_layout) = x.storage_and_layout();
        let (w_store, w_layout) = w.storage_and_layout();
        let gv = cpu_f32(&g_store, g_layout, "gradient")?;
        let yv = cpu_f32(&y_store, y_layout, "output")?;
        let xv = match &*x_store {
            candle_core::Storage::Cpu(cpu) => Input::of(cpu, x_layout, self.rows)?,
            _ => candle_core::bail!("herd-conv2d: x is not on the CPU"),
        };
        let wv = cpu_f32(&w_store, w_layout, "weight")?;
        let (positions, depth, chunk, gi) = (g.positions(), g.depth(), g.chunk_rows(), g.group_images());

        // g' = g ⊙ 1[y > 0] where the output is ReLU-activated.
        let gp: Cow<'_, [f32]> = if p.relu_output {
            Cow::Owned(gv.iter().zip(yv).map(|(&d, &y)| if y > 0.0 { d } else { 0.0 }).collect())
        } else {
            Cow::Borrowed(gv)
        };
        let mut db = vec![0.0f32; g.cout];
        for row in gp.chunks_exact(g.cout) {
            add(&mut db, row);
        }

        // Observation rows carry no gradient.
        let want_dx = x.track_op() && self.rows.is_none();
        // ∂x as the forward pass of the transposed convolution where the stride is 1 (one
        // gather and one well-shaped product per chunk); else ∂cols = g'·W_pᵀ and col2im below.
        let transposed = if want_dx { g.transposed(wv) } else { None };
        let mut dx = match &transposed {
            Some((t, tp)) => t.forward(Input::Nhwc(&gp), tp, None, false, false),
            None if want_dx => vec![0.0f32; x.elem_count()],
            None => Vec::new(),
        };
        let col2im = want_dx && transposed.is_none();
        // The packed filters only where ∂cols = g'·W_pᵀ needs them.
        let wp = if col2im { g.pack(wv) } else { Vec::new() };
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
            let images = gi.min(g.n - img0);
            let grads = &gp[img0 * positions * g.cout..(img0 + images) * positions * g.cout];
            xv.with_images(&g, img0, images, |xs| {
                with_scratch(&COLS, 2 * chunk * depth, |buf| {
                    let (cols, dcols) = buf.split_at_mut(chunk * depth);
                    for (c, gc) in grads.chunks(chunk * g.cout).enumerate() {
                        let (r0, n) = (img0 * positions + c * chunk, gc.len() / g.cout);
                        g.im2col(xs, img0, p.relu_input, r0, n, cols);
                        // ∂W_p [K, C_out] += colsᵀ · g'.
                        // (as ∂W_pᵀ [C_out, K] += g'ᵀ · cols, the same orientation as the forward's).
                        matmul_one_thread(
                            (g.cout, depth, n),
                            dw,
                            (1, g.cout),
                            c > 0,
                            View::transposed(gc, g.cout),
                            View::rows(&cols[..n * depth], depth),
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
                if let (Some(dxg), true) = (dxg, p.relu_input) {
                    let len = dxg.len();
                    dxg.iter_mut().zip(&xs[..len]).for_each(|(d, &v)| {
                        if v <= 0.0 {
                            *d = 0.0
                        }
                    });
                }
            });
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

    /// The first layer straight from observation rows (bytes and f32, planar and interleaved,
    /// batches of one thread group and of several) is the convolution of the rows converted to
    /// channels-last f32 first: the same outputs and weight and bias gradients, bit for bit.
    #[test]
    fn observation_rows_are_the_converted_images() {
        let dev = Device::Cpu;
        for (n, planar, bytes) in [(3, true, true), (9, false, true), (20, true, false), (1, false, false)] {
            let (c, h, w, cout) = (4, 21, 17, 8);
            let rows = ImageRows { chw: (c, h, w), planar, scale: if bytes { 1.0 / 255.0 } else { 0.5 } };
            let raw: Vec<u8> = (0..n * c * h * w).map(|i| ((i * 37 + 11) % 256) as u8).collect();
            let obs = if bytes {
                Tensor::from_vec(raw, (n, c * h * w), &dev).unwrap()
            } else {
                let v: Vec<f32> = raw.iter().map(|&b| f32::from(b) - 100.0).collect();
                Tensor::from_vec(v, (n, c * h * w), &dev).unwrap()
            };
            let wt = Var::from_vec(values(cout * c * 9, 2), (cout, c, 3, 3), &dev).unwrap();
            let b = Var::from_vec(values(cout, 3), cout, &dev).unwrap();
            let p = Conv2dParams { stride: 2, padding: 1, relu_input: false, relu_output: true };
            let direct = conv2d_observations(&obs, rows, wt.as_tensor(), b.as_tensor(), p).unwrap();
            let nhwc = rows.generic(&obs).unwrap();
            let converted = conv2d_nhwc(&nhwc, wt.as_tensor(), b.as_tensor(), p).unwrap();
            let v = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(v(&direct), v(&converted), "{n} images, planar {planar}, bytes {bytes}");
            let up = Tensor::from_vec(values(direct.elem_count(), 4), direct.shape(), &dev).unwrap();
            let ga = (&direct * &up).unwrap().sum_all().unwrap().backward().unwrap();
            let gb = (&converted * &up).unwrap().sum_all().unwrap().backward().unwrap();
            for var in [&wt, &b] {
                assert_eq!(v(ga.get(var.as_tensor()).unwrap()), v(gb.get(var.as_tensor()).unwrap()));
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
