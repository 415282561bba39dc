//! Exact resume at the learner level: N updates, a checkpoint written to disk and read back into
//! a fresh `Ppo`, M more updates — bit for bit the same weights, Adam moments and step counts,
//! value-normalization statistics and update statistics as N + M updates in one go.

use sitecrew_ipc_schema::ModelDims;
use sitecrew_learner::bench::synthetic_batch;
use sitecrew_learner::checkpoint::{self, Counters};
use sitecrew_learner::ppo::{Batch, Ppo, PpoConfig, UpdateStats};

const N: usize = 3;
const M: usize = 3;

fn dims() -> ModelDims {
    ModelDims { obs: 6, state: 9, hidden: 16, choices: 4, drive: 2 }
}

/// The fixed batch of update `k`, its rows stamped with the learner's version (a mix of lags).
fn batch(k: usize, version: u64) -> Batch {
    let mut b = synthetic_batch(&dims(), 8, 24, 100 + k as u64);
    for (i, v) in b.version.iter_mut().enumerate() {
        *v = version.saturating_sub((i % 3) as u64);
    }
    b
}

fn untimed(s: UpdateStats) -> UpdateStats {
    UpdateStats {
        time_total_ms: 0.0,
        time_prepare_ms: 0.0,
        time_forward_ms: 0.0,
        time_backward_ms: 0.0,
        time_step_ms: 0.0,
        ..s
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn run(ppo: &mut Ppo, updates: std::ops::Range<usize>) -> Vec<UpdateStats> {
    updates.map(|k| untimed(ppo.update(&batch(k, ppo.version())).unwrap())).collect()
}

#[test]
fn n_updates_save_load_m_updates_equals_n_plus_m_bitwise() {
    // Value clipping, Huber loss, value norm, gradient clipping and lag all on; 3 epochs × 3
    // minibatches so Adam takes 9 steps per update.
    let config = PpoConfig { epochs: 3, minibatches: 3, max_grad_norm: Some(0.5), max_lag: 1, ..PpoConfig::default() };
    let seed = 42;

    let mut straight = Ppo::new(dims(), config.clone(), seed).unwrap();
    let stats_straight = run(&mut straight, 0..N + M);

    let mut first = Ppo::new(dims(), config.clone(), seed).unwrap();
    let mut stats = run(&mut first, 0..N);
    let dir = std::env::temp_dir().join(format!("sitecrew-resume-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let counters = Counters { updates: N as u64, samples: 1234, ..Counters::default() };
    let path = checkpoint::save_in(&dir, &first.to_checkpoint(counters.clone()).unwrap()).unwrap();
    assert_eq!(path.file_name().unwrap(), "checkpoint-000003.safetensors");
    assert_eq!(checkpoint::latest_in(&dir).unwrap().unwrap(), dir.join(checkpoint::LATEST));
    drop(first);

    let ckpt = checkpoint::read(&dir.join(checkpoint::LATEST)).unwrap();
    assert_eq!((ckpt.meta.policy_version, ckpt.meta.rng_seed, &ckpt.meta.counters), (N as u64, seed, &counters));
    assert_eq!(ckpt.adam.steps, vec![9 * N as u64; 15]);
    let mut resumed = Ppo::from_checkpoint(&ckpt).unwrap();
    stats.extend(run(&mut resumed, N..N + M));

    assert_eq!(resumed.version(), straight.version());
    assert_eq!(bits(&resumed.weights()), bits(&straight.weights()), "weights diverged");
    let (a, b) = (resumed.adam_state().unwrap(), straight.adam_state().unwrap());
    assert!(a.bitwise_eq(&b), "Adam moments diverged");
    assert_eq!(a.steps, vec![9 * (N + M) as u64; 15]);
    let (va, vb) = (resumed.value_norm(), straight.value_norm());
    assert_eq!(
        [va.running_mean, va.running_mean_sq, va.debias].map(f64::to_bits),
        [vb.running_mean, vb.running_mean_sq, vb.debias].map(f64::to_bits)
    );
    assert_eq!(stats, stats_straight, "update statistics diverged");
    // From version 2 on some rows are 2 versions old and dropped (max_lag 1): lag handling is in.
    assert!(stats.iter().skip(2).all(|s| s.samples_dropped > 0));

    // The checkpoints written after both runs hold the same (the safetensors crate orders the
    // metadata by a HashMap, so the bytes may differ in the order of the header's keys).
    let (da, db) = (dir.join("a.safetensors"), dir.join("b.safetensors"));
    checkpoint::write(&da, &resumed.to_checkpoint(Counters::default()).unwrap()).unwrap();
    checkpoint::write(&db, &straight.to_checkpoint(Counters::default()).unwrap()).unwrap();
    let (ca, cb) = (checkpoint::read(&da).unwrap(), checkpoint::read(&db).unwrap());
    assert!(ca.meta == cb.meta && bits(&ca.weights) == bits(&cb.weights) && ca.adam.bitwise_eq(&cb.adam));

    // Without the Adam moments the continuation is not the same: the test can fail.
    let mut no_adam = Ppo::from_checkpoint(&checkpoint::Checkpoint {
        adam: sitecrew_learner::checkpoint::AdamState::empty(&dims()),
        ..ckpt.clone()
    })
    .unwrap();
    run(&mut no_adam, N..N + M);
    assert_ne!(bits(&no_adam.weights()), bits(&straight.weights()));
    std::fs::remove_dir_all(dir).ok();
}
