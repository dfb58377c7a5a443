//! `sin` and `cos` of several lanes at once, rounded exactly as the platform's libm rounds
//! them, so that a vectorised physics kernel stays bit-identical to the scalar port (and so
//! to Gymnasium, whose `math.sin`/`math.cos` are the C library's).
//!
//! A vectorised polynomial cannot simply copy glibc's algorithm (its `do_sin`/`do_cos` use a
//! 440-entry table and their rounding depends on which FMA contractions GCC made). Instead,
//! each lane is evaluated with about 2⁻⁶³ relative error and the rounding is *certified*: the
//! kernel knows its result `r` and the exact remainder `e` of its last addition (Fast2Sum,
//! Dekker 1971), so the true value lies within `|e| + δ` of `r`, δ being the kernel's
//! analysed error (below 0.02 ulp on the domain; 0.012 ulp measured, near |x| = ½, against
//! multiprecision values). glibc 2.28+ states its maximum errors on |x| < 0.855469 as
//! 0.501 ulp (`sin`, |x| < 0.126), 0.518 ulp (`sin`) and 0.51 ulp (`cos`)
//! (`sysdeps/ieee754/dbl-64/s_sin.c`). Where `|e| ≤ 0.45 ulp`, the true value is within
//! 0.47 ulp of `r`, every other double is at least 0.53 ulp away from it, so any libm whose
//! error is below 0.53 ulp — glibc's is — returns `r` itself. Lanes that are not certified
//! (about one in ten: `|e|` close to half an ulp, |x| outside [2⁻³⁰, 0.5], NaN, a result that
//! is a power of two) are recomputed with the libm. The result is therefore the libm's in
//! every lane, which `tests` checks against `f64::sin`/`f64::cos` over millions of arguments.
//!
//! The evaluation (Taylor series; on |x| ≤ ½ the truncation is below 2⁻⁶⁰ of the result):
//! - `sin x = x + x³·(−1/6) + x⁵·P(x²)`: x² and x³ exact as two doubles (FMA), the x³/6 term
//!   in double-double with −1/6 split into two doubles, the rest (< 2⁻¹¹ of the result) in
//!   double;
//! - `cos x = 1 − x²/2 + x⁴·Q(x²)`: x²/2 exact as two doubles, `1 − x²/2` with its exact
//!   rounding error, the x⁴ part (< 2⁻⁸ of the result) in double.

use super::simd::Real;
#[cfg(target_arch = "x86_64")]
use super::simd::x86::F64x4;

/// Arguments outside `[MIN_ARG, MAX_ARG]` in magnitude are left to the libm.
const MAX_ARG: f64 = 0.5;
/// Below this, x² or x⁴ could leave the normal range; such arguments go to the libm.
const MIN_ARG: f64 = 1.0 / (1u64 << 30) as f64;
/// A lane is certified where its final remainder is at most this many ulps.
const CERTIFIED_ULPS: f64 = 0.45;

/// −1/6 as the unevaluated sum of two doubles (`S1_HI` is the double nearest −1/6).
const S1_HI: f64 = f64::from_bits(0xbfc5_5555_5555_5555);
const S1_LO: f64 = f64::from_bits(0xbc65_5555_5555_5555);
/// `sin`: the coefficients of x⁵·z^k, k = 0…5, z = x²: (−1)^k / (2k + 5)!.
const SIN_TAIL: [f64; 6] = [
    1.0 / 120.0,
    -1.0 / 5_040.0,
    1.0 / 362_880.0,
    -1.0 / 39_916_800.0,
    1.0 / 6_227_020_800.0,
    -1.0 / 1_307_674_368_000.0,
];
/// `cos`: the coefficients of x⁴·z^k, k = 0…5: (−1)^k / (2k + 4)!.
const COS_TAIL: [f64; 6] = [
    1.0 / 24.0,
    -1.0 / 720.0,
    1.0 / 40_320.0,
    -1.0 / 3_628_800.0,
    1.0 / 479_001_600.0,
    -1.0 / 87_178_291_200.0,
];

/// Horner's rule on `coeffs` (lowest order first) at `z`.
#[inline(always)]
fn horner<R: Real>(coeffs: &[f64; 6], z: R) -> R {
    let mut acc = R::splat(coeffs[5]);
    for &c in coeffs[..5].iter().rev() {
        acc = acc.mul_add(z, R::splat(c));
    }
    acc
}

const EXPONENT: u64 = 0x7ff0_0000_0000_0000;
const MANTISSA: u64 = 0x000f_ffff_ffff_ffff;

/// Whether `r`, with exact remainder `e` of its last rounding, is certainly what the libm
/// returns for argument `x` (see the module documentation): the scalar form of the vector
/// kernel's certificate, which the tests check the kernel with.
#[cfg(test)]
fn certified(x: f64, r: f64, e: f64) -> bool {
    let bits = r.to_bits();
    // One ulp of r: 2^(exponent − 52), exact for the normal results of this domain.
    let ulp = f64::from_bits(bits & EXPONENT) * f64::EPSILON;
    // Written so that NaN fails every comparison.
    (MIN_ARG..=MAX_ARG).contains(&x.abs()) && bits & MANTISSA != 0 && e.abs() <= CERTIFIED_ULPS * ulp
}

/// `sin x` with about 2⁻⁶³ relative error on the domain, and whether it is certified.
#[cfg(test)]
fn sin_certified(x: f64) -> (f64, bool) {
    let (r, e) = sin_with_remainder(x);
    (r, certified(x, r, e))
}

/// `cos x` with about 2⁻⁶³ relative error on the domain, and whether it is certified.
#[cfg(test)]
fn cos_certified(x: f64) -> (f64, bool) {
    let (r, e) = cos_with_remainder(x);
    (r, certified(x, r, e))
}

/// `(r, e)`: `sin x ≈ r + e`, `r` the rounded result and `e` the exact remainder of its last
/// addition, in every lane.
#[inline(always)]
fn sin_with_remainder<R: Real>(x: R) -> (R, R) {
    let z = x * x;
    let z_lo = x.mul_add(x, -z);
    let x3 = x * z;
    let x3_lo = x.mul_add(z, -x3) + x * z_lo;
    // x³·(−1/6) in double-double.
    let (s1_hi, s1_lo) = (R::splat(S1_HI), R::splat(S1_LO));
    let p = x3 * s1_hi;
    let p_lo = x3.mul_add(s1_hi, -p);
    let rest = (x3 * z) * horner(&SIN_TAIL, z);
    let low = p_lo + (x3_lo * s1_hi + x3 * s1_lo) + rest;
    // x + p exactly as s1 + e1 (Fast2Sum: |x| ≥ |p|), then the small terms.
    let s1 = x + p;
    let e1 = p - (s1 - x);
    let tail = e1 + low;
    let r = s1 + tail;
    let e = tail - (r - s1);
    (r, e)
}

/// `(r, e)` for `cos x`, as [`sin_with_remainder`].
#[inline(always)]
fn cos_with_remainder<R: Real>(x: R) -> (R, R) {
    let z = x * x;
    let z_lo = x.mul_add(x, -z);
    // 1 − z/2 exactly as s1 + e1 (z/2 and its low part are exact halvings).
    let (one, half) = (R::splat(1.0), R::splat(0.5));
    let h = half * z;
    let s1 = one - h;
    let e1 = (one - s1) - h;
    let q = (z * z) * horner(&COS_TAIL, z);
    let tail = (e1 - half * z_lo) + q;
    let r = s1 + tail;
    let e = tail - (r - s1);
    (r, e)
}

/// `(sin xᵢ, cos xᵢ)` for every lane, each exactly the libm's `sin`/`cos`: certified lanes
/// from the kernel, the others from the libm. The portable form, one lane at a time (what the
/// vector form is tested against).
#[cfg(test)]
fn sin_cos<const L: usize>(x: &[f64; L]) -> ([f64; L], [f64; L]) {
    let mut s = [0.0; L];
    let mut c = [0.0; L];
    for k in 0..L {
        let (sk, ok) = sin_certified(x[k]);
        s[k] = if ok { sk } else { x[k].sin() };
        let (ck, ok) = cos_certified(x[k]);
        c[k] = if ok { ck } else { x[k].cos() };
    }
    (s, c)
}

/// The kernel on four AVX2 lanes (only inside an `avx2,fma` function: see
/// [`crate::env::simd::x86`]): `(sin, cos, (sin's certified lanes, cos's))`, one bit per
/// lane. Lanes whose bit is clear must go through [`fix_uncertified`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn sin_cos_x4(x: F64x4) -> (F64x4, F64x4, (u32, u32)) {
    let (s, es) = sin_with_remainder(x);
    let (c, ec) = cos_with_remainder(x);
    (s, c, (certified_x4(x, s, es), certified_x4(x, c, ec)))
}

/// Replaces the uncertified lanes of [`sin_cos_x4`]'s results with the libm's.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn fix_uncertified(x: F64x4, s: F64x4, c: F64x4, (ok_s, ok_c): (u32, u32)) -> (F64x4, F64x4) {
    let (xs, mut ss, mut cs) = (x.to_array(), s.to_array(), c.to_array());
    for k in 0..4 {
        if ok_s & (1 << k) == 0 {
            ss[k] = xs[k].sin();
        }
        if ok_c & (1 << k) == 0 {
            cs[k] = xs[k].cos();
        }
    }
    (F64x4::load(&ss), F64x4::load(&cs))
}

/// The certificate of the module documentation, lane-wise: bit `k` set where lane `k` is
/// certified. (A function rather
/// than a closure: closures are not compiled with their caller's target features.)
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn certified_x4(x: F64x4, r: F64x4, e: F64x4) -> u32 {
    let ax = x.abs();
    let in_domain = ax.le_mask(F64x4::splat(MAX_ARG)) & F64x4::splat(MIN_ARG).le_mask(ax);
    let not_power_of_two = !r.bits_clear_mask(MANTISSA);
    let ulp = r.and_bits(EXPONENT) * F64x4::splat(f64::EPSILON);
    let close = e.abs().le_mask(F64x4::splat(CERTIFIED_ULPS) * ulp);
    in_domain & not_power_of_two & close & 0b1111
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use rand::{Rng, SeedableRng};

    use super::*;

    /// Checks every certified result against the libm, bit for bit, and returns the
    /// fraction of certified lanes.
    fn check(xs: impl Iterator<Item = f64>) -> (f64, f64) {
        let (mut n, mut ok_s, mut ok_c) = (0usize, 0usize, 0usize);
        for x in xs {
            n += 1;
            let (s, s_ok) = sin_certified(x);
            let (c, c_ok) = cos_certified(x);
            if s_ok {
                ok_s += 1;
                assert_eq!(s.to_bits(), x.sin().to_bits(), "sin({x:e}) = {s:e}, libm {:e}", x.sin());
            }
            if c_ok {
                ok_c += 1;
                assert_eq!(c.to_bits(), x.cos().to_bits(), "cos({x:e}) = {c:e}, libm {:e}", x.cos());
            }
        }
        (ok_s as f64 / n as f64, ok_c as f64 / n as f64)
    }

    #[test]
    fn certified_lanes_are_the_libms_results_on_the_whole_domain() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(20261224);
        // Uniform on the domain, then CartPole's range (|θ| ≤ 12° ≈ 0.21 while stepped).
        let (s, c) = check((0..2_000_000).map(|_| rng.random_range(-MAX_ARG..=MAX_ARG)));
        assert!(s > 0.85 && c > 0.85, "certified fractions {s} (sin), {c} (cos)");
        let (s, c) = check((0..2_000_000).map(|_| rng.random_range(-0.21..=0.21)));
        assert!(s > 0.85 && c > 0.85, "certified fractions {s} (sin), {c} (cos)");
        // Log-uniform magnitudes down to MIN_ARG, where x³ and x² are tiny against x and 1.
        let (s, _) = check((0..1_000_000).map(|_| {
            let m = 2f64.powf(rng.random_range(-30.0..-1.0));
            if rng.random() { m } else { -m }
        }));
        assert!(s > 0.85, "certified fraction {s} (sin, small arguments)");
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn sin_cos_avx2(x: &[f64; 4]) -> ([f64; 4], [f64; 4]) {
        let x = F64x4::load(x);
        let (s, c, ok) = sin_cos_x4(x);
        let (s, c) = fix_uncertified(x, s, c, ok);
        (s.to_array(), c.to_array())
    }

    #[test]
    fn every_argument_is_the_libms_through_the_lanes() {
        let specials = [
            0.0,
            -0.0,
            MIN_ARG,
            MIN_ARG / 2.0,
            MAX_ARG,
            -MAX_ARG,
            f64::from_bits(MAX_ARG.to_bits() + 1),
            0.2094,
            1.0,
            -3.0,
            1e6,
            1e-310,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MIN_POSITIVE,
        ];
        let mut rng = rand::rngs::SmallRng::seed_from_u64(7);
        let mut xs: Vec<f64> = specials.to_vec();
        xs.extend((0..100_000).map(|_| rng.random_range(-1.0..1.0)));
        while !xs.len().is_multiple_of(4) {
            xs.push(0.1);
        }
        for lanes in xs.chunks_exact(4) {
            let x: [f64; 4] = lanes.try_into().unwrap();
            let mut forms = vec![sin_cos(&x)];
            #[cfg(target_arch = "x86_64")]
            if crate::env::simd::has_avx2_fma() {
                // SAFETY: the CPU has the features.
                forms.push(unsafe { sin_cos_avx2(&x) });
            }
            for (s, c) in forms {
                for k in 0..4 {
                    assert_eq!(s[k].to_bits(), x[k].sin().to_bits(), "sin({:e})", x[k]);
                    assert_eq!(c[k].to_bits(), x[k].cos().to_bits(), "cos({:e})", x[k]);
                }
            }
        }
    }

    #[test]
    fn the_kernel_meets_its_error_bound_against_multiprecision_values() {
        // `reference/trig_cases.json` (made by `reference/make_trig.py` with mpmath at 200
        // bits): per argument, the correctly rounded sin and cos and how far the exact value
        // lies from them, in ulps. The kernel's r + e must be within 0.02 ulp of the exact
        // value everywhere on the domain (the δ of the module documentation), and a certified
        // lane must be the correctly rounded double.
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../reference/trig_cases.json");
        let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path}: {e}"));
        let doc: serde_json::Value = serde_json::from_str(&text).expect("trig_cases.json is JSON");
        let cases = doc["cases"].as_array().expect("a `cases` array");
        assert!(!cases.is_empty(), "{path}: no cases");
        let bits = |v: &serde_json::Value| {
            f64::from_bits(u64::from_str_radix(v.as_str().expect("hex bits"), 16).expect("hex"))
        };
        let mut worst = 0.0f64;
        for case in cases {
            let x = bits(&case["x"]);
            for (name, kernel, want, residual) in [
                (
                    "sin",
                    sin_with_remainder as fn(f64) -> (f64, f64),
                    &case["sin"],
                    &case["sin_residual_ulps"],
                ),
                ("cos", cos_with_remainder, &case["cos"], &case["cos_residual_ulps"]),
            ] {
                let want = bits(want);
                let residual = residual.as_f64().expect("residual");
                let (r, e) = kernel(x);
                let ulp = f64::from_bits(want.to_bits() & 0x7ff0_0000_0000_0000) * f64::EPSILON;
                // (r + e) − exact, in ulps of the correctly rounded value; every term exact.
                let err = (r - want) / ulp + e / ulp - residual;
                worst = worst.max(err.abs());
                assert!(err.abs() <= 0.02, "{name}({x:e}): kernel error {err} ulp");
                if certified(x, r, e) {
                    assert_eq!(
                        r.to_bits(),
                        want.to_bits(),
                        "{name}({x:e}) certified but not correctly rounded"
                    );
                }
            }
        }
        println!("{} cases, worst kernel error {worst:e} ulp", cases.len());
    }
}
