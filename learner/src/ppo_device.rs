//! The epochs of [`Ppo::update`] with every step on the learner's device ([`LossHead::Tensor`]).
//!
//! Receives what `Ppo::update` prepared on the host (the batch, advantages, value targets, the
//! minibatch plan). Uploads it once, as one tensor per quantity, with the plan's row indices as
//! one integer tensor; each minibatch step then selects its rows on the device, runs both
//! networks and [`tensor_loss`] (the loss head of `ppo.rs` written in burn ops and differentiated
//! by burn's autodiff), clips the gradients to one global norm and steps Adam without reading
//! anything back. The step statistics are summed on the device and read once at the end. On a GPU
//! that leaves two transfers per update, the batch up and the statistics down (the weights go
//! down when the learner publishes them).
//!
//! The host head ([`crate::ppo::policy_head`], [`crate::ppo::value_head`]) stays the reference:
//! the test `tests/device.rs` runs one update both ways on the CPU and, where a Vulkan adapter
//! is present, on wgpu, and compares the weights.

use std::time::Instant;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::activation::log_softmax;
use burn::tensor::{Int, Tensor, TensorData};
use sitecrew_ipc_schema::drive::LIMIT;

use crate::LearnerError;
use crate::model::{mask_to_additive, to_vec};
use crate::ppo::{EpochInputs, EpochSums, GradDrop, GradSquares, LN_2PI, Ppo, PpoConfig, UpdateStats};

/// One minibatch's inputs on the device, `m` rows.
pub struct MinibatchTensors {
    /// Additive action masks `[m, choices]`: 0 allowed, [`crate::model::MASKED_LOGIT`] forbidden.
    pub mask_add: Tensor<2>,
    /// The taken task choice, one-hot `[m, choices]`.
    pub onehot: Tensor<2>,
    /// Taken drive actions `[m, drive]`.
    pub drive: Tensor<2>,
    /// 1 where the drive moved the robot, else 0 `[m, 1]`.
    pub steered: Tensor<2>,
    /// Behaviour log-probabilities `[m, 1]`.
    pub old_logp: Tensor<2>,
    /// (Normalized) advantages `[m, 1]`.
    pub adv: Tensor<2>,
    /// Value targets in the critic's space `[m, 1]`.
    pub ret: Tensor<2>,
    /// Pre-update critic outputs `[m, 1]`.
    pub old_v: Tensor<2>,
}

/// The loss of one minibatch and its parts, each a `[1]` tensor.
pub struct LossTensors {
    /// What is differentiated: `policy_loss − entropy_coef · entropy_choice + value_coef · value_loss`.
    pub total: Tensor<1>,
    /// −E[min(r A, clip(r, 1 ± ε) A)].
    pub policy_loss: Tensor<1>,
    /// E[max(h(R − V), h(R − V_clipped))].
    pub value_loss: Tensor<1>,
    /// E[H(categorical)].
    pub entropy_choice: Tensor<1>,
    /// E[(r − 1) − log r].
    pub approx_kl: Tensor<1>,
    /// E[|r − 1| > ε].
    pub clip_fraction: Tensor<1>,
}

/// The PPO loss of `ppo.rs`'s [`crate::ppo::ppo_head`] in burn ops: the masked categorical over
/// the task choice and the clipped-action Gaussian over the drive (its density inside ±1, ln Φ at
/// a bound), the clipped surrogate, the entropy bonus on the task choice, the clipped Huber (or
/// squared) value loss. `logits [m, choices]` are raw, `mean [m, drive]`, `log_std [drive]`,
/// `value [m, 1]`.
pub fn tensor_loss(
    cfg: &PpoConfig,
    logits: Tensor<2>,
    mean: Tensor<2>,
    log_std: Tensor<1>,
    value: Tensor<2>,
    mb: &MinibatchTensors,
) -> LossTensors {
    let lp = log_softmax(logits + mb.mask_add.clone(), 1);
    let logp_task = (lp.clone() * mb.onehot.clone()).sum_dim(1);
    // A forbidden choice has log p ≈ −1e9 and p = 0 exactly, so it adds 0 to the entropy.
    let ent_cat = (lp.clone().exp() * lp).sum_dim(1).neg();
    let logp_drive = drive_log_prob(mb.drive.clone(), mean, log_std) * mb.steered.clone();
    let logratio = logp_task + logp_drive - mb.old_logp.clone();
    let ratio = logratio.clone().exp();
    let s1 = ratio.clone() * mb.adv.clone();
    let s2 = ratio.clone().clamp(1.0 - cfg.clip, 1.0 + cfg.clip) * mb.adv.clone();
    let policy_loss = s1.min_pair(s2).mean().neg();

    let h = |e: Tensor<2>| match cfg.huber_delta {
        Some(delta) => {
            let a = e.abs();
            let q = a.clone().clamp_max(delta);
            q.clone().square().mul_scalar(0.5) + (a - q).mul_scalar(delta)
        }
        None => e.square().mul_scalar(0.5),
    };
    let value_loss = match cfg.value_clip {
        Some(vc) => {
            let clipped = mb.old_v.clone() + (value.clone() - mb.old_v.clone()).clamp(-vc, vc);
            h(mb.ret.clone() - value).max_pair(h(mb.ret.clone() - clipped)).mean()
        }
        None => h(mb.ret.clone() - value).mean(),
    };
    let entropy_choice = ent_cat.mean();
    let total = policy_loss.clone() - entropy_choice.clone().mul_scalar(cfg.entropy_coef)
        + value_loss.clone().mul_scalar(cfg.value_coef);

    let ratio = ratio.detach();
    let approx_kl = (ratio.clone().sub_scalar(1.0) - logratio.detach()).mean();
    let clip_fraction = ratio.sub_scalar(1.0).abs().greater_elem(cfg.clip).float().mean();
    LossTensors { total, policy_loss, value_loss, entropy_choice: entropy_choice.detach(), approx_kl, clip_fraction }
}

/// Σ over the drive dimensions of the clipped-action log-likelihood, `[m, 1]`: a sample inside
/// ±[`LIMIT`] has the Gaussian's density, one at a bound the probability mass beyond it,
/// ln Φ((μ − 1)/σ) above and ln Φ((−1 − μ)/σ) below (`sitecrew_ipc_schema::drive::log_prob`).
pub fn drive_log_prob(drive: Tensor<2>, mean: Tensor<2>, log_std: Tensor<1>) -> Tensor<2> {
    let limit = LIMIT as f64;
    let ls = log_std.unsqueeze::<2>().expand(mean.shape());
    let inv_sigma = ls.clone().neg().exp();
    let z = (drive.clone() - mean.clone()) * inv_sigma.clone();
    let density = z.square().mul_scalar(-0.5) - ls.add_scalar(0.5 * LN_2PI);
    let above = log_ndtr((mean.clone().sub_scalar(limit)) * inv_sigma.clone());
    let below = log_ndtr((mean.neg().sub_scalar(limit)) * inv_sigma);
    let upper = drive.clone().greater_equal_elem(limit);
    let lower = drive.lower_equal_elem(-limit);
    density.mask_where(upper, above).mask_where(lower, below).sum_dim(1)
}

/// ln Φ(w) for the standard normal CDF, in f32 without underflow: Φ(w) = ½ erfc(−w/√2), with
/// ln erfc(x) for x ≥ 0 as ln t − x² + P(t), t = 1/(1 + x/2), P the Chebyshev fit of Numerical
/// Recipes' `erfcc` (fractional error below 1.2·10⁻⁷ everywhere). So the lower tail stays in log
/// space (w = −40 gives −804.6, not −∞), and the upper side is ln(1 − ½ erfc(|x|)). Both branches
/// are finite with finite derivatives for every w, so the branch `mask_where` does not take
/// passes a zero gradient and never a NaN.
pub fn log_ndtr(w: Tensor<2>) -> Tensor<2> {
    const P: [f64; 10] = [
        -1.265_512_23,
        1.000_023_68,
        0.374_091_96,
        0.096_784_18,
        -0.186_288_06,
        0.278_868_07,
        -1.135_203_98,
        1.488_515_87,
        -0.822_152_23,
        0.170_872_77,
    ];
    let x = w.clone().mul_scalar(-std::f64::consts::FRAC_1_SQRT_2).abs();
    let t = x.clone().mul_scalar(0.5).add_scalar(1.0).recip();
    let mut poly = t.zeros_like().add_scalar(P[9]);
    for &c in P[..9].iter().rev() {
        poly = (poly * t.clone()).add_scalar(c);
    }
    let ln_erfc = t.log() - x.square() + poly;
    let lower = ln_erfc.clone().sub_scalar(std::f64::consts::LN_2);
    let upper = ln_erfc.exp().mul_scalar(-0.5).log1p();
    upper.mask_where(w.lower_equal_elem(0.0), lower)
}

/// The batch on the device, one tensor per quantity, all `n` rows of the batch.
struct BatchTensors {
    obs: Tensor<2>,
    state: Tensor<2>,
    mask_add: Tensor<2>,
    onehot: Tensor<2>,
    drive: Tensor<2>,
    /// Per row: steered, old log-probability, advantage, value target, old value.
    rows: Tensor<2>,
}

impl BatchTensors {
    fn upload(ppo: &Ppo, inputs: &EpochInputs<'_>) -> Self {
        let b = inputs.batch;
        let n = b.len();
        let (o, s, c, d) =
            (ppo.dims.obs as usize, ppo.dims.state as usize, ppo.dims.choices as usize, ppo.dims.drive as usize);
        let dev = &ppo.device;
        let up = |v: Vec<f32>, w: usize| Tensor::<2>::from_data(TensorData::new(v, [n, w]), dev);
        let mask_add = mask_to_additive(&b.mask);
        let mut onehot = vec![0.0f32; n * c];
        for (j, &k) in b.task.iter().enumerate() {
            onehot[j * c + k as usize] = 1.0;
        }
        let mut rows = Vec::with_capacity(n * 5);
        for j in 0..n {
            rows.extend([
                f32::from(u8::from(b.steered[j])),
                b.logp[j],
                inputs.adv[j],
                inputs.target[j],
                inputs.old_v[j],
            ]);
        }
        Self {
            obs: up(b.obs.clone(), o),
            state: up(b.state.clone(), s),
            mask_add: up(mask_add, c),
            onehot: up(onehot, c),
            drive: up(b.drive.clone(), d),
            rows: up(rows, 5),
        }
    }

    /// Rows `idx` of everything the loss reads.
    fn select(&self, idx: Tensor<1, Int>) -> (Tensor<2>, Tensor<2>, MinibatchTensors) {
        let pick = |t: &Tensor<2>| t.clone().select(0, idx.clone());
        let rows = pick(&self.rows);
        let col = |k: usize| rows.clone().narrow(1, k, 1);
        (
            pick(&self.obs),
            pick(&self.state),
            MinibatchTensors {
                mask_add: pick(&self.mask_add),
                onehot: pick(&self.onehot),
                drive: pick(&self.drive),
                steered: col(0),
                old_logp: col(1),
                adv: col(2),
                ret: col(3),
                old_v: col(4),
            },
        )
    }
}

/// Multiplies every gradient by a `[1]` tensor.
struct GradScale<'a> {
    grads: &'a mut GradientsParams,
    scale: Tensor<1>,
}

impl ModuleVisitor for GradScale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, g * self.scale.clone().unsqueeze::<D>());
        }
    }
}

impl Ppo {
    /// The epochs on the device ([`crate::ppo::LossHead::Tensor`]); see the module documentation.
    pub(crate) fn epochs_tensor(
        &mut self,
        inputs: &EpochInputs<'_>,
        plan: &[Vec<usize>],
        stats: &mut UpdateStats,
    ) -> Result<EpochSums, LearnerError> {
        let cfg = self.config.clone();
        let data = BatchTensors::upload(self, inputs);
        let flat: Vec<i64> = plan.iter().flatten().map(|&i| i as i64).collect();
        let all_idx = Tensor::<1, Int>::from_data(
            TensorData::new(flat, [plan.iter().map(Vec::len).sum::<usize>()]),
            &self.device,
        );
        let gauss = self.dims.drive as f64 * 0.5 * (1.0 + LN_2PI);
        // Per step: policy loss, value loss, entropy, approx KL, clip fraction, choice entropy,
        // global / actor / critic gradient norm, clipped; summed on the device.
        let mut acc = Tensor::<1>::zeros([10], &self.device);
        let (mut start, mut steps) = (0, 0);
        for idx in plan {
            let t0 = Instant::now();
            let rows = all_idx.clone().narrow(0, start, idx.len());
            start += idx.len();
            let (obs, state, mb) = data.select(rows);
            let (logits, mean) = self.policy.actor.heads(obs);
            let log_std = self.policy.actor.log_std.val();
            let value = self.policy.critic.forward(state);
            let loss = tensor_loss(&cfg, logits, mean, log_std.clone(), value, &mb);
            // `target_kl` reads the step's KL back: one synchronization per step, only with it set.
            if cfg.target_kl.is_some() {
                let kl = to_vec(loss.approx_kl.clone())?.first().copied().unwrap_or(0.0);
                if self.kl_stops(kl as f64) {
                    stats.kl_stopped = true;
                    break;
                }
            }
            let t1 = Instant::now();

            let mut grads = GradientsParams::from_grads(loss.total.backward(), &self.policy);
            if self.critic_only() {
                self.policy.actor.visit(&mut GradDrop { grads: &mut grads });
            }
            let t2 = Instant::now();

            let mut sq = GradSquares { grads: &grads, path: Vec::new(), actor: Vec::new(), critic: Vec::new() };
            self.policy.visit(&mut sq);
            let sum = |parts: Vec<Tensor<1>>| match parts.is_empty() {
                true => Tensor::<1>::zeros([1], &self.device),
                false => Tensor::cat(parts, 0).sum(),
            };
            let (sq_actor, sq_critic) = (sum(sq.actor), sum(sq.critic));
            let norm = (sq_actor.clone() + sq_critic.clone()).sqrt();
            let clipped = match cfg.max_grad_norm {
                Some(max) => {
                    let scale = norm.clone().add_scalar(1e-6).recip().mul_scalar(max).clamp_max(1.0);
                    self.policy.visit(&mut GradScale { grads: &mut grads, scale });
                    norm.clone().greater_elem(max).float()
                }
                None => Tensor::<1>::zeros([1], &self.device),
            };
            self.policy = self.optim.step(inputs.lr, self.policy.clone(), grads);
            self.bound_log_std();

            let entropy = loss.entropy_choice.clone() + log_std.detach().sum().add_scalar(gauss);
            acc = acc
                + Tensor::cat(
                    vec![
                        loss.policy_loss.detach(),
                        loss.value_loss.detach(),
                        entropy,
                        loss.approx_kl,
                        loss.clip_fraction,
                        loss.entropy_choice,
                        norm,
                        sq_actor.sqrt(),
                        sq_critic.sqrt(),
                        clipped,
                    ],
                    0,
                );
            stats.time_forward_ms += (t1 - t0).as_secs_f64() * 1e3;
            stats.time_backward_ms += (t2 - t1).as_secs_f64() * 1e3;
            stats.time_step_ms += t2.elapsed().as_secs_f64() * 1e3;
            steps += 1;
        }
        let t = Instant::now();
        let acc = to_vec(acc)?;
        stats.time_step_ms += t.elapsed().as_secs_f64() * 1e3;
        let v = |k: usize| acc.get(k).copied().unwrap_or(0.0) as f64;
        Ok(EpochSums {
            parts: [v(0), v(1), v(2), v(3), v(4), v(5)],
            grad_norms: [v(6), v(7), v(8)],
            clipped: v(9),
            steps,
        })
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;
    use sitecrew_ipc_schema::drive;

    use super::*;

    #[test]
    fn the_clipped_action_likelihood_matches_the_host_far_into_both_tails() {
        // Samples at +1, at −1 and inside, for means and σ that put w = (±μ − 1)/σ from −60 to +8.
        let dev = Device::flex();
        let (mut u, mut mu) = (Vec::new(), Vec::new());
        for k in 0..=136 {
            let m = -6.0 + k as f32 * 0.0625;
            u.extend([1.0, -1.0, 0.3, 1.0]);
            mu.extend([m, m, m, m * 0.1]);
        }
        let n = u.len() / 2;
        let log_std = [-1.0f32, -2.0];
        let t = |v: &Vec<f32>| Tensor::<2>::from_data(TensorData::new(v.clone(), [n, 2]), &dev);
        let ls = Tensor::<1>::from_data(TensorData::new(log_std.to_vec(), [2]), &dev);
        let got = to_vec(drive_log_prob(t(&u), t(&mu), ls)).unwrap();
        for j in 0..n {
            let want: f64 =
                (0..2).map(|q| drive::log_prob(u[j * 2 + q] as f64, mu[j * 2 + q] as f64, log_std[q] as f64)).sum();
            let g = got[j] as f64;
            assert!(g.is_finite(), "row {j}: {g}");
            assert!(
                (g - want).abs() <= 2e-5 + 2e-6 * want.abs(),
                "row {j} (u {:?}, μ {:?}): {g} vs {want}",
                &u[j * 2..j * 2 + 2],
                &mu[j * 2..j * 2 + 2]
            );
        }
    }
}
