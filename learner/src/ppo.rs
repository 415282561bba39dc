//! MAPPO's PPO update, top to bottom in the order it runs (after CleanRL's single-file PPO).
//!
//! 1. [`PpoConfig`]: hyperparameters, defaults from the MAPPO reference implementation.
//! 2. [`Batch`]: one update's rollout samples, time-major (`row = t · envs + column`, a column being
//!    one robot of one environment).
//! 3. [`compute_gae`], [`ValueNorm`], the loss head [`ppo_head`] (run as [`policy_head`] beside the
//!    actor and [`value_head`] beside the critic, see [`actor_surrogate`] / [`critic_surrogate`]), the global-norm clip
//!    [`clip_grad_global_norm`].
//! 4. [`Ppo::update`]:
//!    * **policy lag**: samples more than `max_lag` policy versions old are dropped (counted, and the
//!      lag reported);
//!    * **values and GAE on the learner**: the *current* critic evaluates `state` and `next_state` of
//!      every row, [`compute_gae`] turns them into advantages and returns. The actor never runs the
//!      critic: its copy would be up to `max_lag` versions stale, the advantages of a lagged batch
//!      would then mix critics, and the actor would spend its time on a network it does not need for
//!      acting. The two batched no-grad critic passes cost the learner ~5 ms, 3% of an update. The
//!      value-clip reference ("old value") is this same pre-update critic output, in normalized units;
//!    * **value normalization** ([`ValueNorm`]): the critic predicts normalized returns; the running
//!      statistics are updated once per update with the batch's returns, before the epochs;
//!    * **advantage normalization** once over the whole (fresh) batch, as MAPPO does (not per
//!      minibatch as CleanRL does; at 2048-row minibatches the two hardly differ);
//!    * `epochs` × `minibatches` shuffled minibatch steps ([`minibatch_plan`]): clipped surrogate,
//!      clipped value loss (Huber or squared, the larger of clipped and unclipped), entropy bonus on
//!      the task choice; one Adam over both networks; one global-norm gradient clip. On the CPU
//!      the loss head runs on the host ([`LossHead::Host`], below); on a GPU every step runs on
//!      the device ([`LossHead::Tensor`], [`crate::ppo_device`]).
//!
//! Exact resume (weights, Adam moments and step counts per tensor, value-norm statistics, version,
//! seed) is [`crate::checkpoint`]'s, the update benchmark [`crate::bench`]'s: this file holds the
//! algorithm only.
//!
//! **One optimizer.** Actor and critic share no parameter and Adam is per-parameter, so one Adam over
//! both is exactly MAPPO's two Adams (same lr and eps), in one step instead of two. What couples the
//! networks is the gradient clip: here it is one global norm over every gradient
//! (MAPPO clips each network separately at 10); actor and critic norms are reported separately.
//!
//! **`value_coef` = 1**, MAPPO's value. With disjoint parameters and Adam the coefficient scales only
//! the critic's gradients, which Adam divides out again; it matters only through the shared clip. If
//! `grad_norm_critic` dominates `grad_norm`, lowering it (CleanRL's 0.5 comes from a shared trunk)
//! keeps the clip from shrinking the actor's steps.
//!
//! **Speed.** The networks run in burn (flex, autodiff); the loss head after the network outputs
//! runs on the host with a hand-written gradient (see [`ppo_head`]), which removes over a hundred
//! tiny tensor ops (forward and backward) per minibatch step. Each minibatch step runs the actor's
//! half (gather, forward, policy head, backward) on the calling thread and the critic's half on a
//! second one: the networks share no parameter and burn's autodiff keeps disjoint graphs apart, so
//! the gradients are bit for bit those of one graph over both. Only the global-norm clip and Adam
//! wait for both. The two pre-update critic passes run side by side too. In training the task and
//! drive heads run as one product and the first layers' biases are folded into their products
//! (inputs gathered with a ones column), which leaves the results bit for bit unchanged on flex.
//! For the benchmark's shapes (actor 48→64→64→(8+2), critic 96→64→64→1, batch 8192, 10 epochs × 4
//! minibatches) see docs/benchmarks.md; the CPU time of an update is ~150 ms, about 40% of it in
//! gemm, ~18% in copies (burn's flex zero-fills and then copies every product's output), ~10% in
//! the host head. `cargo run --release -p sitecrew-learner --example bench_update` prints the
//! figures as JSON.

use std::sync::mpsc;
use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};

use burn::tensor::{Device, Tensor, TensorData};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use sitecrew_ipc_schema::{ModelDims, drive};

use crate::LearnerError;
use crate::device::DeviceChoice;
use crate::model::{Actor, Critic, Policy, to_vec};

/// ln(2π).
pub(crate) const LN_2PI: f64 = 1.837_877_066_409_345_5;

// ------------------------------------------------------------------------------------------------
// 1. Configuration
// ------------------------------------------------------------------------------------------------

/// PPO hyperparameters. Defaults: the MAPPO reference implementation (marlbenchmark/on-policy),
/// except `epochs`/`minibatches` (MAPPO: 15 × 1; 10 on MPE spread), set to 10 × 4.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Adam learning rate (actor and critic), at the start of the run.
    pub lr: f64,
    /// Anneal the learning rate linearly from `lr` to 0 over the run's budget (time, updates or
    /// samples; [`Ppo::set_budget_left`]), as CleanRL's PPO does: late updates refine the policy
    /// instead of moving it as far as early ones.
    pub anneal_lr: bool,
    /// Adam epsilon.
    pub adam_eps: f32,
    /// PPO ratio clip ε.
    pub clip: f32,
    /// Value clip around the pre-update prediction, in normalized units (`None`: unclipped).
    pub value_clip: Option<f32>,
    /// Discount γ.
    pub gamma: f32,
    /// GAE λ.
    pub gae_lambda: f32,
    /// Entropy bonus coefficient, on the task choice (the drive Gaussian gets none).
    pub entropy_coef: f32,
    /// Value loss coefficient.
    pub value_coef: f32,
    /// Huber δ of the value loss (`None`: ½ e²).
    pub huber_delta: Option<f32>,
    /// Global gradient-norm clip (`None`: no clip).
    pub max_grad_norm: Option<f32>,
    /// Passes over the batch per update.
    pub epochs: usize,
    /// Minibatches per pass.
    pub minibatches: usize,
    /// Normalize the critic's targets with running statistics.
    pub value_norm: bool,
    /// Decay β of [`ValueNorm`].
    pub value_norm_beta: f64,
    /// Normalize advantages over the batch.
    pub norm_adv: bool,
    /// Samples whose policy version is more than this many updates old are dropped.
    pub max_lag: u64,
    /// Upper bound of the drive's `log_std`, enforced after every Adam step (`None`: unbounded).
    /// 0 by default (σ ≤ 1, the half-width of the drive's [−1, 1] range): with σ far beyond it a
    /// policy acts through how often its commands saturate, and the expected executed command
    /// that the deterministic policy drives drifts away from the policy that was trained.
    pub max_log_std: Option<f32>,
    /// The bound of the drive's `log_std` at the end of the run's budget (`None`: `max_log_std`
    /// throughout): it falls linearly from `max_log_std` with the share of the budget used, on
    /// the budget the learning rate anneals over ([`Ppo::set_budget_left`]). Early updates
    /// explore with the wide σ; late ones refine a policy whose deterministic command (the
    /// expected executed one) is close to what it was trained acting on. On `site-large` it
    /// led to more contacts, not fewer (docs/benchmarks.md).
    pub final_max_log_std: Option<f32>,
    /// Updates at the start (policy versions below it) in which only the critic learns: the
    /// actor's gradients are dropped before the clip and Adam. For an actor that starts from a
    /// clone ([`crate::imitate`]), whose critic knows the returns of the demonstrations but not
    /// those of the clone's own stochastic behaviour. 0: none.
    pub critic_warmup_updates: u64,
    /// Early stop on the approximate KL (Stable-Baselines3's `target_kl`): a minibatch step whose
    /// approx KL(old ‖ current), measured on its minibatch before it steps, exceeds 1.5 ×
    /// `target_kl` is not taken, and neither is any later one of the update. It bounds how far
    /// one update moves a sharp policy (a clone of the oracle, [`crate::imitate`]) whose σ makes
    /// the default step size a large one. `None` (the default, as in MAPPO): every step runs.
    pub target_kl: Option<f32>,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            lr: 5e-4,
            anneal_lr: true,
            adam_eps: 1e-5,
            clip: 0.2,
            value_clip: Some(0.2),
            gamma: 0.99,
            gae_lambda: 0.95,
            // MAPPO uses 0.01. Measured on `paper-simplified` (no masking, 2 actors, 2.5 min):
            // with 0.01 the entropy bonus keeps the task head choosing out of order now and then
            // (the drive head's std grows unchecked since the env clips), and the share of
            // episodes with the schedule fully followed wanders between 0.76 and 0.96; with 0.001
            // it stays at 0.89–0.99 from the first 30 s on. (It applies to the task choice only.)
            entropy_coef: 0.001,
            value_coef: 1.0,
            huber_delta: Some(10.0),
            max_grad_norm: Some(10.0),
            epochs: 10,
            minibatches: 4,
            value_norm: true,
            value_norm_beta: 0.99999,
            norm_adv: true,
            max_lag: 4,
            max_log_std: Some(0.0),
            final_max_log_std: None,
            critic_warmup_updates: 0,
            target_kl: None,
        }
    }
}

impl PpoConfig {
    /// Refuses values that make no sense, naming the key.
    pub fn validate(&self) -> Result<(), LearnerError> {
        let bad = |key, reason: &str| Err(LearnerError::Config { key, reason: reason.to_string() });
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr", "must be > 0");
        }
        if !(self.adam_eps.is_finite() && self.adam_eps > 0.0) {
            return bad("adam_eps", "must be > 0");
        }
        if !(self.clip.is_finite() && self.clip > 0.0) {
            return bad("clip", "must be > 0");
        }
        if self.value_clip.is_some_and(|c| !(c.is_finite() && c > 0.0)) {
            return bad("value_clip", "must be > 0");
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("gamma", "must be in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.gae_lambda) {
            return bad("gae_lambda", "must be in [0, 1]");
        }
        if !(self.entropy_coef.is_finite() && self.entropy_coef >= 0.0) {
            return bad("entropy_coef", "must be >= 0");
        }
        if !(self.value_coef.is_finite() && self.value_coef >= 0.0) {
            return bad("value_coef", "must be >= 0");
        }
        if self.huber_delta.is_some_and(|d| !(d.is_finite() && d > 0.0)) {
            return bad("huber_delta", "must be > 0");
        }
        if self.max_grad_norm.is_some_and(|g| !(g.is_finite() && g > 0.0)) {
            return bad("max_grad_norm", "must be > 0");
        }
        if self.epochs == 0 {
            return bad("epochs", "must be >= 1");
        }
        if self.minibatches == 0 {
            return bad("minibatches", "must be >= 1");
        }
        if self.max_log_std.is_some_and(|m| !m.is_finite()) {
            return bad("max_log_std", "must be a finite number");
        }
        match (self.max_log_std, self.final_max_log_std) {
            (_, Some(f)) if !f.is_finite() => return bad("final_max_log_std", "must be a finite number"),
            (None, Some(_)) => return bad("final_max_log_std", "needs max_log_std, the bound it starts from"),
            (Some(m), Some(f)) if f > m => return bad("final_max_log_std", "must be <= max_log_std"),
            _ => {}
        }
        if !(0.0..1.0).contains(&self.value_norm_beta) {
            return bad("value_norm_beta", "must be in [0, 1)");
        }
        if self.target_kl.is_some_and(|t| !(t.is_finite() && t > 0.0)) {
            return bad("target_kl", "must be > 0");
        }
        Ok(())
    }
}

// ------------------------------------------------------------------------------------------------
// 2. The batch
// ------------------------------------------------------------------------------------------------

/// One update's samples, time-major: row `t · envs + c` is step `t` of column `c` (one robot of
/// one environment). Every array is row-major, `n = steps · envs` rows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// T: steps per column.
    pub steps: usize,
    /// N: columns (environments × robots).
    pub envs: usize,
    /// Observations `[n × obs]` (role and agent id included).
    pub obs: Vec<f32>,
    /// Centralized state before the step `[n × state]`.
    pub state: Vec<f32>,
    /// Centralized state after the step, before any auto-reset `[n × state]` (the bootstrap state of
    /// a truncated episode and of the batch's last step; unused where `done`).
    pub next_state: Vec<f32>,
    /// Action masks `[n × choices]`, 1 = allowed.
    pub mask: Vec<u8>,
    /// Sampled task choice `[n]`.
    pub task: Vec<u32>,
    /// Sampled drive action, unsquashed (before the env's clip to [-1, 1]) `[n × drive]`.
    pub drive: Vec<f32>,
    /// Whether the drive moved the robot `[n]`: where it did not (serving, parked), the drive is
    /// no part of the action, and `logp` is the task choice's alone.
    pub steered: Vec<bool>,
    /// Joint log-probability of (task, drive where steered) under the behaviour policy `[n]`.
    pub logp: Vec<f32>,
    /// Reward `[n]`.
    pub reward: Vec<f32>,
    /// Terminated at this step (no bootstrap) `[n]`.
    pub done: Vec<bool>,
    /// Truncated at this step (time limit: bootstrap from `next_state`, then cut the trace) `[n]`.
    pub truncated: Vec<bool>,
    /// Policy version (learner update count) whose weights acted `[n]`.
    pub version: Vec<u64>,
}

impl Batch {
    /// Rows.
    pub fn len(&self) -> usize {
        self.steps * self.envs
    }

    /// Whether it holds no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks every length against `dims`, choices against the mask, and finiteness of rewards.
    pub fn validate(&self, dims: &ModelDims) -> Result<(), LearnerError> {
        let n = self.len();
        let (o, s, c, d) = (dims.obs as usize, dims.state as usize, dims.choices as usize, dims.drive as usize);
        let lens = [
            ("obs", self.obs.len(), n * o),
            ("state", self.state.len(), n * s),
            ("next_state", self.next_state.len(), n * s),
            ("mask", self.mask.len(), n * c),
            ("task", self.task.len(), n),
            ("drive", self.drive.len(), n * d),
            ("steered", self.steered.len(), n),
            ("logp", self.logp.len(), n),
            ("reward", self.reward.len(), n),
            ("done", self.done.len(), n),
            ("truncated", self.truncated.len(), n),
            ("version", self.version.len(), n),
        ];
        check_lengths(&lens)?;
        for row in 0..n {
            let k = self.task[row] as usize;
            if k >= c {
                return Err(LearnerError::BatchValue { row, reason: format!("task choice {k} >= choices {c}") });
            }
            if self.mask[row * c + k] == 0 {
                return Err(LearnerError::BatchValue { row, reason: format!("task choice {k} is masked") });
            }
            if !self.reward[row].is_finite() || !self.logp[row].is_finite() {
                return Err(LearnerError::BatchValue { row, reason: "reward or logp is not finite".into() });
            }
        }
        Ok(())
    }
}

/// The first `(field, got, expected)` whose length is off, as [`LearnerError::Shape`].
pub(crate) fn check_lengths(lens: &[(&'static str, usize, usize)]) -> Result<(), LearnerError> {
    match lens.iter().find(|(_, got, expected)| got != expected) {
        Some(&(field, got, expected)) => Err(LearnerError::Shape { field, expected, got }),
        None => Ok(()),
    }
}

// ------------------------------------------------------------------------------------------------
// GAE
// ------------------------------------------------------------------------------------------------

/// Generalized advantage estimation over time-major `[t_len × n]` arrays.
///
/// `values[i]` = V(s_t), `next_values[i]` = V(s_{t+1}) of the same column (the pre-reset next state).
/// `dones[i]`: terminated at step t — the bootstrap is 0 and the trace is cut. `truncated[i]`: the
/// episode was cut by a time limit — bootstrap from `next_values[i]`, but cut the trace (step t+1
/// belongs to a new episode). The last step of the batch bootstraps from `next_values`.
///
/// δ_t = r_t + γ (1 − done_t) V(s_{t+1}) − V(s_t);  A_t = δ_t + γλ (1 − done_t)(1 − trunc_t) A_{t+1};
/// returns R_t = A_t + V(s_t).
///
/// # Panics
/// If a slice is shorter than `t_len · n` ([`Ppo::update`] validates its batch first).
#[allow(clippy::too_many_arguments)]
pub fn compute_gae(
    rewards: &[f32],
    values: &[f32],
    next_values: &[f32],
    dones: &[bool],
    truncated: &[bool],
    gamma: f32,
    lambda: f32,
    t_len: usize,
    n: usize,
) -> (Vec<f32>, Vec<f32>) {
    let rows = t_len * n;
    debug_assert!(
        [rewards.len(), values.len(), next_values.len(), dones.len(), truncated.len()].iter().all(|&l| l == rows)
    );
    let mut adv = vec![0.0f32; rows];
    let mut last = vec![0.0f32; n];
    for t in (0..t_len).rev() {
        for (c, last_c) in last.iter_mut().enumerate() {
            let i = t * n + c;
            let bootstrap = if dones[i] { 0.0 } else { next_values[i] };
            let delta = rewards[i] + gamma * bootstrap - values[i];
            let carry = if dones[i] || truncated[i] { 0.0 } else { gamma * lambda * *last_c };
            *last_c = delta + carry;
            adv[i] = *last_c;
        }
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

// ------------------------------------------------------------------------------------------------
// Value normalization
// ------------------------------------------------------------------------------------------------

/// MAPPO's `ValueNorm`: exponentially weighted mean and mean square with decay β (0.99999) and a
/// debiasing term, so early estimates are not pulled toward 0; variance floored at 1e-2. The update
/// uses the batch mean and mean square, once per PPO update. Before the first update it is the
/// identity (MAPPO would scale by 0.1 then).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValueNorm {
    /// Decay β.
    pub beta: f64,
    /// Running mean (biased).
    pub running_mean: f64,
    /// Running mean of squares (biased).
    pub running_mean_sq: f64,
    /// Debiasing term 1 − β^k.
    pub debias: f64,
}

impl ValueNorm {
    /// A fresh one (identity until updated).
    pub fn new(beta: f64) -> Self {
        Self { beta, running_mean: 0.0, running_mean_sq: 0.0, debias: 0.0 }
    }

    /// Folds a batch of raw returns in.
    pub fn update(&mut self, xs: &[f32]) {
        if xs.is_empty() {
            return;
        }
        let n = xs.len() as f64;
        let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n;
        let mean_sq = xs.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>() / n;
        let b = self.beta;
        self.running_mean = b * self.running_mean + (1.0 - b) * mean;
        self.running_mean_sq = b * self.running_mean_sq + (1.0 - b) * mean_sq;
        self.debias = b * self.debias + (1.0 - b);
    }

    /// `(mean, std)` of the raw returns.
    pub fn mean_std(&self) -> (f64, f64) {
        if self.debias <= 0.0 {
            return (0.0, 1.0);
        }
        let d = self.debias.max(1e-5);
        let mean = self.running_mean / d;
        let var = (self.running_mean_sq / d - mean * mean).max(1e-2);
        (mean, var.sqrt())
    }

    /// raw → normalized.
    pub fn normalize(&self, x: f32) -> f32 {
        let (m, s) = self.mean_std();
        ((x as f64 - m) / s) as f32
    }

    /// normalized → raw.
    pub fn denormalize(&self, x: f32) -> f32 {
        let (m, s) = self.mean_std();
        (x as f64 * s + m) as f32
    }
}

// ------------------------------------------------------------------------------------------------
// The action distribution and the loss
// ------------------------------------------------------------------------------------------------
//
// The networks run in burn with autodiff; the loss *head* — everything after the logits, the drive
// mean, `log_std` and the value, which is ~60 elementwise tensor ops on `[m, ≤ 8]` tensors — runs
// here on the host, in f64, with its gradient written out by hand. Back in burn the gradient is
// injected with one surrogate per network, Σ heads ⊙ g_heads + Σ log_std ⊙ g_log_std for the actor
// and Σ value ⊙ g_value for the critic, whose backward through the networks is exactly ∂L/∂θ. On flex that cut
// the backward by ~15% and the update by ~7% next to building the head from tensor ops (each its
// own kernel, allocation and autodiff node), measured on the default build; the head itself costs
// ~0.2 ms per 2048-row minibatch. `tests::head_gradient_matches_burn_autodiff` checks it against
// the tensor-op formulation differentiated by burn.

/// Log-probabilities `[choices]` and entropy of a masked categorical (`mask[i] == 0`: forbidden,
/// probability exactly 0, log-probability −∞, no entropy). `logits` are the raw head outputs.
pub fn masked_categorical(logits: &[f32], mask: &[u8]) -> (Vec<f64>, f64) {
    let (mut logp, mut p) = (vec![0.0; logits.len()], vec![0.0; logits.len()]);
    let h = masked_categorical_into(logits, mask, &mut logp, &mut p);
    (logp, h)
}

/// [`masked_categorical`] into caller buffers: log-probabilities and probabilities; returns the
/// entropy.
pub(crate) fn masked_categorical_into(logits: &[f32], mask: &[u8], logp: &mut [f64], p: &mut [f64]) -> f64 {
    let mut max = f64::NEG_INFINITY;
    for (&z, &m) in logits.iter().zip(mask) {
        if m != 0 {
            max = max.max(z as f64);
        }
    }
    let mut sum = 0.0;
    for i in 0..logits.len() {
        p[i] = if mask[i] != 0 { (logits[i] as f64 - max).exp() } else { 0.0 };
        sum += p[i];
    }
    let (log_sum, inv_sum) = (sum.ln(), 1.0 / sum);
    let mut entropy = 0.0;
    for i in 0..logits.len() {
        if mask[i] != 0 {
            logp[i] = logits[i] as f64 - max - log_sum;
            p[i] *= inv_sum;
            entropy -= p[i] * logp[i];
        } else {
            logp[i] = f64::NEG_INFINITY;
        }
    }
    entropy
}

/// Entropy of the diagonal Gaussian: Σ_d log σ + ½ (1 + ln 2π).
pub fn gaussian_entropy(log_std: &[f32]) -> f64 {
    log_std.iter().map(|&l| l as f64 + 0.5 * (1.0 + LN_2PI)).sum()
}

/// The network outputs of one minibatch of `m` rows, on the host.
#[derive(Debug, Clone, Copy)]
pub struct HeadOutputs<'a> {
    /// Raw task logits `[m × choices]` (unmasked).
    pub logits: &'a [f32],
    /// Drive means `[m × drive]`.
    pub mean: &'a [f32],
    /// `log_std [drive]`.
    pub log_std: &'a [f32],
    /// Critic outputs `[m]`.
    pub value: &'a [f32],
}

/// What the loss compares the outputs with, `m` rows.
#[derive(Debug, Clone, Copy)]
pub struct HeadTargets<'a> {
    /// Action masks `[m × choices]`, 1 = allowed.
    pub mask: &'a [u8],
    /// Taken task choices `[m]`.
    pub task: &'a [u32],
    /// Taken drive actions `[m × drive]`.
    pub drive: &'a [f32],
    /// Whether the drive moved the robot `[m]`; where not, the drive is left out of log π.
    pub steered: &'a [bool],
    /// Behaviour log-probabilities `[m]`.
    pub old_logp: &'a [f32],
    /// (Normalized) advantages `[m]`.
    pub adv: &'a [f32],
    /// Value targets in the critic's space `[m]`.
    pub ret: &'a [f32],
    /// Pre-update critic outputs `[m]`.
    pub old_v: &'a [f32],
}

/// The loss and its parts (means over the minibatch).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LossParts {
    /// `policy_loss − entropy_coef · entropy_choice + value_coef · value_loss`.
    pub total: f64,
    /// −E[min(r A, clip(r, 1 ± ε) A)].
    pub policy_loss: f64,
    /// E[max(h(R − V), h(R − V_clipped))], h Huber or ½ e².
    pub value_loss: f64,
    /// E[H(categorical)] + H(Gaussian): the joint action distribution's entropy (reported).
    pub entropy: f64,
    /// E[H(categorical)]: what the entropy bonus rewards. The drive's Gaussian gets no bonus, as
    /// in CleanRL's continuous-action PPO: the env clips drive actions to [−1, 1], and a bonus
    /// on log σ is a constant push that Adam turns into a steady climb wherever the surrogate's
    /// own pull on σ is weak (on a generated site, the joint entropy rose from 2.9 to 8.1 in
    /// 15 minutes with it, to 6.5 without it).
    pub entropy_choice: f64,
    /// E[(r − 1) − log r].
    pub approx_kl: f64,
    /// E[|r − 1| > ε].
    pub clip_fraction: f64,
}

/// ∂L/∂(outputs), shaped like [`HeadOutputs`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HeadGrads {
    /// `[m × choices]` (0 on masked choices).
    pub logits: Vec<f32>,
    /// `[m × drive]`.
    pub mean: Vec<f32>,
    /// `[drive]`.
    pub log_std: Vec<f32>,
    /// `[m]`.
    pub value: Vec<f32>,
}

/// The PPO loss of one minibatch and its gradient with respect to the network outputs.
///
/// Per row j (m rows, means carry 1/m): log π = log p_k + s_j log N(a; μ, σ), s_j = 1 where the
/// drive moved the robot (`steered`) and 0 where the simulator ignored it; r = exp(log π − log π_old);
/// * surrogate: ∂/∂log π of −min(rA, clip(r)A) is −rA where the unclipped term is the minimum, else 0;
///   ∂log p_k/∂z_i = 1[i = k] − p_i; ∂log N/∂μ_d = u_d/σ_d, ∂log N/∂log σ_d = u_d² − 1 (u = (a − μ)/σ);
/// * entropy bonus −β H_cat on the task choice: ∂H_cat/∂z_i = −p_i (log p_i + H_cat) (none on
///   the drive, see [`LossParts::entropy_choice`]);
/// * value: the larger of h(R − v) and h(R − v_c), v_c = V₀ + clip(v − V₀, ±c); h′(e) = clip(e, ±δ)
///   (Huber) or e; ∂v_c/∂v = 1 inside the clip range, else 0.
///
/// The policy part depends on the actor's outputs only and the value part on the critic's only;
/// [`Ppo::update`] runs them as [`policy_head`] and [`value_head`], each beside its own network.
///
/// # Panics
/// If the slices disagree on `m`, or a task choice is ≥ choices ([`Ppo::update`] validates first).
pub fn ppo_head(cfg: &PpoConfig, out: HeadOutputs<'_>, tgt: HeadTargets<'_>) -> (LossParts, HeadGrads) {
    let m = tgt.old_logp.len();
    let (c, d) = (out.logits.len() / m.max(1), out.log_std.len());
    let w = c + d;
    // The actor's fused head layout: per row the logits, then the drive mean.
    let mut heads = vec![0.0f32; m * w];
    for j in 0..m {
        heads[j * w..j * w + c].copy_from_slice(&out.logits[j * c..(j + 1) * c]);
        heads[j * w + c..(j + 1) * w].copy_from_slice(&out.mean[j * d..(j + 1) * d]);
    }
    let (mut parts, g_heads, g_log_std) = policy_head(cfg, &heads, c, out.log_std, &tgt);
    let (value_loss, g_value) = value_head(cfg, out.value, tgt.ret, tgt.old_v);
    parts.value_loss = value_loss;
    parts.total = total_loss(cfg, &parts);
    let mut g = HeadGrads {
        logits: Vec::with_capacity(m * c),
        mean: Vec::with_capacity(m * d),
        log_std: g_log_std,
        value: g_value,
    };
    for row in g_heads.chunks_exact(w.max(1)) {
        g.logits.extend_from_slice(&row[..c]);
        g.mean.extend_from_slice(&row[c..]);
    }
    (parts, g)
}

/// `policy_loss − entropy_coef · entropy_choice + value_coef · value_loss`.
fn total_loss(cfg: &PpoConfig, parts: &LossParts) -> f64 {
    parts.policy_loss - cfg.entropy_coef as f64 * parts.entropy_choice + cfg.value_coef as f64 * parts.value_loss
}

/// The policy part of [`ppo_head`] (surrogate and entropy bonus) on the actor's fused head output
/// `heads [m × (choices + drive)]` (per row the raw logits, then the drive mean; `choices` = `c`).
/// Returns the parts (`value_loss` and `total` left 0), ∂L/∂heads in the same layout, and
/// ∂L/∂log_std. Reads `mask`, `task`, `drive`, `steered`, `old_logp` and `adv` of `tgt`.
///
/// # Panics
/// If the slices disagree on `m`, or a task choice is ≥ `c` ([`Ppo::update`] validates first).
pub fn policy_head(
    cfg: &PpoConfig,
    heads: &[f32],
    c: usize,
    log_std: &[f32],
    tgt: &HeadTargets<'_>,
) -> (LossParts, Vec<f32>, Vec<f32>) {
    let m = tgt.old_logp.len();
    let d = log_std.len();
    let w = c + d;
    let inv_m = 1.0 / m.max(1) as f64;
    let (clip, beta) = (cfg.clip as f64, cfg.entropy_coef as f64);
    let mut g_heads = vec![0.0f32; m * w];
    let mut lp = LossParts::default();
    let mut g_log_std = vec![0.0f64; d];
    let log_sigma: Vec<f64> = log_std.iter().map(|&l| l as f64).collect();
    // Per row and drive dimension: ∂ log p/∂μ and ∂ log p/∂ log σ.
    let mut d_drive = vec![(0.0f64, 0.0f64); d];
    let (mut logp_cat, mut p_cat) = (vec![0.0f64; c], vec![0.0f64; c]);
    for j in 0..m {
        let (row, g_row) = (&heads[j * w..(j + 1) * w], &mut g_heads[j * w..(j + 1) * w]);
        let (z, mu) = row.split_at(c);
        let (gz, g_mu) = g_row.split_at_mut(c);
        let mask = &tgt.mask[j * c..(j + 1) * c];
        let h_cat = masked_categorical_into(z, mask, &mut logp_cat, &mut p_cat);
        let k = tgt.task[j] as usize;
        let a = &tgt.drive[j * d..(j + 1) * d];
        let mut logp_drive = 0.0;
        for q in 0..d {
            d_drive[q] = if tgt.steered[j] {
                let (lp, d_mu, d_ls) = drive::log_prob_grad(a[q] as f64, mu[q] as f64, log_sigma[q]);
                logp_drive += lp;
                (d_mu, d_ls)
            } else {
                (0.0, 0.0)
            };
        }
        let logp = logp_cat[k] + logp_drive;
        let logratio = logp - tgt.old_logp[j] as f64;
        let ratio = logratio.exp();
        let adv = tgt.adv[j] as f64;
        let (s1, s2) = (ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv);
        lp.policy_loss -= s1.min(s2) * inv_m;
        lp.approx_kl += ((ratio - 1.0) - logratio) * inv_m;
        if (ratio - 1.0).abs() > clip {
            lp.clip_fraction += inv_m;
        }
        lp.entropy_choice += h_cat * inv_m;
        // ∂L/∂log π (the unclipped term is the minimum, or both are equal inside the clip range).
        let g_logp = if s1 <= s2 || (ratio - 1.0).abs() <= clip { -s1 * inv_m } else { 0.0 };
        for i in 0..c {
            if mask[i] == 0 {
                continue;
            }
            let p = p_cat[i];
            let onehot = if i == k { 1.0 } else { 0.0 };
            gz[i] = (g_logp * (onehot - p) + beta * inv_m * p * (logp_cat[i] + h_cat)) as f32;
        }
        for q in 0..d {
            let (d_mu, d_ls) = d_drive[q];
            g_mu[q] = (g_logp * d_mu) as f32;
            g_log_std[q] += g_logp * d_ls;
        }
    }
    lp.entropy = lp.entropy_choice + gaussian_entropy(log_std);
    let g_log_std = g_log_std.iter().map(|&x| x as f32).collect();
    (lp, g_heads, g_log_std)
}

/// The value part of [`ppo_head`] on the critic's outputs `value [m]` with targets `ret` and
/// pre-update outputs `old_v`: the value loss (mean) and ∂L/∂value (`value_coef` included).
///
/// # Panics
/// If the slices disagree on `m`.
pub fn value_head(cfg: &PpoConfig, value: &[f32], ret: &[f32], old_v: &[f32]) -> (f64, Vec<f32>) {
    let m = ret.len();
    let inv_m = 1.0 / m.max(1) as f64;
    let huber = |e: f64| -> (f64, f64) {
        match cfg.huber_delta {
            Some(delta) => {
                let delta = delta as f64;
                if e.abs() <= delta { (0.5 * e * e, e) } else { (delta * (e.abs() - 0.5 * delta), delta * e.signum()) }
            }
            None => (0.5 * e * e, e),
        }
    };
    let mut value_loss = 0.0;
    let mut g = vec![0.0f32; m];
    for j in 0..m {
        let (v, v0, r) = (value[j] as f64, old_v[j] as f64, ret[j] as f64);
        let (l1, d1) = huber(r - v);
        let (loss_v, dv) = match cfg.value_clip {
            Some(vc) => {
                let vc = vc as f64;
                let inside = (v - v0).abs() <= vc;
                let (l2, d2) = huber(r - (v0 + (v - v0).clamp(-vc, vc)));
                if l1 >= l2 { (l1, -d1) } else { (l2, if inside { -d2 } else { 0.0 }) }
            }
            None => (l1, -d1),
        };
        value_loss += loss_v * inv_m;
        g[j] = (cfg.value_coef as f64 * dv * inv_m) as f32;
    }
    (value_loss, g)
}

/// The actor's half of a minibatch step: forward on `obs_1 [m, obs + 1]` (observations with a
/// trailing column of ones, see [`Actor::heads_fused`]), [`policy_head`] on the host,
/// and the surrogate Σ heads ⊙ ∂L/∂heads + Σ log_std ⊙ ∂L/∂log_std (constants), whose backward
/// gives ∂L/∂θ. Returns it with the policy parts of the loss.
pub fn actor_surrogate(
    actor: &Actor,
    obs: Tensor<2>,
    tgt: &HeadTargets<'_>,
    cfg: &PpoConfig,
) -> Result<(Tensor<1>, LossParts), LearnerError> {
    let heads = actor.heads_fused(obs);
    let log_std = actor.log_std.val();
    let d = log_std.dims()[0];
    let c = heads.dims()[1] - d;
    let (hv, lv) = (to_vec(heads.clone())?, to_vec(log_std.clone())?);
    let (parts, g_heads, g_log_std) = policy_head(cfg, &hv, c, &lv, tgt);
    let dev = heads.device();
    let g_heads = Tensor::<2>::from_data(TensorData::new(g_heads, heads.shape()), &dev);
    let g_log_std = Tensor::<1>::from_data(TensorData::new(g_log_std, log_std.shape()), &dev);
    let surrogate = (heads * g_heads).sum() + (log_std * g_log_std).sum();
    Ok((surrogate, parts))
}

/// The critic's half of a minibatch step: forward on `state_1 [m, state + 1]` (states with a
/// trailing column of ones, see [`Critic::forward_ones`]), [`value_head`] on the
/// host, and the surrogate Σ value ⊙ ∂L/∂value. Returns it with the value loss.
pub fn critic_surrogate(
    critic: &Critic,
    state: Tensor<2>,
    ret: &[f32],
    old_v: &[f32],
    cfg: &PpoConfig,
) -> Result<(Tensor<1>, f64), LearnerError> {
    let value = critic.forward_ones(state);
    let vl = to_vec(value.clone())?;
    let (value_loss, g) = value_head(cfg, &vl, ret, old_v);
    let g_value = Tensor::<2>::from_data(TensorData::new(g, value.shape()), &value.device());
    Ok(((value * g_value).sum(), value_loss))
}

// ------------------------------------------------------------------------------------------------
// Global-norm gradient clipping
// ------------------------------------------------------------------------------------------------

/// Sums of squares of the gradients of the actor's and the critic's parameters, `[1]` each.
pub(crate) struct GradSquares<'a> {
    pub(crate) grads: &'a GradientsParams,
    pub(crate) path: Vec<String>,
    pub(crate) actor: Vec<Tensor<1>>,
    pub(crate) critic: Vec<Tensor<1>>,
}

impl ModuleVisitor for GradSquares<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let sq = g.square().sum();
            if self.path.first().is_some_and(|p| p == "critic") { self.critic.push(sq) } else { self.actor.push(sq) }
        }
    }
}

/// Multiplies every gradient by one factor.
struct GradScale<'a> {
    grads: &'a mut GradientsParams,
    scale: f32,
}

impl ModuleVisitor for GradScale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, g.mul_scalar(self.scale));
        }
    }
}

/// Drops the gradients of a module's parameters.
pub(crate) struct GradDrop<'a> {
    pub(crate) grads: &'a mut GradientsParams,
}

impl ModuleVisitor for GradDrop<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.grads.remove::<D>(param.id);
    }
}

/// Moves the gradients of a module's parameters from one [`GradientsParams`] into another.
pub(crate) struct GradMove<'a> {
    pub(crate) from: GradientsParams,
    pub(crate) to: &'a mut GradientsParams,
}

impl ModuleVisitor for GradMove<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.from.remove::<D>(param.id) {
            self.to.register(param.id, g);
        }
    }
}

/// Gradient L2 norms `(global, actor, critic)` over every parameter of `policy`.
pub fn grad_norms(policy: &Policy, grads: &GradientsParams) -> Result<(f32, f32, f32), LearnerError> {
    let mut v = GradSquares { grads, path: Vec::new(), actor: Vec::new(), critic: Vec::new() };
    policy.visit(&mut v);
    let sum = |parts: Vec<Tensor<1>>| -> Result<f32, LearnerError> {
        if parts.is_empty() {
            return Ok(0.0);
        }
        Ok(to_vec(Tensor::cat(parts, 0).sum())?.first().copied().unwrap_or(0.0))
    };
    let (a, c) = (sum(v.actor)?, sum(v.critic)?);
    Ok(((a + c).sqrt(), a.sqrt(), c.sqrt()))
}

/// Scales every gradient by `min(1, max_norm / (‖g‖ + 1e-6))`, ‖g‖ the norm over *all* of them
/// (torch's `clip_grad_norm_`; burn's `GradientClippingConfig::Norm` clips each tensor on its own).
/// Returns the norms `(global, actor, critic)` before clipping.
pub fn clip_grad_global_norm(
    policy: &Policy,
    grads: &mut GradientsParams,
    max_norm: f32,
) -> Result<(f32, f32, f32), LearnerError> {
    let norms = grad_norms(policy, grads)?;
    let scale = max_norm / (norms.0 + 1e-6);
    if scale < 1.0 {
        policy.visit(&mut GradScale { grads, scale });
    }
    Ok(norms)
}

// ------------------------------------------------------------------------------------------------
// 3. The update
// ------------------------------------------------------------------------------------------------

/// What one [`Ppo::update`] did (losses are means over its minibatch steps). A statistic that is
/// not finite (a diverged update) is written as `null` in JSON and reads back as NaN.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateStats {
    /// Clipped surrogate loss (negated objective).
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub policy_loss: f32,
    /// Value loss (normalized units).
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub value_loss: f32,
    /// Mean entropy of the joint action distribution.
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub entropy: f32,
    /// … of it, the task choice's alone (what the entropy bonus rewards); the rest is the
    /// drive's Gaussian, `Σ (log_std + ½(1 + ln 2π))`.
    #[serde(default, deserialize_with = "crate::metrics::nan_if_null")]
    pub entropy_choice: f32,
    /// The drive's state-independent log σ per dimension after the update.
    #[serde(default)]
    pub log_std: Vec<f32>,
    /// CleanRL's approx KL(old ‖ new).
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub approx_kl: f32,
    /// Fraction of samples whose ratio left [1 − ε, 1 + ε].
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub clip_fraction: f32,
    /// 1 − Var(R − V) / Var(R) of the pre-update critic on the batch (raw units).
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub explained_variance: f32,
    /// Mean global gradient norm before clipping.
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub grad_norm: f32,
    /// Mean actor gradient norm before clipping.
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub grad_norm_actor: f32,
    /// Mean critic gradient norm before clipping.
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub grad_norm_critic: f32,
    /// Fraction of minibatch steps whose gradient was clipped.
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub grad_clipped_fraction: f32,
    /// Minibatch steps taken.
    pub steps: usize,
    /// Whether `target_kl` stopped the update before its last planned step.
    #[serde(default)]
    pub kl_stopped: bool,
    /// Samples trained on.
    pub samples_used: usize,
    /// Samples dropped for lag > `max_lag`.
    pub samples_dropped: usize,
    /// Mean policy lag (versions) of the batch.
    pub lag_mean: f32,
    /// Largest policy lag in the batch.
    pub lag_max: u64,
    /// Mean raw return (GAE target) of the used samples.
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub return_mean: f32,
    /// Value-normalization mean and std after the update of the statistics.
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub value_norm_mean: f32,
    /// See `value_norm_mean`.
    #[serde(deserialize_with = "crate::metrics::nan_if_null")]
    pub value_norm_std: f32,
    /// Policy version after the update.
    pub version: u64,
    /// Adam's learning rate in this update.
    pub lr: f64,
    /// Wall time of the whole update.
    pub time_total_ms: f64,
    /// … spent before the first minibatch (validation, critic passes, GAE, normalizations).
    pub time_prepare_ms: f64,
    /// … gathering minibatches, the actor's forward and the policy head (the critic's half of
    /// each step runs beside it on another thread).
    pub time_forward_ms: f64,
    /// … in the actor's backward and waiting for the critic's half of the step.
    pub time_backward_ms: f64,
    /// … clipping gradients and stepping Adam.
    pub time_step_ms: f64,
}

/// The PPO learner: policy, optimizer, value normalization, version.
pub struct Ppo {
    /// The configuration.
    pub config: PpoConfig,
    pub(crate) dims: ModelDims,
    pub(crate) device: Device,
    pub(crate) policy: Policy,
    pub(crate) optim: ModuleOptimizer,
    pub(crate) value_norm: ValueNorm,
    pub(crate) version: u64,
    pub(crate) seed: u64,
    /// Share of the run's budget left, in [0, 1] (1 without a budget).
    pub(crate) budget_left: f64,
    /// Where the loss head runs: the host on the CPU, the device on a GPU.
    pub(crate) loss_head: LossHead,
}

/// Adam's β₁ (burn's default, set explicitly so a checkpoint can record it).
pub const ADAM_BETA_1: f32 = 0.9;
/// Adam's β₂.
pub const ADAM_BETA_2: f32 = 0.999;

/// How the minibatch shuffles are drawn: update `k` (the learner at version `k`) shuffles with a
/// fresh `Pcg64Mcg` seeded `seed ^ k · 0x9E37_79B9_7F4A_7C15`. The stream of every update is thus
/// fixed by `(seed, version)`, which is all a checkpoint has to carry to continue it exactly.
pub const RNG_SCHEME: &str = "pcg64mcg(seed ^ version * 0x9e3779b97f4a7c15) per update";

impl Ppo {
    /// A fresh learner on the CPU (`Device::flex().autodiff()`); `seed` fixes the initial weights
    /// and every minibatch shuffle.
    pub fn new(dims: ModelDims, config: PpoConfig, seed: u64) -> Result<Self, LearnerError> {
        Self::new_on(dims, config, seed, DeviceChoice::Cpu)
    }

    /// A fresh learner on `device` (an error naming what is missing if it cannot be opened); the
    /// same seed gives the same initial weights on every device.
    pub fn new_on(dims: ModelDims, config: PpoConfig, seed: u64, device: DeviceChoice) -> Result<Self, LearnerError> {
        config.validate()?;
        let loss_head = LossHead::for_device(device);
        let device = crate::device::open(device)?;
        let policy = Policy::new(&dims, seed, &device);
        let optim = Self::adam(&config);
        let value_norm = ValueNorm::new(config.value_norm_beta);
        Ok(Self { config, dims, device, policy, optim, value_norm, version: 0, seed, budget_left: 1.0, loss_head })
    }

    /// Chooses the loss head of the next updates (by default [`LossHead::for_device`]); both give
    /// the same update up to float rounding.
    pub fn set_loss_head(&mut self, head: LossHead) {
        self.loss_head = head;
    }

    /// The loss head the updates run on.
    pub fn loss_head(&self) -> LossHead {
        self.loss_head
    }

    pub(crate) fn adam(config: &PpoConfig) -> ModuleOptimizer {
        AdamConfig::new().with_beta_1(ADAM_BETA_1).with_beta_2(ADAM_BETA_2).with_epsilon(config.adam_eps).init()
    }

    /// Sets the share of the run's budget left (clamped to [0, 1]) that the next updates anneal
    /// by: the learning rate with `anneal_lr`, the drive's σ bound with `final_max_log_std`.
    pub fn set_budget_left(&mut self, left: f64) {
        self.budget_left = if left.is_finite() { left.clamp(0.0, 1.0) } else { 1.0 };
    }

    /// The learning rate of the next update.
    pub fn lr(&self) -> f64 {
        if self.config.anneal_lr { self.config.lr * self.budget_left } else { self.config.lr }
    }

    /// The bound of the drive's `log_std` after the next update (`None`: unbounded).
    pub fn log_std_bound(&self) -> Option<f32> {
        let max = self.config.max_log_std?;
        Some(match self.config.final_max_log_std {
            Some(end) => end + (max - end) * self.budget_left as f32,
            None => max,
        })
    }

    /// The policy (autodiff parameters; use [`Policy::forward`] or `policy().valid()` for inference).
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// The network dims.
    pub fn dims(&self) -> ModelDims {
        self.dims
    }

    /// Updates done so far (the version stamped on weights published after them).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Relabels the current weights as `version`: a learner restarted from a checkpoint publishes
    /// above every version its predecessor published, and a swapped-in checkpoint becomes the
    /// next version of the running sequence. (The minibatch RNG follows the version, so it is
    /// part of the exact state a checkpoint saves.)
    pub fn set_version(&mut self, version: u64) {
        self.version = version;
    }

    /// The seed of the initial weights and of every minibatch shuffle (see [`RNG_SCHEME`]).
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The value normalization statistics.
    pub fn value_norm(&self) -> &ValueNorm {
        &self.value_norm
    }

    /// The current weights message.
    pub fn weights(&self) -> Vec<f32> {
        self.policy.to_flat()
    }

    /// Critic outputs for `states [n × state]` and `next_states [n × state]`, without autodiff,
    /// the second on another thread.
    fn critic_values(&self, states: &[f32], next_states: &[f32]) -> Result<(Vec<f32>, Vec<f32>), LearnerError> {
        let s = self.dims.state as usize;
        let critic = self.policy.critic.valid();
        let run = |critic: &Critic, states: &[f32]| -> Result<Vec<f32>, LearnerError> {
            let n = states.len() / s.max(1);
            if n == 0 {
                return Ok(Vec::new());
            }
            let device = critic.l1.weight.device();
            let x = Tensor::<2>::from_data(TensorData::new(states.to_vec(), [n, s]), &device);
            to_vec(critic.forward(x))
        };
        let other = critic.clone();
        std::thread::scope(|scope| {
            let next = scope.spawn(move || run(&other, next_states));
            let values = run(&critic, states);
            let next = next.join().map_err(|_| LearnerError::Backend("the critic's value thread panicked".into()))?;
            Ok((values?, next?))
        })
    }

    /// One PPO update on `batch`: see the module documentation for the steps.
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateStats, LearnerError> {
        let t_start = Instant::now();
        let _ftz = FlushSubnormals::on();
        batch.validate(&self.dims)?;
        let cfg = self.config.clone();
        let lr = self.lr();
        let n = batch.len();
        let mut stats = UpdateStats { lr, ..UpdateStats::default() };

        // Policy lag: keep samples at most `max_lag` versions old.
        let mut lag_sum = 0u64;
        let mut fresh = Vec::with_capacity(n);
        for (row, &v) in batch.version.iter().enumerate() {
            if v > self.version {
                return Err(LearnerError::BatchValue {
                    row,
                    reason: format!("policy version {v} is newer than the learner's {}", self.version),
                });
            }
            let lag = self.version - v;
            lag_sum += lag;
            stats.lag_max = stats.lag_max.max(lag);
            if lag <= cfg.max_lag {
                fresh.push(row);
            }
        }
        stats.lag_mean = if n > 0 { lag_sum as f32 / n as f32 } else { 0.0 };
        stats.samples_used = fresh.len();
        stats.samples_dropped = n - fresh.len();

        // Values with the current critic, raw units; GAE over the whole batch (dropped rows too: they
        // still carry the reward chain of their column).
        let (critic_out, next_out) = self.critic_values(&batch.state, &batch.next_state)?;
        let raw = |x: f32| if cfg.value_norm { self.value_norm.denormalize(x) } else { x };
        let values: Vec<f32> = critic_out.iter().map(|&x| raw(x)).collect();
        let next_values: Vec<f32> = next_out.iter().map(|&x| raw(x)).collect();
        let (mut adv, ret) = compute_gae(
            &batch.reward,
            &values,
            &next_values,
            &batch.done,
            &batch.truncated,
            cfg.gamma,
            cfg.gae_lambda,
            batch.steps,
            batch.envs,
        );

        let fresh_ret: Vec<f32> = fresh.iter().map(|&i| ret[i]).collect();
        stats.explained_variance =
            explained_variance(&fresh.iter().map(|&i| values[i]).collect::<Vec<_>>(), &fresh_ret);
        stats.return_mean = mean(&fresh_ret);
        if cfg.value_norm {
            self.value_norm.update(&fresh_ret);
        }
        let (vm, vs) = self.value_norm.mean_std();
        (stats.value_norm_mean, stats.value_norm_std) = (vm as f32, vs as f32);
        // Targets in the critic's space; the clip reference is the critic's own pre-update output.
        let target: Vec<f32> =
            if cfg.value_norm { ret.iter().map(|&r| self.value_norm.normalize(r)).collect() } else { ret };

        if cfg.norm_adv && !fresh.is_empty() {
            let fa: Vec<f32> = fresh.iter().map(|&i| adv[i]).collect();
            let m = mean(&fa);
            let sd = (fa.iter().map(|&a| (a - m) * (a - m)).sum::<f32>() / fa.len() as f32).sqrt();
            adv.iter_mut().for_each(|a| *a = (*a - m) / (sd + 1e-8));
        }

        let old_v = if cfg.value_norm { critic_out } else { values };

        stats.time_prepare_ms = ms_since(t_start);

        // Epochs × minibatches, on the host head or all on the device (see [`LossHead`]).
        let mut rng = Pcg64Mcg::seed_from_u64(self.seed ^ self.version.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let plan = minibatch_plan(fresh, &mut rng, cfg.epochs, cfg.minibatches);
        let inputs = EpochInputs { batch, adv: &adv, target: &target, old_v: &old_v, lr };
        let sums = match self.loss_head {
            LossHead::Host => self.epochs_host(&inputs, &plan, &mut stats)?,
            LossHead::Tensor => self.epochs_tensor(&inputs, &plan, &mut stats)?,
        };
        stats.steps = sums.steps;

        let k = sums.steps.max(1) as f64;
        let [policy_loss, value_loss, entropy, approx_kl, clip_fraction, entropy_choice] = sums.parts;
        stats.policy_loss = (policy_loss / k) as f32;
        stats.value_loss = (value_loss / k) as f32;
        stats.entropy = (entropy / k) as f32;
        stats.approx_kl = (approx_kl / k) as f32;
        stats.clip_fraction = (clip_fraction / k) as f32;
        stats.entropy_choice = (entropy_choice / k) as f32;
        stats.log_std = to_vec(self.policy.actor.log_std.val())?;
        stats.grad_norm = (sums.grad_norms[0] / k) as f32;
        stats.grad_norm_actor = (sums.grad_norms[1] / k) as f32;
        stats.grad_norm_critic = (sums.grad_norms[2] / k) as f32;
        stats.grad_clipped_fraction = (sums.clipped / k) as f32;
        self.version += 1;
        stats.version = self.version;
        stats.time_total_ms = ms_since(t_start);
        Ok(stats)
    }
}

/// How a minibatch step computes the loss and its gradient.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LossHead {
    /// The networks in burn, the loss head on the host in f64 with its gradient written out by
    /// hand ([`policy_head`], [`value_head`]) and injected back; actor and critic on two threads.
    /// The fastest on the CPU (flex), where a tensor op costs a kernel call and an allocation.
    Host,
    /// Everything in burn tensor ops on the learner's device ([`crate::ppo_device`]): the batch
    /// goes up once per update, the loss and its gradient are burn's autodiff, the statistics come
    /// back once per update. The path for a GPU, where every host round trip is a synchronization.
    Tensor,
}

/// What the epochs of an update read besides the policy: the batch and the per-row arrays that
/// [`Ppo::update`] prepared (advantages, value targets and clip references in the critic's
/// space), and the learning rate.
pub(crate) struct EpochInputs<'a> {
    pub(crate) batch: &'a Batch,
    pub(crate) adv: &'a [f32],
    pub(crate) target: &'a [f32],
    pub(crate) old_v: &'a [f32],
    pub(crate) lr: f64,
}

impl LossHead {
    /// The faster head of a device: the host's on the CPU, the tensor one elsewhere.
    pub fn for_device(device: DeviceChoice) -> Self {
        match device {
            DeviceChoice::Cpu => Self::Host,
            DeviceChoice::Wgpu => Self::Tensor,
        }
    }
}

/// Sums over the minibatch steps of an update, in the order of [`UpdateStats`]' fields.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct EpochSums {
    /// policy loss, value loss, entropy, approx KL, clip fraction, choice entropy.
    pub(crate) parts: [f64; 6],
    /// Gradient norms before clipping: global, actor, critic.
    pub(crate) grad_norms: [f64; 3],
    /// Steps whose global norm was clipped.
    pub(crate) clipped: f64,
    /// Minibatch steps.
    pub(crate) steps: usize,
}

/// The rows of every minibatch step, in order: per epoch a shuffle of `order`, cut into
/// `minibatches` runs whose sizes differ by at most 1, each sorted (the loss is a mean over the
/// minibatch, so its row order is free, and sorted rows make the gathers run through memory in
/// order). The sort happens in place, so the next epoch shuffles the sorted runs; both loss heads
/// walk this one plan, which fixes the update by `(seed, version)` alone.
pub(crate) fn minibatch_plan(
    mut order: Vec<usize>,
    rng: &mut Pcg64Mcg,
    epochs: usize,
    minibatches: usize,
) -> Vec<Vec<usize>> {
    let mut plan = Vec::with_capacity(epochs * minibatches);
    for _epoch in 0..epochs {
        shuffle(&mut order, rng);
        let m_total = order.len();
        for k in 0..minibatches {
            let idx = &mut order[k * m_total / minibatches..(k + 1) * m_total / minibatches];
            if idx.is_empty() {
                continue;
            }
            idx.sort_unstable();
            plan.push(idx.to_vec());
        }
    }
    plan
}

impl Ppo {
    /// The epochs on the host head ([`LossHead::Host`]).
    fn epochs_host(
        &mut self,
        inputs: &EpochInputs<'_>,
        plan: &[Vec<usize>],
        stats: &mut UpdateStats,
    ) -> Result<EpochSums, LearnerError> {
        let cfg = self.config.clone();
        let (batch, adv, lr) = (inputs.batch, inputs.adv, inputs.lr);
        let (o, s, c, d) =
            (self.dims.obs as usize, self.dims.state as usize, self.dims.choices as usize, self.dims.drive as usize);
        let mut sums = EpochSums::default();
        // The critic's half of every minibatch step (gather, forward, value head, backward) runs on
        // a second thread beside the actor's half on this one: the two networks share no parameter
        // and burn's autodiff keeps disjoint graphs apart, so each half is exactly what one graph
        // over both would compute. The clip and Adam wait for both.
        let device = self.device.clone();
        let (state, device) = (&batch.state, &device);
        let (target, old_v) = (inputs.target, inputs.old_v);
        std::thread::scope(|scope| -> Result<(), LearnerError> {
            let (job_tx, job_rx) = mpsc::channel::<(Critic, Vec<usize>)>();
            let (res_tx, res_rx) = mpsc::channel::<Result<(GradientsParams, f64), LearnerError>>();
            let cfg_worker = &cfg;
            scope.spawn(move || {
                for (critic, idx) in job_rx {
                    let step = || -> Result<(GradientsParams, f64), LearnerError> {
                        let x = gather_tensor_ones(state, s, &idx, device);
                        let (ret_mb, old_v_mb) = (gather(target, 1, &idx), gather(old_v, 1, &idx));
                        let (surrogate, value_loss) = critic_surrogate(&critic, x, &ret_mb, &old_v_mb, cfg_worker)?;
                        Ok((GradientsParams::from_grads(surrogate.backward(), &critic), value_loss))
                    };
                    if res_tx.send(step()).is_err() {
                        break;
                    }
                }
            });
            let worker_gone = || LearnerError::Backend("the critic's worker thread stopped".into());
            for idx in plan {
                let idx = idx.as_slice();
                let t0 = Instant::now();
                job_tx.send((self.policy.critic.clone(), idx.to_vec())).map_err(|_| worker_gone())?;

                // Actor: forward, policy head on the host.
                let obs = gather_tensor_ones(&batch.obs, o, idx, device);
                let (mask, task) = (gather(&batch.mask, c, idx), gather(&batch.task, 1, idx));
                let (drive, old_logp) = (gather(&batch.drive, d, idx), gather(&batch.logp, 1, idx));
                let (steered, adv_mb) = (gather(&batch.steered, 1, idx), gather(adv, 1, idx));
                let tgt = HeadTargets {
                    mask: &mask,
                    task: &task,
                    drive: &drive,
                    steered: &steered,
                    old_logp: &old_logp,
                    adv: &adv_mb,
                    ret: &[],
                    old_v: &[],
                };
                let (surrogate, mut parts) = actor_surrogate(&self.policy.actor, obs, &tgt, &cfg)?;
                if self.kl_stops(parts.approx_kl) {
                    stats.kl_stopped = true;
                    break;
                }
                let t1 = Instant::now();

                // Actor backward; the critic's gradients join them.
                let mut grads = GradientsParams::from_grads(surrogate.backward(), &self.policy.actor);
                let (critic_grads, value_loss) = res_rx.recv().map_err(|_| worker_gone())??;
                self.policy.critic.visit(&mut GradMove { from: critic_grads, to: &mut grads });
                if self.critic_only() {
                    self.policy.actor.visit(&mut GradDrop { grads: &mut grads });
                }
                parts.value_loss = value_loss;
                parts.total = total_loss(&cfg, &parts);
                let t2 = Instant::now();

                // Global-norm clip, Adam.
                let norms = match cfg.max_grad_norm {
                    Some(max) => clip_grad_global_norm(&self.policy, &mut grads, max)?,
                    None => grad_norms(&self.policy, &grads)?,
                };
                if cfg.max_grad_norm.is_some_and(|max| norms.0 > max) {
                    sums.clipped += 1.0;
                }
                self.policy = self.optim.step(lr, self.policy.clone(), grads);
                self.bound_log_std();

                stats.time_forward_ms += (t1 - t0).as_secs_f64() * 1e3;
                stats.time_backward_ms += (t2 - t1).as_secs_f64() * 1e3;
                stats.time_step_ms += ms_since(t2);
                let part_values = [
                    parts.policy_loss,
                    parts.value_loss,
                    parts.entropy,
                    parts.approx_kl,
                    parts.clip_fraction,
                    parts.entropy_choice,
                ];
                for (acc, x) in sums.parts.iter_mut().zip(part_values) {
                    *acc += x;
                }
                for (acc, x) in sums.grad_norms.iter_mut().zip([norms.0, norms.1, norms.2]) {
                    *acc += x as f64;
                }
                sums.steps += 1;
            }
            Ok(())
        })?;
        Ok(sums)
    }

    /// Whether a minibatch step whose approx KL before it is `approx_kl` must not be taken, nor
    /// any after it (`target_kl`; never while the critic learns alone).
    pub(crate) fn kl_stops(&self, approx_kl: f64) -> bool {
        !self.critic_only() && self.config.target_kl.is_some_and(|t| approx_kl > 1.5 * t as f64)
    }

    /// Whether this update trains the critic alone (`critic_warmup_updates`).
    pub(crate) fn critic_only(&self) -> bool {
        self.version < self.config.critic_warmup_updates
    }

    /// Clamps the drive's `log_std` to [`Ppo::log_std_bound`] after an optimizer step (gradient
    /// tracking kept as it was).
    pub(crate) fn bound_log_std(&mut self) {
        if let Some(max) = self.log_std_bound() {
            self.clamp_log_std(f32::NEG_INFINITY, max);
        }
    }

    /// Clamps the drive's `log_std` to `[min, max]` (gradient tracking kept as it was).
    pub(crate) fn clamp_log_std(&mut self, min: f32, max: f32) {
        self.policy.actor.log_std = self.policy.actor.log_std.clone().map(|t| {
            let grad = t.is_require_grad();
            let bounded = t.clamp(min, max).detach();
            if grad { bounded.require_grad() } else { bounded }
        });
    }
}

/// Flushes subnormal floats to zero on this thread (and the threads it starts) while it lives;
/// restores the previous mode when dropped.
///
/// Adam's moments of parameters whose gradients fade (units that no longer fire, a log σ at
/// rest) decay geometrically into the subnormal range: after 15 minutes of training one in seven
/// of them was subnormal, and arithmetic on subnormals takes microcode assists, which made every
/// update slower the longer a run went. With FTZ/DAZ (x86's MXCSR bits 15 and 6) such values are
/// zero instead; no value a network or the loss needs is within 10⁻³⁸ of zero.
pub struct FlushSubnormals {
    #[cfg(target_arch = "x86_64")]
    previous: u32,
}

impl FlushSubnormals {
    /// FTZ/DAZ on (a no-op on architectures other than x86-64).
    pub fn on() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            let previous = mxcsr();
            set_mxcsr(previous | MXCSR_FTZ | MXCSR_DAZ);
            Self { previous }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Self {}
    }
}

impl Drop for FlushSubnormals {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        set_mxcsr(self.previous);
    }
}

#[cfg(target_arch = "x86_64")]
const MXCSR_FTZ: u32 = 1 << 15;
#[cfg(target_arch = "x86_64")]
const MXCSR_DAZ: u32 = 1 << 6;

#[cfg(target_arch = "x86_64")]
fn mxcsr() -> u32 {
    let mut csr = 0u32;
    // SAFETY: `stmxcsr` stores the 32-bit MXCSR register to a valid, writable u32.
    unsafe { std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags)) };
    csr
}

#[cfg(target_arch = "x86_64")]
fn set_mxcsr(csr: u32) {
    // SAFETY: `ldmxcsr` loads MXCSR from a valid u32; only rounding/flush/exception-mask bits of
    // a value read by `mxcsr` (plus FTZ/DAZ) are ever set, so no reserved bit faults.
    unsafe { std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags, readonly)) };
}

/// Rows `idx` of a row-major `[_, w]` array, in order.
pub(crate) fn gather<T: Copy>(src: &[T], w: usize, idx: &[usize]) -> Vec<T> {
    let mut out = Vec::with_capacity(idx.len() * w);
    for &i in idx {
        out.extend_from_slice(&src[i * w..(i + 1) * w]);
    }
    out
}

/// Rows `idx` of a row-major `[_, w]` array, each followed by a 1, as a `[idx.len(), w + 1]`
/// tensor (the input of [`crate::model::linear_ones`]).
pub(crate) fn gather_tensor_ones(src: &[f32], w: usize, idx: &[usize], device: &Device) -> Tensor<2> {
    let mut out = Vec::with_capacity(idx.len() * (w + 1));
    for &i in idx {
        out.extend_from_slice(&src[i * w..(i + 1) * w]);
        out.push(1.0);
    }
    Tensor::<2>::from_data(TensorData::new(out, [idx.len(), w + 1]), device)
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

pub(crate) fn shuffle(xs: &mut [usize], rng: &mut Pcg64Mcg) {
    for i in (1..xs.len()).rev() {
        let j = rng.random_range(0..=i);
        xs.swap(i, j);
    }
}

fn mean(xs: &[f32]) -> f32 {
    if xs.is_empty() { 0.0 } else { (xs.iter().map(|&x| x as f64).sum::<f64>() / xs.len() as f64) as f32 }
}

/// 1 − Var(y − ŷ) / Var(y); NaN-free: 0 when Var(y) is 0.
pub fn explained_variance(pred: &[f32], target: &[f32]) -> f32 {
    let var = |xs: &mut dyn Iterator<Item = f64>, n: f64| -> f64 {
        let v: Vec<f64> = xs.collect();
        let m = v.iter().sum::<f64>() / n;
        v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n
    };
    let n = target.len() as f64;
    if target.is_empty() {
        return 0.0;
    }
    let vy = var(&mut target.iter().map(|&x| x as f64), n);
    if vy <= 0.0 {
        return 0.0;
    }
    let vr = var(&mut target.iter().zip(pred).map(|(&y, &p)| (y - p) as f64), n);
    (1.0 - vr / vy) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::synthetic_batch;

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn a_critic_warmup_leaves_the_actor_as_it_was() {
        let dims = ModelDims { obs: 10, state: 14, hidden: 16, choices: 4, drive: 2 };
        for head in [LossHead::Host, LossHead::Tensor] {
            let cfg = PpoConfig { epochs: 2, minibatches: 2, critic_warmup_updates: 1, ..PpoConfig::default() };
            let mut ppo = Ppo::new(dims, cfg, 11).unwrap();
            ppo.set_loss_head(head);
            let split = dims.actor_len();
            let w0 = ppo.weights();
            ppo.update(&synthetic_batch(&dims, 8, 16, 1)).unwrap();
            let w1 = ppo.weights();
            assert_eq!(w0[..split], w1[..split], "{head:?}: the actor moved during the warm-up");
            assert_ne!(w0[split..], w1[split..], "{head:?}: the critic did not learn");
            ppo.update(&synthetic_batch(&dims, 8, 16, 2)).unwrap();
            assert_ne!(w1[..split], ppo.weights()[..split], "{head:?}: the actor did not learn after it");
        }
    }

    #[test]
    fn target_kl_stops_an_update_once_the_policy_has_moved_far_enough() {
        let dims = ModelDims { obs: 4, state: 5, hidden: 8, choices: 3, drive: 2 };
        // An on-policy batch: the first step's KL is 0; with a large learning rate the steps after
        // it see the policy moved.
        let mut b = synthetic_batch(&dims, 4, 16, 9);
        let fresh = Ppo::new(dims, PpoConfig::default(), 3).unwrap();
        let out = fresh.policy().forward(&b.obs, &b.state, &b.mask).unwrap();
        b.logp = (0..b.len()).map(|i| cpu_log_prob(&out, &b, i, 3, 2)).collect();
        let run = |target_kl: Option<f32>, critic_warmup_updates: u64, head: LossHead| {
            let cfg = PpoConfig {
                lr: 1e-2,
                target_kl,
                critic_warmup_updates,
                epochs: 4,
                minibatches: 2,
                anneal_lr: false,
                ..PpoConfig::default()
            };
            let mut ppo = Ppo::new(dims, cfg, 3).unwrap();
            ppo.set_loss_head(head);
            ppo.update(&b).unwrap()
        };
        for head in [LossHead::Host, LossHead::Tensor] {
            let st = run(None, 0, head);
            assert_eq!((st.steps, st.kl_stopped), (8, false), "{head:?}");
            let st = run(Some(1e-5), 0, head);
            assert!(st.kl_stopped && (1..8).contains(&st.steps), "{head:?}: {} steps", st.steps);
            assert!(st.approx_kl < 1.5e-5, "{head:?}: the steps taken were the ones below the bound: {st:?}");
            // The actor does not move while the critic learns alone: nothing to stop.
            let st = run(Some(1e-5), 1, head);
            assert_eq!((st.steps, st.kl_stopped), (8, false), "{head:?}");
        }
        assert!(PpoConfig { target_kl: Some(0.0), ..PpoConfig::default() }.validate().is_err());
    }

    #[test]
    fn gae_three_steps_with_a_done_and_a_truncation() {
        // Two columns, three steps, time-major (i = t·2 + c), γ = 0.9, λ = 0.8.
        // Column 0 terminates at t = 1; column 1 is truncated at t = 1.
        let rewards = [1.0, 0.0, 2.0, 1.0, 3.0, 0.0];
        let values = [0.5, 1.0, 1.0, 2.0, 1.5, 3.0];
        let next_values = [1.0, 2.0, 9.0, 5.0, 2.0, 4.0];
        let dones = [false, false, true, false, false, false];
        let truncated = [false, false, false, true, false, false];
        let (adv, ret) = compute_gae(&rewards, &values, &next_values, &dones, &truncated, 0.9, 0.8, 3, 2);
        // Column 0: t2: δ = 3 + 0.9·2 − 1.5 = 3.3; t1 (done): δ = 2 − 1 = 1, no carry;
        //           t0: δ = 1 + 0.9·1 − 0.5 = 1.4, A = 1.4 + 0.72·1 = 2.12.
        // Column 1: t2: δ = 0.9·4 − 3 = 0.6; t1 (truncated): δ = 1 + 0.9·5 − 2 = 3.5, no carry;
        //           t0: δ = 0.9·2 − 1 = 0.8, A = 0.8 + 0.72·3.5 = 3.32.
        let want_adv = [2.12, 3.32, 1.0, 3.5, 3.3, 0.6];
        let want_ret = [2.62, 4.32, 2.0, 5.5, 4.8, 3.6];
        for i in 0..6 {
            assert!(close(adv[i], want_adv[i], 1e-5), "adv[{i}] = {} != {}", adv[i], want_adv[i]);
            assert!(close(ret[i], want_ret[i], 1e-5), "ret[{i}] = {} != {}", ret[i], want_ret[i]);
        }
    }

    #[test]
    fn masked_categorical_and_drive_log_prob_and_entropy() {
        // logits [0, ln 3, 5] with choice 2 masked → p = [1/4, 3/4, 0].
        let (logp, h) = masked_categorical(&[0.0, 3f32.ln(), 5.0], &[1, 1, 0]);
        assert!(close64(logp[0], 0.25f64.ln(), 1e-7) && close64(logp[1], 0.75f64.ln(), 1e-7));
        assert_eq!(logp[2], f64::NEG_INFINITY);
        // −(¼ ln ¼ + ¾ ln ¾) = 0.562335; the masked choice adds nothing.
        assert!(close64(h, 0.562_335_144, 1e-8), "{h}");
        // Unmasked, the 5 dominates: entropy drops, choice 1 gets less.
        let (logp_all, h_all) = masked_categorical(&[0.0, 3f32.ln(), 5.0], &[1, 1, 1]);
        assert!(logp_all[1] < logp[1] && h_all < h);
        // Drive: μ = 0, σ = 2, a = 0.5 (inside the range) → z = 0.25: −0.03125 − ln 2 − ½ ln 2π.
        let lp_drive = drive::log_prob(0.5, 0.0, 2f64.ln());
        assert!(close64(lp_drive, -1.643_335_6, 1e-6), "{lp_drive}");
        // ln 2 + ½ (1 + ln 2π) = 2.112086 (the reported entropy is the unclipped Gaussian's).
        assert!(close64(gaussian_entropy(&[2f32.ln()]), 2.112_085_7, 1e-6));
        // Joint log-prob of choice 1 and that drive: ln 0.75 − 1.643336 = −1.931018.
        assert!(close64(logp[1] + lp_drive, -1.931_017_6, 1e-6));
    }

    fn close64(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    /// The tensor-op formulation of the loss, for burn's autodiff to differentiate.
    fn reference_loss(cfg: &PpoConfig, t: [Tensor<2>; 11], log_std: Tensor<1>) -> Tensor<1> {
        use burn::tensor::activation::log_softmax;
        let [logits, mask_add, onehot, mean, drive, steered, value, old_logp, adv, ret, old_v] = t;
        let lp = log_softmax(logits + mask_add, 1);
        let logp_task = (lp.clone() * onehot).sum_dim(1);
        let ent_cat = (lp.clone().exp() * lp).sum_dim(1).neg();
        // The clipped-action likelihood: the density inside ±1, ln Φ((±μ − 1)/σ) at a bound.
        let ls = log_std.clone().unsqueeze::<2>();
        let inv_sigma = ls.clone().neg().exp();
        let upper = drive.clone().greater_equal_elem(1.0);
        let lower = drive.clone().lower_equal_elem(-1.0);
        let z = (drive - mean.clone()) * inv_sigma.clone();
        let density = z.square().mul_scalar(-0.5) - ls.clone().expand(mean.shape()).add_scalar(0.5 * LN_2PI);
        let log_ndtr =
            |w: Tensor<2>| (w.mul_scalar(std::f64::consts::FRAC_1_SQRT_2).erf().add_scalar(1.0).mul_scalar(0.5)).log();
        let above = log_ndtr((mean.clone().sub_scalar(1.0)) * inv_sigma.clone());
        let below = log_ndtr((mean.neg().sub_scalar(1.0)) * inv_sigma);
        let logp_drive = density.mask_where(upper, above).mask_where(lower, below).sum_dim(1) * steered;
        let ratio = (logp_task + logp_drive - old_logp).exp();
        let s1 = ratio.clone() * adv.clone();
        let s2 = ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip) * adv;
        let pg = s1.min_pair(s2).mean().neg();
        let delta = cfg.huber_delta.unwrap_or(1.0);
        let h = |e: Tensor<2>| {
            let a = e.abs();
            let q = a.clone().clamp_max(delta);
            q.clone().square().mul_scalar(0.5) + (a - q).mul_scalar(delta)
        };
        let vc = cfg.value_clip.unwrap_or(1.0);
        let clipped = old_v.clone() + (value.clone() - old_v).clamp(-vc, vc);
        let vl = h(ret.clone() - value).max_pair(h(ret - clipped)).mean();
        pg - ent_cat.mean().mul_scalar(cfg.entropy_coef) + vl.mul_scalar(cfg.value_coef)
    }

    #[test]
    fn head_gradient_matches_burn_autodiff() {
        // Ratios far from 1 (both clip branches), values inside and outside the value clip, errors
        // inside and beyond the Huber δ, a masked choice per row.
        let cfg = PpoConfig { huber_delta: Some(0.7), entropy_coef: 0.05, value_coef: 0.8, ..PpoConfig::default() };
        let (m, c, d) = (6usize, 3usize, 2usize);
        let mut rng = Pcg64Mcg::seed_from_u64(4);
        let mut r = |lo: f32, hi: f32, n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(lo..hi)).collect() };
        let logits = r(-2.0, 2.0, m * c);
        let mean = r(-1.0, 1.0, m * d);
        let drive = r(-1.5, 1.5, m * d);
        let log_std = vec![-0.3f32, 0.2];
        let value = r(-2.0, 2.0, m);
        let old_v = r(-2.0, 2.0, m);
        let ret = r(-2.0, 2.0, m);
        let adv = r(-1.0, 1.0, m);
        let old_logp = r(-4.0, -1.0, m);
        let mask: Vec<u8> = (0..m * c).map(|i| u8::from(i % c != (i / c) % c || i / c == 0)).collect();
        let task: Vec<u32> = (0..m).map(|j| (0..c).find(|&k| mask[j * c + k] != 0).unwrap_or(0) as u32).collect();
        // Rows 1 and 4 did not steer: their drive is no part of log π.
        let steered: Vec<bool> = (0..m).map(|j| j % 3 != 1).collect();
        let out = HeadOutputs { logits: &logits, mean: &mean, log_std: &log_std, value: &value };
        let tgt = HeadTargets {
            mask: &mask,
            task: &task,
            drive: &drive,
            steered: &steered,
            old_logp: &old_logp,
            adv: &adv,
            ret: &ret,
            old_v: &old_v,
        };
        let (parts, g) = ppo_head(&cfg, out, tgt);
        assert!(parts.clip_fraction > 0.0 && parts.clip_fraction < 1.0, "{parts:?}");

        let dev = Device::flex().autodiff();
        let leaf =
            |v: &Vec<f32>, w: usize| Tensor::<2>::from_data(TensorData::new(v.clone(), [m, w]), &dev).require_grad();
        let cst = |v: Vec<f32>, w: usize| Tensor::<2>::from_data(TensorData::new(v, [m, w]), &dev);
        let (tl, tm, tv) = (leaf(&logits, c), leaf(&mean, d), leaf(&value, 1));
        let tls = Tensor::<1>::from_data(TensorData::new(log_std.clone(), [d]), &dev).require_grad();
        let mut onehot = vec![0.0; m * c];
        (0..m).for_each(|j| onehot[j * c + task[j] as usize] = 1.0);
        let loss = reference_loss(
            &cfg,
            [
                tl.clone(),
                cst(crate::model::mask_to_additive(&mask), c),
                cst(onehot, c),
                tm.clone(),
                cst(drive.clone(), d),
                cst(steered.iter().map(|&s| f32::from(u8::from(s))).collect(), 1),
                tv.clone(),
                cst(old_logp.clone(), 1),
                cst(adv.clone(), 1),
                cst(ret.clone(), 1),
                cst(old_v.clone(), 1),
            ],
            tls.clone(),
        );
        let total = to_vec(loss.clone()).unwrap()[0];
        assert!(close(total, parts.total as f32, 1e-4), "{total} vs {}", parts.total);
        let grads = loss.backward();
        let check = |name: &str, burn: Vec<f32>, host: &[f32]| {
            for (i, (b, h)) in burn.iter().zip(host).enumerate() {
                assert!(close(*b, *h, 1e-5), "{name}[{i}]: burn {b} vs host {h}");
            }
        };
        check("logits", to_vec(tl.grad(&grads).unwrap()).unwrap(), &g.logits);
        check("mean", to_vec(tm.grad(&grads).unwrap()).unwrap(), &g.mean);
        check("value", to_vec(tv.grad(&grads).unwrap()).unwrap(), &g.value);
        check("log_std", to_vec(tls.grad(&grads).unwrap()).unwrap(), &g.log_std);
    }

    /// Registers gradient `k` everywhere (1 on the actor, 2 on the critic).
    struct FillGrads<'a> {
        grads: &'a mut GradientsParams,
        path: Vec<String>,
    }

    impl ModuleVisitor for FillGrads<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let k = if self.path[0] == "critic" { 2.0 } else { 1.0 };
            self.grads.register(param.id, param.val().ones_like().mul_scalar(k));
        }
    }

    fn grad_values(policy: &Policy, grads: &GradientsParams) -> (Vec<f32>, Vec<f32>) {
        let a = to_vec(grads.get::<2>(policy.actor.l2.weight.id).unwrap()).unwrap();
        let c = to_vec(grads.get::<1>(policy.critic.value.bias.as_ref().unwrap().id).unwrap()).unwrap();
        (a, c)
    }

    #[test]
    fn global_norm_clip_uses_one_scale_for_all_gradients() {
        let dims = ModelDims { obs: 3, state: 4, hidden: 5, choices: 2, drive: 1 };
        let policy = Policy::new(&dims, 0, &Device::flex());
        let mut grads = GradientsParams::new();
        policy.visit(&mut FillGrads { grads: &mut grads, path: Vec::new() });
        let (na, nc) = (dims.actor_len() as f32, (dims.total_len() - dims.actor_len()) as f32);
        let want = (na + 4.0 * nc).sqrt();
        // Above the norm: nothing changes.
        let (g, ga, gc) = clip_grad_global_norm(&policy, &mut grads, want + 1.0).unwrap();
        assert!(close(g, want, 1e-3) && close(ga, na.sqrt(), 1e-3) && close(gc, 2.0 * nc.sqrt(), 1e-3));
        assert_eq!(grad_values(&policy, &grads), (vec![1.0; 25], vec![2.0]));
        // Clip to 1: every gradient × 1/‖g‖, so the actor/critic ratio stays 1 : 2 (a per-tensor clip
        // would make every tensor's norm 1 instead).
        clip_grad_global_norm(&policy, &mut grads, 1.0).unwrap();
        let scale = 1.0 / (want + 1e-6);
        let (a, c) = grad_values(&policy, &grads);
        assert!(a.iter().all(|&x| close(x, scale, 1e-6)), "{a:?}");
        assert!(close(c[0], 2.0 * scale, 1e-6));
        let (after, _, _) = grad_norms(&policy, &grads).unwrap();
        assert!(close(after, 1.0, 1e-4), "{after}");
    }

    #[test]
    fn value_norm_debiased_statistics() {
        let mut vn = ValueNorm::new(0.5);
        assert_eq!(vn.normalize(3.0), 3.0); // identity before any update
        vn.update(&[1.0, 2.0, 3.0]);
        // running mean 0.5·2 = 1, debias 0.5 → mean 2; mean square 14/3 → var 14/3 − 4 = 2/3.
        let (m, s) = vn.mean_std();
        assert!((m - 2.0).abs() < 1e-12 && (s - (2.0f64 / 3.0).sqrt()).abs() < 1e-12);
        assert!(close(vn.normalize(3.0), 1.224_745, 1e-5));
        assert!(close(vn.denormalize(vn.normalize(-7.5)), -7.5, 1e-5));
    }

    #[test]
    fn config_defaults_and_unknown_keys() {
        let c: PpoConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(c, PpoConfig::default());
        assert_eq!((c.lr, c.adam_eps, c.clip, c.gamma, c.gae_lambda), (5e-4, 1e-5, 0.2, 0.99, 0.95));
        assert_eq!(
            (c.entropy_coef, c.huber_delta, c.max_grad_norm, c.value_norm),
            (0.001, Some(10.0), Some(10.0), true)
        );
        let err = serde_json::from_str::<PpoConfig>(r#"{"learning_rate": 1.0}"#).unwrap_err();
        assert!(err.to_string().contains("learning_rate"), "{err}");
        let bad = PpoConfig { minibatches: 0, ..PpoConfig::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("minibatches"));
    }

    #[test]
    fn first_minibatch_of_an_on_policy_batch_has_ratio_one() {
        // With old log-probs taken from the current policy, ratio = 1: approx_kl = 0, clip_fraction 0,
        // and the surrogate is −mean(adv).
        let dims = ModelDims { obs: 4, state: 5, hidden: 8, choices: 3, drive: 2 };
        let ppo = Ppo::new(dims, PpoConfig::default(), 3).unwrap();
        let b = synthetic_batch(&dims, 1, 16, 9);
        let out = ppo.policy().forward(&b.obs, &b.state, &b.mask).unwrap();
        let logp: Vec<f32> = (0..16).map(|i| cpu_log_prob(&out, &b, i, 3, 2)).collect();
        let adv: Vec<f32> = (0..16).map(|i| i as f32 - 7.0).collect();
        let zeros = vec![0.0; 16];
        let (parts, _) = ppo_head(
            &ppo.config,
            HeadOutputs { logits: &out.logits, mean: &out.drive_mean, log_std: &out.log_std, value: &out.value },
            HeadTargets {
                mask: &b.mask,
                task: &b.task,
                drive: &b.drive,
                steered: &b.steered,
                old_logp: &logp,
                adv: &adv,
                ret: &zeros,
                old_v: &out.value,
            },
        );
        assert!(close64(parts.policy_loss, -mean(&adv) as f64, 1e-4), "{parts:?}");
        assert!(parts.approx_kl.abs() < 1e-6 && parts.clip_fraction == 0.0, "{parts:?}");
    }

    /// log π(task, drive | obs) on the host from a forward's outputs.
    fn cpu_log_prob(out: &crate::model::PolicyOutput, b: &Batch, i: usize, c: usize, d: usize) -> f32 {
        let l = &out.logits[i * c..(i + 1) * c];
        let mx = l.iter().cloned().fold(f32::MIN, f32::max);
        let lse = mx + l.iter().map(|x| (x - mx).exp()).sum::<f32>().ln();
        let mut lp = l[b.task[i] as usize] - lse;
        if !b.steered[i] {
            return lp;
        }
        for k in 0..d {
            lp += drive::log_prob(b.drive[i * d + k] as f64, out.drive_mean[i * d + k] as f64, out.log_std[k] as f64)
                as f32;
        }
        lp
    }

    #[test]
    fn subnormals_are_flushed_while_the_guard_lives() {
        use std::hint::black_box;
        let tiny = || black_box(1e-30f32) * black_box(1e-10f32);
        let before = tiny();
        {
            let _ftz = FlushSubnormals::on();
            #[cfg(target_arch = "x86_64")]
            assert_eq!(tiny(), 0.0);
            // Spawned threads start in the same mode.
            #[cfg(target_arch = "x86_64")]
            assert_eq!(std::thread::scope(|s| s.spawn(tiny).join().unwrap()), 0.0);
        }
        assert_eq!(tiny(), before);
        assert!(before > 0.0 && before < f32::MIN_POSITIVE, "1e-40 is subnormal");
    }

    #[test]
    fn stale_samples_are_dropped_and_lag_reported() {
        let dims = ModelDims { obs: 4, state: 4, hidden: 8, choices: 3, drive: 1 };
        let mut ppo =
            Ppo::new(dims, PpoConfig { max_lag: 1, epochs: 1, minibatches: 1, ..PpoConfig::default() }, 0).unwrap();
        let mut b = synthetic_batch(&dims, 2, 8, 0);
        for _ in 0..3 {
            b.version.iter_mut().for_each(|v| *v = ppo.version());
            ppo.update(&b).unwrap();
        }
        // Learner at version 3: rows from versions 3, 2, 1, 0 have lag 0, 1, 2, 3.
        for (i, v) in b.version.iter_mut().enumerate() {
            *v = 3 - (i % 4) as u64;
        }
        let st = ppo.update(&b).unwrap();
        assert_eq!((st.samples_used, st.samples_dropped, st.lag_max), (8, 8, 3));
        assert!(close(st.lag_mean, 1.5, 1e-6));
        b.version[0] = 99;
        assert!(ppo.update(&b).unwrap_err().to_string().contains("newer"));
    }

    #[test]
    fn the_drive_log_std_stays_under_its_bound() {
        let dims = ModelDims { obs: 4, state: 4, hidden: 8, choices: 3, drive: 2 };
        let cfg = PpoConfig { max_log_std: Some(-0.5), epochs: 2, minibatches: 2, ..PpoConfig::default() };
        let mut ppo = Ppo::new(dims, cfg, 0).unwrap();
        // Starts at 0 (σ = 1), above the bound: the first step brings it under.
        let b = synthetic_batch(&dims, 4, 8, 1);
        ppo.update(&b).unwrap();
        let log_std = to_vec(ppo.policy().actor.log_std.val()).unwrap();
        assert!(log_std.iter().all(|&l| l <= -0.5), "{log_std:?}");
        // …and stays trainable.
        ppo.update(&synthetic_batch(&dims, 4, 8, 2)).unwrap();
        assert!(ppo.policy().actor.log_std.val().is_require_grad());
        assert!(PpoConfig { max_log_std: Some(f32::NAN), ..PpoConfig::default() }.validate().is_err());
    }

    #[test]
    fn the_drive_log_std_bound_falls_with_the_budget_used() {
        let dims = ModelDims { obs: 4, state: 4, hidden: 8, choices: 3, drive: 2 };
        let cfg = PpoConfig {
            max_log_std: Some(0.0),
            final_max_log_std: Some(-2.0),
            epochs: 2,
            minibatches: 2,
            ..PpoConfig::default()
        };
        let mut ppo = Ppo::new(dims, cfg.clone(), 0).unwrap();
        assert_eq!(ppo.log_std_bound(), Some(0.0), "no budget used");
        ppo.set_budget_left(0.75);
        assert_eq!(ppo.log_std_bound(), Some(-0.5));
        ppo.update(&synthetic_batch(&dims, 4, 8, 1)).unwrap();
        let log_std = to_vec(ppo.policy().actor.log_std.val()).unwrap();
        assert!(log_std.iter().all(|&l| l <= -0.5), "a quarter of the budget used: {log_std:?}");
        ppo.set_budget_left(0.0);
        ppo.update(&synthetic_batch(&dims, 4, 8, 2)).unwrap();
        let log_std = to_vec(ppo.policy().actor.log_std.val()).unwrap();
        assert!(log_std.iter().all(|&l| l <= -2.0), "the whole budget used: {log_std:?}");
        // The learning rate anneals on the same share, independently.
        assert_eq!(ppo.lr(), 0.0);
        let bad = |c: PpoConfig| c.validate().unwrap_err().to_string();
        assert!(bad(PpoConfig { final_max_log_std: Some(0.5), ..cfg.clone() }).contains("final_max_log_std"));
        assert!(bad(PpoConfig { max_log_std: None, ..cfg.clone() }).contains("needs max_log_std"));
        assert!(bad(PpoConfig { final_max_log_std: Some(f32::INFINITY), ..cfg }).contains("final_max_log_std"));
    }

    #[test]
    fn batch_validation_names_the_problem() {
        let dims = ModelDims { obs: 4, state: 4, hidden: 8, choices: 3, drive: 1 };
        let mut ppo = Ppo::new(dims, PpoConfig::default(), 0).unwrap();
        let mut b = synthetic_batch(&dims, 2, 4, 0);
        b.reward.pop();
        assert!(ppo.update(&b).unwrap_err().to_string().contains("`reward`"));
        let mut b = synthetic_batch(&dims, 2, 4, 0);
        b.mask[3 * 3 + b.task[3] as usize] = 0;
        assert!(ppo.update(&b).unwrap_err().to_string().contains("row 3"));
    }

    /// Contextual bandit: obs = [f0, f1, f2, target]; reward = 1[task = argmax f] − (a − target)².
    #[test]
    fn learns_a_contextual_bandit() {
        let dims = ModelDims { obs: 4, state: 4, hidden: 32, choices: 3, drive: 1 };
        let config = PpoConfig { lr: 3e-3, epochs: 4, minibatches: 4, ..PpoConfig::default() };
        let mut ppo = Ppo::new(dims, config, 5).unwrap();
        let mut rng = Pcg64Mcg::seed_from_u64(17);
        let n = 1024;
        let mut history = Vec::new();
        for _ in 0..40 {
            let obs: Vec<f32> = (0..n * 4)
                .map(|k| if k % 4 == 3 { rng.random_range(-0.5..0.5) } else { rng.random_range(0.0..1.0) })
                .collect();
            let mask = vec![1u8; n * 3];
            let out = ppo.policy().forward(&obs, &obs, &mask).unwrap();
            let mut b = Batch {
                steps: 1,
                envs: n,
                obs: obs.clone(),
                state: obs.clone(),
                next_state: obs.clone(),
                mask,
                done: vec![true; n],
                truncated: vec![false; n],
                steered: vec![true; n],
                version: vec![ppo.version(); n],
                ..Batch::default()
            };
            let (mut task_hits, mut drive_r) = (0.0, 0.0);
            for i in 0..n {
                let l = &out.logits[i * 3..i * 3 + 3];
                let mx = l.iter().cloned().fold(f32::MIN, f32::max);
                let p: Vec<f32> = l.iter().map(|x| (x - mx).exp()).collect();
                let u = rng.random_range(0.0..p.iter().sum::<f32>());
                let k = if u < p[0] {
                    0
                } else if u < p[0] + p[1] {
                    1
                } else {
                    2
                };
                let eps = {
                    let (u1, u2): (f32, f32) = (rng.random_range(1e-7..1.0), rng.random_range(0.0..1.0));
                    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
                };
                let a = out.drive_mean[i] + out.log_std[0].exp() * eps;
                let f = &obs[i * 4..i * 4 + 3];
                let best = (0..3).max_by(|&x, &y| f[x].total_cmp(&f[y])).unwrap_or(0);
                let hit = f32::from(k == best);
                let dr = -(a - obs[i * 4 + 3]).powi(2);
                task_hits += hit;
                drive_r += dr;
                b.task.push(k as u32);
                b.drive.push(a);
                b.reward.push(hit + dr);
            }
            b.logp = (0..n).map(|i| cpu_log_prob(&out, &b, i, 3, 1)).collect();
            history.push((task_hits / n as f32, drive_r / n as f32));
            ppo.update(&b).unwrap();
        }
        let (acc0, dr0) = history[0];
        let (acc, dr) = history[history.len() - 5..].iter().fold((0.0, 0.0), |s, h| (s.0 + h.0 / 5.0, s.1 + h.1 / 5.0));
        eprintln!("bandit: task accuracy {acc0:.3} → {acc:.3}, drive reward {dr0:.3} → {dr:.3}");
        assert!(acc0 < 0.45, "{acc0}");
        assert!(acc > 0.8, "task accuracy after 40 updates: {acc}");
        assert!(dr > dr0 + 0.3, "drive reward {dr0} → {dr}");
    }
}
