//! # sitecrew-bridge
//!
//! Carries a run's messages between hosts over Zenoh, so that actors on other machines feed one
//! learner. Each host keeps its own iceoryx2 bus and its zero-copy path; only the link between
//! hosts goes over the network, and a remote actor is, to the learner, an actor.
//!
//! **What it receives.** On the learner's host ([`listen`]): the run's iceoryx2 services (weights
//! and control out), a Zenoh endpoint to listen on, the run's key file ([`key`]) and what a
//! joining host needs to act in the run ([`handshake::RunInfo`]). On a joined host ([`remote`]):
//! the endpoint to connect to, the key file, and the joined host's own iceoryx2 bus, where its
//! actors publish their chunks and episodes as they do on the learner's.
//!
//! **What it produces.** On the learner's host, every chunk and episode of a joined host's
//! actors, republished on the learner's bus unchanged (actor, incarnation, `seq` and policy
//! versions as the actor wrote them; the learner checks them as it checks a local actor's); on a
//! joined host, the learner's weights (once per host) and control commands, republished on its
//! local bus, where its actors read them in place.
//!
//! **How it behaves.**
//! - *Lossless with backpressure.* Zenoh carries data reliably in order, and every publisher
//!   blocks instead of dropping when the link is congested (`CongestionControl::Block`). The
//!   learner's side hands a chunk to the learner's bus with the bus's own lossless backpressure,
//!   and the Zenoh thread that delivered it waits for room in a bounded [`crossbeam_channel`]
//!   meanwhile; so a slow learner slows the remote actors down instead of losing their chunks.
//! - *Nobody gets in who should not.* Zenoh's user/password authentication with the run's key
//!   (written with mode 0600 into the run directory); then a versioned handshake
//!   ([`handshake`], bincode over serde) refuses a host of another `SCHEMA_VERSION` or bridge
//!   protocol with a message naming both.
//! - *Checked on arrival.* The wire format is the `#[repr(C)]` messages of `sitecrew-ipc-schema`
//!   as bytes ([`sitecrew_ipc_schema::wire`]); a frame that fails the same validation a local
//!   message would is counted and dropped, never passed on, and never stops the bridge.
//!
//! | key under `sitecrew/` | direction | what |
//! |---|---|---|
//! | `join` | joiner → learner host (query) | [`handshake::JoinRequest`] → [`handshake::JoinReply`] |
//! | `<run>/up/<host>/rollout` | joined host → learner host | `ChunkHeader` bytes + payload bytes |
//! | `<run>/up/<host>/episode` | joined host → learner host | `EpisodeStat` bytes |
//! | `<run>/down/weights` | learner host → every joined host | `WeightsHeader` bytes + policy bytes |
//! | `<run>/down/control` | learner host → every joined host | `Control` bytes |
//! | `<run>/alive/learner` | liveliness token of the learner's side | |

mod error;
pub mod handshake;
pub mod key;
pub mod link;
pub mod listen;
pub mod remote;
pub mod spool;

pub use error::{BridgeError, Result};

/// Version of the bridge's own protocol (the handshake and the key layout). A joiner of another
/// version is refused.
pub const BRIDGE_VERSION: u32 = 1;

/// What a bridge counted, for its log and its tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BridgeCounts {
    /// Rollout chunks passed on.
    pub chunks: u64,
    /// Episode stats passed on.
    pub episodes: u64,
    /// Weights versions passed on.
    pub weights: u64,
    /// Control commands passed on.
    pub controls: u64,
    /// Frames refused on arrival (wrong size, failed validation).
    pub rejected: u64,
    /// Chunks sent again from the spool (see [`spool`]) after a bridge started anew.
    pub resent: u64,
}
