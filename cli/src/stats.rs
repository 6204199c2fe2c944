//! The statistics of `fairgne report`: mean and sample standard deviation, Welch's
//! unequal-variance t-test (the t distribution from statrs) and Cohen's d.

use statrs::distribution::{ContinuousCDF as _, StudentsT};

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

/// One-sided Clopper–Pearson lower bound on a success probability from `k` successes in
/// `n` trials, at `confidence` (0.95: the true share is at least this with 95 % confidence).
/// k = 0 gives 0; k = n gives (1 − confidence)^{1/n}; else the Beta(k, n − k + 1) quantile at
/// 1 − confidence. NaN for n = 0.
pub fn clopper_pearson_lower(k: u64, n: u64, confidence: f64) -> f64 {
    let alpha = 1.0 - confidence;
    match (k, n) {
        (_, 0) => f64::NAN,
        (0, _) => 0.0,
        (k, n) if k >= n => alpha.powf(1.0 / n as f64),
        (k, n) => statrs::distribution::Beta::new(k as f64, (n - k + 1) as f64)
            .map_or(f64::NAN, |b| b.inverse_cdf(alpha)),
    }
}

/// "constraint met in k of n evaluation episodes (τ = …), at least p with 95 % confidence":
/// the one sentence the end of a run and a run's report both say.
pub fn constraint_sentence(k: u64, n: u64, tau: f64) -> String {
    format!(
        "constraint met in {k} of {n} evaluation episodes (τ = {tau}), at least {:.2} with 95 % confidence",
        clopper_pearson_lower(k, n, 0.95)
    )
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

    /// Against the binomial tail solved by bisection in Python (P(X ≥ k | n, p) = 0.05, exact
    /// sums: the definition of the bound), and the closed forms at k = 0 and k = n.
    #[test]
    fn clopper_pearson_lower_bounds() {
        assert_eq!(clopper_pearson_lower(0, 50, 0.95), 0.0);
        let all = clopper_pearson_lower(50, 50, 0.95);
        assert!((all - 0.05f64.powf(1.0 / 50.0)).abs() < 1e-15 && (all - 0.9418).abs() < 1e-4);
        for (k, n, want) in [
            (48, 50, 0.879_385_845),
            (25, 50, 0.376_245_891),
            (1, 10, 0.005_116_197),
        ] {
            let got = clopper_pearson_lower(k, n, 0.95);
            assert!((got - want).abs() < 1e-6, "k {k} n {n}: {got} vs {want}");
        }
        assert!(clopper_pearson_lower(0, 0, 0.95).is_nan());
        assert_eq!(
            constraint_sentence(50, 50, 0.85),
            "constraint met in 50 of 50 evaluation episodes (τ = 0.85), at least 0.94 with 95 % confidence"
        );
    }
}
