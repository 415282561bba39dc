//! The PPO update benchmark (`sitecrew bench learner`, `examples/bench_update.rs`): times
//! [`Ppo::update`] on synthetic batches of the training shapes.
//!
//! It **receives** the network dims, the batch shape (rows, epochs, minibatches, runs) and the
//! device (with its loss head, or another one to compare) and
//! **produces** a [`BenchResult`]: median, fastest and slowest wall time of an update, its CPU time,
//! and the time of each phase of the update.

use std::time::Instant;

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use sitecrew_ipc_schema::ModelDims;

use crate::LearnerError;
use crate::device::{self, DeviceChoice};
use crate::ppo::{Batch, LossHead, Ppo, PpoConfig};

/// What [`bench_update`] measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchResult {
    /// `batch × epochs / median update time`.
    pub sample_passes_per_s: f64,
    /// Median update time.
    pub update_ms_p50: f64,
    /// Fastest update.
    pub update_ms_min: f64,
    /// Slowest update.
    pub update_ms_max: f64,
    /// Median CPU time of an update, all threads of the process (`CLOCK_PROCESS_CPUTIME_ID`): on a
    /// loaded machine the wall-clock figures include waiting for a core, this does not.
    pub update_cpu_ms_p50: f64,
    /// `batch × epochs / median CPU time`.
    pub sample_passes_per_cpu_s: f64,
    /// Median time per update before the first minibatch (critic passes, GAE, normalizations).
    pub prepare_ms_p50: f64,
    /// Median time per update gathering minibatches, in the actor's forward and the policy head.
    pub forward_ms_p50: f64,
    /// Median time per update in the actor's backward and waiting for the critic's half.
    pub backward_ms_p50: f64,
    /// Median time per update clipping gradients and stepping Adam.
    pub step_ms_p50: f64,
    /// Timed updates (after one warm-up).
    pub runs: usize,
    /// Samples per update.
    pub batch: usize,
    /// Epochs per update.
    pub epochs: usize,
    /// Minibatches per epoch.
    pub minibatches: usize,
    /// The network dims.
    pub dims: [u32; 5],
    /// The device (`cpu`, `wgpu`).
    pub device: String,
    /// The adapter behind it (for wgpu: name, type and driver).
    pub adapter: String,
    /// The loss head (`host` or `tensor`).
    pub loss_head: String,
}

/// CPU seconds used by the whole process so far (0 where the clock is unavailable).
pub fn process_cpu_s() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `clock_gettime` writes one `timespec` through a valid pointer.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0.0;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// A synthetic batch of `steps × envs` rows for `dims` (uniform observations and states, allowed
/// random choices, Gaussian drive actions, rewards in [-1, 1], a few terminations and truncations).
pub fn synthetic_batch(dims: &ModelDims, steps: usize, envs: usize, seed: u64) -> Batch {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let n = steps * envs;
    let (o, s, c, d) = (dims.obs as usize, dims.state as usize, dims.choices as usize, dims.drive as usize);
    let uni = |len: usize, rng: &mut Pcg64Mcg| -> Vec<f32> { (0..len).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let obs = uni(n * o, &mut rng);
    let state = uni(n * s, &mut rng);
    let next_state = uni(n * s, &mut rng);
    let drive = uni(n * d, &mut rng);
    let reward = uni(n, &mut rng);
    let mut mask = vec![1u8; n * c];
    let mut task = vec![0u32; n];
    for i in 0..n {
        for k in 0..c.saturating_sub(1) {
            mask[i * c + k] = u8::from(rng.random_range(0..4) != 0);
        }
        let allowed: Vec<usize> = (0..c).filter(|&k| mask[i * c + k] != 0).collect();
        if !allowed.is_empty() {
            task[i] = allowed[rng.random_range(0..allowed.len())] as u32;
        }
    }
    let logp = (0..n).map(|_| rng.random_range(-4.0..-1.0)).collect();
    let done = (0..n).map(|_| rng.random_range(0..100) == 0).collect();
    let truncated = (0..n).map(|_| rng.random_range(0..200) == 0).collect();
    let steered = (0..n).map(|_| rng.random_range(0..3) != 0).collect();
    Batch {
        steps,
        envs,
        obs,
        state,
        next_state,
        mask,
        task,
        drive,
        steered,
        logp,
        reward,
        done,
        truncated,
        version: vec![0; n],
    }
}

/// Times [`Ppo::update`] on a synthetic batch of `batch` rows: one warm-up update, then `runs` timed
/// ones (every sample stamped with the learner's current version, so none is dropped).
/// The update runs on `device` with its own loss head unless `head` names one. On a GPU the time
/// of an update includes its end: the statistics read back once per update wait for the device.
#[allow(clippy::too_many_arguments)]
pub fn bench_update(
    dims: ModelDims,
    batch: usize,
    epochs: usize,
    minibatches: usize,
    runs: usize,
    device: DeviceChoice,
    head: Option<LossHead>,
) -> Result<BenchResult, LearnerError> {
    let config = PpoConfig { epochs, minibatches, ..PpoConfig::default() };
    let mut ppo = Ppo::new_on(dims, config, 0, device)?;
    if let Some(h) = head {
        ppo.set_loss_head(h);
    }
    let envs = 64.min(batch.max(1));
    let mut b = synthetic_batch(&dims, batch / envs, envs, 1);
    let mut times = Vec::with_capacity(runs);
    let mut cpu = Vec::with_capacity(runs);
    let mut phases: [Vec<f64>; 4] = Default::default();
    for run in 0..=runs {
        b.version.iter_mut().for_each(|v| *v = ppo.version());
        let (t0, c0) = (Instant::now(), process_cpu_s());
        let st = ppo.update(&b)?;
        if run > 0 {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            cpu.push((process_cpu_s() - c0) * 1e3);
            for (p, x) in
                phases.iter_mut().zip([st.time_prepare_ms, st.time_forward_ms, st.time_backward_ms, st.time_step_ms])
            {
                p.push(x);
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let (p50, cpu_p50) = (median(&mut times), median(&mut cpu));
    let [pp, pf, pb, ps] = phases.each_mut().map(median);
    Ok(BenchResult {
        sample_passes_per_s: (b.len() * epochs) as f64 / (p50 / 1e3),
        update_ms_p50: p50,
        update_ms_min: times.first().copied().unwrap_or(f64::NAN),
        update_ms_max: times.last().copied().unwrap_or(f64::NAN),
        update_cpu_ms_p50: cpu_p50,
        sample_passes_per_cpu_s: (b.len() * epochs) as f64 / (cpu_p50 / 1e3),
        prepare_ms_p50: pp,
        forward_ms_p50: pf,
        backward_ms_p50: pb,
        step_ms_p50: ps,
        runs: times.len(),
        batch: b.len(),
        epochs,
        minibatches,
        dims: [dims.obs, dims.state, dims.hidden, dims.choices, dims.drive],
        device: device.to_string(),
        adapter: device::describe(device),
        loss_head: match ppo.loss_head() {
            LossHead::Host => "host".into(),
            LossHead::Tensor => "tensor".into(),
        },
    })
}
