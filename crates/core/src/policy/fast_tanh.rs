//! tanh as one vectorised Candle op.
//!
//! Candle's `Tensor::tanh` calls libm's scalar `tanhf` per element (~14 ns each here), which
//! dominated the forward pass of a 64-64 tanh MLP: at batch 256, 900 µs of the separate
//! actor-critic's 915 µs. This op evaluates Eigen's rational approximation (the one
//! TensorFlow's CPU kernels use: a degree 13/6 odd/even polynomial ratio on inputs clamped to
//! ±7.9053, absolute error below 5e-7 over the whole line) in a loop LLVM vectorises, and its
//! backward pass `∂tanh(x) = 1 − tanh(x)²` in one fused loop too.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Storage, Tensor};

use crate::Result;

/// `tanh(x)` elementwise, with a gradient (off the CPU: Candle's own `tanh`).
pub fn tanh(x: &Tensor) -> Result<Tensor> {
    if !x.device().is_cpu() {
        return Ok(x.tanh()?);
    }
    Ok(x.contiguous()?.apply_op1(FastTanh)?)
}

/// Eigen's `ptanh_float` (Eigen/src/Core/arch/Default/GenericPacketMathFunctions.h).
#[inline(always)]
pub(crate) fn tanh_f32(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    const A1: f32 = 4.893_524_6e-3;
    const A3: f32 = 6.372_619_3e-4;
    const A5: f32 = 1.485_722_4e-5;
    const A7: f32 = 5.122_297e-8;
    const A9: f32 = -8.604_672e-11;
    const A11: f32 = 2.000_188e-13;
    const A13: f32 = -2.760_768_5e-16;
    const B0: f32 = 4.893_525e-3;
    const B2: f32 = 2.268_434_6e-3;
    const B4: f32 = 1.185_347_1e-4;
    const B6: f32 = 1.198_258_4e-6;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    // Horner's rule with fused multiply-adds (rounded once each, the same on every CPU: a
    // hardware FMA where the vector paths run, libm's exact `fmaf` in the scalar fallback —
    // so callers in hot loops compile them for FMA, see `has_avx2_fma`).
    let mut p = x2.mul_add(A13, A11);
    p = p.mul_add(x2, A9);
    p = p.mul_add(x2, A7);
    p = p.mul_add(x2, A5);
    p = p.mul_add(x2, A3);
    p = p.mul_add(x2, A1);
    p *= x;
    let mut q = x2.mul_add(B6, B4);
    q = q.mul_add(x2, B2);
    q = q.mul_add(x2, B0);
    p / q
}

/// `tanh_f32` of every element in place, in the widest vectors this CPU has (AVX-512 or
/// AVX2 with FMA, detected at run time; the release build's baseline is SSE2). The loop is
/// the same IEEE fused multiply-adds, multiplications, one division and the clamp at every
/// width, so every width gives bit-identical results.
pub(crate) fn tanh_in_place(xs: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        let fma = std::arch::is_x86_feature_detected!("fma");
        if fma && std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F and FMA, checked just above.
            return unsafe { wide::tanh_avx512(xs) };
        }
        if has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA, checked just above.
            return unsafe { wide::tanh_avx2(xs) };
        }
    }
    tanh_loop(xs)
}

/// Whether this CPU has AVX2 and FMA, for the loops that call [`tanh_f32`] element by
/// element (the LSTM cell's): compiled for them, its fused multiply-adds are instructions,
/// where the baseline build would call libm's `fmaf` for each.
#[cfg(target_arch = "x86_64")]
#[inline]
pub(crate) fn has_avx2_fma() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// `g ← g ⊙ (1 − y²)` in place, the gradient through `y = tanh(x)`, as wide as
/// [`tanh_in_place`] (bit-identical at every width too: a subtraction and two products).
pub(crate) fn tanh_grad_in_place(g: &mut [f32], y: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, checked just above.
            return unsafe { wide::tanh_grad_in_place_avx512(g, y) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            return unsafe { wide::tanh_grad_in_place_avx2(g, y) };
        }
    }
    tanh_grad_in_place_loop(g, y)
}

#[inline(always)]
fn tanh_grad_in_place_loop(g: &mut [f32], y: &[f32]) {
    for (g, &y) in g.iter_mut().zip(y) {
        *g *= 1.0 - y * y;
    }
}

#[inline(always)]
fn tanh_loop(xs: &mut [f32]) {
    xs.iter_mut().for_each(|v| *v = tanh_f32(*v));
}

/// The loops above compiled for wider vector units; LLVM vectorises each at its width.
#[cfg(target_arch = "x86_64")]
mod wide {
    #[target_feature(enable = "avx512f,fma")]
    pub(super) fn tanh_avx512(xs: &mut [f32]) {
        super::tanh_loop(xs)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn tanh_avx2(xs: &mut [f32]) {
        super::tanh_loop(xs)
    }

    #[target_feature(enable = "avx512f")]
    pub(super) fn tanh_grad_in_place_avx512(g: &mut [f32], y: &[f32]) {
        super::tanh_grad_in_place_loop(g, y)
    }

    #[target_feature(enable = "avx2")]
    pub(super) fn tanh_grad_in_place_avx2(g: &mut [f32], y: &[f32]) {
        super::tanh_grad_in_place_loop(g, y)
    }
}

/// The elements of a contiguous storage (inputs are made contiguous before the op runs).
pub(crate) fn contiguous<'a, T>(s: &'a [T], layout: &Layout) -> candle_core::Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&s[a..b]),
        None => candle_core::bail!("herd-fast-tanh: non-contiguous input {layout:?}"),
    }
}

/// The f32 elements of a contiguous CPU storage; `what` names the input in the error.
pub(crate) fn f32_of<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    match s {
        CpuStorage::F32(v) => contiguous(v, l),
        _ => candle_core::bail!("herd fused op: {what} is not f32"),
    }
}

/// The f32 elements of a tensor's storage, which must be on the CPU (a backward pass reads
/// the forward's tensors in place).
pub(crate) fn cpu_f32<'a>(s: &'a Storage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    match s {
        Storage::Cpu(c) => f32_of(c, l, what),
        _ => candle_core::bail!("herd fused op: {what} is not on the CPU"),
    }
}

struct FastTanh;

impl CustomOp1 for FastTanh {
    fn name(&self) -> &'static str {
        "herd-fast-tanh"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let shape = layout.shape().clone();
        match storage {
            CpuStorage::F32(s) => {
                let mut y = contiguous(s, layout)?.to_vec();
                tanh_in_place(&mut y);
                Ok((CpuStorage::F32(y), shape))
            }
            CpuStorage::F64(s) => {
                let x = contiguous(s, layout)?;
                Ok((CpuStorage::F64(x.iter().map(|v| v.tanh()).collect()), shape))
            }
            _ => candle_core::bail!("herd-fast-tanh: only f32 and f64 are supported"),
        }
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(res.contiguous()?.apply_op2_no_bwd(&grad_res.contiguous()?, &TanhGrad)?))
    }
}

/// `grad · (1 − y²)` for `y = tanh(x)`.
struct TanhGrad;

impl CustomOp2 for TanhGrad {
    fn name(&self) -> &'static str {
        "herd-fast-tanh-grad"
    }

    fn cpu_fwd(
        &self,
        y: &CpuStorage,
        ly: &Layout,
        g: &CpuStorage,
        lg: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let shape = ly.shape().clone();
        match (y, g) {
            (CpuStorage::F32(y), CpuStorage::F32(g)) => {
                let (y, g) = (contiguous(y, ly)?, contiguous(g, lg)?);
                let mut out = g.to_vec();
                tanh_grad_in_place(&mut out, y);
                Ok((CpuStorage::F32(out), shape))
            }
            (CpuStorage::F64(y), CpuStorage::F64(g)) => {
                let (y, g) = (contiguous(y, ly)?, contiguous(g, lg)?);
                Ok((CpuStorage::F64(y.iter().zip(g).map(|(&y, &g)| g * (1.0 - y * y)).collect()), shape))
            }
            _ => candle_core::bail!("herd-fast-tanh-grad: mismatched or unsupported dtypes"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Measured worst case 4.1e-7, just past the clamp at 7.905 where tanh is 1 − 3.7e-7.
    const TANH_ABS_TOL: f64 = 5e-7;

    #[test]
    fn matches_std_tanh_everywhere() {
        let mut worst = 0.0f64;
        for i in -2_000_000..=2_000_000 {
            let x = i as f32 * 1e-5; // [-20, 20]
            worst = worst.max((tanh_f32(x) as f64 - (x as f64).tanh()).abs());
        }
        for x in [f32::MAX, f32::MIN, 1e-30, -1e-30, 0.0] {
            worst = worst.max((tanh_f32(x) as f64 - (x as f64).tanh()).abs());
        }
        assert!(worst < TANH_ABS_TOL, "worst absolute error {worst}");
    }

    /// The wide loops this CPU dispatches to give exactly the scalar function's bits (the
    /// deterministic mode's byte-identical checkpoints rest on it), on a length that leaves a
    /// tail after every vector width, for values across the clamp and non-finite ones.
    #[test]
    fn wide_loops_are_bit_identical_to_the_scalar_function() {
        let mut xs: Vec<f32> = (0..100_003).map(|i| (i as f32 - 50_000.0) * 2.1e-4).collect();
        xs.extend([f32::MAX, f32::MIN, f32::INFINITY, f32::NEG_INFINITY, 1e-30, -0.0]);
        let mut wide = xs.clone();
        tanh_in_place(&mut wide);
        for (x, w) in xs.iter().zip(&wide) {
            assert_eq!(w.to_bits(), tanh_f32(*x).to_bits(), "tanh({x})");
        }
        let g: Vec<f32> = (0..xs.len()).map(|i| 1.5 - (i % 7) as f32 * 0.43).collect();
        let mut grad = g.clone();
        tanh_grad_in_place(&mut grad, &wide);
        assert_eq!(grad.len(), xs.len());
        for ((y, g), d) in wide.iter().zip(&g).zip(&grad) {
            assert_eq!(d.to_bits(), (g * (1.0 - y * y)).to_bits(), "grad at y = {y}");
        }
    }

    #[test]
    fn gradient_is_one_minus_tanh_squared() {
        let xs = [-3.0f32, -0.5, 0.0, 0.25, 2.0];
        let x = Var::from_slice(&xs, 5, &Device::Cpu).unwrap();
        // A strided (transposed) input goes through the non-contiguous path too.
        let y = tanh(x.as_tensor()).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let gx = g.get(x.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for (x, g) in xs.iter().zip(gx) {
            let want = 1.0 - (*x as f64).tanh().powi(2);
            assert!((g as f64 - want).abs() < 1e-6, "{g} vs {want}");
        }
        let m = Tensor::from_vec(vec![0.1f32, 0.2, 0.3, 0.4, 0.5, 0.6], (2, 3), &Device::Cpu)
            .unwrap()
            .t()
            .unwrap();
        let y = tanh(&m).unwrap().to_vec2::<f32>().unwrap();
        assert!((y[2][1] as f64 - 0.6f64.tanh()).abs() < 1e-6);
    }
}
