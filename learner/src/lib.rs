//! # sitecrew-learner
//!
//! The learning core of sitecrew's MAPPO learner, on burn 0.22 with autodiff: the flex CPU backend
//! by default, burn's wgpu backend on a Vulkan GPU with the cargo feature `wgpu`.
//!
//! It **receives** a [`ppo::Batch`]: `samples_per_update` (the paper's T^th) time-major rollout
//! samples from the actors — per robot-step the observation, the centralized state before and after
//! the step, the action mask, the sampled task choice and drive action, whether the drive moved the
//! robot, their log-probability under the behaviour policy, the reward, termination/truncation
//! flags and the policy version that acted.
//! It **produces** new weights (the flat `[f32]` of a weights message, in
//! [`sitecrew_ipc_schema::ModelDims::tensors`] order, via [`model::Policy::to_flat`]), per-update
//! statistics ([`ppo::UpdateStats`]) and resumable checkpoints ([`checkpoint`]: one safetensors
//! file with the weights, Adam's moments, the version, the counters and the config).
//!
//! * [`model`]: the shared actor (task logits + drive mean + `log_std`), the centralized critic,
//!   their MAPPO initialisation and the flat weight layout.
//! * [`device`]: the learner's device (`cpu` or `wgpu`) and what is missing when it cannot be
//!   opened.
//! * [`ppo`]: the algorithm — GAE, value normalization, the clipped PPO update with a global-norm
//!   gradient clip, bounded policy lag.
//! * [`ppo_device`]: the same update with every minibatch step on the device (the loss head in
//!   burn ops), for a GPU.
//! * [`imitate`]: behaviour cloning of a demonstrator (the oracle) into the actor and its returns
//!   into the critic, the warm start before PPO.
//! * [`checkpoint`]: the learner's state ↔ a checkpoint (exact resume: weights, Adam moments, value
//!   normalization, version, seed), the file (safetensors), its validation, and finding the latest
//!   checkpoint of a run directory.
//! * [`bench`]: the update benchmark on synthetic batches.
//! * [`batcher`]: chunks off the bus into the next update's batch, with per-actor quotas.
//! * [`gather`]: chunk accounting by `(actor, incarnation, seq)`, the check of every chunk's
//!   payload, and chunk → batch.
//! * [`args`]: the learner process's command line.
//! * [`metrics`]: the typed lines of `metrics.jsonl` and `episodes.jsonl`.
//! * [`process`]: the learner process (rollouts from shared memory, weights back, metrics,
//!   checkpoints, `--resume`).
//! * [`sink`]: the learner's end of the bus without PPO, for the bus benchmarks.

pub mod args;
pub mod batcher;
pub mod bench;
pub mod checkpoint;
pub mod device;
pub mod gather;
pub mod imitate;
pub mod metrics;
pub mod model;
pub mod ppo;
pub mod ppo_device;
pub mod process;
pub mod sink;

/// Everything that can go wrong in the learner core.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The shared-memory bus failed.
    #[error("shared memory: {0}")]
    Ipc(String),
    /// A weights message of the wrong length.
    #[error("weights message has the wrong length: expected {expected} floats, got {got}")]
    WeightsLength {
        /// Floats the layout needs.
        expected: usize,
        /// Floats given.
        got: usize,
    },
    /// An input array of the wrong length.
    #[error("`{field}` has the wrong length: expected {expected}, got {got}")]
    Shape {
        /// The array.
        field: &'static str,
        /// Elements expected.
        expected: usize,
        /// Elements given.
        got: usize,
    },
    /// A batch value out of range (row and reason named).
    #[error("batch row {row}: {reason}")]
    BatchValue {
        /// Row (time-major sample index).
        row: usize,
        /// What is wrong.
        reason: String,
    },
    /// A bad configuration value (key named).
    #[error("config `{key}`: {reason}")]
    Config {
        /// The key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The module does not match the weights layout.
    #[error("layout mismatch: {0}")]
    Layout(String),
    /// A learner state that cannot be restored.
    #[error("learner state: {0}")]
    State(String),
    /// A checkpoint file that cannot be used (file and offending key or tensor named).
    #[error("checkpoint {}: {what}", path.display())]
    Checkpoint {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong, naming the metadata key or tensor.
        what: String,
    },
    /// The device asked for cannot be used (what is missing and how to get it).
    #[error("device: {0}")]
    Device(String),
    /// An error reported by burn (reading tensor data, records).
    #[error("burn: {0}")]
    Backend(String),
}

/// A bus error as a [`LearnerError`].
pub(crate) fn ipc(e: sitecrew_ipc_schema::IpcError) -> LearnerError {
    LearnerError::Ipc(e.to_string())
}
