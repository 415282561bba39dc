//! The random baseline: a uniformly drawn allowed task choice and a uniform drive command.

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::Policy;
use crate::vec_env::{Buffers, VecEnv};

/// Uniform random actions (task choices respect the action mask).
pub struct RandomPolicy {
    rng: Pcg64Mcg,
}

impl RandomPolicy {
    /// Seeded, for reproducible evaluations and benchmarks.
    pub fn new(seed: u64) -> Self {
        Self { rng: Pcg64Mcg::seed_from_u64(seed ^ 0x00C0_FFEE) }
    }
}

impl Policy for RandomPolicy {
    fn name(&self) -> &'static str {
        "random"
    }

    fn act(&mut self, env: &VecEnv, out: &Buffers, choice: &mut [u32], drive: &mut [f32]) {
        let choices = env.dims().choices;
        for (a, c) in choice.iter_mut().enumerate() {
            let mask = &out.mask[a * choices..(a + 1) * choices];
            let allowed = mask.iter().filter(|&&m| m != 0).count();
            let mut pick = self.rng.random_range(0..allowed.max(1));
            *c = (choices - 1) as u32;
            for (k, &m) in mask.iter().enumerate() {
                if m != 0 {
                    if pick == 0 {
                        *c = k as u32;
                        break;
                    }
                    pick -= 1;
                }
            }
        }
        for d in drive.iter_mut() {
            *d = self.rng.random_range(-1.0..=1.0);
        }
    }
}
