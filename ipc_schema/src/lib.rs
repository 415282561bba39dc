//! # sitecrew-ipc-schema
//!
//! The contract between sitecrew's processes over iceoryx2 shared memory: message layouts, the
//! services that carry them, per-run names and cleanup, and the schema version peers compare
//! before they talk. Actors, the learner and the orchestrator all use this one crate, so every
//! shared type exists once (iceoryx2 refuses two copies of a type as incompatible).
//!
//! | module | service(s) under `sitecrew/<run>/` | direction | delivery |
//! |---|---|---|---|
//! | [`rollout`] | `rollouts` + event `rollouts-ready` | actors → learner | lossless (safe overflow off, backpressure) |
//! | [`weights`] | `weights` + event `weights-ready` | learner → actors | latest wins, history 1 |
//! | [`stats`] | `episodes` | actors → learner / orchestrator | lossless, 256 per actor buffered |
//! | [`control`] | `control` + event `control-ready` | orchestrator → all | latest wins, history 1 |
//! | [`status`] | `status` | actors, learner → orchestrator | latest wins (heartbeats) |
//! | [`request`] | `requests`, `learner-requests` | CLI → orchestrator → learner | request-response, resent until answered |
//!
//! [`wire`] gives the messages as bytes for carrying them between hosts (the bridge): the same
//! `#[repr(C)]` layouts, checked on arrival by the same validation.
//!
//! **What it receives:** a run id (`[a-z0-9-]{1,40}`) and the sizes of the messages
//! ([`RolloutDims`], [`ModelDims`]). **What it produces:** an [`IpcContext`] per process (an
//! iceoryx2 node whose config has the per-run prefix `sc_<run>_`, so two runs or two tests never
//! meet), typed publishers and subscribers for each service that validate every header (schema
//! version, dims, layout hash, length) and report a mismatch as an [`IpcError`] naming the field,
//! and [`cleanup`] / [`leftover_files`] to leave no file of a finished run behind; and [`drive`],
//! the drive action's distribution, which gives a rollout's `logp` its meaning on both sides.
//!
//! The schema version: every service is created with the attribute `sitecrew.schema =
//! SCHEMA_VERSION`, and every message header carries it. A process that opens a service created
//! by a peer of another version, or receives a message from one, gets
//! [`IpcError::Schema`] whose message names both versions ([`check_schema`]).

pub mod control;
pub mod drive;
mod error;
pub mod model;
pub mod request;
pub mod rollout;
pub mod run;
pub mod stats;
pub mod status;
mod wake;
pub mod weights;
pub mod wire;

pub use control::{Command, Control, ControlPublisher, ControlSubscriber};
pub use error::{IpcError, Result, SchemaError, check_schema};
pub use model::{ModelDims, TENSOR_NAMES, Tensor, TensorSpec};
pub use request::{Reply, Request, RequestClient, RequestKind, RequestServer};
pub use rollout::{
    AckKind, ChunkHeader, Field, MAX_CHUNKS_IN_FLIGHT, RolloutArrays, RolloutArraysMut, RolloutChunk, RolloutChunkMut,
    RolloutDims, RolloutLayout, RolloutOptions, RolloutPublisher, RolloutSubscriber, SeqCheck, SeqTracker,
    critic_inputs,
};
pub use run::{
    Channel, CleanupReport, IpcContext, SPOOL_SUFFIX, cleanup, leftover_files, run_config, run_prefix, validate_run_id,
};
pub use stats::{EpisodePublisher, EpisodeStat, EpisodeSubscriber, MAX_ROBOTS, MAX_TERMS};
pub use status::{Heartbeat, StatusPublisher, StatusSubscriber, unix_ns};
pub use wake::{WaitSet, Waiter, Wake, WakeListener};
pub use weights::{WeightsHeader, WeightsPublisher, WeightsSample, WeightsSubscriber};

/// The iceoryx2 this crate is built on, for services it does not wrap.
pub use iceoryx2;

/// Version of the shared-memory message layouts and of what the observations in them mean (the
/// features of `sitecrew_env::layout`). A process refuses a peer whose version differs.
pub const SCHEMA_VERSION: u32 = 10;

/// The schema versions whose observations mean what this build's do: this one and those that
/// differ from it only in how messages are laid out (8: the chunk carried the centralized state
/// once per robot). A checkpoint records the schema version it was trained under, and one of any
/// other is refused: its policy was trained on other observations (9 was given to observations
/// that this build does not have).
pub const SAME_OBSERVATIONS: &[u32] = &[8, SCHEMA_VERSION];

/// Actor ids of joined host `h` start at `h × ACTOR_IDS_PER_HOST`; the learner's own host has
/// ids below it. The learner counts a remote actor's chunk it already had as resent by a bridge
/// (the spool), not as a duplicate.
pub const ACTOR_IDS_PER_HOST: u32 = 1000;

/// Whether `actor_id` is an actor of a joined host.
pub fn is_remote_actor(actor_id: u32) -> bool {
    actor_id >= ACTOR_IDS_PER_HOST
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_schema_names_both_versions() {
        assert!(check_schema(3, 3).is_ok());
        let e = check_schema(1, 2).unwrap_err();
        assert_eq!((e.ours, e.theirs), (1, 2));
        let msg = e.to_string();
        assert!(msg.contains("schema version 1") && msg.contains("schema version 2"), "{msg}");
    }
}
