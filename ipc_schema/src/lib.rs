//! # sitecrew-ipc-schema
//!
//! The message layouts every sitecrew process shares: today the shapes of the MAPPO networks and
//! the order of their parameters in a weights message ([`ModelDims`]), and the schema version that
//! peers compare before they talk. The iceoryx2 services (rollout chunks, weights, episode stats,
//! control) and their per-run names arrive with the actor–learner processes.
//!
//! It receives nothing and produces nothing at run time: it is the contract between processes.

pub mod model;

pub use model::{ModelDims, TENSOR_NAMES, TensorSpec};

/// Version of the shared-memory message layouts. A process refuses a peer whose version differs.
pub const SCHEMA_VERSION: u32 = 1;
