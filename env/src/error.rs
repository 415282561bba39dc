//! Errors of the simulator crate.

use thiserror::Error;

/// A scenario that could not be read, parsed or accepted.
#[derive(Debug, Error)]
pub enum ScenarioError {
    /// The TOML did not parse (unknown keys land here, with their name and line).
    #[error("{origin}: {message}")]
    Parse {
        /// File path or embedded name.
        origin: String,
        /// The parser's message.
        message: String,
    },
    /// A value is out of range or inconsistent with another.
    #[error("scenario key `{key}`: {reason}")]
    Invalid {
        /// Dotted key path, e.g. `site.obstacles[2].radius`.
        key: String,
        /// Why it was refused.
        reason: String,
    },
    /// Neither an embedded scenario nor a readable file.
    #[error("unknown scenario `{name}`: not a file, and not one of the embedded scenarios ({available})")]
    Unknown {
        /// What was asked for.
        name: String,
        /// The embedded names.
        available: String,
    },
    /// The file could not be read.
    #[error("cannot read scenario file {path}: {message}")]
    Io {
        /// The path.
        path: String,
        /// The OS error.
        message: String,
    },
}

/// Errors of building or driving an environment.
#[derive(Debug, Error)]
pub enum EnvError {
    /// The scenario was refused.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// A buffer handed to `reset`/`step` has the wrong length.
    #[error("buffer `{name}` has {got} elements, expected {expected}")]
    BufferSize {
        /// Which buffer.
        name: &'static str,
        /// Its length.
        got: usize,
        /// The length the layout needs.
        expected: usize,
    },
}
