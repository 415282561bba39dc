//! The drive action's distribution: what the `logp` of a rollout step means for its drive part.
//!
//! The policy gives a mean μ and a log σ per drive dimension; the actor draws u ~ N(μ, σ²) and
//! writes u to the rollout; the simulator executes clip(u, −[`LIMIT`], [`LIMIT`]). The
//! log-likelihood of a step is that of the *executed* command (the clipped-action policy gradient
//! of Fujita & Maeda, 2018): inside the range the Gaussian density, at a bound the probability
//! mass beyond it, log Φ((μ − 1)/σ) for u ≥ 1 and log Φ((−1 − μ)/σ) for u ≤ −1. Taking the plain
//! density of u instead treats every u past a bound as a different action although the robot
//! does the same thing, so where full speed or a full turn is best, σ can grow for free: trained
//! that way, the drive σ rose past 3 (of a range of ±1) on sites with a walking worker, which left
//! the robots' training behaviour close to random.
//!
//! Actor (which writes `logp`) and learner (which differentiates it) both call [`log_prob_grad`],
//! so the two sides cannot disagree on the formula.

/// Drive commands are normalized to `[−LIMIT, LIMIT]` (the simulator clips them there).
pub const LIMIT: f32 = 1.0;

/// `½ ln 2π`.
const HALF_LN_TAU: f64 = 0.918_938_533_204_672_8;
/// `1 / √2`.
const FRAC_1_SQRT_2: f64 = std::f64::consts::FRAC_1_SQRT_2;

/// `(ln Φ(w), φ(w) / Φ(w))` for the standard normal CDF Φ and density φ, accurate far into the
/// lower tail (where Φ underflows, an asymptotic series takes over).
fn log_ndtr(w: f64) -> (f64, f64) {
    if w < -20.0 {
        // Φ(w) = φ(w)/(−w) · (1 − 1/w² + 3/w⁴ − 15/w⁶ + …); the next term is below 1e-8 here.
        let r = 1.0 / (w * w);
        let s = 1.0 - r + 3.0 * r * r - 15.0 * r * r * r;
        return (-0.5 * w * w - (-w).ln() - HALF_LN_TAU + s.ln(), -w / s);
    }
    let phi = (-0.5 * w * w - HALF_LN_TAU).exp();
    if w < 0.0 {
        let cdf = 0.5 * libm::erfc(-w * FRAC_1_SQRT_2);
        (cdf.ln(), phi / cdf)
    } else {
        let tail = 0.5 * libm::erfc(w * FRAC_1_SQRT_2);
        ((-tail).ln_1p(), phi / (1.0 - tail))
    }
}

/// One drive dimension's log-likelihood of the raw sample `u` under mean `mu` and `log_sigma`,
/// with its partial derivatives: `(log p, ∂ log p/∂μ, ∂ log p/∂ log σ)`.
pub fn log_prob_grad(u: f64, mu: f64, log_sigma: f64) -> (f64, f64, f64) {
    let inv_sigma = (-log_sigma).exp();
    let limit = LIMIT as f64;
    if u >= limit || u <= -limit {
        // At a bound: ln Φ(w) with w = (μ − 1)/σ above, (−1 − μ)/σ below; ∂w/∂ln σ = −w.
        let (sign, w) = if u >= limit { (1.0, (mu - limit) * inv_sigma) } else { (-1.0, (-limit - mu) * inv_sigma) };
        let (logp, mills) = log_ndtr(w);
        (logp, mills * sign * inv_sigma, -mills * w)
    } else {
        let z = (u - mu) * inv_sigma;
        (-0.5 * z * z - log_sigma - HALF_LN_TAU, z * inv_sigma, z * z - 1.0)
    }
}

/// One drive dimension's log-likelihood of the raw sample `u` ([`log_prob_grad`] without the
/// derivatives).
pub fn log_prob(u: f64, mu: f64, log_sigma: f64) -> f64 {
    log_prob_grad(u, mu, log_sigma).0
}

/// The mean of the executed command clip(u, ±[`LIMIT`]) for u ~ N(μ, σ²): the policy's expected
/// drive, what a deterministic run executes. It is clip(μ) when σ is small; where σ is large the
/// policy acts through how often it saturates, and the expected command follows those odds
/// (μ = 0.5, σ = 3: the command saturates at +1 in 43% and at −1 in 31% of the steps, an expected 0.13), which
/// clip(μ) = 0.5 does not.
pub fn executed_mean(mu: f64, log_sigma: f64) -> f64 {
    let sigma = log_sigma.exp();
    let limit = LIMIT as f64;
    if !sigma.is_finite() || sigma <= 1e-12 {
        return mu.clamp(-limit, limit);
    }
    let cdf = |w: f64| 0.5 * libm::erfc(-w * FRAC_1_SQRT_2);
    let pdf = |w: f64| (-0.5 * w * w - HALF_LN_TAU).exp();
    let (lo, hi) = ((-limit - mu) / sigma, (limit - mu) / sigma);
    let (below, above) = (cdf(lo), 1.0 - cdf(hi));
    // E[u; −1 < u < 1] = μ·P(inside) + σ·(φ(lo) − φ(hi)).
    let inside = mu * (1.0 - below - above) + sigma * (pdf(lo) - pdf(hi));
    (limit * (above - below) + inside).clamp(-limit, limit)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_executed_mean_is_the_mean_of_the_clipped_command() {
        assert!(executed_mean(0.0, 1.0).abs() < 1e-15);
        assert!((executed_mean(0.3, -30.0) - 0.3).abs() < 1e-12, "σ → 0: the mean itself");
        assert!((executed_mean(4.0, -30.0) - 1.0).abs() < 1e-12, "σ → 0: the clipped mean");
        assert!((executed_mean(-0.7, 1.0) + executed_mean(0.7, 1.0)).abs() < 1e-12, "odd in μ");
        assert!(executed_mean(40.0, 0.0) > 1.0 - 1e-12);
        // Against a quadrature of clip(u)·N(u; μ, σ²) (midpoint rule over ±12σ).
        for (mu, ls) in [(0.5f64, 3f64.ln()), (-0.2, -0.5), (1.7, 0.4), (0.9, 1.2)] {
            let sigma = ls.exp();
            let n = 200_000;
            let h = 24.0 * sigma / n as f64;
            let mut sum = 0.0;
            for k in 0..n {
                let u = mu - 12.0 * sigma + (k as f64 + 0.5) * h;
                let z = (u - mu) / sigma;
                sum += u.clamp(-1.0, 1.0) * (-0.5 * z * z - HALF_LN_TAU).exp() / sigma * h;
            }
            let got = executed_mean(mu, ls);
            assert!((got - sum).abs() < 1e-6, "μ {mu}, σ {sigma}: {got} vs {sum}");
        }
        // The example of the doc comment.
        assert!((executed_mean(0.5, 3f64.ln()) - 0.13).abs() < 0.005, "{}", executed_mean(0.5, 3f64.ln()));
    }

    #[test]
    fn inside_the_range_it_is_the_gaussian_density() {
        // μ = 0.1, σ = 2, u = 0.6 → z = 0.25: −0.03125 − ln 2 − ½ ln 2π.
        let lp = log_prob(0.6, 0.1, 2f64.ln());
        assert!((lp - (-0.03125 - 2f64.ln() - HALF_LN_TAU)).abs() < 1e-12, "{lp}");
    }

    #[test]
    fn at_a_bound_it_is_the_mass_beyond_it() {
        // μ = 1, any σ: half the mass lies above 1, whatever u ≥ 1 was drawn.
        for u in [1.0, 1.5, 30.0] {
            assert!((log_prob(u, 1.0, 0.3) - 0.5f64.ln()).abs() < 1e-12);
        }
        // μ = 0, σ = 1: P(u ≤ −1) = Φ(−1) = 0.158655.
        assert!((log_prob(-2.0, 0.0, 0.0) - 0.158_655_253_931_457_f64.ln()).abs() < 1e-9);
        // Far in the tail the series and erfc agree where both hold.
        let (a, ma) = log_ndtr(-19.999_999);
        let (b, mb) = log_ndtr(-20.000_001);
        assert!((a - b).abs() < 1e-4 && (ma - mb).abs() < 1e-4, "{a} {b} {ma} {mb}");
        assert!(log_ndtr(-200.0).0.is_finite() && log_ndtr(40.0).0 == 0.0);
    }

    #[test]
    fn growing_sigma_past_a_bound_costs_likelihood() {
        // With the mean past the bound, a wider σ puts less mass at the bound; the plain density
        // of the same sample would reward the wider σ instead.
        let (_, _, d_log_sigma) = log_prob_grad(1.4, 2.0, 0.0);
        assert!(d_log_sigma < 0.0, "{d_log_sigma}");
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let h = 1e-6;
        for &(u, mu, ls) in &[
            (0.3, -0.2, -0.5),
            (1.0, 0.4, 0.1),
            (2.5, 1.7, 1.2),
            (-1.3, 0.2, -1.0),
            (-4.0, -3.0, 0.7),
            (1.1, -8.0, -2.0),
        ] {
            let (_, dmu, dls) = log_prob_grad(u, mu, ls);
            let num_mu = (log_prob(u, mu + h, ls) - log_prob(u, mu - h, ls)) / (2.0 * h);
            let num_ls = (log_prob(u, mu, ls + h) - log_prob(u, mu, ls - h)) / (2.0 * h);
            let tol = 1e-5 * (1.0 + dmu.abs().max(dls.abs()));
            assert!((dmu - num_mu).abs() < tol, "∂μ at {u} {mu} {ls}: {dmu} vs {num_mu}");
            assert!((dls - num_ls).abs() < tol, "∂ln σ at {u} {mu} {ls}: {dls} vs {num_ls}");
        }
    }
}
