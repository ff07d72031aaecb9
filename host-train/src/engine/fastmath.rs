//! Branch-free `exp`, `sigmoid` and `tanh` for the tape's elementwise loops.
//!
//! Why: the standard library's `expf`/`tanhf` are calls into the C library, one element at a
//! time; they were 30% of a tape update in `perf` (GRU gates, SiLU, the 255-bin softmaxes).
//! These are inlined polynomials without branches, so LLVM vectorises the loops that call
//! them. `exp` is Cephes' `expf` scheme (range reduction by `ln 2`, degree-6 polynomial):
//! within 2 ulp of `f32::exp` on `[-87, 88]` (tested), inputs outside clamped there, NaN in,
//! NaN out.

const LOG2E: f32 = std::f32::consts::LOG2_E;
/// 1.5 * 2^23: adding and subtracting it rounds an `f32` to the nearest integer.
const ROUND: f32 = 12_582_912.0;

/// `e^x`.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    // min/max rather than `clamp` (which LLVM does not vectorise); NaN is put back at the end.
    let xc = if x < -87.0 { -87.0 } else { x };
    let xc = if xc > 88.0 { 88.0 } else { xc };
    let t = xc * LOG2E + ROUND;
    let n = t - ROUND;
    // The integer n, read from t's mantissa (no float-to-int conversion in the loop).
    let k = t.to_bits() as i32 - ROUND.to_bits() as i32;
    let r = xc - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    // 2^n from its exponent bits (n is in [-126, 127] after the clamp).
    let y = y * f32::from_bits(((k + 127) as u32) << 23);
    if x.is_nan() { x } else { y }
}

/// `1 / (1 + e^-x)`.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// `tanh(x)`, as `(1 - e^-2|x|) / (1 + e^-2|x|)` with the sign of `x` (absolute error below
/// 1e-7; relative error grows near 0, where candle's `tanh` and this one both pass `x`
/// through almost unchanged).
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let e = exp(-2.0 * x.abs());
    ((1.0 - e) / (1.0 + e)).copysign(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(a: f32, b: f32) -> u32 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    #[test]
    fn exp_is_within_two_ulp_of_std() {
        let mut worst = 0;
        for i in 0..=2_000_000 {
            let x = -87.0 + 175.0 * i as f32 / 2_000_000.0;
            worst = worst.max(ulps(exp(x), x.exp()));
        }
        assert!(worst <= 2, "worst {worst} ulp");
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn sigmoid_and_tanh_are_close_to_std() {
        for i in 0..=200_000 {
            let x = -20.0 + 40.0 * i as f32 / 200_000.0;
            let s = 1.0 / (1.0 + (-x).exp());
            assert!((sigmoid(x) - s).abs() <= 1e-7 + 2e-7 * s, "sigmoid({x})");
            assert!((tanh(x) - x.tanh()).abs() <= 2e-7, "tanh({x}) {} vs {}", tanh(x), x.tanh());
        }
        assert!(tanh(f32::NAN).is_nan() && sigmoid(f32::NAN).is_nan());
    }
}

#[cfg(test)]
mod speed {
    #[test]
    #[ignore]
    fn exp_speed() {
        let xs: Vec<f32> = (0..1_000_000).map(|i| (i as f32) * 1e-5 - 5.0).collect();
        let t = std::time::Instant::now();
        let a: Vec<f32> = xs.iter().map(|x| super::exp(*x)).collect();
        let fast = t.elapsed();
        let mut d = vec![0f32; xs.len()];
        for _ in 0..3 {
            let t = std::time::Instant::now();
            for (o, x) in d.iter_mut().zip(&xs) {
                *o = super::exp(*x);
            }
            let f = t.elapsed();
            let t = std::time::Instant::now();
            for (o, x) in d.iter_mut().zip(&xs) {
                *o = x.exp();
            }
            let g = t.elapsed();
            let t = std::time::Instant::now();
            for (o, x) in d.iter_mut().zip(&xs) {
                *o = super::sigmoid(*x);
            }
            eprintln!("warm: fast {f:?} std {g:?} sigmoid {:?} {}", t.elapsed(), d[3]);
        }
        let t = std::time::Instant::now();
        let b: Vec<f32> = xs.iter().map(|x| x.exp()).collect();
        let std = t.elapsed();
        let t = std::time::Instant::now();
        let c: Vec<f32> = xs.iter().map(|x| super::tanh(*x)).collect();
        let th = t.elapsed();
        eprintln!("fast {fast:?} std {std:?} tanh {th:?} {}", a[7] + b[7] + c[7]);
    }
}
