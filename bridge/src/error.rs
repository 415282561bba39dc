//! The bridge's errors.

use sitecrew_ipc_schema::IpcError;

/// A failure of the bridge; every message names what failed and where.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// A Zenoh operation failed.
    #[error("zenoh: cannot {what}: {message}")]
    Zenoh {
        /// What was being done.
        what: String,
        /// Zenoh's message.
        message: String,
    },
    /// No session with the learner's side: nobody listens there, or it did not let us in.
    #[error("cannot connect to {endpoint}: {why} (zenoh: {message})")]
    Connect {
        /// The endpoint.
        endpoint: String,
        /// Which of the usual causes it is, as far as can be told.
        why: String,
        /// Zenoh's message.
        message: String,
    },
    /// The key file is missing, unreadable, malformed or readable by others.
    #[error("key file {path}: {reason}")]
    Key {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The learner's host refused to let this host join.
    #[error("the run refused this host: {0}")]
    Refused(String),
    /// The handshake did not complete (no answer, an answer that does not decode).
    #[error("join handshake: {0}")]
    Handshake(String),
    /// `sitecrew scale --host` did not get its host scaled.
    #[error("scale: {0}")]
    Scale(String),
    /// A file of the bridge's own (the spool) could not be used.
    #[error("{0}")]
    Io(String),
    /// The local iceoryx2 bus failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
}

impl BridgeError {
    /// A Zenoh error while doing `what`.
    pub fn zenoh(what: impl Into<String>, e: impl std::fmt::Display) -> Self {
        BridgeError::Zenoh { what: what.into(), message: e.to_string() }
    }
}

/// The bridge's result.
pub type Result<T, E = BridgeError> = std::result::Result<T, E>;
