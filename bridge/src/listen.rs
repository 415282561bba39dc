//! The learner's side of the bridge: lets hosts join, passes their chunks and episodes onto the
//! learner's bus, and sends the learner's weights and the orchestrator's commands out to them.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::time::Duration;

use crossbeam_channel::{RecvTimeoutError, bounded};
use sitecrew_ipc_schema::wire;
use sitecrew_ipc_schema::{
    ChunkHeader, ControlSubscriber, EpisodePublisher, EpisodeStat, Heartbeat, IpcContext, IpcError, RolloutPublisher,
    SCHEMA_VERSION, StatusPublisher, WeightsSubscriber,
};
use zenoh::Wait;
use zenoh::bytes::ZBytes;
use zenoh::qos::{CongestionControl, Priority};

use crate::error::{BridgeError, Result};
use crate::handshake::{self, RunInfo};
use crate::key::RunKey;
use crate::{BridgeCounts, link};

/// What the learner's side is started with.
#[derive(Debug, Clone)]
pub struct ListenArgs {
    /// The run (its iceoryx2 prefix on this host).
    pub run: String,
    /// Zenoh endpoint to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub endpoint: String,
    /// The run's key file.
    pub key_file: PathBuf,
    /// What a joiner is told (its `host` and `actor_id_base` are filled per joiner).
    pub info: RunInfo,
}

/// What arrives from the joined hosts, by the last part of its key.
#[derive(Debug)]
pub(crate) enum Up {
    /// Still Zenoh's buffer: the bus thread copies it once, into shared memory.
    Rollout(u32, ZBytes),
    Episode(Vec<u8>),
    Status(Vec<u8>),
    /// A joined host's side started (its epoch): it wants the newest weights, and its credit
    /// count starts over.
    Hello(u32, u64),
}

/// The file beside the run's key that lists the hosts that joined, a line `<number> <name>` each.
pub const HOSTS_FILE: &str = "joined-hosts";

/// The hosts of a [`HOSTS_FILE`]: `(number, name)` in the order they joined (none when the file
/// is missing or unreadable; lines that do not parse are skipped).
pub fn read_hosts(path: &std::path::Path) -> Vec<(u32, String)> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines()
        .filter_map(|l| {
            let (n, name) = l.split_once(' ').unwrap_or((l, ""));
            Some((n.trim().parse().ok()?, name.trim().to_string()))
        })
        .collect()
}

/// The last host number given in this run (0 when none was).
fn last_host(path: &std::path::Path) -> u32 {
    read_hosts(path).iter().map(|h| h.0).max().unwrap_or(0)
}

/// Adds host `host` called `name` to the file (rewritten whole: a reader sees the old list or the
/// new one).
fn note_host(path: &std::path::Path, host: u32, name: &str) -> std::io::Result<()> {
    let mut text = std::fs::read_to_string(path).unwrap_or_default();
    let name: String = name.chars().map(|c| if c.is_whitespace() || c.is_control() { '_' } else { c }).collect();
    text.push_str(&format!("{host} {name}\n"));
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}

/// Frames the Zenoh thread may hold for the bus thread before it waits (backpressure).
const UP_QUEUE: usize = 2;

/// The host number in a key `sitecrew/<run>/up/<host>/<what>`.
fn host_of(key: &str) -> Option<u32> {
    let mut parts = key.rsplit('/');
    parts.next()?;
    parts.next()?.parse().ok()
}

/// Flow control across the link: each joined host may have `window` chunks on their way to the
/// learner that it has not taken yet; the learner's side counts, per host, the chunks the
/// learner has taken (or that died with a restarted learner) and sends the host the running
/// total, tagged with the epoch of the host's bridge (a restarted one starts over).
#[derive(Debug, Default)]
struct Credits {
    /// host → (epoch, chunks settled so far).
    hosts: std::collections::HashMap<u32, (u64, u64)>,
    /// (host, epoch) of each forwarded chunk not yet settled, in the order forwarded.
    pending: std::collections::VecDeque<(u32, u64)>,
    /// Hosts whose total changed since it was last sent.
    dirty: std::collections::BTreeSet<u32>,
}

impl Credits {
    fn hello(&mut self, host: u32, epoch: u64) {
        self.hosts.insert(host, (epoch, 0));
    }

    fn epoch(&self, host: u32) -> u64 {
        self.hosts.get(&host).map_or(0, |h| h.0)
    }

    fn forwarded(&mut self, host: u32) {
        self.pending.push_back((host, self.epoch(host)));
    }

    /// A chunk of `host` that will never reach the learner (refused on arrival).
    fn settle_now(&mut self, host: u32) {
        if let Some(h) = self.hosts.get_mut(&host) {
            h.1 += 1;
            self.dirty.insert(host);
        }
    }

    fn settled(&mut self, n: u64) {
        for _ in 0..n {
            let Some((host, epoch)) = self.pending.pop_front() else { break };
            if let Some(h) = self.hosts.get_mut(&host)
                && h.0 == epoch
            {
                h.1 += 1;
                self.dirty.insert(host);
            }
        }
    }

    /// `(host, credit frame)` for every host whose total changed.
    fn take_dirty(&mut self) -> Vec<(u32, [u8; 16])> {
        let dirty = std::mem::take(&mut self.dirty);
        dirty
            .into_iter()
            .filter_map(|host| {
                let (epoch, total) = *self.hosts.get(&host)?;
                Some((host, link::credit_frame(epoch, total)))
            })
            .collect()
    }
}

/// Runs the learner's side until `stop` is set; returns what it passed on.
pub fn run(args: &ListenArgs, stop: &AtomicBool) -> Result<BridgeCounts> {
    if !link::keep_freed_buffers() {
        tracing::debug!("the allocator keeps its defaults: freed chunk buffers go back to the kernel");
    }
    let key = RunKey::read(&args.key_file)?;
    let ctx = IpcContext::new(&args.run)?;
    let (model, rdims) = (args.info.model_dims(), args.info.rollout_dims());
    // Its own header fields are never sent: `forward` sends each chunk's own.
    let mut rollouts = RolloutPublisher::new(&ctx, rdims, u32::MAX, 0)?;
    let episodes = EpisodePublisher::new(&ctx)?;
    let weights = WeightsSubscriber::new(&ctx, model)?;
    let control = ControlSubscriber::new(&ctx)?;
    let mut status = StatusPublisher::new(&ctx)?;

    let session = link::open(link::listener_config(&args.endpoint, &key, &args.key_file)?, &args.endpoint)?;
    let _alive = session
        .liveliness()
        .declare_token(link::learner_alive_key(&args.run))
        .wait()
        .map_err(|e| BridgeError::zenoh("declare the learner's liveliness token", e))?;

    // Host numbers are never given twice in a run, also across a restart of this process.
    let hosts_file = args.key_file.with_file_name(HOSTS_FILE);
    let hosts = Arc::new(AtomicU32::new(last_host(&hosts_file)));
    let template = args.info.clone();
    let _join = session
        .declare_queryable(link::JOIN_KEY)
        .callback(move |query| {
            let request = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let host = hosts.fetch_add(1, Ordering::SeqCst) + 1;
            let reply = handshake::answer(&request, host, &template);
            match &reply {
                handshake::JoinReply::Accepted(info) => {
                    tracing::info!(host = info.host, actor_id_base = info.actor_id_base, "a host joined the run");
                    let name =
                        handshake::decode::<handshake::JoinRequest>(&request).map(|r| r.host).unwrap_or_default();
                    if let Err(e) = note_host(&hosts_file, host, &name) {
                        tracing::warn!("could not note host {host} in {}: {e}", hosts_file.display());
                    }
                }
                handshake::JoinReply::Refused(why) => tracing::warn!("refused a host: {why}"),
            }
            if let Err(e) = query.reply(link::JOIN_KEY, handshake::encode(&reply)).wait() {
                tracing::warn!("could not answer a join request: {e}");
            }
        })
        .wait()
        .map_err(|e| BridgeError::zenoh("declare the join queryable", e))?;

    let (tx, rx) = bounded::<Up>(UP_QUEUE);
    let _up = session
        .declare_subscriber(link::up_keys(&args.run))
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            let bytes = || sample.payload().to_bytes().into_owned();
            let Some(host) = host_of(key) else { return };
            let up = if key.ends_with("/rollout") {
                Up::Rollout(host, sample.payload().clone())
            } else if key.ends_with("/episode") {
                Up::Episode(bytes())
            } else if key.ends_with("/status") {
                Up::Status(bytes())
            } else if key.ends_with("/hello") {
                let b = bytes();
                let Ok(epoch) = <[u8; 8]>::try_from(b.as_slice()) else { return };
                Up::Hello(host, u64::from_le_bytes(epoch))
            } else {
                return;
            };
            // Blocks while the bus thread is behind: the backpressure reaches the senders.
            let _ = tx.send(up);
        })
        .wait()
        .map_err(|e| BridgeError::zenoh("subscribe to the joined hosts", e))?;
    let put = |key: String, what: &str| {
        session
            .declare_publisher(key)
            .congestion_control(CongestionControl::Block)
            .priority(Priority::DataHigh)
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("declare the {what} publisher"), e))
    };
    let weights_out = put(link::weights_key(&args.run), "weights")?;
    let control_out = put(link::control_key(&args.run), "control")?;
    tracing::info!(endpoint = %args.endpoint, "listening for hosts to join");

    let mut counts = BridgeCounts::default();
    let mut credits = Credits::default();
    let mut sent_version: Option<u64> = None;
    let mut frame = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        let mut resend = false;
        // While the learner holds chunks it forwarded, it looks for their release (and credits
        // the hosts) every half millisecond; otherwise every 2 ms.
        let poll = if credits.pending.is_empty() { Duration::from_millis(2) } else { Duration::from_micros(500) };
        match rx.recv_timeout(poll) {
            Ok(Up::Rollout(host, bytes)) => {
                if pass_chunk(&mut rollouts, &bytes, &mut counts, stop)? {
                    credits.forwarded(host);
                } else {
                    credits.settle_now(host);
                }
            }
            Ok(Up::Episode(bytes)) => match wire::from_bytes::<EpisodeStat>(&bytes) {
                Some(stat) if stat.validate(SCHEMA_VERSION).is_ok() => {
                    episodes.send(&stat)?;
                    counts.episodes += 1;
                }
                _ => reject(&mut counts, "an episode frame", bytes.len()),
            },
            Ok(Up::Status(bytes)) => match wire::from_bytes::<Heartbeat>(&bytes) {
                // A joined host's actors, for the orchestrator's status (it sends the time of
                // arrival, not the other host's clock).
                Some(beat) if beat.validate(SCHEMA_VERSION).is_ok() => status.send(&beat)?,
                _ => reject(&mut counts, "a heartbeat frame", bytes.len()),
            },
            Ok(Up::Hello(host, epoch)) => {
                tracing::info!(host, "a joined host's bridge is up");
                credits.hello(host, epoch);
                resend = true;
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        // The newest weights go out once per version, and again to a host that says hello (it
        // joined after they were sent): `frame` keeps them.
        let mut fresh = false;
        if weights.has_new()?
            && let Some(w) = weights.latest()?
            && sent_version != Some(w.version())
        {
            frame.clear();
            frame.extend_from_slice(wire::as_bytes(w.header()));
            frame.extend_from_slice(wire::f32_bytes(w.weights()));
            sent_version = Some(w.version());
            fresh = true;
        }
        if (fresh || resend) && !frame.is_empty() {
            weights_out.put(&frame[..]).wait().map_err(|e| BridgeError::zenoh("send weights", e))?;
            counts.weights += 1;
        }
        credits.settled(rollouts.settled_forwards()?);
        for (host, f) in credits.take_dirty() {
            session
                .put(link::credit_key(&args.run, host), f.to_vec())
                .congestion_control(CongestionControl::Block)
                .priority(Priority::DataHigh)
                .wait()
                .map_err(|e| BridgeError::zenoh("send credits", e))?;
        }
        while let Some(c) = control.receive()? {
            control_out.put(wire::as_bytes(&c)).wait().map_err(|e| BridgeError::zenoh("send a control command", e))?;
            counts.controls += 1;
        }
    }
    drop(rx);
    session.close().wait().map_err(|e| BridgeError::zenoh("close the session", e))?;
    Ok(counts)
}

fn reject(counts: &mut BridgeCounts, what: &str, len: usize) {
    counts.rejected += 1;
    tracing::warn!(bytes = len, "refused {what} that does not pass the bus's checks");
}

/// Passes one chunk onto the learner's bus, waiting for a learner while none is connected (it
/// is never sent to nobody); false when it was refused — `forward` checks it as the learner's
/// bus checks a local chunk — or the bridge stopped first.
///
/// The frame's slices (Zenoh's fragments of it) are copied straight into the loaned chunk, never
/// gathered into one buffer first.
fn pass_chunk(
    out: &mut RolloutPublisher,
    frame: &ZBytes,
    counts: &mut BridgeCounts,
    stop: &AtomicBool,
) -> Result<bool> {
    let slices: Vec<&[u8]> = frame.slices().collect();
    let bytes = frame.len();
    let Some((header, payload)) = wire::split_parts::<ChunkHeader>(&slices) else {
        reject(counts, "a rollout frame shorter than its header", bytes);
        return Ok(false);
    };
    while !stop.load(Ordering::Relaxed) {
        match out.forward(&header, &payload) {
            Ok(0) => {}
            Ok(_) => {
                counts.chunks += 1;
                return Ok(true);
            }
            Err(e @ (IpcError::Schema { .. } | IpcError::InvalidMessage { .. })) => {
                reject(counts, &format!("a rollout chunk of actor {} ({e})", header.actor_id), bytes);
                return Ok(false);
            }
            Err(e) => return Err(e.into()),
        }
        // No learner connected now (restarting): wait for it, then send again.
        match out.wait_for_subscribers(1, Duration::from_secs(1)) {
            Ok(()) | Err(IpcError::Timeout { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_numbers_are_noted_and_read_back() {
        let path = std::env::temp_dir().join(format!("sitecrew-hosts-{}", std::process::id()));
        let _ = std::fs::remove_file(&path);
        assert_eq!(last_host(&path), 0);
        note_host(&path, 1, "site b").unwrap();
        note_host(&path, 2, "c").unwrap();
        assert_eq!(read_hosts(&path), vec![(1, "site_b".to_string()), (2, "c".to_string())]);
        assert_eq!(last_host(&path), 2);
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn credits_follow_each_hosts_epoch() {
        assert_eq!(host_of("sitecrew/r1/up/3/rollout"), Some(3));
        assert_eq!(host_of("sitecrew/r1/up/x/rollout"), None);
        let mut c = Credits::default();
        c.hello(1, 10);
        c.hello(2, 20);
        c.forwarded(1);
        c.forwarded(2);
        c.forwarded(1);
        c.settled(2);
        let frames = c.take_dirty();
        let total = |f: &[u8; 16]| link::parse_credit(f).unwrap();
        assert_eq!(frames.iter().map(|(h, f)| (*h, total(f))).collect::<Vec<_>>(), vec![(1, (10, 1)), (2, (20, 1))]);
        assert!(c.take_dirty().is_empty());
        // Host 1's bridge restarts: its old chunk in flight no longer counts for it.
        c.hello(1, 11);
        c.settled(1);
        assert!(c.take_dirty().is_empty());
        c.settle_now(1);
        assert_eq!(c.take_dirty().iter().map(|(h, f)| (*h, total(f))).collect::<Vec<_>>(), vec![(1, (11, 1))]);
    }
}
