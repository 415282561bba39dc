//! 95% confidence intervals for `sitecrew eval`: Wilson score intervals for rates, percentile
//! bootstrap intervals for means (seeded, so the same episodes give the same interval).

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

/// z of a two-sided 95% interval.
const Z95: f64 = 1.959_963_984_540_054;
/// Bootstrap resamples.
const RESAMPLES: usize = 2000;

/// Wilson score interval of `k` successes in `n` trials; `(0, 1)` without trials.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Percentile bootstrap interval of the mean of `xs`; `None` for no values.
pub fn bootstrap_mean(xs: &[f64]) -> Option<(f64, f64)> {
    if xs.is_empty() {
        return None;
    }
    let mut rng = Pcg64Mcg::seed_from_u64(0x05EE_D0C1 ^ xs.len() as u64);
    let n = xs.len();
    let mut means: Vec<f64> =
        (0..RESAMPLES).map(|_| (0..n).map(|_| xs[rng.random_range(0..n)]).sum::<f64>() / n as f64).collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((q * (RESAMPLES - 1) as f64).round() as usize).min(RESAMPLES - 1)];
    Some((at(0.025), at(0.975)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_published_values() {
        // 81 of 100: (0.7222, 0.8751) (Wilson 1927; Newcombe 1998, method 3).
        let (lo, hi) = wilson(81, 100);
        assert!((lo - 0.7222).abs() < 1e-3 && (hi - 0.8751).abs() < 1e-3, "{lo} {hi}");
        // All successes: the upper bound is 1, the lower one well below it.
        let (lo, hi) = wilson(200, 200);
        assert!((hi - 1.0).abs() < 1e-12 && (lo - 0.9812).abs() < 1e-3, "{lo} {hi}");
        assert_eq!(wilson(0, 0), (0.0, 1.0));
    }

    #[test]
    fn bootstrap_covers_the_mean_and_shrinks_with_more_data() {
        let small: Vec<f64> = (0..20).map(|i| (i % 5) as f64).collect();
        let large: Vec<f64> = (0..2000).map(|i| (i % 5) as f64).collect();
        let (lo, hi) = bootstrap_mean(&small).unwrap();
        let (lo2, hi2) = bootstrap_mean(&large).unwrap();
        assert!(lo < 2.0 && 2.0 < hi, "{lo} {hi}");
        assert!(lo2 < 2.0 && 2.0 < hi2 && hi2 - lo2 < (hi - lo) / 3.0, "{lo2} {hi2} vs {lo} {hi}");
        assert_eq!(bootstrap_mean(&[3.0; 10]), Some((3.0, 3.0)));
        assert_eq!(bootstrap_mean(&[]), None);
    }
}
