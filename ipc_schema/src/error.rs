//! Errors of the IPC layer, written by hand (the crate depends on iceoryx2 only).

use std::fmt;

/// A peer speaks another version of the shared-memory message layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SchemaError {
    /// The version this process was built with.
    pub ours: u32,
    /// The version its peer announced (in a service attribute or a message header).
    pub theirs: u32,
}

impl fmt::Display for SchemaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "IPC schema version mismatch: this process speaks schema version {}, its peer speaks schema version {}; \
             rebuild both from the same sitecrew-ipc-schema",
            self.ours, self.theirs
        )
    }
}

impl std::error::Error for SchemaError {}

/// Refuses a peer whose schema version differs from ours; the error names both versions.
pub fn check_schema(ours: u32, theirs: u32) -> Result<(), SchemaError> {
    if ours == theirs { Ok(()) } else { Err(SchemaError { ours, theirs }) }
}

/// Everything that can go wrong on the IPC layer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum IpcError {
    /// A run id that is not `[a-z0-9-]{1,40}`.
    InvalidRunId {
        /// The run id as given.
        run: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// The peer speaks another schema version.
    Schema {
        /// The service where the mismatch was seen.
        service: String,
        /// Both versions.
        error: SchemaError,
    },
    /// A received message (rollout chunk, weights, stats) whose header disagrees with what this end
    /// expects: the field is named, with the expected and the received value.
    InvalidMessage {
        /// `"rollout chunk"`, `"weights"`, ...
        message: &'static str,
        /// The header field (or `"payload length"`).
        field: &'static str,
        /// What this end expects.
        expected: u64,
        /// What arrived.
        got: u64,
    },
    /// A received message with a value no sender of ours writes (a NaN, a negative duration):
    /// the field is named, with the value.
    InvalidValue {
        /// `"episode stat"`, ...
        message: &'static str,
        /// The field.
        field: &'static str,
        /// What arrived, printed.
        value: String,
    },
    /// Dimensions that cannot describe a message (e.g. more robots than the stats record holds).
    InvalidDims {
        /// What is wrong.
        reason: String,
    },
    /// An iceoryx2 call failed. `op` says what we tried, `detail` is iceoryx2's error.
    Iceoryx {
        /// What was being done, e.g. `open service sitecrew/r1/rollouts`.
        op: String,
        /// The iceoryx2 error (Debug form, which names the variant).
        detail: String,
    },
    /// Every connection that has a chunk waiting has already lent its most (the receiver holds
    /// them): release one before receiving more.
    BorrowLimit,
    /// A wait was interrupted by a signal (SIGINT/SIGTERM).
    Interrupted,
    /// A wait for a peer ran out of time.
    Timeout {
        /// What was awaited.
        what: String,
    },
}

impl IpcError {
    pub(crate) fn ipc(op: impl Into<String>, e: impl fmt::Debug) -> Self {
        IpcError::Iceoryx { op: op.into(), detail: format!("{e:?}") }
    }
}

impl fmt::Display for IpcError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IpcError::InvalidRunId { run, reason } => write!(f, "invalid run id {run:?}: {reason}"),
            IpcError::Schema { service, error } => write!(f, "service {service}: {error}"),
            IpcError::InvalidMessage { message, field, expected, got } => {
                write!(f, "invalid {message}: {field} is {got}, expected {expected}")
            }
            IpcError::InvalidValue { message, field, value } => write!(f, "invalid {message}: {field} is {value}"),
            IpcError::InvalidDims { reason } => write!(f, "invalid dims: {reason}"),
            IpcError::Iceoryx { op, detail } => write!(f, "iceoryx2: could not {op}: {detail}"),
            IpcError::BorrowLimit => write!(f, "every waiting connection has lent its most chunks; release one first"),
            IpcError::Interrupted => write!(f, "interrupted by a signal"),
            IpcError::Timeout { what } => write!(f, "timed out waiting for {what}"),
        }
    }
}

impl std::error::Error for IpcError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            IpcError::Schema { error, .. } => Some(error),
            _ => None,
        }
    }
}

impl From<SchemaError> for IpcError {
    fn from(error: SchemaError) -> Self {
        IpcError::Schema { service: "(message header)".into(), error }
    }
}

/// Result of the IPC layer.
pub type Result<T, E = IpcError> = std::result::Result<T, E>;
