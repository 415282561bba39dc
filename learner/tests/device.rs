//! The update off the host head agrees with it: the tensor loss head (every minibatch step in burn
//! ops, `ppo_device.rs`) on the CPU, and — with the `wgpu` feature and a Vulkan adapter — the
//! whole update on wgpu, against the host head on flex, from the same batch and seed. Compared:
//! the weights after the update, its losses and gradient norms, within 1e-4 (absolute plus
//! relative: GPU exp/log are not exact to the last bit). A checkpoint written on one device
//! continues on the other.
//!
//! Without an adapter the wgpu test says it is skipped and passes, unless
//! `SITECREW_REQUIRE_VULKAN=1` is set (CI installs Mesa's lavapipe and sets it).

use sitecrew_ipc_schema::ModelDims;
use sitecrew_learner::bench::synthetic_batch;
use sitecrew_learner::checkpoint::Counters;
use sitecrew_learner::device::DeviceChoice;
use sitecrew_learner::ppo::{Batch, LossHead, Ppo, PpoConfig, UpdateStats};

fn dims() -> ModelDims {
    ModelDims { obs: 12, state: 20, hidden: 32, choices: 5, drive: 2 }
}

/// A batch whose drive actions are partly at the ±1 bounds (the clipped-action likelihood's
/// ln Φ branch), with behaviour log-probabilities far from the policy's (both clip branches).
fn batch() -> Batch {
    let mut b = synthetic_batch(&dims(), 16, 32, 5);
    for (i, a) in b.drive.iter_mut().enumerate() {
        match i % 7 {
            0 => *a = 1.0,
            3 => *a = -1.0,
            _ => {}
        }
    }
    b
}

fn config() -> PpoConfig {
    PpoConfig { epochs: 3, minibatches: 4, huber_delta: Some(1.0), value_clip: Some(0.2), ..PpoConfig::default() }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-4 + 1e-4 * b.abs()
}

/// Asserts that two learners hold the same weights and gave the same statistics.
fn assert_agree(what: &str, a: &Ppo, b: &Ppo, sa: &UpdateStats, sb: &UpdateStats) {
    let (wa, wb) = (a.weights(), b.weights());
    assert_eq!(wa.len(), wb.len());
    let worst = wa
        .iter()
        .zip(&wb)
        .map(|(x, y)| ((*x - *y).abs(), *x, *y))
        .fold((0.0f32, 0.0, 0.0), |m, e| if e.0 > m.0 { e } else { m });
    for (i, (x, y)) in wa.iter().zip(&wb).enumerate() {
        assert!(close(*x as f64, *y as f64), "{what}: weight {i}: {x} vs {y} (largest gap {worst:?})");
    }
    for (name, x, y) in [
        ("policy_loss", sa.policy_loss, sb.policy_loss),
        ("value_loss", sa.value_loss, sb.value_loss),
        ("entropy", sa.entropy, sb.entropy),
        ("entropy_choice", sa.entropy_choice, sb.entropy_choice),
        ("approx_kl", sa.approx_kl, sb.approx_kl),
        ("clip_fraction", sa.clip_fraction, sb.clip_fraction),
        ("grad_norm", sa.grad_norm, sb.grad_norm),
        ("grad_norm_actor", sa.grad_norm_actor, sb.grad_norm_actor),
        ("grad_norm_critic", sa.grad_norm_critic, sb.grad_norm_critic),
        ("grad_clipped_fraction", sa.grad_clipped_fraction, sb.grad_clipped_fraction),
    ] {
        assert!(close(x as f64, y as f64), "{what}: {name}: {x} vs {y}");
    }
    assert_eq!(sa.steps, sb.steps, "{what}: minibatch steps");
    assert!(sa.clip_fraction > 0.0, "{what}: the batch reaches the surrogate's clip ({})", sa.clip_fraction);
}

#[test]
fn the_tensor_loss_head_gives_the_host_heads_update_on_the_cpu() {
    let b = batch();
    let mut host = Ppo::new(dims(), config(), 9).unwrap();
    let mut tensor = Ppo::new(dims(), config(), 9).unwrap();
    tensor.set_loss_head(LossHead::Tensor);
    assert_eq!(host.loss_head(), LossHead::Host);
    for k in 0..2 {
        let (sh, st) = (host.update(&b).unwrap(), tensor.update(&b).unwrap());
        assert_agree(&format!("flex, update {k}"), &host, &tensor, &sh, &st);
    }
}

#[test]
fn the_whole_update_on_wgpu_matches_the_cpu() {
    let required = std::env::var("SITECREW_REQUIRE_VULKAN").is_ok_and(|v| v == "1");
    let mut gpu = match Ppo::new_on(dims(), config(), 9, DeviceChoice::Wgpu) {
        Ok(p) => p,
        Err(e) if !required => {
            eprintln!("skipped (set SITECREW_REQUIRE_VULKAN=1 to require it): {e}");
            return;
        }
        Err(e) => panic!("SITECREW_REQUIRE_VULKAN=1 but {e}"),
    };
    eprintln!("device: {}", sitecrew_learner::device::describe(DeviceChoice::Wgpu));
    assert_eq!(gpu.loss_head(), LossHead::Tensor);
    let b = batch();
    let mut cpu = Ppo::new(dims(), config(), 9).unwrap();
    assert_eq!(gpu.weights(), cpu.weights(), "one seed, the same initial weights on both devices");
    let (sc, sg) = (cpu.update(&b).unwrap(), gpu.update(&b).unwrap());
    assert_agree("wgpu vs flex", &cpu, &gpu, &sc, &sg);

    // A checkpoint written on the GPU continues on the CPU, and the other way round.
    let from_gpu = Ppo::from_checkpoint(&gpu.to_checkpoint(Counters::default()).unwrap()).unwrap();
    assert_eq!(from_gpu.weights(), gpu.weights(), "GPU checkpoint → CPU: bit for bit");
    let mut to_gpu =
        Ppo::from_checkpoint_on(&cpu.to_checkpoint(Counters::default()).unwrap(), DeviceChoice::Wgpu).unwrap();
    assert_eq!(to_gpu.weights(), cpu.weights(), "CPU checkpoint → GPU: bit for bit");
    let (sc, sg) = (cpu.update(&b).unwrap(), to_gpu.update(&b).unwrap());
    assert_agree("second update, resumed on wgpu", &cpu, &to_gpu, &sc, &sg);
}
