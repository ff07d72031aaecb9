//! Small-sample statistics for episodes and seeds: mean, 95% confidence interval (Student t),
//! Welch's unequal-variance t-test and its generalisation to a contrast of several groups
//! (the difference of two gaps), from the regularised incomplete beta function, and Fisher's
//! exact test of two counts (episodes upside down in two arms). The one home
//! of the interval both CLIs print: `firmware-sim run`'s return and `host-train sweep`'s
//! tables.
//!
//! Checked against SciPy (`scipy.stats.t.ppf`, `t.cdf`, `ttest_ind(equal_var=False)`) and,
//! for Fisher's test, exact rational sums (Python's `fractions`, `math.comb`) in the tests
//! below.

/// Mean, sample standard deviation and 95% CI half-width of one cell's values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    /// Number of values.
    pub n: usize,
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation (n - 1); `NaN` below two values.
    pub std: f64,
    /// Half-width of the 95% confidence interval of the mean, `t(0.975, n - 1) * std / sqrt(n)`;
    /// `NaN` below two values.
    pub ci95: f64,
}

/// Summarises `xs` (empty: n = 0 and NaN everywhere).
pub fn summarise(xs: &[f64]) -> Summary {
    let n = xs.len();
    let mean = if n == 0 { f64::NAN } else { xs.iter().sum::<f64>() / n as f64 };
    if n < 2 {
        return Summary { n, mean, std: f64::NAN, ci95: f64::NAN };
    }
    let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1) as f64;
    let std = var.sqrt();
    let ci95 = t_quantile(0.975, (n - 1) as f64) * std / (n as f64).sqrt();
    Summary { n, mean, std, ci95 }
}

/// Welch's t-test of `a` against `b`: the statistic, the Welch-Satterthwaite degrees of
/// freedom and the two-sided p-value. `None` when either side has fewer than two values or
/// both have zero variance.
pub fn welch(a: &[f64], b: &[f64]) -> Option<(f64, f64, f64)> {
    contrast(&[(a, 1.0), (b, -1.0)])
}

/// The t-test of a contrast `sum c_i mean_i = 0` over independent groups with unequal
/// variances (Welch-Satterthwaite): the statistic, degrees of freedom and two-sided p-value.
/// With `[(a, 1), (b, -1)]` it is [`welch`]; with `[(a2, 1), (b2, -1), (a1, -1), (b1, 1)]` it
/// tests whether the gap a - b differs between two settings. `None` when a group with a
/// non-zero coefficient has fewer than two values, or the standard error is zero.
pub fn contrast(groups: &[(&[f64], f64)]) -> Option<(f64, f64, f64)> {
    let mut estimate = 0.0;
    let mut se2 = 0.0;
    let mut df_denominator = 0.0;
    for &(xs, c) in groups {
        if c == 0.0 {
            continue;
        }
        let s = summarise(xs);
        if s.n < 2 {
            return None;
        }
        let v = c * c * s.std * s.std / s.n as f64;
        estimate += c * s.mean;
        se2 += v;
        df_denominator += v * v / (s.n - 1) as f64;
    }
    if se2 <= 0.0 || !se2.is_finite() {
        return None;
    }
    let t = estimate / se2.sqrt();
    let df = se2 * se2 / df_denominator;
    let p = 2.0 * t_cdf(-t.abs(), df);
    Some((t, df, p.min(1.0)))
}

/// Fisher's exact test, two-sided, of `a` events in `n_a` trials against `b` in `n_b` (a 2 x 2
/// table with both margins fixed): the probability, under the hypergeometric law of tables
/// with those margins, of every table no more probable than the one observed (R's
/// `fisher.test` and SciPy's `fisher_exact` sum the same tables, with a relative tolerance of
/// 1e-7 for ties). `None` when a count exceeds its trials or an arm has no trial.
pub fn fisher_exact(a: usize, n_a: usize, b: usize, n_b: usize) -> Option<f64> {
    if a > n_a || b > n_b || n_a == 0 || n_b == 0 {
        return None;
    }
    let events = a + b;
    let ln_choose = |n: usize, k: usize| {
        ln_gamma(n as f64 + 1.0) - ln_gamma(k as f64 + 1.0) - ln_gamma((n - k) as f64 + 1.0)
    };
    let ln_total = ln_choose(n_a + n_b, events);
    let ln_p = |x: usize| ln_choose(n_a, x) + ln_choose(n_b, events - x) - ln_total;
    let observed = ln_p(a);
    // Ties within a relative 1e-7 count as "no more probable", as R and SciPy do.
    let cut = observed + 1e-7f64.ln_1p();
    let p: f64 = (events.saturating_sub(n_b)..=events.min(n_a))
        .map(ln_p)
        .filter(|&l| l <= cut)
        .map(f64::exp)
        .sum();
    Some(p.min(1.0))
}

/// Student t cumulative distribution function with `df` (> 0, may be fractional) degrees of
/// freedom.
pub fn t_cdf(t: f64, df: f64) -> f64 {
    let x = df / (df + t * t);
    let tail = 0.5 * inc_beta(0.5 * df, 0.5, x);
    if t > 0.0 { 1.0 - tail } else { tail }
}

/// The `p` quantile (0 < p < 1) of the Student t distribution, by bisection on [`t_cdf`].
pub fn t_quantile(p: f64, df: f64) -> f64 {
    let (mut lo, mut hi) = (-1e6, 1e6);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if t_cdf(mid, df) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// ln Gamma(x) for x > 0 (Lanczos, g = 7, 9 terms; ~1e-15 relative).
fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Gamma(x) Gamma(1 - x) = pi / sin(pi x).
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (i, g) in G.iter().enumerate().skip(1) {
        a += g / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The regularised incomplete beta function I_x(a, b), by its continued fraction (modified
/// Lentz), using the symmetry I_x(a, b) = 1 - I_{1-x}(b, a) where that converges faster.
fn inc_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - inc_beta(b, a, 1.0 - x);
    }
    const TINY: f64 = 1e-300;
    let mut f = 1.0;
    let mut c = 1.0;
    let mut d = 0.0;
    for i in 0..=400 {
        let m = (i / 2) as f64;
        let num = if i == 0 {
            1.0
        } else if i % 2 == 0 {
            m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m))
        } else {
            -((a + m) * (a + b + m) * x) / ((a + 2.0 * m) * (a + 2.0 * m + 1.0))
        };
        d = 1.0 + num * d;
        if d.abs() < TINY {
            d = TINY;
        }
        d = 1.0 / d;
        c = 1.0 + num / c;
        if c.abs() < TINY {
            c = TINY;
        }
        let cd = c * d;
        f *= cd;
        if (1.0 - cd).abs() < 1e-15 {
            break;
        }
    }
    ln_front.exp() * (f - 1.0) / a
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * b.abs().max(1e-12)
    }

    #[test]
    fn quantiles_and_cdf_match_scipy() {
        // scipy.stats.t.ppf(0.975, df)
        for (df, want) in [
            (1.0, 12.706204736174694),
            (2.0, 4.302652729749462),
            (4.0, 2.7764451051977934),
            (30.5, 2.04086944518632),
        ] {
            let got = t_quantile(0.975, df);
            assert!(close(got, want, 1e-9), "df {df}: {got} vs {want}");
        }
        // scipy.stats.t.cdf(-1.3, 3.7)
        assert!(close(t_cdf(-1.3, 3.7), 0.13433336208631375, 1e-9));
        assert!(close(t_cdf(1.3, 3.7), 1.0 - 0.13433336208631375, 1e-9));
    }

    #[test]
    fn fisher_matches_exact_sums() {
        // Exact two-sided sums (fractions.Fraction over math.comb); the first is R's
        // `fisher.test` on the tea-tasting table, 0.4857.
        for ((a, n_a, b, n_b), want) in [
            ((3, 4, 1, 4), 0.4857142857142857),
            ((1, 10, 11, 14), 0.0027594561852200836),
            ((4, 40, 57, 80), 8.603374155091774e-11),
            ((0, 100, 20, 100), 6.643374155415397e-07),
            ((4, 100, 7, 100), 0.5371378752365882),
            ((23, 100, 40, 100), 0.014529468314870005),
            ((2, 60, 20, 100), 0.0035318191543882403),
            ((5, 5, 0, 5), 0.007936507936507936),
            ((0, 5, 0, 5), 1.0),
        ] {
            let got = fisher_exact(a, n_a, b, n_b).unwrap();
            assert!(close(got, want, 1e-9), "{a}/{n_a} vs {b}/{n_b}: {got} vs {want}");
            let swapped = fisher_exact(b, n_b, a, n_a).unwrap();
            assert!(close(swapped, got, 1e-12), "symmetric in the arms");
        }
        assert_eq!(fisher_exact(3, 2, 0, 5), None, "more events than trials");
        assert_eq!(fisher_exact(0, 0, 1, 5), None, "an arm with no trial");
    }

    #[test]
    fn welch_matches_scipy() {
        // scipy.stats.ttest_ind(a, b, equal_var=False): statistic, df, pvalue.
        type Case<'a> = (&'a [f64], &'a [f64], f64, f64, f64);
        let cases: [Case; 3] = [
            (
                &[1.0, 2.0, 3.0],
                &[4.0, 5.0, 6.5],
                -3.4125007385087236,
                3.8059405940594067,
                0.029145305862049335,
            ),
            (
                &[1327.9, 1200.5, 1410.2],
                &[893.1, 950.3, 870.0],
                6.234824667038185,
                2.5983290574988427,
                0.012549232578346546,
            ),
            (
                &[10.0, 12.0, 11.0, 13.5],
                &[9.0, 9.5, 14.0],
                0.45072317305436305,
                2.8855759082165555,
                0.6838920102829912,
            ),
        ];
        for (a, b, t, df, p) in cases {
            let (gt, gdf, gp) = welch(a, b).unwrap();
            assert!(close(gt, t, 1e-12) && close(gdf, df, 1e-12), "{gt} {gdf}");
            assert!(close(gp, p, 1e-8), "p {gp} vs {p}");
        }
        assert_eq!(welch(&[1.0], &[2.0, 3.0]), None);
        assert_eq!(welch(&[1.0, 1.0], &[2.0, 2.0]), None);
    }

    #[test]
    fn contrast_of_four_groups_is_the_difference_of_gaps() {
        // Equal sizes (3) and variances (1): se^2 = 4 / 3, df = (4/3)^2 / (4 (1/3)^2 / 2) = 8.
        let (a1, b1) = ([1.0, 2.0, 3.0], [0.0, 1.0, 2.0]);
        let (a2, b2) = ([5.0, 6.0, 7.0], [1.0, 2.0, 3.0]);
        let (t, df, p) = contrast(&[(&a2, 1.0), (&b2, -1.0), (&a1, -1.0), (&b1, 1.0)]).unwrap();
        let want_t = (4.0 - 1.0) / (4.0f64 / 3.0).sqrt();
        assert!(close(t, want_t, 1e-12) && close(df, 8.0, 1e-12), "{t} {df}");
        assert!(close(p, 2.0 * t_cdf(-want_t, 8.0), 1e-12));
        // Closed form for even df (Abramowitz & Stegun 26.7.3): with theta = atan(t / sqrt 8),
        // p = 1 - sin(theta) (1 + cos^2/2 + 3 cos^4/8 + 15 cos^6/48) = 0.031712487410019.
        assert!(close(p, 0.031712487410019086, 1e-9), "{p}");
        // The same gap in both settings: t = 0, p = 1.
        let (t, _, p) = contrast(&[(&a1, 1.0), (&b1, -1.0), (&a1, -1.0), (&b1, 1.0)]).unwrap();
        assert_eq!((t, p), (0.0, 1.0));
        // Two groups are Welch's test; a group with coefficient 0 is ignored, even if empty.
        let (a, b) = ([1.0, 2.0, 3.0], [4.0, 5.0, 6.5]);
        assert_eq!(contrast(&[(&a, 1.0), (&b, -1.0), (&[], 0.0)]), welch(&a, &b));
        assert_eq!(contrast(&[(&a, 1.0), (&b, -1.0), (&[7.0], 1.0)]), None);
    }

    #[test]
    fn summary_ci_uses_student_t() {
        let s = summarise(&[1.0, 2.0, 3.0]);
        assert_eq!((s.n, s.mean, s.std), (3, 2.0, 1.0));
        assert!(close(s.ci95, 4.302652729749462 / 3f64.sqrt(), 1e-9));
        assert!(summarise(&[5.0]).ci95.is_nan());
        assert_eq!(summarise(&[]).n, 0);
    }
}
