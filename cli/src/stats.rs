//! The statistics of `fairgne report`: mean and sample standard deviation, Welch's
//! unequal-variance t-test (the t distribution from statrs), Cohen's d and the
//! Clopper–Pearson bound on a share of episodes.

use statrs::distribution::{Beta, ContinuousCDF as _, StudentsT};

pub fn mean(x: &[f64]) -> f64 {
    if x.is_empty() {
        return f64::NAN;
    }
    x.iter().sum::<f64>() / x.len() as f64
}

/// Sample variance (n − 1 in the denominator); 0 for a single value.
pub fn variance(x: &[f64]) -> f64 {
    if x.len() < 2 {
        return 0.0;
    }
    let m = mean(x);
    x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / (x.len() - 1) as f64
}

/// Sample standard deviation (n − 1).
pub fn std(x: &[f64]) -> f64 {
    variance(x).sqrt()
}

/// Welch's t-test of `a` against `b`: t, the Welch–Satterthwaite degrees of freedom,
/// and the two-sided p-value (scipy's `ttest_ind(a, b, equal_var=False)`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Welch {
    pub t: f64,
    pub df: f64,
    pub p: f64,
}

/// Welch's test; `None` when either sample has fewer than two values. With both
/// variances 0 the test is degenerate: equal means give t = 0, p = 1; different means
/// give t = ±∞, p = 0 (df is then undefined: NaN).
pub fn welch(a: &[f64], b: &[f64]) -> Option<Welch> {
    if a.len() < 2 || b.len() < 2 {
        return None;
    }
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let (va, vb) = (variance(a) / na, variance(b) / nb);
    let diff = mean(a) - mean(b);
    let se2 = va + vb;
    if se2 == 0.0 {
        return Some(if diff == 0.0 {
            Welch {
                t: 0.0,
                df: f64::NAN,
                p: 1.0,
            }
        } else {
            Welch {
                t: diff.signum() * f64::INFINITY,
                df: f64::NAN,
                p: 0.0,
            }
        });
    }
    let t = diff / se2.sqrt();
    let df = se2 * se2 / (va * va / (na - 1.0) + vb * vb / (nb - 1.0));
    let dist = StudentsT::new(0.0, 1.0, df).ok()?;
    let p = (2.0 * (1.0 - dist.cdf(t.abs()))).clamp(0.0, 1.0);
    Some(Welch { t, df, p })
}

/// Cohen's d with the pooled standard deviation
/// √(((n_a − 1)s_a² + (n_b − 1)s_b²) / (n_a + n_b − 2)); NaN when it is 0 or undefined.
pub fn cohens_d(a: &[f64], b: &[f64]) -> f64 {
    let (na, nb) = (a.len() as f64, b.len() as f64);
    if na + nb <= 2.0 {
        return f64::NAN;
    }
    let pooled = (((na - 1.0) * variance(a) + (nb - 1.0) * variance(b)) / (na + nb - 2.0)).sqrt();
    if pooled == 0.0 {
        return f64::NAN;
    }
    (mean(a) - mean(b)) / pooled
}

/// The one-sided Clopper–Pearson lower bound on a proportion from `k` successes in `n`
/// trials: the p with P(X ≥ k | n, p) = 1 − `confidence`, i.e. the Beta(k, n − k + 1)
/// quantile at 1 − `confidence` (exact: (1 − confidence)^{1/n} at k = n; 0 at k = 0 and
/// for n = 0, where nothing was observed).
pub fn clopper_pearson_lower(k: u64, n: u64, confidence: f64) -> f64 {
    assert!(k <= n, "clopper_pearson_lower: {k} successes in {n} trials");
    assert!(
        confidence > 0.0 && confidence < 1.0,
        "clopper_pearson_lower: confidence must be in (0, 1), got {confidence}"
    );
    let alpha = 1.0 - confidence;
    if k == 0 {
        return 0.0;
    }
    if k == n {
        return alpha.powf(1.0 / n as f64);
    }
    Beta::new(k as f64, (n - k + 1) as f64)
        .expect("both shapes are positive")
        .inverse_cdf(alpha)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * b.abs().max(1.0)
    }

    /// Reference values from scipy 1.x, computed outside this code base:
    /// `scipy.stats.ttest_ind(a, b, equal_var=False)` and its `.df`, on the samples below.
    /// Reference values from scipy 1.17.1, computed outside this code base:
    /// `r = scipy.stats.ttest_ind(a, b, equal_var=False)`, then `r.statistic, r.df, r.pvalue`.
    /// (a, b, t, df, p).
    type Case = (&'static [f64], &'static [f64], f64, f64, f64);
    const SCIPY: &[Case] = &[
        (
            &[0.98, 1.0, 0.98],
            &[0.96, 0.94, 1.0],
            1.0606601717798212,
            2.5599999999999996,
            0.3785307603878126,
        ),
        (
            &[0.91, 0.93, 0.92],
            &[0.66, 0.61, 0.64],
            18.122060890226873,
            2.616216216216216,
            0.0008008855886569875,
        ),
        (
            &[0.1, 0.5, 0.9, 0.3],
            &[0.2, 0.25, 0.3],
            1.1547005383792517,
            3.169995923359152,
            0.327778676997133,
        ),
    ];

    #[test]
    fn welch_matches_scipy() {
        for &(a, b, t, df, p) in SCIPY {
            let w = welch(a, b).unwrap();
            assert!(close(w.t, t, 1e-9), "t {} vs {t}", w.t);
            assert!(close(w.df, df, 1e-9), "df {} vs {df}", w.df);
            assert!(close(w.p, p, 1e-7), "p {} vs {p}", w.p);
        }
    }

    #[test]
    fn degenerate_welch_cases() {
        assert_eq!(welch(&[1.0], &[1.0, 2.0]), None);
        let w = welch(&[1.0, 1.0, 1.0], &[1.0, 1.0]).unwrap();
        assert_eq!((w.t, w.p), (0.0, 1.0));
        let w = welch(&[1.0, 1.0, 1.0], &[0.0, 0.0, 0.0]).unwrap();
        assert_eq!((w.t, w.p), (f64::INFINITY, 0.0));
    }

    /// Reference values computed outside this code base (no scipy at hand): the p at which
    /// the exact binomial tail Σ_{i ≥ k} C(n, i) p^i (1 − p)^{n − i} equals 1 − confidence,
    /// by 200 bisection steps in Python's `math.comb` arithmetic. (k, n, confidence, bound).
    const CLOPPER_PEARSON: &[(u64, u64, f64, f64)] = &[
        (50, 50, 0.95, 0.941_844_920_883_027_7),
        (48, 50, 0.95, 0.879_385_844_577_955_9),
        (46, 50, 0.95, 0.826_208_841_835_806_5),
        (25, 50, 0.95, 0.376_245_891_209_320_45),
        (1, 10, 0.95, 0.005_116_196_891_823_706),
        (7, 10, 0.99, 0.297_116_472_320_537_34),
        (0, 50, 0.95, 0.0),
    ];

    #[test]
    fn clopper_pearson_matches_the_binomial_tail() {
        for &(k, n, c, want) in CLOPPER_PEARSON {
            let got = clopper_pearson_lower(k, n, c);
            assert!(
                (got - want).abs() < 1e-9,
                "({k}, {n}, {c}): {got} vs {want}"
            );
        }
        // Nothing observed bounds nothing; one success of one at 95 %: 0.05.
        assert_eq!(clopper_pearson_lower(0, 0, 0.95), 0.0);
        assert!((clopper_pearson_lower(1, 1, 0.95) - 0.05).abs() < 1e-15);
    }

    /// Hand-computed: a = [1, 2, 3] (mean 2, s² = 1), b = [2, 4, 6] (mean 4, s² = 4);
    /// pooled s = √((2·1 + 2·4) / 4) = √2.5, d = (2 − 4)/√2.5 = −1.2649110640673518.
    #[test]
    fn cohens_d_by_hand() {
        let d = cohens_d(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]);
        assert!((d - (-1.264_911_064_067_351_8)).abs() < 1e-12, "{d}");
        assert!(cohens_d(&[1.0, 1.0], &[1.0, 1.0]).is_nan());
        assert_eq!(
            std(&[2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0]),
            (32.0f64 / 7.0).sqrt()
        );
        assert_eq!(std(&[3.0]), 0.0);
    }
}
