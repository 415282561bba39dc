//! Per-run isolation: the iceoryx2 config prefix, service names, cleanup and a leftover-file scan.
//!
//! Every run (and every test) has a run id `[a-z0-9-]{1,40}`. Its processes build their iceoryx2
//! nodes from a [`Config`] cloned from the global one with `global.prefix = "sc_<run>_"`, so every
//! file iceoryx2 creates (shared memory in `/dev/shm`, static service and node records under
//! `/tmp/iceoryx2/`) carries that prefix, and two runs on one machine never see each other's
//! services or nodes. Service names also carry the run: `sitecrew/<run>/<channel>`.

use std::path::{Path, PathBuf};

use iceoryx2::config::Config;
use iceoryx2::node::NodeState;
use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};

use crate::SCHEMA_VERSION;
use crate::error::{IpcError, Result, check_schema};

/// Longest run id.
pub const MAX_RUN_ID_LEN: usize = 40;

/// Service attribute that carries the schema version of the process that created a service.
pub const SCHEMA_ATTRIBUTE: &str = "sitecrew.schema";

/// Where shared-memory segments live on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// The end of the name of a joined host's bridge spool in [`SHM_DIR`] (after the run's prefix):
/// [`cleanup`] removes it with the run's other files once no process of the run is alive.
pub const SPOOL_SUFFIX: &str = "bridge.spool";

/// The channels of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    /// Publish-subscribe, actors → learner: rollout chunks ([`crate::rollout`]).
    Rollouts,
    /// Event, actors → learner: a chunk was sent, or a new actor waits to be connected.
    RolloutsReady,
    /// Publish-subscribe, learner → actors: "I have connected to publisher X" (lossless handshake).
    RolloutsAck,
    /// Publish-subscribe, learner → actors: policy weights ([`crate::weights`]).
    Weights,
    /// Event, learner → actors: new weights were published.
    WeightsReady,
    /// Publish-subscribe, actors → learner/orchestrator: finished episodes ([`crate::stats`]).
    Episodes,
    /// Publish-subscribe, orchestrator → everyone: stop, pause, resume ([`crate::control`]).
    Control,
    /// Event, orchestrator → everyone: a control command was sent.
    ControlReady,
    /// Publish-subscribe, actors and learner → orchestrator: heartbeats ([`crate::status`]).
    Status,
    /// Request-response, `sitecrew scale`/`swap` → orchestrator ([`crate::request`]).
    Requests,
    /// Request-response, orchestrator → learner: swap in a checkpoint ([`crate::request`]).
    LearnerRequests,
    /// Event, clients → the orchestrator: a request was sent on [`Channel::Requests`].
    RequestsReady,
    /// Event, the orchestrator → the learner: a request was sent on [`Channel::LearnerRequests`].
    LearnerRequestsReady,
}

impl Channel {
    /// Every channel.
    pub const ALL: [Channel; 13] = [
        Channel::Rollouts,
        Channel::RolloutsReady,
        Channel::RolloutsAck,
        Channel::Weights,
        Channel::WeightsReady,
        Channel::Episodes,
        Channel::Control,
        Channel::ControlReady,
        Channel::Status,
        Channel::Requests,
        Channel::LearnerRequests,
        Channel::RequestsReady,
        Channel::LearnerRequestsReady,
    ];

    /// The last part of its service name.
    pub fn name(self) -> &'static str {
        match self {
            Channel::Rollouts => "rollouts",
            Channel::RolloutsReady => "rollouts-ready",
            Channel::RolloutsAck => "rollouts-ack",
            Channel::Weights => "weights",
            Channel::WeightsReady => "weights-ready",
            Channel::Episodes => "episodes",
            Channel::Control => "control",
            Channel::ControlReady => "control-ready",
            Channel::Status => "status",
            Channel::Requests => "requests",
            Channel::LearnerRequests => "learner-requests",
            Channel::RequestsReady => "requests-ready",
            Channel::LearnerRequestsReady => "learner-requests-ready",
        }
    }
}

/// Checks a run id: 1 to 40 characters of `[a-z0-9-]`.
pub fn validate_run_id(run: &str) -> Result<()> {
    let bad = |reason| Err(IpcError::InvalidRunId { run: run.to_string(), reason });
    if run.is_empty() {
        return bad("it is empty");
    }
    if run.len() > MAX_RUN_ID_LEN {
        return bad("it is longer than 40 characters");
    }
    if !run.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-') {
        return bad("only a-z, 0-9 and '-' are allowed");
    }
    Ok(())
}

/// The iceoryx2 file prefix of a run: `sc_<run>_`. Run ids hold no `_`, so no run's prefix is a
/// prefix of another's.
pub fn run_prefix(run: &str) -> Result<String> {
    validate_run_id(run)?;
    Ok(format!("sc_{run}_"))
}

/// The service name of a channel of a run: `sitecrew/<run>/<channel>`.
pub fn service_name(run: &str, channel: Channel) -> Result<String> {
    validate_run_id(run)?;
    Ok(format!("sitecrew/{run}/{}", channel.name()))
}

/// The iceoryx2 config of a run: the global config (from `config/iceoryx2.toml` etc. when there
/// is one, else the defaults) with `global.prefix` set to [`run_prefix`].
pub fn run_config(run: &str) -> Result<Config> {
    let prefix = run_prefix(run)?;
    // iceoryx2 logs to stdout, and warns there that no config file was found; keep stdout for
    // the programs' own output unless IOX2_LOG_LEVEL asks for more.
    static QUIET: std::sync::Once = std::sync::Once::new();
    QUIET.call_once(|| iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error));
    let mut config = Config::global_config().clone();
    config.global.prefix =
        FileName::new(prefix.as_bytes()).map_err(|e| IpcError::ipc(format!("use prefix {prefix}"), e))?;
    Ok(config)
}

/// One process's (or one thread's) handle on a run: its config and an iceoryx2 node.
///
/// iceoryx2's `ipc::Service` ports are not `Send`: give every thread its own context.
#[derive(Debug)]
pub struct IpcContext {
    run: String,
    config: Config,
    node: Node<ipc::Service>,
    schema_version: u32,
}

impl IpcContext {
    /// A context for `run`, with a node that installs no signal handlers (SIGINT and SIGTERM keep
    /// their default action; stop processes through [`crate::control`]).
    pub fn new(run: &str) -> Result<Self> {
        Self::with_signal_handling(run, SignalHandlingMode::Disabled)
    }

    /// A context whose node handles SIGINT/SIGTERM the iceoryx2 way: a [`crate::WaitSet`] wait
    /// then ends with [`IpcError::Interrupted`] at a termination request (other waits go on).
    pub fn with_signal_handling(run: &str, mode: SignalHandlingMode) -> Result<Self> {
        let config = run_config(run)?;
        let node = NodeBuilder::new()
            .config(&config)
            .signal_handling_mode(mode)
            .create::<ipc::Service>()
            .map_err(|e| IpcError::ipc(format!("create a node for run {run}"), e))?;
        restrict_to_owner(run);
        Ok(Self { run: run.to_string(), config, node, schema_version: SCHEMA_VERSION })
    }

    /// Pretends to speak another schema version (tests of the mismatch path only).
    #[doc(hidden)]
    pub fn with_schema_version(mut self, version: u32) -> Self {
        self.schema_version = version;
        self
    }

    /// The run id.
    pub fn run(&self) -> &str {
        &self.run
    }

    /// The schema version this context announces ([`SCHEMA_VERSION`]).
    pub fn schema_version(&self) -> u32 {
        self.schema_version
    }

    /// The run's iceoryx2 config.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The iceoryx2 node, for services this crate does not wrap.
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    /// The service name of one of the run's channels.
    pub fn service_name(&self, channel: Channel) -> String {
        format!("sitecrew/{}/{}", self.run, channel.name())
    }

    pub(crate) fn iox_service_name(&self, channel: Channel) -> Result<ServiceName> {
        let name = self.service_name(channel);
        ServiceName::new(&name).map_err(|e| IpcError::ipc(format!("use service name {name}"), e))
    }

    /// Before opening `channel`: when the service exists, its creator's schema version (a service
    /// attribute) must equal ours; the error names both.
    pub(crate) fn check_peer_schema(&self, channel: Channel, pattern: MessagingPattern) -> Result<()> {
        let name = self.iox_service_name(channel)?;
        let details = <ipc::Service as Service>::details(&name, &self.config, pattern)
            .map_err(|e| IpcError::ipc(format!("read the details of service {name}"), e))?;
        let Some(details) = details else { return Ok(()) };
        let key = schema_key()?;
        let Some(value) = details.static_details.attributes().key_value(&key, 0) else {
            return Err(IpcError::InvalidMessage {
                message: "service attributes",
                field: "sitecrew.schema (missing)",
                expected: self.schema_version as u64,
                got: 0,
            });
        };
        let text = value.to_string();
        let theirs: u32 = text.trim().parse().map_err(|_| IpcError::Iceoryx {
            op: format!("read the schema attribute of service {name}"),
            detail: format!("not a number: {text:?}"),
        })?;
        check_schema(self.schema_version, theirs)
            .map_err(|error| IpcError::Schema { service: self.service_name(channel), error })
    }

    /// The attribute requirement every service of the run is created with and opened against.
    pub(crate) fn schema_verifier(&self) -> Result<AttributeVerifier> {
        let value = AttributeValue::try_from(self.schema_version.to_string().as_str())
            .map_err(|e| IpcError::ipc("make the schema attribute", e))?;
        AttributeVerifier::new()
            .require(&schema_key()?, &value)
            .map_err(|e| IpcError::ipc("make the schema attribute", e))
    }
}

fn schema_key() -> Result<AttributeKey> {
    AttributeKey::try_from(SCHEMA_ATTRIBUTE).map_err(|e| IpcError::ipc("make the schema attribute key", e))
}

/// What [`cleanup`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Dead nodes (crashed processes) whose resources were removed.
    pub dead_nodes_removed: usize,
    /// Dead nodes whose removal failed (another process is removing them, or permissions).
    pub dead_nodes_failed: usize,
    /// Nodes of the run that are still alive (their files are left alone).
    pub alive_nodes: usize,
    /// Files removed by hand: the per-prefix `…global_mgmt` segment iceoryx2 leaves after a
    /// clean exit (only when no node of the run is alive).
    pub files_removed: Vec<PathBuf>,
}

/// Removes what a run left behind: the resources of its dead nodes (iceoryx2's own stale-resource
/// cleanup) and, once no node of the run is alive, the `/dev/shm/<prefix>…global_mgmt` segment
/// iceoryx2 keeps for every prefix even after a clean exit. Call it when a run ends (the
/// orchestrator) or at the end of a test; the processes of the run must have been reaped.
pub fn cleanup(run: &str) -> Result<CleanupReport> {
    let config = run_config(run)?;
    let mut report = CleanupReport::default();
    Node::<ipc::Service>::list(&config, |state| {
        match state {
            NodeState::Alive(_) => report.alive_nodes += 1,
            NodeState::Dead(view) => match view.try_remove_stale_resources() {
                Ok(()) => report.dead_nodes_removed += 1,
                Err(_) => report.dead_nodes_failed += 1,
            },
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => {}
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::ipc(format!("list the nodes of run {run}"), e))?;
    if report.alive_nodes == 0 {
        let prefix = run_prefix(run)?;
        for path in files_with_prefix(Path::new(SHM_DIR), &prefix, false) {
            let ours = path
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.ends_with("global_mgmt") || n.ends_with(SPOOL_SUFFIX));
            if ours && std::fs::remove_file(&path).is_ok() {
                report.files_removed.push(path);
            }
        }
    }
    Ok(report)
}

/// Cleans up every run on this machine that no live process uses any more (all its processes
/// were SIGKILLed, so nobody ran [`cleanup`]): finds the run ids in the names of `/dev/shm` and
/// iceoryx2 files with the `sc_<run>_` prefix, and for each whose nodes are all dead, runs
/// [`cleanup`]. Returns the runs cleaned.
pub fn cleanup_stale_runs() -> Result<Vec<String>> {
    let mut runs: Vec<String> = Vec::new();
    let root = iceoryx2_root("probe")?;
    let mut names = files_with_prefix(Path::new(SHM_DIR), "sc_", false);
    names.extend(files_with_prefix(&root, "sc_", true));
    for path in names {
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else { continue };
        let Some(run) = name.strip_prefix("sc_").and_then(|r| r.split('_').next()) else { continue };
        if validate_run_id(run).is_ok() && !runs.iter().any(|r| r == run) {
            runs.push(run.to_string());
        }
    }
    let mut cleaned = Vec::new();
    for run in runs {
        let config = run_config(&run)?;
        let mut alive = 0;
        Node::<ipc::Service>::list(&config, |state| {
            if matches!(state, NodeState::Alive(_)) {
                alive += 1;
            }
            CallbackProgression::Continue
        })
        .map_err(|e| IpcError::ipc(format!("list the nodes of run {run}"), e))?;
        if alive == 0 {
            cleanup(&run)?;
            cleaned.push(run);
        }
    }
    Ok(cleaned)
}

/// The iceoryx2 root directory of the run's config (`/tmp/iceoryx2/` by default).
pub fn iceoryx2_root(run: &str) -> Result<PathBuf> {
    let config = run_config(run)?;
    Ok(PathBuf::from(config.global.root_path().to_string()))
}

/// Every file or directory whose name starts with the run's prefix in `/dev/shm` and anywhere
/// under the iceoryx2 root directory: empty once a run is over and [`cleanup`] has run.
pub fn leftover_files(run: &str) -> Result<Vec<PathBuf>> {
    let prefix = run_prefix(run)?;
    let mut out = files_with_prefix(Path::new(SHM_DIR), &prefix, false);
    out.extend(files_with_prefix(&iceoryx2_root(run)?, &prefix, true));
    out.sort();
    Ok(out)
}

/// Makes the run's `/dev/shm` files owner-only (0600). iceoryx2 0.10 creates them so, except the
/// node's global management segment (`…node.<version>.global_mgmt`), which it creates 0666: any
/// user could write it. Every process of a run is the same user's, so owner-only costs nothing.
/// A file that vanishes meanwhile (another process's cleanup) or is another user's is left alone.
fn restrict_to_owner(run: &str) {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    // The process's own user: the owner of its /proc entry.
    let Ok(me) = std::fs::metadata("/proc/self").map(|m| m.uid()) else { return };
    for path in files_with_prefix(Path::new(SHM_DIR), &format!("sc_{run}_"), false) {
        let Ok(meta) = std::fs::metadata(&path) else { continue };
        if meta.uid() == me && meta.permissions().mode() & 0o077 != 0 {
            let _ = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600));
        }
    }
}

fn files_with_prefix(dir: &Path, prefix: &str, recurse: bool) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else { return out };
    for entry in entries.flatten() {
        let path = entry.path();
        let matches = entry.file_name().to_str().is_some_and(|n| n.starts_with(prefix));
        if matches {
            out.push(path.clone());
        }
        if recurse && !matches && entry.file_type().is_ok_and(|t| t.is_dir()) {
            out.extend(files_with_prefix(&path, prefix, true));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_ids_are_validated() {
        assert!(validate_run_id("run-01").is_ok());
        assert!(validate_run_id(&"a".repeat(40)).is_ok());
        for bad in ["", "Run", "a_b", "a/b", "a b", &"a".repeat(41)] {
            let err = validate_run_id(bad).unwrap_err();
            assert!(matches!(err, IpcError::InvalidRunId { .. }), "{bad:?}: {err}");
        }
        assert_eq!(run_prefix("r1").unwrap(), "sc_r1_");
        assert_eq!(service_name("r1", Channel::WeightsReady).unwrap(), "sitecrew/r1/weights-ready");
    }

    #[test]
    fn run_config_sets_the_prefix() {
        let cfg = run_config("cfg-test").unwrap();
        assert_eq!(cfg.global.prefix.to_string(), "sc_cfg-test_");
        assert_ne!(Config::global_config().global.prefix, cfg.global.prefix);
    }
}
