//! A learned policy loaded from a training checkpoint, acting through the actor's inference kernel
//! (the same code the actor processes run), in deterministic mode: the most likely task choice
//! and the expected executed drive command (the mean of the clipped Gaussian,
//! `ipc_schema::drive::executed_mean`).

use std::path::Path;

use anyhow::{Result, bail};
use sitecrew_actor::kernel::{self, Scratch};
use sitecrew_actor::process::dims_for;
use sitecrew_env::policy::Policy;
use sitecrew_env::{Buffers, Scenario, VecEnv};
use sitecrew_ipc_schema::{ModelDims, Tensor};

/// The weights of a checkpoint and their shapes.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Network shapes.
    pub dims: ModelDims,
    /// Flat weights in `ModelDims::tensors` order.
    pub weights: Vec<f32>,
    /// Policy version (updates) it was saved at.
    pub version: u64,
}

impl Checkpoint {
    /// Reads a checkpoint written by the learner (`checkpoint-NNNNNN.safetensors` or
    /// `latest.safetensors`); refuses a truncated, corrupt or foreign file with an error naming
    /// the file and the offending key or tensor, and loads nothing of it then.
    pub fn load(path: &Path) -> Result<Self> {
        let ckpt = sitecrew_learner::checkpoint::read(path)?;
        Ok(Self { dims: ckpt.meta.dims, weights: ckpt.weights, version: ckpt.meta.policy_version })
    }

    /// Checks that the networks fit `scenario`'s observations and actions.
    pub fn check_fits(&self, scenario: &Scenario) -> Result<()> {
        let (want, _) = dims_for(scenario, 1, 1, self.dims.hidden)?;
        if want != self.dims {
            bail!(
                "the checkpoint's networks (obs {}, state {}, choices {}, drive {}) do not fit scenario `{}` \
                 (obs {}, state {}, choices {}, drive {})",
                self.dims.obs,
                self.dims.state,
                self.dims.choices,
                self.dims.drive,
                scenario.name,
                want.obs,
                want.state,
                want.choices,
                want.drive
            );
        }
        Ok(())
    }
}

/// Acts with a checkpoint's policy.
pub struct LearnedPolicy {
    ckpt: std::sync::Arc<Checkpoint>,
    scratch: Scratch,
    logits: Vec<f32>,
    mean: Vec<f32>,
    logp: Vec<f32>,
}

impl LearnedPolicy {
    /// A policy acting with `ckpt`.
    pub fn new(ckpt: std::sync::Arc<Checkpoint>) -> Self {
        Self { ckpt, scratch: Scratch::new(), logits: Vec::new(), mean: Vec::new(), logp: Vec::new() }
    }
}

impl Policy for LearnedPolicy {
    fn name(&self) -> &'static str {
        "learned"
    }

    fn act(&mut self, env: &VecEnv, out: &Buffers, choice: &mut [u32], drive: &mut [f32]) {
        let d = env.dims();
        let n = d.agents();
        let dims = &self.ckpt.dims;
        self.logits.resize(n * d.choices, 0.0);
        self.mean.resize(n * d.drive, 0.0);
        self.logp.resize(n, 0.0);
        let w = &self.ckpt.weights;
        let log_std = &w[dims.tensor(Tensor::LogStd).range()];
        // The dims were checked against the scenario when the checkpoint was loaded.
        kernel::forward(dims, w, &out.obs, n, &mut self.scratch, &mut self.logits, &mut self.mean)
            .and_then(|_| {
                kernel::deterministic(dims, &self.logits, &self.mean, log_std, &out.mask, choice, drive, &mut self.logp)
            })
            .expect("checkpoint dims were checked against the scenario");
    }
}
