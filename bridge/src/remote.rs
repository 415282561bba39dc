//! A joined host's side of the bridge: takes its actors' chunks and episodes off its own bus and
//! sends them to the learner's host; republishes the learner's weights and the orchestrator's
//! commands on its bus.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crossbeam_channel::{TryRecvError, bounded};
use sitecrew_ipc_schema::control::{ALL_ACTORS, ALL_TARGETS};
use sitecrew_ipc_schema::weights::validate_weights;
use sitecrew_ipc_schema::wire;
use sitecrew_ipc_schema::{
    Channel, Command, Control, ControlPublisher, EpisodeSubscriber, IpcContext, IpcError, ModelDims, Request,
    RequestClient, RequestKind, RolloutSubscriber, SCHEMA_VERSION, StatusSubscriber, WaitSet, Wake, WeightsHeader,
    WeightsPublisher, check_schema,
};
use zenoh::Wait;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

use crate::error::{BridgeError, Result};
use crate::handshake::{self, JoinReply, JoinRequest, RunInfo, ScaleReply, ScaleRequest};
use crate::key::RunKey;
use crate::spool::{self, Spool};
use crate::{BridgeCounts, link};

/// What a joined host's side is started with.
#[derive(Debug, Clone)]
pub struct RemoteArgs {
    /// This host's own run id (its iceoryx2 prefix here).
    pub local_run: String,
    /// The learner's side, e.g. `tcp/hostA:7447`.
    pub endpoint: String,
    /// The run's key file.
    pub key_file: PathBuf,
    /// What the handshake said.
    pub info: RunInfo,
    /// Chunks this host may have on their way that the learner has not taken yet: its actors
    /// times their window (`chunks_in_flight`), so a remote actor's chunks are as fresh as a
    /// local one's.
    pub window: u64,
}

/// What comes down from the learner's side.
enum Down {
    Weights(Vec<u8>),
    Control(Vec<u8>),
    Credit(Vec<u8>),
}

/// Why the joined host's side ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    /// The run sent stop to every actor: the run is over.
    RunEnded,
    /// The learner's side went away (closed, or silent for a lease).
    LearnerGone,
    /// This host was told to stop.
    Stopped,
}

/// Chunks the joined host's bus holds per actor for the bridge.
const LOCAL_BUFFER: usize = 4;

/// How long it goes on after the run's stop, for the actors' last chunks and episodes.
const AFTER_STOP: Duration = Duration::from_secs(2);

/// Runs until the run ends, the learner's side goes away or `stop` is set.
pub fn run(args: &RemoteArgs, stop: &AtomicBool) -> Result<(End, BridgeCounts)> {
    if !link::keep_freed_buffers() {
        tracing::debug!("the allocator keeps its defaults: freed chunk buffers go back to the kernel");
    }
    let key = RunKey::read(&args.key_file)?;
    let ctx = IpcContext::new(&args.local_run)?;
    let (model, rdims) = (args.info.model_dims(), args.info.rollout_dims());
    let rollouts = RolloutSubscriber::new(&ctx, rdims, LOCAL_BUFFER)?;
    let episodes = EpisodeSubscriber::new(&ctx)?;
    let mut weights = WeightsPublisher::new(&ctx, model)?;
    let mut control = ControlPublisher::new(&ctx)?;
    let status = StatusSubscriber::new(&ctx)?;

    let join_window = args.window.max(1);
    // What a predecessor sent and the learner had not taken when it ended: sent again first.
    let frame_len = size_of::<sitecrew_ipc_schema::ChunkHeader>() + rollouts.layout().bytes();
    // Room for what a predecessor left and a window of new chunks.
    let (mut spool, left) = Spool::open(&spool::path(&args.local_run)?, frame_len, 2 * join_window as usize)?;
    // The actors' flow control reaches the learner: a chunk counts as taken when the learner has
    // taken it, so it never waits in this bridge's buffer (where a killed bridge would lose it).
    rollouts.defer_taken_acks();
    let session = link::open(link::joiner_config(&args.endpoint, &key)?, &args.endpoint)?;
    let (run, host) = (args.info.run_id.as_str(), args.info.host);
    let put = |key: String, what: &str| {
        session
            .declare_publisher(key)
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| BridgeError::zenoh(format!("declare the {what} publisher"), e))
    };
    let rollouts_out = put(link::rollout_key(run, host), "rollout")?;
    let episodes_out = put(link::episode_key(run, host), "episode")?;
    let status_out = put(link::status_key(run, host), "status")?;

    let (tx, down_rx) = bounded::<Down>(16);
    let credit_key = link::credit_key(run, host);
    let _down = session
        .declare_subscriber(link::down_keys(run))
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            let bytes = sample.payload().to_bytes().into_owned();
            let down = if key.ends_with("/weights") {
                Down::Weights(bytes)
            } else if key.ends_with("/control") {
                Down::Control(bytes)
            } else if key == credit_key {
                Down::Credit(bytes)
            } else {
                return;
            };
            let _ = tx.send(down);
        })
        .wait()
        .map_err(|e| BridgeError::zenoh("subscribe to the learner's side", e))?;
    // What comes down the link must wake the loop below as a new chunk does (a credit lets an
    // actor go on): a thread of its own passes it on and notifies this host's chunk event, on
    // which the loop waits.
    let (relay_tx, rx) = bounded::<Down>(16);
    let relay_run = args.local_run.clone();
    let relay = std::thread::Builder::new()
        .name("link-down".into())
        .spawn(move || -> Result<()> {
            let ctx = IpcContext::new(&relay_run)?;
            let wake = Wake::new(&ctx, Channel::RolloutsReady)?;
            for down in down_rx {
                if relay_tx.send(down).is_err() {
                    break;
                }
                wake.notify()?;
            }
            Ok(())
        })
        .map_err(|e| BridgeError::zenoh("start the link's relay thread", e))?;
    let gone = Arc::new(AtomicBool::new(false));
    let seen = Arc::new(AtomicBool::new(false));
    let (g, s) = (gone.clone(), seen.clone());
    let _alive = session
        .liveliness()
        .declare_subscriber(link::learner_alive_key(run))
        .history(true)
        .callback(move |sample| match sample.kind() {
            SampleKind::Put => s.store(true, Ordering::SeqCst),
            SampleKind::Delete => g.store(true, Ordering::SeqCst),
        })
        .wait()
        .map_err(|e| BridgeError::zenoh("follow the learner's liveliness", e))?;
    // `sitecrew scale --host`: passed to this host's supervisor (`join`) on its bus, from a
    // thread of its own (iceoryx2 ports belong to one thread, and the answer takes a moment).
    let (local_run, scale_key) = (args.local_run.clone(), link::scale_key(run, host));
    let _scale = session
        .declare_queryable(scale_key.clone())
        .callback(move |query| {
            let (local_run, scale_key) = (local_run.clone(), scale_key.clone());
            std::thread::spawn(move || {
                let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let reply = match handshake::decode::<ScaleRequest>(&bytes) {
                    Ok(req) => ask_supervisor(&local_run, req.actors),
                    Err(e) => ScaleReply::Refused(format!("an unreadable scale request: {e}")),
                };
                if let Err(e) = query.reply(scale_key, handshake::encode(&reply)).wait() {
                    tracing::warn!("could not answer a scale request: {e}");
                }
            });
        })
        .wait()
        .map_err(|e| BridgeError::zenoh("declare the scale queryable", e))?;
    // Now that the weights can arrive: ask for the newest, and start the credit count over.
    let epoch = sitecrew_ipc_schema::unix_ns();
    session
        .put(link::hello_key(run, host), epoch.to_le_bytes().to_vec())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(|e| BridgeError::zenoh("greet the learner's side", e))?;
    tracing::info!(host, endpoint = %args.endpoint, "joined run {run}");

    let wait_set = WaitSet::new()?;
    let waiter = wait_set.attach(&[rollouts.wake()])?;
    let mut counts = BridgeCounts::default();
    let mut stat_buf = Vec::new();
    let mut beats = Vec::new();
    let mut stopped_at: Option<Instant> = None;
    // Chunks of this bridge's epoch the learner has taken (or that never reach it).
    let mut credited = 0u64;
    for f in &left {
        rollouts_out.put(&f[..]).wait().map_err(|e| BridgeError::zenoh("send a chunk again", e))?;
        counts.resent += 1;
    }
    if !left.is_empty() {
        tracing::info!(chunks = left.len(), "sent again what the spool held");
    }
    let end = loop {
        if stop.load(Ordering::Relaxed) {
            break End::Stopped;
        }
        if gone.load(Ordering::SeqCst) {
            // After the run's stop, the learner's side going away is the run's end.
            break if stopped_at.is_some() { End::RunEnded } else { End::LearnerGone };
        }
        if stopped_at.is_some_and(|t| t.elapsed() >= AFTER_STOP) {
            break End::RunEnded;
        }
        let mut busy = false;
        // The window grows with the host's actors (`scale --host`): each may have its chunks in
        // flight, as on the learner's bus.
        let window = join_window.max(rollouts.publishers() as u64 * args.info.chunks_in_flight.max(1));
        spool.grow(2 * window as usize)?;
        // Take every chunk off this host's bus at once (the actors wait for the learner to take
        // it, as they wait for a local learner); the spool's room is only a guard.
        let room = (spool.len() as u64) < 2 * window;
        match if room { rollouts.receive() } else { Ok(None) } {
            Ok(Some(chunk)) => {
                let (header, payload) = (wire::as_bytes(chunk.header()), chunk.payload_bytes());
                // One copy, off the bus into the spool, where it stays until the learner has
                // taken it (in a file that outlives this process); the link sends it from there.
                // The actor keeps its own copy until then too (`--keep-in-flight`), so a bridge
                // that dies before the copy is done loses nothing.
                let frame = spool.push_parts(&[header, payload], Some((chunk.publisher(), chunk.header().seq)))?;
                drop(chunk);
                // Blocks while the link or the learner is behind.
                rollouts_out.put(frame).wait().map_err(|e| BridgeError::zenoh("send a chunk", e))?;
                counts.chunks += 1;
                busy = true;
            }
            Ok(None) => {}
            Err(e @ (IpcError::Schema { .. } | IpcError::InvalidMessage { .. })) => {
                counts.rejected += 1;
                tracing::warn!("refused a chunk of this host's bus: {e}");
            }
            Err(e) => return Err(e.into()),
        }
        stat_buf.clear();
        let (_, dropped) = episodes.drain_into(&mut stat_buf)?;
        counts.rejected += dropped as u64;
        for stat in &stat_buf {
            episodes_out.put(wire::as_bytes(stat)).wait().map_err(|e| BridgeError::zenoh("send an episode", e))?;
            counts.episodes += 1;
            busy = true;
        }
        beats.clear();
        counts.rejected += status.drain_into(&mut beats)? as u64;
        for beat in beats.iter().filter(|b| b.role == sitecrew_ipc_schema::status::ROLE_ACTOR) {
            status_out.put(wire::as_bytes(beat)).wait().map_err(|e| BridgeError::zenoh("send a heartbeat", e))?;
        }
        loop {
            match rx.try_recv() {
                Ok(Down::Credit(bytes)) => match link::parse_credit(&bytes) {
                    Some((their_epoch, total)) if their_epoch == epoch && total > credited => {
                        for (publisher, seq) in spool.settle(total - credited)? {
                            rollouts.ack_taken(publisher, seq)?;
                        }
                        credited = total;
                    }
                    // Another epoch's (this bridge's predecessor's): not ours.
                    Some(_) => {}
                    None => counts.rejected += 1,
                },
                Ok(Down::Weights(bytes)) => match weights_frame(&bytes, &model) {
                    Some((header, payload)) => {
                        weights.publish_with(header.version, |out| {
                            wire::f32s_from_bytes(payload, out);
                        })?;
                        counts.weights += 1;
                    }
                    None => {
                        counts.rejected += 1;
                        tracing::warn!(bytes = bytes.len(), "refused a weights frame");
                    }
                },
                Ok(Down::Control(bytes)) => match control_frame(&bytes) {
                    Some((command, target)) => {
                        control.send(command, target)?;
                        counts.controls += 1;
                        if command == Command::Stop && (target == ALL_TARGETS || target == ALL_ACTORS) {
                            stopped_at.get_or_insert_with(Instant::now);
                        }
                    }
                    None => {
                        counts.rejected += 1;
                        tracing::warn!(bytes = bytes.len(), "refused a control frame");
                    }
                },
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    let why = match relay.join() {
                        Ok(Err(e)) => e.to_string(),
                        _ => "the session ended".into(),
                    };
                    return Err(BridgeError::zenoh("receive from the link", why));
                }
            }
            busy = true;
        }
        weights.update_connections()?;
        if !busy {
            if room {
                // Until an actor's chunk or something from the link (the relay wakes this) comes.
                waiter.wait_until(Duration::from_millis(5), || Ok(!rx.is_empty() || rollouts.has_chunks()?))?;
            } else {
                std::thread::sleep(Duration::from_micros(500));
            }
        }
    };
    if !seen.load(Ordering::SeqCst) && end == End::Stopped {
        tracing::warn!("stopped before the learner's side was ever seen");
    }
    session.close().wait().map_err(|e| BridgeError::zenoh("close the session", e))?;
    drop(_down);
    let _ = relay.join();
    // The spool is for a bridge started anew to reach the learner again; otherwise nobody
    // needs what it holds.
    if end != End::LearnerGone {
        spool.remove()?;
    }
    Ok((end, counts))
}

/// One question to the run at `endpoint`: opens a session with the key, queries `key_expr` with
/// `request` and returns the first answer, decoded (`None` when none came within `timeout`; an
/// error text when it could not be read).
fn ask<Q: serde::Serialize, A: for<'de> serde::Deserialize<'de>>(
    endpoint: &str,
    key: &RunKey,
    key_expr: &str,
    request: &Q,
    timeout: Duration,
) -> Result<Option<std::result::Result<A, String>>> {
    let session = link::open(link::joiner_config(endpoint, key)?, endpoint)?;
    let replies = session
        .get(key_expr)
        .payload(handshake::encode(request))
        .timeout(timeout)
        .wait()
        .map_err(|e| BridgeError::zenoh(format!("send a request to {endpoint}"), e))?;
    let answer = replies.recv().ok().map(|reply| match reply.result() {
        Ok(sample) => handshake::decode::<A>(&sample.payload().to_bytes()).map_err(|e| e.to_string()),
        Err(e) => Err(format!("an error: {}", e.payload().try_to_string().unwrap_or_default())),
    });
    let _ = session.close().wait();
    Ok(answer)
}

/// The join handshake: asks the run at `endpoint` to let this host in, and returns what the run
/// answered.
pub fn ask_to_join(endpoint: &str, key: &RunKey, request: &JoinRequest) -> Result<RunInfo> {
    match ask(endpoint, key, link::JOIN_KEY, request, Duration::from_secs(10))? {
        None => Err(BridgeError::Handshake(format!("no run answered at {endpoint} within 10 s"))),
        Some(Err(e)) => Err(BridgeError::Handshake(format!("the answer from {endpoint} is unusable: {e}"))),
        Some(Ok(JoinReply::Refused(why))) => Err(BridgeError::Refused(why)),
        Some(Ok(JoinReply::Accepted(info))) => Ok(info),
    }
}

/// Asks this host's supervisor on bus `local_run` to run `actors` actors.
fn ask_supervisor(local_run: &str, actors: u32) -> ScaleReply {
    let asked = IpcContext::new(local_run).and_then(|ctx| {
        let mut client = RequestClient::new(&ctx, Channel::Requests)?;
        client.call(&Request::new(RequestKind::Scale, u64::from(actors), ""), Duration::from_secs(10))
    });
    match asked {
        Ok(r) if r.is_ok() => match u32::try_from(r.value) {
            Ok(n) => ScaleReply::Done(n, r.text()),
            Err(_) => ScaleReply::Refused(format!("this host's supervisor answered {} actors", r.value)),
        },
        Ok(r) => ScaleReply::Refused(r.text()),
        Err(e) => ScaleReply::Refused(format!("this host's supervisor did not answer: {e}")),
    }
}

/// `sitecrew scale --host`: through the run's bridge at `endpoint`, asks joined host `host` of
/// run `run` to run `actors` actors; returns how many it scales to and its message.
pub fn ask_scale(endpoint: &str, key: &RunKey, run: &str, host: u32, actors: u32) -> Result<(u32, String)> {
    let request = ScaleRequest { actors };
    match ask(endpoint, key, &link::scale_key(run, host), &request, Duration::from_secs(15))? {
        None => Err(BridgeError::Scale(format!("host {host} of run {run} did not answer within 15 s (is it joined?)"))),
        Some(Err(e)) => Err(BridgeError::Scale(format!("host {host}'s answer is unusable: {e}"))),
        Some(Ok(ScaleReply::Refused(why))) => Err(BridgeError::Scale(format!("host {host} refused: {why}"))),
        Some(Ok(ScaleReply::Done(n, text))) => Ok((n, text)),
    }
}

/// A weights frame's header and policy bytes, checked as the learner's bus checks weights.
fn weights_frame<'b>(bytes: &'b [u8], model: &ModelDims) -> Option<(WeightsHeader, &'b [u8])> {
    let (header, payload) = wire::split::<WeightsHeader>(bytes)?;
    if !payload.len().is_multiple_of(size_of::<f32>()) {
        return None;
    }
    validate_weights(SCHEMA_VERSION, model, &header, payload.len() / size_of::<f32>()).ok()?;
    Some((header, payload))
}

/// A control frame's command and target, if it is one.
fn control_frame(bytes: &[u8]) -> Option<(Command, u32)> {
    let c = wire::from_bytes::<Control>(bytes)?;
    check_schema(SCHEMA_VERSION, c.schema_version).ok()?;
    Some((c.command().ok()?, c.target))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_frames_are_checked() {
        let good = Control { schema_version: SCHEMA_VERSION, command: 1, seq: 1, target: ALL_TARGETS, reserved: 0 };
        assert_eq!(control_frame(wire::as_bytes(&good)), Some((Command::Stop, ALL_TARGETS)));
        let other = Control { schema_version: SCHEMA_VERSION + 1, ..good };
        assert_eq!(control_frame(wire::as_bytes(&other)), None);
        let unknown = Control { command: 77, ..good };
        assert_eq!(control_frame(wire::as_bytes(&unknown)), None);
        assert_eq!(control_frame(&[0u8; 3]), None);
    }
}
