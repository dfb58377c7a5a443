//! [`Real`]: the float64 arithmetic the physics kernels are written in, once, for one
//! environment (`f64`) and for [`LANES`](super::LANES) environments side by side
//! ([`x86::F64x4`], four AVX2 lanes). Every operation is the IEEE-754 operation of each lane,
//! rounded once, so a kernel gives the same bits per lane as on `f64`; nothing is contracted
//! into a fused multiply-add except where [`Real::mul_add`] asks for one.

use std::ops::{Add, Div, Mul, Neg, Sub};

/// A float64 scalar or vector of lanes (see the module documentation).
pub(crate) trait Real:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self> + Neg<Output = Self>
{
    /// Every lane `x`.
    fn splat(x: f64) -> Self;
    /// `self · a + b` rounded once.
    fn mul_add(self, a: Self, b: Self) -> Self;
}

impl Real for f64 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        f64::mul_add(self, a, b)
    }
}

/// Whether this CPU runs the four-lane kernels ([`x86::F64x4`]): AVX2 and FMA on x86-64 (the
/// certified `sin`/`cos` need the FMA); never elsewhere.
#[inline]
pub(crate) fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    //! Four float64 lanes in one AVX2 register.
    //!
    //! The methods use AVX2 and FMA instructions: they are `#[inline(always)]` so that they
    //! compile into the caller, and a `F64x4` may only be used inside a function compiled
    //! with `#[target_feature(enable = "avx2,fma")]`, called after checking that the CPU has
    //! both (as `cartpole::lanes` does). The constructors are therefore crate-private.

    use std::arch::x86_64::{
        __m256d, _CMP_LE_OQ, _CMP_LT_OQ, _mm_storeu_ps, _mm256_add_pd, _mm256_and_pd, _mm256_andnot_pd,
        _mm256_castpd_si256, _mm256_castsi256_pd, _mm256_cmp_pd, _mm256_cmpeq_epi64, _mm256_cvtpd_ps,
        _mm256_div_pd, _mm256_fmadd_pd, _mm256_loadu_pd, _mm256_movemask_pd, _mm256_mul_pd,
        _mm256_permute2f128_pd, _mm256_set1_epi64x, _mm256_set1_pd, _mm256_setzero_si256, _mm256_storeu_pd,
        _mm256_sub_pd, _mm256_unpackhi_pd, _mm256_unpacklo_pd, _mm256_xor_pd,
    };
    use std::ops::{Add, Div, Mul, Neg, Sub};

    use super::Real;

    /// Four float64 lanes (see the module documentation).
    #[derive(Clone, Copy)]
    pub(crate) struct F64x4(__m256d);

    // SAFETY (every `unsafe` block below): the intrinsics need AVX, AVX2 or FMA, which the
    // function this code is inlined into is compiled for and which the CPU was checked to
    // have before it was called (module documentation); loads and stores go through
    // references to whole `[f64; 4]` arrays.
    impl F64x4 {
        #[inline(always)]
        pub(crate) fn load(x: &[f64; 4]) -> Self {
            Self(unsafe { _mm256_loadu_pd(x.as_ptr()) })
        }
        #[inline(always)]
        pub(crate) fn to_array(self) -> [f64; 4] {
            let mut out = [0.0; 4];
            unsafe { _mm256_storeu_pd(out.as_mut_ptr(), self.0) };
            out
        }
        /// The transpose of four rows of four lanes: lane `k` of output `i` is lane `i` of
        /// row `k` (structure-of-arrays from arrays-of-structures and back, in registers, so
        /// that every load and store is one whole register).
        #[inline(always)]
        pub(crate) fn transpose([r0, r1, r2, r3]: [Self; 4]) -> [Self; 4] {
            unsafe {
                let t0 = _mm256_unpacklo_pd(r0.0, r1.0);
                let t1 = _mm256_unpackhi_pd(r0.0, r1.0);
                let t2 = _mm256_unpacklo_pd(r2.0, r3.0);
                let t3 = _mm256_unpackhi_pd(r2.0, r3.0);
                [
                    Self(_mm256_permute2f128_pd::<0x20>(t0, t2)),
                    Self(_mm256_permute2f128_pd::<0x20>(t1, t3)),
                    Self(_mm256_permute2f128_pd::<0x31>(t0, t2)),
                    Self(_mm256_permute2f128_pd::<0x31>(t1, t3)),
                ]
            }
        }
        /// Each lane rounded to float32 (as `as f32` rounds), stored in `out`.
        #[inline(always)]
        pub(crate) fn store_f32(self, out: &mut [f32; 4]) {
            unsafe { _mm_storeu_ps(out.as_mut_ptr(), _mm256_cvtpd_ps(self.0)) }
        }
        /// Stores the lanes in `out`.
        #[inline(always)]
        pub(crate) fn store(self, out: &mut [f64; 4]) {
            unsafe { _mm256_storeu_pd(out.as_mut_ptr(), self.0) }
        }
        /// |x| of each lane.
        #[inline(always)]
        pub(crate) fn abs(self) -> Self {
            Self(unsafe { _mm256_andnot_pd(_mm256_set1_pd(-0.0), self.0) })
        }
        /// Bit `k` set where lane `k` of `self ≤ other` (false for NaN).
        #[inline(always)]
        pub(crate) fn le_mask(self, other: Self) -> u32 {
            unsafe { _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LE_OQ>(self.0, other.0)) as u32 }
        }
        /// Bit `k` set where lane `k` of `self < other` (false for NaN).
        #[inline(always)]
        pub(crate) fn lt_mask(self, other: Self) -> u32 {
            unsafe { _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_LT_OQ>(self.0, other.0)) as u32 }
        }
        /// Each lane's bits ANDed with `mask`, read back as a float64.
        #[inline(always)]
        pub(crate) fn and_bits(self, mask: u64) -> Self {
            Self(unsafe { _mm256_and_pd(self.0, _mm256_castsi256_pd(_mm256_set1_epi64x(mask as i64))) })
        }
        /// Bit `k` set where lane `k`'s bits ANDed with `mask` are zero.
        #[inline(always)]
        pub(crate) fn bits_clear_mask(self, mask: u64) -> u32 {
            unsafe {
                let masked = _mm256_and_pd(self.0, _mm256_castsi256_pd(_mm256_set1_epi64x(mask as i64)));
                let zero = _mm256_cmpeq_epi64(_mm256_castpd_si256(masked), _mm256_setzero_si256());
                _mm256_movemask_pd(_mm256_castsi256_pd(zero)) as u32
            }
        }
    }

    impl Real for F64x4 {
        #[inline(always)]
        fn splat(x: f64) -> Self {
            Self(unsafe { _mm256_set1_pd(x) })
        }
        #[inline(always)]
        fn mul_add(self, a: Self, b: Self) -> Self {
            Self(unsafe { _mm256_fmadd_pd(self.0, a.0, b.0) })
        }
    }

    macro_rules! binary {
        ($trait:ident, $method:ident, $intrinsic:ident) => {
            impl $trait for F64x4 {
                type Output = Self;
                #[inline(always)]
                fn $method(self, rhs: Self) -> Self {
                    Self(unsafe { $intrinsic(self.0, rhs.0) })
                }
            }
        };
    }
    binary!(Add, add, _mm256_add_pd);
    binary!(Sub, sub, _mm256_sub_pd);
    binary!(Mul, mul, _mm256_mul_pd);
    binary!(Div, div, _mm256_div_pd);

    impl Neg for F64x4 {
        type Output = Self;
        #[inline(always)]
        fn neg(self) -> Self {
            Self(unsafe { _mm256_xor_pd(self.0, _mm256_set1_pd(-0.0)) })
        }
    }
}
