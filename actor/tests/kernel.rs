//! The inference kernel against hand-computed values, the reference triple loops, and the
//! statistics of its sampler.

use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use sitecrew_actor::kernel::{self, Isa, KernelError, Scratch, reference};
use sitecrew_ipc_schema::{ModelDims, drive};

const TINY: ModelDims = ModelDims { obs: 2, state: 2, hidden: 2, choices: 3, drive: 1 };

/// The tiny network, tensor by tensor in message order (weights `[d_in, d_out]` row-major).
fn tiny_weights() -> Vec<f32> {
    let tensors: [&[f32]; 15] = [
        &[1.0, -1.0, 2.0, 0.5],           // actor.l1.weight [[1, -1], [2, 0.5]]
        &[0.5, -1.0],                     // actor.l1.bias
        &[0.5, 0.25, 3.0, 1.0],           // actor.l2.weight [[0.5, 0.25], [3, 1]]
        &[0.0, -1.0],                     // actor.l2.bias
        &[1.0, 0.0, -1.0, 2.0, 4.0, 0.0], // actor.task.weight [[1, 0, -1], [2, 4, 0]]
        &[0.25, 0.0, 1.0],                // actor.task.bias
        &[2.0, -4.0],                     // actor.drive.weight [[2], [-4]]
        &[0.5],                           // actor.drive.bias
        &[-0.5],                          // actor.log_std
        &[1.0, 2.0, -1.0, 1.0],           // critic.l1.weight [[1, 2], [-1, 1]]
        &[0.0, 0.5],                      // critic.l1.bias
        &[1.0, 0.0, 0.5, -1.0],           // critic.l2.weight [[1, 0], [0.5, -1]]
        &[-1.0, 0.0],                     // critic.l2.bias
        &[2.0, 10.0],                     // critic.value.weight [[2], [10]]
        &[0.125],                         // critic.value.bias
    ];
    for (t, spec) in tensors.iter().zip(TINY.tensors()) {
        assert_eq!(t.len(), spec.len(), "{}", spec.name);
    }
    let w: Vec<f32> = tensors.concat();
    assert_eq!(w.len(), TINY.total_len());
    w
}

// Actor, obs [1, 2]:
//   l1: [0.5 + 1·1 + 2·2, −1 + 1·(−1) + 2·0.5] = [5.5, −1] → ReLU [5.5, 0]
//   l2: [0 + 5.5·0.5 + 0·3, −1 + 5.5·0.25 + 0·1] = [2.75, 0.375]
//   logits: [0.25 + 2.75·1 + 0.375·2, 0 + 2.75·0 + 0.375·4, 1 + 2.75·(−1) + 0.375·0] = [3.75, 1.5, −1.75]
//   mean: 0.5 + 2.75·2 + 0.375·(−4) = 4.5
// Actor, obs [−1, 0]:
//   l1: [0.5 − 1, −1 + 1] = [−0.5, 0] → [0, 0]; l2: [0, −1] → [0, 0]; logits = task bias, mean = 0.5
const TINY_OBS: [[f32; 2]; 2] = [[1.0, 2.0], [-1.0, 0.0]];
const TINY_LOGITS: [[f32; 3]; 2] = [[3.75, 1.5, -1.75], [0.25, 0.0, 1.0]];
const TINY_MEAN: [f32; 2] = [4.5, 0.5];

/// `(dims, weights, input, n, outputs...)`, panicking on error.
type ForwardFn = Box<dyn Fn(&ModelDims, &[f32], &[f32], usize, &mut [f32], &mut [f32])>;

/// Every kernel version this CPU runs, plus the reference.
fn forwards() -> Vec<(String, ForwardFn)> {
    let mut v: Vec<(String, ForwardFn)> = vec![(
        "reference".into(),
        Box::new(|d, w, o, n, l, m| reference::forward(d, w, o, n, &mut Scratch::new(), l, m).unwrap()),
    )];
    for isa in Isa::all_available() {
        v.push((
            format!("{isa:?}"),
            Box::new(move |d, w, o, n, l, m| kernel::forward(d, w, o, n, &mut Scratch::with_isa(isa), l, m).unwrap()),
        ));
    }
    v
}

#[test]
fn tiny_network_matches_hand_arithmetic() {
    let w = tiny_weights();
    // 2 rows (single-row paths) and 13 rows alternating them (6-row and 4-row tiles plus leftovers).
    for n in [2usize, 13] {
        let obs: Vec<f32> = (0..n).flat_map(|r| TINY_OBS[r % 2]).collect();
        for (name, f) in forwards() {
            let (mut logits, mut mean) = (vec![f32::NAN; n * 3], vec![f32::NAN; n]);
            f(&TINY, &w, &obs, n, &mut logits, &mut mean);
            for r in 0..n {
                assert_eq!(&logits[r * 3..r * 3 + 3], &TINY_LOGITS[r % 2], "{name} n={n} row {r} logits");
                assert_eq!(mean[r], TINY_MEAN[r % 2], "{name} n={n} row {r} mean");
            }
        }
    }
}

fn random_weights(dims: &ModelDims, seed: u64) -> Vec<f32> {
    use rand::RngExt;
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    (0..dims.total_len()).map(|_| rng.random_range(-0.3f32..0.3)).collect()
}

fn random_inputs(len: usize, seed: u64) -> Vec<f32> {
    use rand::RngExt;
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    (0..len).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

#[test]
fn every_version_matches_the_reference_triple_loop() {
    let cases = [
        (ModelDims { obs: 78, state: 55, hidden: 64, choices: 5, drive: 2 }, 768),
        (ModelDims { obs: 78, state: 55, hidden: 64, choices: 5, drive: 2 }, 13),
        // several 96-row chunks and a last one of 11 rows (no whole 12- or 6-row tile at its end)
        (ModelDims { obs: 78, state: 55, hidden: 64, choices: 5, drive: 2 }, 203),
        // column blocks of 32/16/8 plus a 5-column remainder; one- and multi-row tiles
        (ModelDims { obs: 11, state: 3, hidden: 37, choices: 9, drive: 3 }, 7),
        (ModelDims { obs: 1, state: 1, hidden: 1, choices: 1, drive: 0 }, 5),
    ];
    for (dims, n) in cases {
        let w = random_weights(&dims, 1);
        let obs = random_inputs(n * dims.obs as usize, 2);
        let (c, d) = (dims.choices as usize, dims.drive as usize);
        let (mut l0, mut m0) = (vec![0.0; n * c], vec![0.0; n * d]);
        reference::forward(&dims, &w, &obs, n, &mut Scratch::new(), &mut l0, &mut m0).unwrap();
        for isa in Isa::all_available() {
            // one Scratch for two rounds: buffers reused across sizes and nets
            let mut scratch = Scratch::with_isa(isa);
            for _ in 0..2 {
                let (mut l, mut m) = (vec![0.0; n * c], vec![0.0; n * d]);
                kernel::forward(&dims, &w, &obs, n, &mut scratch, &mut l, &mut m).unwrap();
                for (what, got, want) in [("logits", &l, &l0), ("mean", &m, &m0)] {
                    for (i, (g, e)) in got.iter().zip(want.iter()).enumerate() {
                        if isa == Isa::Portable {
                            assert_eq!(g.to_bits(), e.to_bits(), "{isa:?} {dims:?} {what}[{i}]: {g} vs {e}");
                        } else {
                            assert!(
                                (g - e).abs() <= 1e-5 * (1.0 + e.abs()),
                                "{isa:?} {dims:?} {what}[{i}]: {g} vs {e}"
                            );
                        }
                    }
                }
            }
        }
    }
}

const POLICY: ModelDims = ModelDims { obs: 1, state: 1, hidden: 1, choices: 3, drive: 1 };

#[test]
fn masked_categorical_and_clipped_drive_log_prob_by_hand() {
    // logits [1, 2, 3], choice 1 masked out: allowed {0, 2}, log Z = ln(e¹ + e³) = 3 + ln(1 + e⁻²).
    //   log π(2) = −ln(1 + e⁻²) = −0.126_928_01, log π(0) = −2 − ln(1 + e⁻²) = −2.126_928, log π(1) = −∞.
    // Drive: mean 0.5, log_std ln 2 (std 2), drive 0.9 (inside ±1): z = 0.2,
    //   log N = −z²/2 − ln 2 − ln(2π)/2 = −0.02 − 0.693_147_2 − 0.918_938_5 = −1.632_085_7;
    //   drive 1.5 (past the bound, executed as 1): ln P(u ≥ 1) = ln Φ(−0.25) = −0.913_061_8.
    let logits = [1.0f32, 2.0, 3.0];
    let mask = [1u8, 0, 1];
    let (mean, log_std) = ([0.5f32], [std::f32::consts::LN_2]);
    let three = |steered: Option<&[u8]>| {
        let mut out = [0.0f32; 3];
        let (l, m, k) = (logits.repeat(3), mean.repeat(3), mask.repeat(3));
        kernel::log_prob(&POLICY, &l, &m, &log_std, &k, &[2, 0, 1], &[0.9, 1.5, 1.5], steered, &mut out).unwrap();
        out
    };
    let mut out = three(None);
    assert!((out[0] - (-0.126_928_01 - 1.632_085_7)).abs() < 1e-6, "{}", out[0]);
    assert!((out[1] - (-2.126_928 - 0.913_061_8)).abs() < 1e-6, "{}", out[1]);
    assert_eq!(out[2], f32::NEG_INFINITY);
    // Where the drive did not steer, the choice alone.
    let alone = three(Some(&[1, 0, 0]));
    assert_eq!(alone[0], out[0]);
    assert!((alone[1] - (-2.126_928)).abs() < 1e-6, "{}", alone[1]);
    assert_eq!(alone[2], f32::NEG_INFINITY);

    // Unmasked, the same logits: log π(1) = 2 − ln(e + e² + e³) = −1.407_605_9; a drive at the mean
    // with log_std 0: log N = −0.918_938_5.
    kernel::log_prob(&POLICY, &logits, &[0.0], &[0.0], &[1, 1, 1], &[1], &[0.0], None, &mut out[..1]).unwrap();
    assert!((out[0] - (-1.407_605_9 - 0.918_938_5)).abs() < 1e-6, "{}", out[0]);

    // A choice past the model is an error, not a panic.
    let err = kernel::log_prob(&POLICY, &logits, &mean, &log_std, &mask, &[3], &[0.0], None, &mut out[..1]);
    assert_eq!(err, Err(KernelError::Choice { row: 0, choice: 3, choices: 3 }));
}

#[test]
fn sampling_frequencies_converge_to_the_masked_softmax() {
    // logits [0, ln 2, ln 3, 5, ln 4] with choice 3 masked: π = [1, 2, 3, 0, 4] / 10. Choice 3 has the
    // largest logit, so a mask leak would show at once.
    let dims = ModelDims { obs: 1, state: 1, hidden: 1, choices: 5, drive: 2 };
    let n = 200_000;
    let logits: Vec<f32> = [0.0, 2f32.ln(), 3f32.ln(), 5.0, 4f32.ln()].repeat(n);
    let mask: Vec<u8> = [1, 1, 1, 0, 1].repeat(n);
    let mean: Vec<f32> = [0.5, -1.0].repeat(n);
    let log_std = [2f32.ln(), -1.0];
    let mut rng = Pcg64Mcg::seed_from_u64(7);
    let (mut choice, mut drive, mut logp, mut drive_logp) =
        (vec![0u32; n], vec![0.0f32; 2 * n], vec![0.0f32; n], vec![0.0f32; n]);
    kernel::sample(
        &dims,
        &logits,
        &mean,
        &log_std,
        &mask,
        &mut rng,
        &mut choice,
        &mut drive,
        &mut logp,
        &mut drive_logp,
    )
    .unwrap();

    // Tolerance: 5 binomial standard deviations, sqrt(p(1 − p)/n) ≤ 0.0011 → at most 0.0056.
    let want = [0.1, 0.2, 0.3, 0.0, 0.4];
    for (k, &p) in want.iter().enumerate() {
        let count = choice.iter().filter(|&&c| c as usize == k).count();
        let freq = count as f64 / n as f64;
        let tol = 5.0 * (p * (1.0 - p) / n as f64).sqrt();
        assert!((freq - p).abs() <= tol, "choice {k}: frequency {freq}, probability {p}, tolerance {tol}");
    }
    assert_eq!(choice.iter().filter(|&&c| c == 3).count(), 0, "masked choice drawn");

    // Drive: sample mean within 5 standard errors (std/√n), sample std within 1 % (its relative
    // standard error is 1/√(2n) = 0.16 %).
    for (j, (&mu, &ls)) in [0.5f64, -1.0].iter().zip(&log_std).enumerate() {
        let sd = (ls as f64).exp();
        let xs: Vec<f64> = drive.iter().skip(j).step_by(2).map(|&x| x as f64).collect();
        let m = xs.iter().sum::<f64>() / n as f64;
        let s = (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
        assert!((m - mu).abs() <= 5.0 * sd / (n as f64).sqrt(), "drive {j}: mean {m}, want {mu}");
        assert!((s / sd - 1.0).abs() <= 0.01, "drive {j}: std {s}, want {sd}");
    }

    // The log-probabilities the sampler returns are the ones log_prob computes for its actions.
    let mut again = vec![0.0f32; n];
    kernel::log_prob(&dims, &logits, &mean, &log_std, &mask, &choice, &drive, None, &mut again).unwrap();
    for (r, ((a, ad), b)) in logp.iter().zip(&drive_logp).zip(&again).enumerate() {
        assert!((a + ad - b).abs() <= 1e-4 * (1.0 + b.abs()), "row {r}: sample {a} + {ad}, log_prob {b}");
    }
    kernel::log_prob(&dims, &logits, &mean, &log_std, &mask, &choice, &drive, Some(&vec![0; n]), &mut again).unwrap();
    assert!(logp.iter().zip(&again).all(|(a, b)| (a - b).abs() <= 1e-5 * (1.0 + b.abs())));

    // Same seed, same draws.
    let mut rng = Pcg64Mcg::seed_from_u64(7);
    let (mut c2, mut d2, mut l2, mut ld2) = (vec![0u32; n], vec![0.0f32; 2 * n], vec![0.0f32; n], vec![0.0f32; n]);
    kernel::sample(&dims, &logits, &mean, &log_std, &mask, &mut rng, &mut c2, &mut d2, &mut l2, &mut ld2).unwrap();
    assert!(c2 == choice && d2 == drive && l2 == logp && ld2 == drive_logp);
}

#[test]
fn no_allowed_choice_falls_back_to_wait() {
    // Row 0 allows nothing: only "wait" (choice 2), probability 1, although its logit is the lowest.
    // Row 1 allows choice 0 only. Both have probability 1 → the categorical term is 0, and the drive
    // term at the mean with log_std 0 is −ln(2π)/2.
    let logits = [5.0f32, 4.0, -3.0, 1.0, 9.0, 2.0];
    let mask = [0u8, 0, 0, 1, 0, 0];
    let (mean, log_std) = ([0.25f32, -0.25], [0.0f32]);
    let mut rng = Pcg64Mcg::seed_from_u64(3);
    for _ in 0..100 {
        let (mut c, mut d, mut l, mut ld) = ([0u32; 2], [0.0f32; 2], [0.0f32; 2], [0.0f32; 2]);
        kernel::sample(&POLICY, &logits, &mean, &log_std, &mask, &mut rng, &mut c, &mut d, &mut l, &mut ld).unwrap();
        assert_eq!(c, [2, 0]);
        assert_eq!(l, [0.0; 2], "a choice of probability 1");
    }
    let (mut c, mut d, mut l) = ([0u32; 2], [0.0f32; 2], [0.0f32; 2]);
    kernel::deterministic(&POLICY, &logits, &mean, &log_std, &mask, &mut c, &mut d, &mut l).unwrap();
    assert_eq!(c, [2, 0]);
    for r in 0..2 {
        let u = drive::executed_mean(mean[r] as f64, 0.0);
        assert_eq!(d[r], u as f32);
        assert!((l[r] as f64 - drive::log_prob(u, mean[r] as f64, 0.0)).abs() < 1e-6, "{}", l[r]);
    }
    let mut out = [0.0f32; 2];
    kernel::log_prob(&POLICY, &logits, &mean, &log_std, &mask, &[2, 0], &mean, None, &mut out).unwrap();
    assert!(out.iter().all(|&lp| (lp - (-0.918_938_5)).abs() < 1e-6), "{out:?}");
    kernel::log_prob(&POLICY, &logits, &mean, &log_std, &mask, &[0, 1], &mean, None, &mut out).unwrap();
    assert_eq!(out, [f32::NEG_INFINITY; 2]);
}

#[test]
fn deterministic_takes_the_allowed_argmax_and_the_expected_drive() {
    // logits [1, 3, 2] with choice 1 masked → argmax over {0, 2} is 2; [4, 4, 0] all allowed → the
    // first of the tie, 0.
    let logits = [1.0f32, 3.0, 2.0, 4.0, 4.0, 0.0];
    let mask = [1u8, 0, 1, 1, 1, 1];
    let (mean, log_std) = ([0.75f32, -2.0], [0.5f32]);
    let (mut c, mut d, mut l) = ([9u32; 2], [0.0f32; 2], [0.0f32; 2]);
    kernel::deterministic(&POLICY, &logits, &mean, &log_std, &mask, &mut c, &mut d, &mut l).unwrap();
    assert_eq!(c, [2, 0]);
    // σ = e^0.5 is wide against the range: the expected executed command, pulled in from the
    // mean by the mass clipped at the far bound (0.75 → 0.33; −2 → −0.75).
    let expected = mean.map(|m| drive::executed_mean(m as f64, 0.5) as f32);
    assert_eq!(d, expected);
    assert!((d[0] - 0.332).abs() < 0.001 && (d[1] + 0.747).abs() < 0.001, "{d:?}");
    // row 0: log π(2) = 2 − ln(e + e²) = −ln(1 + e⁻¹) = −0.313_261_7, plus the drive's likelihood.
    let lp = -0.313_261_7 + drive::log_prob(d[0] as f64, 0.75, 0.5) as f32;
    assert!((l[0] - lp).abs() < 1e-6, "{} vs {lp}", l[0]);
    // A narrow σ: the mean itself, clipped to the range.
    kernel::deterministic(&POLICY, &logits, &mean, &[-8.0], &mask, &mut c, &mut d, &mut l).unwrap();
    assert!((d[0] - 0.75).abs() < 1e-6 && (d[1] + 1.0).abs() < 1e-6, "{d:?}");
}

#[test]
fn wrong_slice_lengths_are_errors() {
    let w = tiny_weights();
    let mut s = Scratch::new();
    let (mut logits, mut mean) = ([0.0f32; 6], [0.0f32; 2]);
    let obs = [0.0f32; 4];
    let len = |buffer, expected, got| Err(KernelError::Length { buffer, expected, got });
    assert_eq!(kernel::forward(&TINY, &w, &obs[..3], 2, &mut s, &mut logits, &mut mean), len("obs", 4, 3));
    // A weights message (the actor's tensors) or a whole learner flat; nothing else.
    let short = TINY.actor_len() - 1;
    assert_eq!(
        kernel::forward(&TINY, &w[..short], &obs, 2, &mut s, &mut logits, &mut mean),
        len("weights", TINY.actor_len(), short)
    );
    let whole = kernel::forward(&TINY, &w, &obs, 2, &mut s, &mut logits, &mut mean).map(|_| (logits, mean));
    let policy = kernel::forward(&TINY, &w[..TINY.actor_len()], &obs, 2, &mut s, &mut logits, &mut mean);
    assert_eq!(policy.map(|_| (logits, mean)), whole, "the critic's tensors are not read");
    assert_eq!(kernel::forward(&TINY, &w, &obs, 2, &mut s, &mut logits[..5], &mut mean), len("out_logits", 6, 5));
    assert_eq!(kernel::forward(&TINY, &w, &obs, 2, &mut s, &mut logits, &mut mean[..1]), len("out_mean", 2, 1));
    assert_eq!(reference::forward(&TINY, &w, &obs[..3], 2, &mut s, &mut logits, &mut mean), len("obs", 4, 3));

    let err = kernel::forward(&TINY, &w, &obs[..3], 2, &mut s, &mut logits, &mut mean).unwrap_err();
    assert_eq!(err.to_string(), "buffer `obs` has 3 elements, expected 4");

    let mut rng = Pcg64Mcg::seed_from_u64(0);
    let (mut c, mut d, mut l, mut ld) = ([0u32; 2], [0.0f32; 2], [0.0f32; 2], [0.0f32; 2]);
    let mask = [1u8; 6];
    assert_eq!(
        kernel::sample(&TINY, &logits, &mean, &[0.0], &mask[..5], &mut rng, &mut c, &mut d, &mut l, &mut ld),
        len("mask", 6, 5)
    );
    assert_eq!(
        kernel::sample(&TINY, &logits, &mean, &[], &mask, &mut rng, &mut c, &mut d, &mut l, &mut ld),
        len("log_std", 1, 0)
    );
    assert_eq!(
        kernel::sample(&TINY, &logits, &mean, &[0.0], &mask, &mut rng, &mut c, &mut d[..1], &mut l, &mut ld),
        len("out_drive", 2, 1)
    );
    assert_eq!(
        kernel::deterministic(&TINY, &logits[..4], &mean, &[0.0], &mask, &mut c, &mut d, &mut l),
        len("logits", 6, 4)
    );
    assert_eq!(
        kernel::log_prob(&TINY, &logits, &mean, &[0.0], &mask, &[0, 0], &d[..1], None, &mut l),
        len("drive", 2, 1)
    );
    assert_eq!(
        kernel::sample(&TINY, &logits, &mean, &[0.0], &mask, &mut rng, &mut c, &mut d, &mut l, &mut ld[..1]),
        len("out_drive_logp", 2, 1)
    );
    assert_eq!(
        kernel::log_prob(&TINY, &logits, &mean, &[0.0], &mask, &[0, 0], &d, Some(&[1]), &mut l),
        len("steered", 2, 1)
    );
    let none = ModelDims { choices: 0, ..TINY };
    assert_eq!(
        kernel::sample(&none, &[], &mean, &[0.0], &[], &mut rng, &mut c, &mut d, &mut l, &mut ld),
        Err(KernelError::NoChoices)
    );
}
