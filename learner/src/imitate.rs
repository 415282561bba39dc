//! Behaviour cloning: the actor fitted to a demonstrator's actions and the critic to the
//! discounted returns of its episodes, before PPO takes over (a warm start).
//!
//! It **receives** [`Demonstrations`]: per robot-step of the demonstrator's episodes the
//! observation, the critic's input, the action mask, the task choice and drive command the
//! demonstrator took, whether the drive moved the robot, and the discounted return from that step
//! on. It **produces** the learner's weights and value normalization after [`Ppo::imitate`], with
//! [`REPORTS`] [`ImitationReport`]s of statistics spread over the fit.
//!
//! The actor's loss is the negative log-likelihood of the demonstrator's actions under the same
//! distribution PPO trains: the masked categorical of the task choice, on the rows where the mask
//! left a choice (more than one option allowed), and the clipped-command likelihood of the drive
//! ([`sitecrew_ipc_schema::drive::log_prob_grad`]) on the rows where the drive moved the robot —
//! each a mean over its own rows. The drive's `log_std` is fitted by the same likelihood (the
//! maximum-likelihood σ is the spread of the demonstrator's commands around the fitted mean, the
//! noise PPO starts exploring with), bounded like PPO's by `max_log_std` and here also below by
//! [`ImitationConfig::min_log_std`]. The critic regresses the returns in the space of the value
//! normalization, whose statistics are set from the returns first. One Adam over both networks,
//! the global-norm clip of PPO; afterwards Adam starts afresh, so that PPO's first steps are not
//! driven by moments of another loss. The version stays where it was.

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use sitecrew_ipc_schema::{ModelDims, drive};

use crate::LearnerError;
use crate::model::to_vec;
use crate::ppo::{
    GradMove, Ppo, PpoConfig, check_lengths, clip_grad_global_norm, critic_surrogate, explained_variance, gather,
    gather_tensor_ones, masked_categorical_into, shuffle,
};

/// A demonstrator's robot-steps, `n` rows, every array row-major.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Demonstrations {
    /// Observations `[n × obs]`.
    pub obs: Vec<f32>,
    /// The critic's inputs `[n × state]`.
    pub state: Vec<f32>,
    /// Action masks `[n × choices]`, 1 = allowed.
    pub mask: Vec<u8>,
    /// The demonstrator's task choice `[n]`.
    pub task: Vec<u32>,
    /// The demonstrator's drive command `[n × drive]`.
    pub drive: Vec<f32>,
    /// Whether the drive moved the robot `[n]`.
    pub steered: Vec<bool>,
    /// Discounted return from the step to the end of its episode `[n]`.
    pub ret: Vec<f32>,
}

impl Demonstrations {
    /// Rows.
    pub fn len(&self) -> usize {
        self.task.len()
    }

    /// Whether it holds no rows.
    pub fn is_empty(&self) -> bool {
        self.task.is_empty()
    }

    /// Appends another set's rows.
    pub fn extend(&mut self, other: Demonstrations) {
        self.obs.extend(other.obs);
        self.state.extend(other.state);
        self.mask.extend(other.mask);
        self.task.extend(other.task);
        self.drive.extend(other.drive);
        self.steered.extend(other.steered);
        self.ret.extend(other.ret);
    }

    /// Drops the first `rows` rows (all of them if there are fewer), keeping the rest in order.
    pub fn drop_front(&mut self, rows: usize, dims: &ModelDims) {
        let rows = rows.min(self.len());
        let (o, s, c, d) = (dims.obs as usize, dims.state as usize, dims.choices as usize, dims.drive as usize);
        self.obs.drain(..rows * o);
        self.state.drain(..rows * s);
        self.mask.drain(..rows * c);
        self.task.drain(..rows);
        self.drive.drain(..rows * d);
        self.steered.drain(..rows);
        self.ret.drain(..rows);
    }

    /// Checks every length against `dims`, each choice against its mask, and that every value is
    /// finite.
    pub fn validate(&self, dims: &ModelDims) -> Result<(), LearnerError> {
        let n = self.len();
        let (o, s, c, d) = (dims.obs as usize, dims.state as usize, dims.choices as usize, dims.drive as usize);
        let lens = [
            ("obs", self.obs.len(), n * o),
            ("state", self.state.len(), n * s),
            ("mask", self.mask.len(), n * c),
            ("drive", self.drive.len(), n * d),
            ("steered", self.steered.len(), n),
            ("ret", self.ret.len(), n),
        ];
        check_lengths(&lens)?;
        for row in 0..n {
            let k = self.task[row] as usize;
            if k >= c || self.mask[row * c + k] == 0 {
                return Err(LearnerError::BatchValue {
                    row,
                    reason: format!("demonstrated task choice {k} is not an allowed choice"),
                });
            }
            let finite = self.ret[row].is_finite()
                && self.obs[row * o..(row + 1) * o].iter().all(|x| x.is_finite())
                && self.state[row * s..(row + 1) * s].iter().all(|x| x.is_finite())
                && self.drive[row * d..(row + 1) * d].iter().all(|x| x.is_finite());
            if !finite {
                return Err(LearnerError::BatchValue { row, reason: "a value is not finite".into() });
            }
        }
        Ok(())
    }
}

/// How long and how fast the networks are fitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImitationConfig {
    /// Minibatch steps in all (passes over the demonstrations follow from their size: the cost
    /// of the fit is fixed, whatever the site's episode length).
    pub steps: usize,
    /// Rows per minibatch step.
    pub minibatch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Lower bound of the drive's `log_std` while fitting: a demonstrator that drives the same
    /// way every time would otherwise leave PPO a σ too small to explore with.
    pub min_log_std: f32,
}

impl Default for ImitationConfig {
    fn default() -> Self {
        Self { steps: 8000, minibatch: 512, lr: 1e-3, min_log_std: -1.5 }
    }
}

impl ImitationConfig {
    /// Refuses values that make no sense, naming the key.
    pub fn validate(&self) -> Result<(), LearnerError> {
        let bad = |key, reason: &str| Err(LearnerError::Config { key, reason: reason.to_string() });
        if self.steps == 0 {
            return bad("steps", "must be >= 1");
        }
        if self.minibatch == 0 {
            return bad("minibatch", "must be >= 1");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr", "must be > 0");
        }
        if !self.min_log_std.is_finite() {
            return bad("min_log_std", "must be a finite number");
        }
        Ok(())
    }
}

/// Reports of a fit: this many, evenly spaced over its steps.
pub const REPORTS: usize = 20;

/// Rows of the demonstrations the critic's explained variance is measured on at each report.
pub const EXPLAINED_ROWS: usize = 8192;

/// A stretch of a fit's minibatch steps (means over them).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ImitationReport {
    /// Minibatch steps done at the end of the stretch.
    pub step: usize,
    /// Passes over the demonstrations done.
    pub passes: f32,
    /// −log π(task) on the rows with a choice.
    pub task_nll: f32,
    /// Share of those rows where the most likely choice is the demonstrator's.
    pub task_accuracy: f32,
    /// −log π(drive) (summed over the drive's dimensions) on the steered rows.
    pub drive_nll: f32,
    /// The critic's loss, in normalized units.
    pub value_loss: f32,
    /// The critic's explained variance of the returns at the end of the stretch (on up to
    /// [`EXPLAINED_ROWS`] rows).
    pub explained_variance: f32,
    /// The drive's `log_std` at the end of the stretch.
    pub log_std: Vec<f32>,
}

/// What the demonstrator did on the `m` rows of a minibatch.
#[derive(Debug, Clone, Copy)]
pub struct Shown<'a> {
    /// Action masks `[m × choices]`.
    pub mask: &'a [u8],
    /// Task choices `[m]`.
    pub task: &'a [u32],
    /// Drive commands `[m × drive]`.
    pub drive: &'a [f32],
    /// Whether the drive moved the robot `[m]`.
    pub steered: &'a [bool],
}

/// The behaviour-cloning loss of one minibatch over the actor's fused head output `heads [m ×
/// (c + drive)]` (per row the raw logits, then the drive mean), with its gradient in the same
/// layout and with respect to `log_std`.
///
/// L = (1/m_c) Σ_{rows with a choice} −log p_k + (1/m_s) Σ_{steered rows} Σ_q −log N_clip(a_q; μ_q, σ_q),
/// m_c and m_s the counts of those rows; ∂(−log p_k)/∂z_i = p_i − 1[i = k] on allowed choices.
/// Returns `(task_nll, correct choices, rows with a choice, drive_nll)` with the gradients.
pub fn bc_head(
    heads: &[f32],
    c: usize,
    log_std: &[f32],
    shown: &Shown<'_>,
) -> ((f64, usize, usize, f64), Vec<f32>, Vec<f32>) {
    let Shown { mask, task, drive, steered } = *shown;
    let m = task.len();
    let d = log_std.len();
    let w = c + d;
    let decisions: Vec<bool> =
        (0..m).map(|j| mask[j * c..(j + 1) * c].iter().filter(|&&x| x != 0).count() > 1).collect();
    let m_c = decisions.iter().filter(|&&x| x).count();
    let m_s = steered.iter().filter(|&&x| x).count();
    let (inv_c, inv_s) = (1.0 / m_c.max(1) as f64, 1.0 / m_s.max(1) as f64);
    let mut g_heads = vec![0.0f32; m * w];
    let mut g_log_std = vec![0.0f64; d];
    let (mut task_nll, mut drive_nll, mut correct) = (0.0, 0.0, 0usize);
    let (mut logp, mut p) = (vec![0.0f64; c], vec![0.0f64; c]);
    for j in 0..m {
        let (row, g_row) = (&heads[j * w..(j + 1) * w], &mut g_heads[j * w..(j + 1) * w]);
        let (z, mu) = row.split_at(c);
        let (gz, g_mu) = g_row.split_at_mut(c);
        if decisions[j] {
            let mask = &mask[j * c..(j + 1) * c];
            masked_categorical_into(z, mask, &mut logp, &mut p);
            let k = task[j] as usize;
            task_nll -= logp[k] * inv_c;
            let best = (0..c).filter(|&i| mask[i] != 0).max_by(|&a, &b| p[a].total_cmp(&p[b]));
            correct += (best == Some(k)) as usize;
            for i in 0..c {
                if mask[i] != 0 {
                    gz[i] = ((p[i] - if i == k { 1.0 } else { 0.0 }) * inv_c) as f32;
                }
            }
        }
        if steered[j] {
            for q in 0..d {
                let (lp, d_mu, d_ls) = drive::log_prob_grad(drive[j * d + q] as f64, mu[q] as f64, log_std[q] as f64);
                drive_nll -= lp * inv_s;
                g_mu[q] = (-d_mu * inv_s) as f32;
                g_log_std[q] -= d_ls * inv_s;
            }
        }
    }
    let g_log_std = g_log_std.iter().map(|&x| x as f32).collect();
    ((task_nll, correct, m_c, drive_nll), g_heads, g_log_std)
}

impl Ppo {
    /// Fits the actor to `demos`' actions and the critic to their returns (see the module
    /// documentation); returns [`REPORTS`] reports spread over the fit. The version is
    /// unchanged and Adam starts afresh afterwards.
    pub fn imitate(
        &mut self,
        demos: &Demonstrations,
        config: &ImitationConfig,
    ) -> Result<Vec<ImitationReport>, LearnerError> {
        config.validate()?;
        demos.validate(&self.dims)?;
        if demos.is_empty() {
            return Err(LearnerError::BatchValue { row: 0, reason: "no demonstrations".into() });
        }
        let (o, s, c) = (self.dims.obs as usize, self.dims.state as usize, self.dims.choices as usize);
        let d = self.dims.drive as usize;
        let n = demos.len();
        // The critic's loss without the clip around a previous prediction (there is none).
        let value_cfg = PpoConfig { value_clip: None, ..self.config.clone() };
        if self.config.value_norm {
            self.value_norm.update(&demos.ret);
        }
        let target: Vec<f32> = if self.config.value_norm {
            demos.ret.iter().map(|&r| self.value_norm.normalize(r)).collect()
        } else {
            demos.ret.clone()
        };
        let device = self.device.clone();
        let mut rng = Pcg64Mcg::seed_from_u64(self.seed ^ 0xB0C0_1D5E_ED00_0000);
        let mut order: Vec<usize> = (0..n).collect();
        shuffle(&mut order, &mut rng);
        // A fixed sample of rows for the explained variance.
        let mut probe: Vec<usize> = order[..n.min(EXPLAINED_ROWS)].to_vec();
        probe.sort_unstable();
        let (probe_state, probe_target) = (gather(&demos.state, s, &probe), gather(&target, 1, &probe));
        let mb = config.minibatch.min(n);
        let every = config.steps.div_ceil(REPORTS).max(1);
        let mut reports = Vec::with_capacity(REPORTS);
        let mut report = ImitationReport::default();
        let (mut at, mut in_report, mut correct, mut decisions) = (0usize, 0usize, 0usize, 0usize);
        for step in 1..=config.steps {
            if at + mb > n {
                shuffle(&mut order, &mut rng);
                at = 0;
            }
            let mut idx = order[at..at + mb].to_vec();
            at += mb;
            idx.sort_unstable();
            let obs = gather_tensor_ones(&demos.obs, o, &idx, &device);
            let (mask, task) = (gather(&demos.mask, c, &idx), gather(&demos.task, 1, &idx));
            let (drive, steered) = (gather(&demos.drive, d, &idx), gather(&demos.steered, 1, &idx));
            let heads = self.policy.actor.heads_fused(obs);
            let log_std = self.policy.actor.log_std.val();
            let (hv, lv) = (to_vec(heads.clone())?, to_vec(log_std.clone())?);
            let ((task_nll, ok, dec, drive_nll), g_heads, g_log_std) =
                bc_head(&hv, c, &lv, &Shown { mask: &mask, task: &task, drive: &drive, steered: &steered });
            let g_heads = Tensor::<2>::from_data(TensorData::new(g_heads, heads.shape()), &device);
            let g_log_std = Tensor::<1>::from_data(TensorData::new(g_log_std, log_std.shape()), &device);
            let surrogate = (heads * g_heads).sum() + (log_std * g_log_std).sum();
            let mut grads = GradientsParams::from_grads(surrogate.backward(), &self.policy.actor);

            let state = gather_tensor_ones(&demos.state, s, &idx, &device);
            let ret = gather(&target, 1, &idx);
            let (surrogate, value_loss) = critic_surrogate(&self.policy.critic, state, &ret, &ret, &value_cfg)?;
            let critic_grads = GradientsParams::from_grads(surrogate.backward(), &self.policy.critic);
            self.policy.critic.visit(&mut GradMove { from: critic_grads, to: &mut grads });
            if let Some(max) = self.config.max_grad_norm {
                clip_grad_global_norm(&self.policy, &mut grads, max)?;
            }
            self.policy = self.optim.step(config.lr, self.policy.clone(), grads);
            self.bound_log_std();
            self.clamp_log_std(config.min_log_std, f32::INFINITY);

            report.task_nll += task_nll as f32;
            report.drive_nll += drive_nll as f32;
            report.value_loss += value_loss as f32;
            (correct, decisions, in_report) = (correct + ok, decisions + dec, in_report + 1);
            if step % every == 0 || step == config.steps {
                let k = in_report.max(1) as f32;
                report.step = step;
                report.passes = (step * mb) as f32 / n as f32;
                report.task_nll /= k;
                report.drive_nll /= k;
                report.value_loss /= k;
                report.task_accuracy = if decisions > 0 { correct as f32 / decisions as f32 } else { 1.0 };
                report.log_std = to_vec(self.policy.actor.log_std.val())?;
                let values = {
                    let x = Tensor::<2>::from_data(TensorData::new(probe_state.clone(), [probe.len(), s]), &device);
                    to_vec(self.policy.critic.valid().forward(x))?
                };
                report.explained_variance = explained_variance(&values, &probe_target);
                tracing::info!(
                    step,
                    task_nll = report.task_nll,
                    task_accuracy = report.task_accuracy,
                    drive_nll = report.drive_nll,
                    value_loss = report.value_loss,
                    explained_variance = report.explained_variance,
                    "imitation"
                );
                reports.push(std::mem::take(&mut report));
                (in_report, correct, decisions) = (0, 0, 0);
            }
        }
        self.optim = Self::adam(&self.config);
        Ok(reports)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The loss of [`bc_head`] at `heads`/`log_std`.
    fn loss(heads: &[f32], c: usize, log_std: &[f32], shown: &Shown<'_>) -> f64 {
        let ((t, _, _, d), _, _) = bc_head(heads, c, log_std, shown);
        t + d
    }

    #[test]
    fn the_cloning_gradient_is_the_losss_derivative() {
        // Three rows, 3 choices + 2 drive dimensions: a row with a choice and a steered drive
        // inside the range, a row with one allowed choice and a saturated command, a row whose
        // drive did not move the robot.
        let c = 3;
        let heads = vec![0.3, -0.2, 0.5, 0.1, -0.4, 1.2, 0.0, -0.7, 0.9, 0.2, -0.1, 0.4, 0.3, 0.6, -0.5];
        let log_std = vec![-0.3, 0.2];
        let mask = vec![1, 1, 0, 0, 0, 1, 1, 1, 1];
        let task = vec![1, 2, 0];
        let drive = vec![0.4, -0.2, 1.0, -1.0, 0.5, 0.5];
        let steered = vec![true, true, false];
        let shown = Shown { mask: &mask, task: &task, drive: &drive, steered: &steered };
        let (_, g_heads, g_log_std) = bc_head(&heads, c, &log_std, &shown);
        let h = 1e-3f32;
        for i in 0..heads.len() {
            let (mut up, mut down) = (heads.clone(), heads.clone());
            up[i] += h;
            down[i] -= h;
            let fd = (loss(&up, c, &log_std, &shown) - loss(&down, c, &log_std, &shown)) / (2.0 * h as f64);
            assert!(
                (fd - g_heads[i] as f64).abs() < 1e-3,
                "heads[{i}]: finite difference {fd}, gradient {}",
                g_heads[i]
            );
        }
        for q in 0..log_std.len() {
            let (mut up, mut down) = (log_std.clone(), log_std.clone());
            up[q] += h;
            down[q] -= h;
            let fd = (loss(&heads, c, &up, &shown) - loss(&heads, c, &down, &shown)) / (2.0 * h as f64);
            assert!((fd - g_log_std[q] as f64).abs() < 1e-3, "log_std[{q}]: {fd} vs {}", g_log_std[q]);
        }
        // The row with one allowed choice and the unsteered row's drive carry no gradient.
        assert!(g_heads[5..8].iter().all(|&g| g == 0.0));
        assert!(g_heads[13..15].iter().all(|&g| g == 0.0));
        let ((_, _, decisions, _), _, _) = bc_head(&heads, c, &log_std, &shown);
        assert_eq!(decisions, 2);
    }

    #[test]
    fn imitation_fits_the_demonstrators_choices_drive_and_returns() {
        // The demonstrator picks choice 0 when obs[0] > 0 and 2 otherwise, drives at obs[1]
        // (saturating beyond ±1), and its return is 3·obs[2] − 1.
        use rand::RngExt;
        let dims = ModelDims { obs: 4, state: 3, hidden: 32, choices: 3, drive: 1 };
        let mut rng = Pcg64Mcg::seed_from_u64(7);
        let mut demos = Demonstrations::default();
        for _ in 0..4096 {
            let x: [f32; 4] = std::array::from_fn(|_| rng.random_range(-1.5f32..1.5));
            demos.obs.extend_from_slice(&x);
            demos.state.extend_from_slice(&[x[2], x[0], 0.5]);
            demos.mask.extend_from_slice(&[1, 1, 1]);
            demos.task.push(if x[0] > 0.0 { 0 } else { 2 });
            demos.drive.push(x[1].clamp(-1.0, 1.0));
            demos.steered.push(true);
            demos.ret.push(3.0 * x[2] - 1.0);
        }
        let mut ppo = Ppo::new(dims, PpoConfig::default(), 3).unwrap();
        let before = ppo.weights();
        let cfg = ImitationConfig { steps: 640, minibatch: 256, ..ImitationConfig::default() };
        let reports = ppo.imitate(&demos, &cfg).unwrap();
        assert_eq!(reports.len(), REPORTS);
        let (first, last) = (&reports[0], reports.last().unwrap());
        assert!(last.task_accuracy > 0.97, "task accuracy {}", last.task_accuracy);
        assert!(last.task_nll < 0.2 * first.task_nll, "task nll {} -> {}", first.task_nll, last.task_nll);
        assert!(last.drive_nll < first.drive_nll - 0.5, "drive nll {} -> {}", first.drive_nll, last.drive_nll);
        assert!(last.explained_variance > 0.9, "explained variance {}", last.explained_variance);
        assert!(last.log_std[0] >= cfg.min_log_std && last.log_std[0] < 0.0, "log std {:?}", last.log_std);
        assert_eq!(ppo.version(), 0);
        assert_ne!(before, ppo.weights());
        // Dropping the oldest rows keeps the newest, whole.
        let mut tail = demos.clone();
        tail.drop_front(4000, &dims);
        assert_eq!(tail.len(), 96);
        assert_eq!((tail.obs.len(), tail.state.len(), tail.mask.len()), (96 * 4, 96 * 3, 96 * 3));
        assert_eq!((tail.task[0], tail.ret[95]), (demos.task[4000], demos.ret[4095]));
        tail.validate(&dims).unwrap();
        // A demonstration that breaks its own mask is refused, naming the row.
        let mut bad = demos.clone();
        bad.mask[3 * 5 + bad.task[5] as usize] = 0;
        let err = ppo.imitate(&bad, &cfg).unwrap_err().to_string();
        assert!(err.contains("row 5"), "{err}");
    }
}
