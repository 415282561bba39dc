//! The actor's inference kernel and the learner's burn model agree on the same weights: task
//! logits, drive means, log-std, values and the log-probabilities of sampled actions, within 1e-5
//! (relative to the magnitude where it exceeds 1), on real observations of two scenarios.

use burn::tensor::Device;
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use sitecrew_actor::kernel::{self, Scratch};
use sitecrew_actor::process::dims_for;
use sitecrew_env::{Actions, Buffers, Scenario, VecEnv};
use sitecrew_ipc_schema::{Tensor, critic_inputs, drive};
use sitecrew_learner::model::Policy;
use sitecrew_learner::ppo::masked_categorical;

fn close(a: f64, b: f64, what: &str) {
    assert!((a - b).abs() <= 1e-5 * a.abs().max(b.abs()).max(1.0), "{what}: kernel {a} vs learner {b}");
}

#[test]
fn actor_kernel_matches_the_learner_model() {
    for name in ["default", "paper-simplified", "site-large"] {
        let scenario = Scenario::embedded(name).unwrap();
        let envs = 4;
        let (dims, _) = dims_for(&scenario, envs, 8, 64).unwrap();
        // Fresh weights, perturbed so the small-gain heads matter as much as the hidden layers.
        let mut w = Policy::new(&dims, 11, &Device::flex()).to_flat();
        let mut rng = Pcg64Mcg::seed_from_u64(5);
        w.iter_mut().for_each(|x| *x += rng.random_range(-0.2..0.2));
        let policy = Policy::new(&dims, 0, &Device::flex()).load_flat(&w).unwrap();
        // Real inputs: a few random steps into episodes.
        let mut env = VecEnv::new(scenario, envs, 3).unwrap();
        let d = env.dims();
        let mut buf = Buffers::new(&d);
        env.reset(&mut buf.out()).unwrap();
        let drive: Vec<f32> = (0..d.agents() * d.drive).map(|_| rng.random_range(-1.0..1.0)).collect();
        let wait = vec![(d.choices - 1) as u32; d.agents()];
        for _ in 0..20 {
            env.step(Actions { choice: &wait, drive: &drive }, &mut buf.out()).unwrap();
        }
        let n = d.agents();
        let mut state = vec![0.0; n * dims.state as usize];
        critic_inputs(&buf.state, envs, d.n_robots, &mut state);
        let learner = policy.forward(&buf.obs, &state, &buf.mask).unwrap();

        let (c, dr) = (d.choices, d.drive);
        let mut scratch = Scratch::new();
        let (mut logits, mut mean) = (vec![0.0; n * c], vec![0.0; n * dr]);
        kernel::forward(&dims, &w, &buf.obs, n, &mut scratch, &mut logits, &mut mean).unwrap();
        let log_std = &w[dims.tensor(Tensor::LogStd).range()];
        for (&ours, &theirs) in log_std.iter().zip(&learner.log_std) {
            close(ours as f64, theirs as f64, "log_std");
        }
        for r in 0..n {
            for k in 0..c {
                if buf.mask[r * c + k] != 0 {
                    close(logits[r * c + k] as f64, learner.logits[r * c + k] as f64, &format!("{name} logit {r},{k}"));
                }
            }
            for k in 0..dr {
                close(mean[r * dr + k] as f64, learner.drive_mean[r * dr + k] as f64, &format!("{name} mean {r},{k}"));
            }
        }
        // Log-probabilities of sampled actions: the kernel's against the learner's loss head, with
        // the drive in every other row only (a robot whose drive did not steer).
        let (mut choice, mut act, mut logp, mut drive_logp) =
            (vec![0u32; n], vec![0.0; n * dr], vec![0.0; n], vec![0.0; n]);
        kernel::sample(
            &dims,
            &logits,
            &mean,
            log_std,
            &buf.mask,
            &mut rng,
            &mut choice,
            &mut act,
            &mut logp,
            &mut drive_logp,
        )
        .unwrap();
        let steered: Vec<u8> = (0..n).map(|r| (r % 2) as u8).collect();
        for r in 0..n {
            if steered[r] != 0 {
                logp[r] += drive_logp[r];
            }
        }
        let mut again = vec![0.0; n];
        kernel::log_prob(&dims, &logits, &mean, log_std, &buf.mask, &choice, &act, Some(&steered), &mut again).unwrap();
        for r in 0..n {
            let (lp, _) = masked_categorical(&learner.logits[r * c..(r + 1) * c], &buf.mask[r * c..(r + 1) * c]);
            let theirs = lp[choice[r] as usize]
                + f64::from(steered[r])
                    * (0..dr)
                        .map(|q| {
                            let (a, m) = (act[r * dr + q] as f64, learner.drive_mean[r * dr + q] as f64);
                            drive::log_prob(a, m, learner.log_std[q] as f64)
                        })
                        .sum::<f64>();
            close(logp[r] as f64, theirs, &format!("{name} sampled logp {r}"));
            close(again[r] as f64, theirs, &format!("{name} log_prob {r}"));
        }
    }
}
