//! The Zenoh side: session configs for both ends, and the key expressions of a run.

use std::path::Path;

use zenoh::{Config, Session, Wait};

use crate::error::{BridgeError, Result};
use crate::key::{RunKey, USER};

/// The key of the join handshake (a queryable on the learner's side).
pub const JOIN_KEY: &str = "sitecrew/join";

/// `sitecrew/<run>/up/<host>/rollout`: a joined host's chunks.
pub fn rollout_key(run: &str, host: u32) -> String {
    format!("sitecrew/{run}/up/{host}/rollout")
}

/// `sitecrew/<run>/up/<host>/episode`: a joined host's finished episodes.
pub fn episode_key(run: &str, host: u32) -> String {
    format!("sitecrew/{run}/up/{host}/episode")
}

/// `sitecrew/<run>/up/<host>/status`: a joined host's actors' heartbeats.
pub fn status_key(run: &str, host: u32) -> String {
    format!("sitecrew/{run}/up/{host}/status")
}

/// `sitecrew/<run>/up/**`: everything the joined hosts send.
pub fn up_keys(run: &str) -> String {
    format!("sitecrew/{run}/up/**")
}

/// `sitecrew/<run>/down/weights`: the learner's weights.
pub fn weights_key(run: &str) -> String {
    format!("sitecrew/{run}/down/weights")
}

/// `sitecrew/<run>/down/control`: the orchestrator's commands.
pub fn control_key(run: &str) -> String {
    format!("sitecrew/{run}/down/control")
}

/// `sitecrew/<run>/down/<host>/credit`: how many of a joined host's chunks the learner has taken.
pub fn credit_key(run: &str, host: u32) -> String {
    format!("sitecrew/{run}/down/{host}/credit")
}

/// A credit frame: the epoch of the joined host's bridge and the running total of its chunks the
/// learner has settled, u64 little-endian each.
pub fn credit_frame(epoch: u64, total: u64) -> [u8; 16] {
    let mut f = [0u8; 16];
    f[..8].copy_from_slice(&epoch.to_le_bytes());
    f[8..].copy_from_slice(&total.to_le_bytes());
    f
}

/// `(epoch, total)` of a credit frame; `None` for anything but 16 bytes.
pub fn parse_credit(bytes: &[u8]) -> Option<(u64, u64)> {
    let f: [u8; 16] = bytes.try_into().ok()?;
    let word =
        |i: usize| u64::from_le_bytes([f[i], f[i + 1], f[i + 2], f[i + 3], f[i + 4], f[i + 5], f[i + 6], f[i + 7]]);
    Some((word(0), word(8)))
}

/// `sitecrew/<run>/up/<host>/hello`: a joined host's bridge has started (payload: its epoch).
pub fn hello_key(run: &str, host: u32) -> String {
    format!("sitecrew/{run}/up/{host}/hello")
}

/// `sitecrew/<run>/scale/<host>`: a joined host's queryable for `sitecrew scale --host`.
pub fn scale_key(run: &str, host: u32) -> String {
    format!("sitecrew/{run}/scale/{host}")
}

/// `sitecrew/<run>/down/**`: everything the learner's side sends.
pub fn down_keys(run: &str) -> String {
    format!("sitecrew/{run}/down/**")
}

/// `sitecrew/<run>/alive/learner`: held by the learner's side while it runs.
pub fn learner_alive_key(run: &str) -> String {
    format!("sitecrew/{run}/alive/learner")
}

/// Lease of a Zenoh link (ms): a host that vanishes without closing is noticed after this, and a
/// link that stalls for less (a process stopped for a while, a network hiccup) goes on where it
/// stopped, nothing lost.
pub const LEASE_MS: u64 = 15_000;

/// How long a blocked send may wait for room before Zenoh gives the session up (µs; Zenoh's
/// default is 5 s, shorter than a learner restarting from its checkpoint may take).
pub const BLOCK_BEFORE_CLOSE_US: u64 = 60_000_000;

/// Keeps the large buffers a bridge frees for its next frames, instead of handing them back to
/// the kernel. A chunk crosses as a ~2-MB buffer on each side (the frame copied off the joined
/// host's bus; Zenoh's reassembled message on the learner's); glibc returns a buffer that size
/// to the kernel when it is freed (its own mapping, or the trimmed top of a thread's heap), so
/// every chunk faulted in and cleared 2 MB of fresh pages again. With these thresholds the
/// buffers are reused from the heap, whose size stays what the bridge holds at its peak (a few
/// chunks). Process-wide: call it at the start of a bridge process. False where the allocator
/// refused (or is not glibc's); the bridge works the same, only slower.
pub fn keep_freed_buffers() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // The largest mmap threshold glibc takes on 64-bit hosts (half its 64-MB heap size).
        const MMAP_THRESHOLD: libc::c_int = 32 << 20;
        const TRIM_THRESHOLD: libc::c_int = 256 << 20;
        // SAFETY: mallopt only sets allocator parameters, under the allocator's own lock.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

fn set(config: &mut Config, key: &str, value: &str) -> Result<()> {
    config.insert_json5(key, value).map_err(|e| BridgeError::zenoh(format!("set {key} = {value}"), e))
}

fn common(config: &mut Config) -> Result<()> {
    // Only the endpoints we name: no multicast or gossip discovery on a site's network.
    set(config, "scouting/multicast/enabled", "false")?;
    set(config, "scouting/gossip/enabled", "false")?;
    set(config, "transport/link/tx/lease", &LEASE_MS.to_string())?;
    // A rollout chunk is ~2 MB, 32 batches of 64 KB: with Zenoh's 2-batch data queue a put
    // hands over to the sending thread 16 times a chunk; 16 batches (its maximum) cut that to 2
    // (`bench bridge` ratio 0.36 → 0.39, before the loop woke for credits).
    set(config, "transport/link/tx/queue/size/data", "16")?;
    set(
        config,
        "transport/link/tx/queue/congestion_control/block/wait_before_close",
        &BLOCK_BEFORE_CLOSE_US.to_string(),
    )?;
    Ok(())
}

fn json_str(s: &str) -> String {
    let escaped: String = s.chars().flat_map(|c| if c == '"' || c == '\\' { vec!['\\', c] } else { vec![c] }).collect();
    format!("\"{escaped}\"")
}

/// The learner's side: a peer listening on `endpoint` (e.g. `tcp/0.0.0.0:7447`) that lets in
/// only hosts presenting the key in `key_file` (which is also its dictionary).
pub fn listener_config(endpoint: &str, key: &RunKey, key_file: &Path) -> Result<Config> {
    let mut c = Config::default();
    set(&mut c, "mode", "\"peer\"")?;
    set(&mut c, "listen/endpoints", &format!("[{}]", json_str(endpoint)))?;
    set(&mut c, "listen/exit_on_failure", "true")?;
    common(&mut c)?;
    let usrpwd = format!(
        "{{user: {}, password: {}, dictionary_file: {}}}",
        json_str(USER),
        json_str(key.password()),
        json_str(&key_file.display().to_string())
    );
    set(&mut c, "transport/auth/usrpwd", &usrpwd)?;
    Ok(c)
}

/// A joined host's side: a client of the learner's side at `endpoint` (e.g.
/// `tcp/hostA:7447`), presenting `key`; opening fails at once when nobody listens there or the
/// key is refused.
pub fn joiner_config(endpoint: &str, key: &RunKey) -> Result<Config> {
    let mut c = Config::default();
    set(&mut c, "mode", "\"client\"")?;
    set(&mut c, "connect/endpoints", &format!("[{}]", json_str(endpoint)))?;
    set(&mut c, "connect/timeout_ms", "5000")?;
    set(&mut c, "connect/exit_on_failure", "true")?;
    common(&mut c)?;
    let usrpwd = format!("{{user: {}, password: {}}}", json_str(USER), json_str(key.password()));
    set(&mut c, "transport/auth/usrpwd", &usrpwd)?;
    Ok(c)
}

/// Opens a session. When it fails, the error says which of the two usual causes it is, as far as
/// a TCP endpoint tells: nobody listens there, or something listens and refused us (the key is
/// not the run's, or it is no sitecrew run).
pub fn open(config: Config, endpoint: &str) -> Result<Session> {
    zenoh::open(config).wait().map_err(|e| {
        let why = match tcp_reachable(endpoint) {
            Some(true) => {
                "it answers but did not let this host in: the key file is not this run's (or it is no sitecrew run)"
            }
            Some(false) => "nothing listens there (no run, or a firewall between)",
            None => "no session",
        };
        BridgeError::Connect { endpoint: endpoint.to_string(), why: why.to_string(), message: e.to_string() }
    })
}

/// Whether a TCP connection to a `tcp/host:port` endpoint opens within a second; `None` for
/// other endpoints.
fn tcp_reachable(endpoint: &str) -> Option<bool> {
    use std::net::{TcpStream, ToSocketAddrs};
    let addr = endpoint.strip_prefix("tcp/")?.split('#').next()?;
    let addrs: Vec<_> = addr.to_socket_addrs().ok()?.collect();
    Some(addrs.iter().any(|a| TcpStream::connect_timeout(a, std::time::Duration::from_secs(1)).is_ok()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_the_thresholds() {
        assert!(keep_freed_buffers(), "glibc refused the mmap or trim threshold");
    }

    #[test]
    fn configs_take_the_endpoint_and_the_key() {
        let key = RunKey::parse(&format!("sitecrew:{}", "0f".repeat(32))).unwrap();
        let l = listener_config("tcp/127.0.0.1:7447", &key, Path::new("/tmp/run \"x\".key")).unwrap();
        let text = format!("{l}");
        assert!(text.contains("127.0.0.1:7447") && text.contains("dictionary_file"), "{text}");
        let j = joiner_config("tcp/10.0.0.5:7447", &key).unwrap();
        let text = format!("{j}");
        assert!(text.contains("10.0.0.5:7447") && text.contains("client"), "{text}");
        assert!(joiner_config("not an endpoint", &key).is_err());
    }
}
