//! `dst (+)= lhs · rhs` in f32 for the small dense layers of RL networks: `gemm` for the
//! products it is built for, three short loops for the skinny ones it is not.
//!
//! A 64 × 64 actor-critic's products come in two kinds. Hidden layers (`[B, 64] · [64, 64]`
//! and their gradients) are what `gemm` (the crate Candle's own CPU matmul calls) tiles well:
//! ~75 GFLOP/s on one core here. The first layer reads a handful of observation features
//! (`k = 4` for CartPole), a head writes two logits or one value (`n ≤ 2`), and the head's
//! weight gradient has two rows (`m ≤ 2`): there `gemm` spends its time packing and in edge
//! tiles, 10–30 GFLOP/s, measured here (`[512, 64] · [64, 2]` took 13 µs for 0.13 M
//! multiply-adds). Those three shapes take a loop each, with the small dimension innermost
//! in registers:
//!
//! - **small k** (`k ≤ SMALL`): each destination row is `Σ_p lhs[r, p] · rhs[p, :]`, the
//!   right-hand rows read contiguously, 32 columns kept in registers across `p`;
//! - **small n** (`n ≤ SMALL`): each element is a dot product of a left row and a right
//!   column, both contiguous, in eight lanes summed at the end;
//! - **small m** (`m ≤ SMALL`): each destination row is `Σ_r lhs[i, r] · rhs[r, :]`, 32
//!   columns in registers across all `k` rows of the right-hand side.
//!
//! A product that fits none of them may fit one as its transpose (`Cᵀ = Bᵀ·Aᵀ`: a weight
//! gradient `g'ᵀ·x` with four input features is a small-m product transposed), or, when `k`
//! is small but the right-hand rows are not contiguous (a first layer's `x·Wᵀ`), after
//! copying the right-hand side row-major. The loops run
//! compiled for AVX2 + FMA where the CPU has them (fused multiply-adds; [`has_avx2_fma`]),
//! else for the baseline with separate multiplies and adds, so their sums round differently
//! from `gemm`'s and from each other's: values agree to rounding, as Candle's generic ops do.

use gemm::{Parallelism, gemm};

use super::fast_tanh::has_avx2_fma;
use super::scratch::with_scratch;

/// The largest dimension the skinny loops take.
const SMALL: usize = 8;

/// Products below this many multiply-adds run on the calling thread whatever the thread
/// setting: measured here (`herd bench policy`), splitting even a batch-1024 forward of the
/// 64×64 network (4 M multiply-adds a layer) over two threads made it slower, not faster.
const PARALLEL_MIN_MACS: usize = 1 << 24;

/// Batch-size-aware threading: one thread for small products, else the configured count
/// ([`super::matmul_threads`]).
fn parallelism(macs: usize) -> Parallelism {
    if macs < PARALLEL_MIN_MACS {
        return Parallelism::None;
    }
    match super::matmul_threads() {
        0 | 1 => Parallelism::None,
        n => Parallelism::Rayon(n),
    }
}

/// `rows` copies of `row`, one after the other (a bias to accumulate a product onto): a
/// handful of doubling copies rather than one short copy per row.
pub(crate) fn repeat_rows(row: &[f32], rows: usize) -> Vec<f32> {
    let len = row.len() * rows;
    let mut out = Vec::with_capacity(len);
    if rows > 0 {
        out.extend_from_slice(row);
    }
    while out.len() < len {
        let n = out.len().min(len - out.len());
        out.extend_from_within(..n);
    }
    out
}

/// A strided matrix view: element `(i, j)` at `i·rs + j·cs`.
#[derive(Clone, Copy)]
pub(crate) struct View<'a> {
    /// The values.
    pub(crate) data: &'a [f32],
    /// Row stride.
    pub(crate) rs: usize,
    /// Column stride.
    pub(crate) cs: usize,
}

impl<'a> View<'a> {
    /// A row-major `rows × cols` matrix (row stride `cols`).
    pub(crate) fn rows(data: &'a [f32], cols: usize) -> Self {
        Self { data, rs: cols, cs: 1 }
    }

    /// The transpose of a row-major matrix with `cols` columns.
    pub(crate) fn transposed(data: &'a [f32], cols: usize) -> Self {
        Self { data, rs: 1, cs: cols }
    }

    fn t(self) -> Self {
        Self { data: self.data, rs: self.cs, cs: self.rs }
    }

    /// Whether `rows × cols` elements lie inside the slice.
    fn fits(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `dst[m×n] (+)= lhs[m×k] · rhs[k×n]`, `dst` with row stride `dst_rs` and column stride
/// `dst_cs`; `accumulate` adds to what `dst` holds, else overwrites it (it need not be
/// initialised to anything in particular then, but must be valid f32s).
///
/// # Panics
/// When a view or the destination is too small for the shape.
pub(crate) fn matmul(
    shape: (usize, usize, usize),
    dst: &mut [f32],
    dst_strides: (usize, usize),
    accumulate: bool,
    lhs: View<'_>,
    rhs: View<'_>,
) {
    product(shape, dst, dst_strides, accumulate, lhs, rhs, true)
}

/// [`matmul`] on the calling thread whatever the thread setting: for callers that split a
/// larger computation across threads themselves (the convolutions of `policy::conv2d`), and
/// whose sums must not depend on how many threads there are.
///
/// # Panics
/// As [`matmul`].
pub(crate) fn matmul_one_thread(
    shape: (usize, usize, usize),
    dst: &mut [f32],
    dst_strides: (usize, usize),
    accumulate: bool,
    lhs: View<'_>,
    rhs: View<'_>,
) {
    product(shape, dst, dst_strides, accumulate, lhs, rhs, false)
}

fn product(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    (dst_rs, dst_cs): (usize, usize),
    accumulate: bool,
    lhs: View<'_>,
    rhs: View<'_>,
    threads: bool,
) {
    assert!(lhs.fits(m, k) && rhs.fits(k, n), "herd matmul: an operand is out of bounds");
    assert!(
        m == 0 || n == 0 || (m - 1) * dst_rs + (n - 1) * dst_cs < dst.len(),
        "herd matmul: destination too small"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    dst[i * dst_rs + j * dst_cs] = 0.0;
                }
            }
        }
        return;
    }
    let p = Product { m, n, k, dst_rs, dst_cs, accumulate, lhs, rhs };
    if let Some(kernel) = p.kernel() {
        return run(kernel, &p, dst);
    }
    let t = p.transposed();
    if let Some(kernel) = t.kernel() {
        return run(kernel, &t, dst);
    }
    if k <= SMALL {
        // A first layer's `x·Wᵀ` with a few input features: `Wᵀ` (k × n) copied row-major
        // costs k·n moves, against gemm's packing of it and its edge tiles.
        let packed: Vec<f32> =
            (0..k).flat_map(|q| (0..n).map(move |j| rhs.data[q * rhs.rs + j * rhs.cs])).collect();
        let p = Product { rhs: View::rows(&packed, n), ..p };
        return run(Kernel::SmallK, &p, dst);
    }
    if dst_cs == 1 && rhs.cs != 1 && (2..n).contains(&m) {
        return column_major_then_moved(&p, dst, threads);
    }
    call_gemm(&p, dst, threads)
}

thread_local! {
    /// [`column_major_then_moved`]'s product before it is moved into place.
    static COLUMN_MAJOR: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A row-major destination of fewer rows than columns — a small batch through a layer,
/// `x·Wᵀ` with `Wᵀ` a view of the weights: gemm solves a row-major product as its transpose
/// (to write columns), whose left operand is then the weights, and copies them into its panels
/// element by element on every call (`n·k` strided moves; 37 % of a MinAtar actor's time at
/// batch 16 in the profile). Written column-major instead, the product keeps its orientation
/// and gemm copies only the batch (`m·k`, fewer), then the `m·n` result is moved (or added)
/// into `dst`. Each sum is the same products in the same order.
fn column_major_then_moved(p: &Product<'_>, dst: &mut [f32], threads: bool) {
    let (m, n) = (p.m, p.n);
    with_scratch(&COLUMN_MAJOR, m * n, |tmp| {
        call_gemm(&Product { dst_rs: 1, dst_cs: m, accumulate: false, ..*p }, tmp, threads);
        for i in 0..m {
            let row = &mut dst[i * p.dst_rs..i * p.dst_rs + n];
            for (j, d) in row.iter_mut().enumerate() {
                let v = tmp[j * m + i];
                *d = if p.accumulate { *d + v } else { v };
            }
        }
    })
}

/// The product through `gemm`, on [`parallelism`]'s threads where `threads` allows.
fn call_gemm(p: &Product<'_>, dst: &mut [f32], threads: bool) {
    let Product { m, n, k, dst_rs, dst_cs, accumulate, lhs, rhs } = *p;
    // SAFETY: `matmul` asserted that every element gemm reads or writes lies inside the
    // slices, and dst does not alias the inputs (it is borrowed mutably while they are
    // borrowed shared).
    unsafe {
        gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_cs as isize,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            if threads { parallelism(m * n * k) } else { Parallelism::None },
        )
    }
}

/// One product's shape, operands and destination layout.
#[derive(Clone, Copy)]
struct Product<'a> {
    m: usize,
    n: usize,
    k: usize,
    dst_rs: usize,
    dst_cs: usize,
    accumulate: bool,
    lhs: View<'a>,
    rhs: View<'a>,
}

#[derive(Clone, Copy)]
enum Kernel {
    SmallK,
    SmallN,
    SmallM,
}

impl<'a> Product<'a> {
    /// `Cᵀ = Bᵀ·Aᵀ`: the same product with the destination written transposed.
    fn transposed(&self) -> Product<'a> {
        Product {
            m: self.n,
            n: self.m,
            k: self.k,
            dst_rs: self.dst_cs,
            dst_cs: self.dst_rs,
            accumulate: self.accumulate,
            lhs: self.rhs.t(),
            rhs: self.lhs.t(),
        }
    }

    /// Which skinny loop takes this product as it stands, if any.
    fn kernel(&self) -> Option<Kernel> {
        if self.k <= SMALL && self.rhs.cs == 1 {
            Some(Kernel::SmallK)
        } else if self.n <= SMALL && self.lhs.cs == 1 && self.rhs.rs == 1 {
            Some(Kernel::SmallN)
        } else if self.m <= SMALL && self.rhs.cs == 1 {
            Some(Kernel::SmallM)
        } else {
            None
        }
    }
}

fn run(kernel: Kernel, p: &Product<'_>, dst: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA (checked at run time just above), and `matmul`
        // asserted that every element of the product lies inside its slices.
        return unsafe { wide::run(kernel, p, dst) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = has_avx2_fma;
    run_generic::<false>(kernel, p, dst)
}

/// The loops in AVX2 + FMA intrinsics: LLVM does not keep the generic loops' register
/// blocks in vector registers (it unrolls them into scalar code), so these spell them out,
/// with the small dimension a constant so that its accumulators stay in registers.
#[cfg(target_arch = "x86_64")]
mod wide {
    use std::arch::x86_64::{
        __m256, _mm_add_ps, _mm_cvtss_f32, _mm_hadd_ps, _mm256_add_ps, _mm256_broadcast_ss,
        _mm256_castps256_ps128, _mm256_extractf128_ps, _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_setzero_ps,
        _mm256_storeu_ps,
    };

    use super::{Kernel, Product};

    const V: usize = 8;

    /// The product `p` into `dst`.
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA, and every element the product reads or writes must
    /// lie inside its slices (what [`super::matmul`] asserts before it calls this).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(kernel: Kernel, p: &Product<'_>, dst: &mut [f32]) {
        // SAFETY (for every call below): upheld by the caller, as documented above.
        unsafe {
            match (kernel, p.k, p.n) {
                (Kernel::SmallK, 1, _) => small_k::<1>(p, dst),
                (Kernel::SmallK, 2, _) => small_k::<2>(p, dst),
                (Kernel::SmallK, 3, _) => small_k::<3>(p, dst),
                (Kernel::SmallK, 4, _) => small_k::<4>(p, dst),
                (Kernel::SmallK, 5, _) => small_k::<5>(p, dst),
                (Kernel::SmallK, 6, _) => small_k::<6>(p, dst),
                (Kernel::SmallK, 7, _) => small_k::<7>(p, dst),
                (Kernel::SmallK, _, _) => small_k::<8>(p, dst),
                (Kernel::SmallN, _, 1) => small_n::<1>(p, dst),
                (Kernel::SmallN, _, 2) => small_n::<2>(p, dst),
                (Kernel::SmallN, _, 3) => small_n::<3>(p, dst),
                (Kernel::SmallN, _, 4) => small_n::<4>(p, dst),
                (Kernel::SmallN, _, 5) => small_n::<5>(p, dst),
                (Kernel::SmallN, _, 6) => small_n::<6>(p, dst),
                (Kernel::SmallN, _, 7) => small_n::<7>(p, dst),
                (Kernel::SmallN, _, _) => small_n::<8>(p, dst),
                (Kernel::SmallM, _, _) => small_m(p, dst),
            }
        }
    }

    /// Writes (or adds) eight values at `d`, `cs` apart.
    ///
    /// # Safety
    /// AVX enabled; the eight elements in bounds.
    #[inline(always)]
    unsafe fn put(d: *mut f32, cs: usize, v: __m256, accumulate: bool) {
        unsafe {
            if cs == 1 {
                let v = if accumulate { _mm256_add_ps(_mm256_loadu_ps(d), v) } else { v };
                _mm256_storeu_ps(d, v);
            } else {
                put_strided(d, cs, v, accumulate)
            }
        }
    }

    /// [`put`] into a column (a destination written transposed): out of line, so that the
    /// loops around `put` do not keep eight strided pointers in registers for it.
    ///
    /// # Safety
    /// As [`put`].
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    #[cold]
    unsafe fn put_strided(d: *mut f32, cs: usize, v: __m256, accumulate: bool) {
        let mut out = [0.0f32; V];
        unsafe {
            _mm256_storeu_ps(out.as_mut_ptr(), v);
            for (j, &x) in out.iter().enumerate() {
                put1(d.add(j * cs), x, accumulate);
            }
        }
    }

    /// Writes (or adds) one value.
    ///
    /// # Safety
    /// The element in bounds.
    #[inline(always)]
    unsafe fn put1(d: *mut f32, x: f32, accumulate: bool) {
        unsafe { *d = if accumulate { *d + x } else { x } }
    }

    #[inline(always)]
    unsafe fn hsum(v: __m256) -> f32 {
        unsafe {
            let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
            let s = _mm_hadd_ps(s, s);
            _mm_cvtss_f32(_mm_hadd_ps(s, s))
        }
    }

    /// `k = K ≤ SMALL`: row `r` is `Σ_q lhs[r, q] · rhs[q, :]`, four vectors at a time.
    ///
    /// # Safety
    /// As [`run`].
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    unsafe fn small_k<const K: usize>(p: &Product<'_>, dst: &mut [f32]) {
        let (lp, rp, dp) = (p.lhs.data.as_ptr(), p.rhs.data.as_ptr(), dst.as_mut_ptr());
        let (lrs, lcs, rrs, drs, dcs, acc) = (p.lhs.rs, p.lhs.cs, p.rhs.rs, p.dst_rs, p.dst_cs, p.accumulate);
        unsafe {
            for r in 0..p.m {
                let a: [f32; K] = std::array::from_fn(|q| *lp.add(r * lrs + q * lcs));
                let d = dp.add(r * drs);
                let mut c = 0;
                while c + 4 * V <= p.n {
                    let mut s = [_mm256_setzero_ps(); 4];
                    for (q, a) in a.iter().enumerate() {
                        let a = _mm256_broadcast_ss(a);
                        let w = rp.add(q * rrs + c);
                        for (t, s) in s.iter_mut().enumerate() {
                            *s = _mm256_fmadd_ps(a, _mm256_loadu_ps(w.add(t * V)), *s);
                        }
                    }
                    for (t, &s) in s.iter().enumerate() {
                        put(d.add((c + t * V) * dcs), dcs, s, acc);
                    }
                    c += 4 * V;
                }
                while c + V <= p.n {
                    let mut s = _mm256_setzero_ps();
                    for (q, a) in a.iter().enumerate() {
                        s = _mm256_fmadd_ps(_mm256_broadcast_ss(a), _mm256_loadu_ps(rp.add(q * rrs + c)), s);
                    }
                    put(d.add(c * dcs), dcs, s, acc);
                    c += V;
                }
                for j in c..p.n {
                    let mut s = 0.0f32;
                    for (q, &a) in a.iter().enumerate() {
                        s = a.mul_add(*rp.add(q * rrs + j), s);
                    }
                    put1(d.add(j * dcs), s, acc);
                }
            }
        }
    }

    /// `n = N ≤ SMALL`: a left row against all `N` right columns at once, one accumulator
    /// each.
    ///
    /// # Safety
    /// As [`run`].
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    unsafe fn small_n<const N: usize>(p: &Product<'_>, dst: &mut [f32]) {
        let (lp, rp, dp) = (p.lhs.data.as_ptr(), p.rhs.data.as_ptr(), dst.as_mut_ptr());
        let (lrs, rcs, drs, dcs, acc, k) = (p.lhs.rs, p.rhs.cs, p.dst_rs, p.dst_cs, p.accumulate, p.k);
        let whole = k / V * V;
        unsafe {
            for r in 0..p.m {
                let row = lp.add(r * lrs);
                let mut s = [_mm256_setzero_ps(); N];
                let mut t = 0;
                while t < whole {
                    let x = _mm256_loadu_ps(row.add(t));
                    for (j, s) in s.iter_mut().enumerate() {
                        *s = _mm256_fmadd_ps(x, _mm256_loadu_ps(rp.add(j * rcs + t)), *s);
                    }
                    t += V;
                }
                for (j, &s) in s.iter().enumerate() {
                    let mut sum = hsum(s);
                    for q in whole..k {
                        sum = (*row.add(q)).mul_add(*rp.add(j * rcs + q), sum);
                    }
                    put1(dp.add(r * drs + j * dcs), sum, acc);
                }
            }
        }
    }

    /// `m ≤ SMALL`: two destination rows and four vectors of columns at a time, summed over
    /// all `k` right-hand rows in registers.
    ///
    /// # Safety
    /// As [`run`].
    #[target_feature(enable = "avx2,fma")]
    #[inline(never)]
    unsafe fn small_m(p: &Product<'_>, dst: &mut [f32]) {
        let (lp, rp, dp) = (p.lhs.data.as_ptr(), p.rhs.data.as_ptr(), dst.as_mut_ptr());
        let (lrs, lcs, rrs, drs, dcs, acc) = (p.lhs.rs, p.lhs.cs, p.rhs.rs, p.dst_rs, p.dst_cs, p.accumulate);
        let mut i = 0;
        unsafe {
            while i < p.m {
                // Row i + 1 too when there is one; else row i twice (the copy is not stored).
                let rows = if i + 1 < p.m { 2 } else { 1 };
                let (x0, x1) = (lp.add(i * lrs), lp.add((i + rows - 1) * lrs));
                let mut c = 0;
                while c + 4 * V <= p.n {
                    let (mut a0, mut a1) = ([_mm256_setzero_ps(); 4], [_mm256_setzero_ps(); 4]);
                    for r in 0..p.k {
                        let w = rp.add(r * rrs + c);
                        let (b0, b1) =
                            (_mm256_broadcast_ss(&*x0.add(r * lcs)), _mm256_broadcast_ss(&*x1.add(r * lcs)));
                        for t in 0..4 {
                            let w = _mm256_loadu_ps(w.add(t * V));
                            a0[t] = _mm256_fmadd_ps(b0, w, a0[t]);
                            a1[t] = _mm256_fmadd_ps(b1, w, a1[t]);
                        }
                    }
                    for t in 0..4 {
                        put(dp.add(i * drs + (c + t * V) * dcs), dcs, a0[t], acc);
                        if rows == 2 {
                            put(dp.add((i + 1) * drs + (c + t * V) * dcs), dcs, a1[t], acc);
                        }
                    }
                    c += 4 * V;
                }
                while c + V <= p.n {
                    let (mut s0, mut s1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
                    for r in 0..p.k {
                        let w = _mm256_loadu_ps(rp.add(r * rrs + c));
                        s0 = _mm256_fmadd_ps(_mm256_broadcast_ss(&*x0.add(r * lcs)), w, s0);
                        s1 = _mm256_fmadd_ps(_mm256_broadcast_ss(&*x1.add(r * lcs)), w, s1);
                    }
                    put(dp.add(i * drs + c * dcs), dcs, s0, acc);
                    if rows == 2 {
                        put(dp.add((i + 1) * drs + c * dcs), dcs, s1, acc);
                    }
                    c += V;
                }
                for row in i..i + rows {
                    for j in c..p.n {
                        let mut s = 0.0f32;
                        for r in 0..p.k {
                            s = (*lp.add(row * lrs + r * lcs)).mul_add(*rp.add(r * rrs + j), s);
                        }
                        put1(dp.add(row * drs + j * dcs), s, acc);
                    }
                }
                i += rows;
            }
        }
    }
}

#[inline(always)]
fn run_generic<const FMA: bool>(kernel: Kernel, p: &Product<'_>, dst: &mut [f32]) {
    match kernel {
        Kernel::SmallK => small_k::<FMA>(p, dst),
        Kernel::SmallN => small_n::<FMA>(p, dst),
        Kernel::SmallM => small_m::<FMA>(p, dst),
    }
}

/// `a·b + c`, fused where the loop is compiled for FMA.
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// Columns a register block holds (four AVX registers).
const BLOCK: usize = 32;

/// Stores a finished block of `acc` (its first `width` values) at `dst[base + j·cs]`, added
/// to what is there when `accumulate`.
#[inline(always)]
fn store(dst: &mut [f32], base: usize, cs: usize, acc: &[f32], accumulate: bool) {
    if cs == 1 {
        let d = &mut dst[base..base + acc.len()];
        if accumulate {
            d.iter_mut().zip(acc).for_each(|(d, &a)| *d += a);
        } else {
            d.copy_from_slice(acc);
        }
    } else {
        for (j, &a) in acc.iter().enumerate() {
            let d = &mut dst[base + j * cs];
            *d = if accumulate { *d + a } else { a };
        }
    }
}

/// `k ≤ SMALL`: row `r` of the destination is `Σ_p lhs[r, p] · rhs[p, :]`.
#[inline(always)]
fn small_k<const FMA: bool>(p: &Product<'_>, dst: &mut [f32]) {
    let (lhs, rhs) = (p.lhs, p.rhs);
    let mut a = [0.0f32; SMALL];
    for r in 0..p.m {
        for (q, a) in a[..p.k].iter_mut().enumerate() {
            *a = lhs.data[r * lhs.rs + q * lhs.cs];
        }
        let mut c = 0;
        while c + BLOCK <= p.n {
            let mut acc = [0.0f32; BLOCK];
            for (q, &a) in a[..p.k].iter().enumerate() {
                let row = &rhs.data[q * rhs.rs + c..q * rhs.rs + c + BLOCK];
                for (s, &w) in acc.iter_mut().zip(row) {
                    *s = madd::<FMA>(a, w, *s);
                }
            }
            store(dst, r * p.dst_rs + c * p.dst_cs, p.dst_cs, &acc, p.accumulate);
            c += BLOCK;
        }
        if c < p.n {
            let width = p.n - c;
            let mut acc = [0.0f32; BLOCK];
            for (q, &a) in a[..p.k].iter().enumerate() {
                let row = &rhs.data[q * rhs.rs + c..q * rhs.rs + c + width];
                for (s, &w) in acc[..width].iter_mut().zip(row) {
                    *s = madd::<FMA>(a, w, *s);
                }
            }
            store(dst, r * p.dst_rs + c * p.dst_cs, p.dst_cs, &acc[..width], p.accumulate);
        }
    }
}

/// Lanes of a dot product.
const LANES: usize = 8;

/// `n ≤ SMALL`: element `(r, j)` is the dot product of left row `r` and right column `j`.
#[inline(always)]
fn small_n<const FMA: bool>(p: &Product<'_>, dst: &mut [f32]) {
    let (lhs, rhs, k) = (p.lhs, p.rhs, p.k);
    let whole = k / LANES * LANES;
    for r in 0..p.m {
        let row = &lhs.data[r * lhs.rs..r * lhs.rs + k];
        for j in 0..p.n {
            let col = &rhs.data[j * rhs.cs..j * rhs.cs + k];
            let mut acc = [0.0f32; LANES];
            for (x, w) in row[..whole].chunks_exact(LANES).zip(col[..whole].chunks_exact(LANES)) {
                for ((s, &x), &w) in acc.iter_mut().zip(x).zip(w) {
                    *s = madd::<FMA>(x, w, *s);
                }
            }
            let mut sum = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
            for (&x, &w) in row[whole..].iter().zip(&col[whole..]) {
                sum = madd::<FMA>(x, w, sum);
            }
            let d = &mut dst[r * p.dst_rs + j * p.dst_cs];
            *d = if p.accumulate { *d + sum } else { sum };
        }
    }
}

/// `m ≤ SMALL`: row `i` of the destination is `Σ_r lhs[i, r] · rhs[r, :]`.
#[inline(always)]
fn small_m<const FMA: bool>(p: &Product<'_>, dst: &mut [f32]) {
    let (lhs, rhs) = (p.lhs, p.rhs);
    for i in 0..p.m {
        let mut c = 0;
        while c < p.n {
            let width = BLOCK.min(p.n - c);
            let mut acc = [0.0f32; BLOCK];
            if width == BLOCK {
                for r in 0..p.k {
                    let a = lhs.data[i * lhs.rs + r * lhs.cs];
                    let row = &rhs.data[r * rhs.rs + c..r * rhs.rs + c + BLOCK];
                    for (s, &w) in acc.iter_mut().zip(row) {
                        *s = madd::<FMA>(a, w, *s);
                    }
                }
            } else {
                for r in 0..p.k {
                    let a = lhs.data[i * lhs.rs + r * lhs.cs];
                    let row = &rhs.data[r * rhs.rs + c..r * rhs.rs + c + width];
                    for (s, &w) in acc[..width].iter_mut().zip(row) {
                        *s = madd::<FMA>(a, w, *s);
                    }
                }
            }
            store(dst, i * p.dst_rs + c * p.dst_cs, p.dst_cs, &acc[..width], p.accumulate);
            c += width;
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// `n` values spread over [−1, 1], different for each `seed` (the fused ops' tests share
    /// them).
    pub(crate) fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u32).wrapping_mul(2_654_435_761) ^ seed.wrapping_mul(40_503)) % 2001) as f32)
            .map(|v| v / 1000.0 - 1.0)
            .collect()
    }

    /// Every kernel (its AVX2 and its portable loop) and gemm against a plain f64 triple loop,
    /// over shapes on both sides of each threshold, every operand layout (row-major or
    /// transposed), a strided destination (written transposed, or inside a wider row), with
    /// and without accumulation.
    #[test]
    fn matches_a_triple_loop_for_every_shape_and_layout() {
        let dims = [1usize, 2, 3, 7, 8, 9, 31, 33, 64, 130];
        let mut checked = [0usize; 4];
        for &m in &dims {
            for &n in &dims {
                for &k in &[1usize, 2, 4, 8, 9, 64, 257] {
                    if m * n * k > 600_000 {
                        continue;
                    }
                    for layout in 0..16u32 {
                        let (lt, rt, dt, acc) =
                            (layout & 1 != 0, layout & 2 != 0, layout & 4 != 0, layout & 8 != 0);
                        let a = values(m * k, 1 + layout);
                        let b = values(k * n, 7 + layout);
                        let lhs = if lt { View::transposed(&a, m) } else { View::rows(&a, k) };
                        let rhs = if rt { View::transposed(&b, k) } else { View::rows(&b, n) };
                        // A destination padded to a wider row (3 spare columns), or transposed.
                        let (drs, dcs) = if dt { (1, m + 2) } else { (n + 3, 1) };
                        let len = (m - 1) * drs + (n - 1) * dcs + 1;
                        let init = values(len, 99);
                        let mut dst = init.clone();
                        matmul((m, n, k), &mut dst, (drs, dcs), acc, lhs, rhs);
                        let p = Product { m, n, k, dst_rs: drs, dst_cs: dcs, accumulate: acc, lhs, rhs };
                        let which = p.kernel().or_else(|| p.transposed().kernel());
                        checked[which.map_or(3, |w| w as usize)] += 1;
                        // The portable loops too (the dispatch above takes the AVX2 ones on
                        // a CPU that has them), on the product as the dispatch saw it.
                        let mut portable = init.clone();
                        match (p.kernel(), p.transposed().kernel()) {
                            (Some(kn), _) => run_generic::<false>(kn, &p, &mut portable),
                            (None, Some(kn)) => run_generic::<false>(kn, &p.transposed(), &mut portable),
                            (None, None) => portable.clone_from(&dst),
                        }
                        for dst in [&dst, &portable] {
                            for i in 0..m {
                                for j in 0..n {
                                    let mut want = if acc { init[i * drs + j * dcs] as f64 } else { 0.0 };
                                    let mut mag = want.abs();
                                    for q in 0..k {
                                        let x = lhs.data[i * lhs.rs + q * lhs.cs] as f64
                                            * rhs.data[q * rhs.rs + j * rhs.cs] as f64;
                                        want += x;
                                        mag += x.abs();
                                    }
                                    let got = dst[i * drs + j * dcs] as f64;
                                    assert!(
                                        (got - want).abs() <= 1e-6 * (1.0 + mag),
                                        "{m}×{k}·{k}×{n} layout {layout} ({i},{j}): {got} vs {want}"
                                    );
                                }
                            }
                        }
                        // Nothing outside the destination's elements was touched.
                        let mut is_dst = vec![false; len];
                        for i in 0..m {
                            for j in 0..n {
                                is_dst[i * drs + j * dcs] = true;
                            }
                        }
                        for (x, ((&d, &g), &i0)) in dst.iter().zip(&portable).zip(&init).enumerate() {
                            if !is_dst[x] {
                                assert_eq!(
                                    (d, g),
                                    (i0, i0),
                                    "{m}×{k}·{k}×{n} layout {layout}: wrote outside at {x}"
                                );
                            }
                        }
                    }
                }
            }
        }
        // Each loop and gemm took some of the products.
        assert!(checked.iter().all(|&c| c > 50), "products per kernel: {checked:?}");
    }

    /// `repeat_rows` gives exactly `rows` copies, for counts on both sides of each doubling.
    #[test]
    fn repeat_rows_gives_every_copy() {
        let row = [1.0f32, -2.0, 3.5];
        for rows in 0..70 {
            let out = repeat_rows(&row, rows);
            assert_eq!(out.len(), rows * 3);
            assert!(out.chunks_exact(3).all(|c| c == row), "{rows} rows");
        }
    }

    /// An empty inner dimension clears (or keeps) the destination.
    #[test]
    fn an_empty_sum_is_zero() {
        let mut dst = vec![5.0f32; 6];
        matmul((2, 3, 0), &mut dst, (3, 1), false, View::rows(&[], 0), View::rows(&[], 3));
        assert_eq!(dst, vec![0.0; 6]);
        let mut dst = vec![5.0f32; 6];
        matmul((2, 3, 0), &mut dst, (3, 1), true, View::rows(&[], 0), View::rows(&[], 3));
        assert_eq!(dst, vec![5.0; 6]);
    }
}
