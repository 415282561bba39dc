//! # sitecrew-ipc-schema
//!
//! The message types every sitecrew process shares over iceoryx2 shared memory: rollout chunks,
//! weights, episode stats and control messages, their service names under a per-run prefix, and
//! the schema version that peers compare before they talk.
//!
//! Status: the workspace skeleton. The messages arrive with the actor–learner issue; until then
//! this crate only fixes the schema version that every later process will announce.

/// Version of the shared-memory message layouts. A process refuses a peer whose version differs.
pub const SCHEMA_VERSION: u32 = 1;
