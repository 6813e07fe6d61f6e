//! Vectorising approximations of e^x and erf (libm's scalar functions do not vectorise),
//! each with its bound tested against an f64 reference.

/// e^x for x <= 0 (softmax's shifted logits), within 3e-7 relative for x >= -87 and a
/// tiny positive number below, where e^x underflows: x = n ln 2 + r with |r| <= ln 2 / 2,
/// e^r by its Taylor polynomial to r^7, 2^n from the exponent bits. Only multiplications,
/// additions and conversions, so it vectorises, unlike libm's scalar `expf`.
#[inline(always)]
pub(crate) fn exp_nonpositive(x: f32) -> f32 {
    // 1.5 * 2^23: adding it rounds to the nearest integer in f32 (SSE2, no round op).
    const ROUND: f32 = 12_582_912.0;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 0.0);
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.0 / 5040.0;
    for c in [
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * r + c;
    }
    // 2^n from t's low mantissa bits, which hold n (t's ulp is 1): n + 127 in 1..=127
    // lands in the exponent field. A float-to-int `as` would not vectorise (it saturates,
    // one lane at a time).
    f32::from_bits(t.to_bits().wrapping_add(127) << 23) * p
}

/// erf by a rational approximation in x^2 on [-4, 4] (erf is +-1 to f32 precision
/// outside): only multiplications, additions and one division, so it vectorises; within
/// 1e-6 of the exact function (tested).
#[inline(always)]
pub(crate) fn erf_fast(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = -2.726_142_3e-10_f32;
    for a in [
        2.770_681_4e-8,
        -2.101_024e-6,
        -5.692_506_4e-5,
        -7.349_906_3e-4,
        -2.9546e-3,
        -1.609_603_3e-2,
    ] {
        p = p * x2 + a;
    }
    let mut q = -1.456_607_2e-5_f32;
    for b in [-2.133_740_6e-4, -1.682_827e-3, -7.373_329e-3, -1.426_474e-2] {
        q = q * x2 + b;
    }
    x * p / q
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fast_erf_is_within_1e6_of_the_exact_one() {
        let mut worst = 0f64;
        for i in -60_000..=60_000 {
            let x = i as f64 * 1e-4;
            let exact = libm_erf(x);
            worst = worst.max((erf_fast(x as f32) as f64 - exact).abs());
        }
        assert!(worst < 1e-6, "max error {worst:e}");
        assert_eq!(erf_fast(0.0), 0.0);
        assert!((erf_fast(10.0) - 1.0).abs() < 1e-6);
    }

    #[test]
    fn the_fast_exp_is_within_3e7_of_the_exact_one() {
        let mut worst = 0f64;
        for i in 0..=870_000 {
            let x = -(i as f32) * 1e-4;
            let exact = (x as f64).exp();
            worst = worst.max((exp_nonpositive(x) as f64 - exact).abs() / exact);
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        let tiny = exp_nonpositive(-1e4);
        assert!(tiny > 0.0 && tiny < 1e-37, "{tiny}");
    }

    /// erf by its Taylor series (|x| < 3) and its asymptotic continued fraction beyond,
    /// in f64: an independent reference.
    fn libm_erf(x: f64) -> f64 {
        if x.abs() < 3.0 {
            let (mut term, mut sum) = (x, x);
            for n in 1..200 {
                term *= -x * x / n as f64;
                sum += term / (2 * n + 1) as f64;
            }
            2.0 / std::f64::consts::PI.sqrt() * sum
        } else {
            // erfc(x) = exp(-x^2) / sqrt(pi) * 1 / (x + 1/2 / (x + 1 / (x + 3/2 / (x + ...))))
            let a = x.abs();
            let mut f = a;
            for k in (1..60).rev() {
                f = a + (k as f64 / 2.0) / f;
            }
            let erfc = (-a * a).exp() / std::f64::consts::PI.sqrt() / f;
            (1.0 - erfc).copysign(x)
        }
    }
}
