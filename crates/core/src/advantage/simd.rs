//! The instruction-set dispatch and the block-of-columns driver that V-trace and GAE share.
//!
//! Both estimators are backward recurrences over time that are independent across the B
//! columns of a time-major `[T][B]` batch, and both run as one elementwise pre-pass over all
//! T·B entries followed by the recurrence on blocks of columns. A [`ColumnPass`] says what the
//! two phases compute; [`run`] compiles them for AVX2 (with FMA if the pass allows it) where the
//! CPU has it, else for the baseline target (SSE2 on x86-64), and walks the blocks.

/// Columns per narrow block: one AVX2 register of f32 (two SSE ones).
pub(crate) const LANES: usize = 8;

/// A backward pass over a shape-checked, non-empty `[T][B]` batch that fills two `[T][B]`
/// output buffers, `a` and `b`: first [`ColumnPass::prepare`] over every entry, then
/// [`ColumnPass::block`] on every column, several at a time.
pub(crate) trait ColumnPass {
    /// The working float type.
    type F;
    /// Whether the AVX2 build may also enable fused multiply-adds. FMA rounds a·b + c once
    /// instead of twice, so a pass that must give bit-identical results on every CPU leaves
    /// this `false`: then only AVX2 is enabled and both builds round every operation alike.
    const FMA: bool;

    /// B, the number of columns.
    fn columns(&self) -> usize;

    /// The elementwise phase, in one contiguous, branch-free loop that vectorises. `FMA`:
    /// whether the code is compiled with fused multiply-adds available (only ever `true` when
    /// [`ColumnPass::FMA`] is).
    fn prepare<const FMA: bool>(&self, a: &mut [Self::F], b: &mut [Self::F]);

    /// The recurrence on columns `j..j + W`, every time step, after [`ColumnPass::prepare`].
    fn block<const W: usize>(&self, j: usize, a: &mut [Self::F], b: &mut [Self::F]);
}

/// Runs `pass` compiled for AVX2 where the CPU has it (and FMA, if [`ColumnPass::FMA`] asks
/// for it and the CPU has that too; Intel since Haswell, AMD since Excavator), else for the
/// baseline target. A pass that asks for FMA runs on the baseline build when the CPU lacks
/// it, so its two builds are AVX2 + FMA and baseline, never AVX2 alone. AVX2 doubles the
/// vector width over x86-64's SSE2.
///
/// The blocks are `WIDE` columns wide while the batch is that wide (several independent
/// recurrences in flight hide the latency of each, and a block reads whole cache lines of every
/// row), then [`LANES`] wide, then one column at a time.
///
/// The outputs are separate `&mut` arguments all the way down, not fields of `pass`: that
/// tells the compiler that stores to them alias none of the inputs.
pub(crate) fn run<P: ColumnPass, const WIDE: usize>(pass: &P, a: &mut [P::F], b: &mut [P::F]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected;
        if P::FMA {
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                // SAFETY: `run_avx2_fma` only requires AVX2 and FMA, and the CPU has both
                // (checked just above).
                unsafe { run_avx2_fma::<P, WIDE>(pass, a, b) };
                return;
            }
        } else if is_x86_feature_detected!("avx2") {
            // SAFETY: `run_avx2` only requires AVX2, and the CPU has it (checked just above).
            unsafe { run_avx2::<P, WIDE>(pass, a, b) };
            return;
        }
    }
    phases::<P, WIDE, false>(pass, a, b);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn run_avx2_fma<P: ColumnPass, const WIDE: usize>(pass: &P, a: &mut [P::F], b: &mut [P::F]) {
    phases::<P, WIDE, true>(pass, a, b);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn run_avx2<P: ColumnPass, const WIDE: usize>(pass: &P, a: &mut [P::F], b: &mut [P::F]) {
    phases::<P, WIDE, false>(pass, a, b);
}

/// Both phases, inlined into the instruction-set build that calls it.
#[inline(always)]
fn phases<P: ColumnPass, const WIDE: usize, const FMA: bool>(pass: &P, a: &mut [P::F], b: &mut [P::F]) {
    pass.prepare::<FMA>(a, b);
    // One block of columns at a time over the whole time loop, so that a block's running
    // state stays in registers (a row-at-a-time loop over short rows spends its time on
    // per-row overhead instead).
    let columns = pass.columns();
    let mut j = 0;
    while j + WIDE <= columns {
        pass.block::<WIDE>(j, a, b);
        j += WIDE;
    }
    while j + LANES <= columns {
        pass.block::<LANES>(j, a, b);
        j += LANES;
    }
    for j in j..columns {
        pass.block::<1>(j, a, b);
    }
}

/// `row[i..i + W]` as an array, which the compiler keeps in registers.
#[inline(always)]
pub(crate) fn lanes<F: Copy, const W: usize>(row: &[F], i: usize) -> [F; W] {
    let row = &row[i..i + W];
    std::array::from_fn(|l| row[l])
}
