//! Heartbeats, actors and learner → orchestrator: who is alive, which policy version it acts on
//! or publishes, since when, and how fast it goes.
//!
//! Publish-subscribe of a fixed [`Heartbeat`] record. Each process sends one every
//! [`HEARTBEAT_PERIOD`] and at once when its policy version changes. Latest wins: safe overflow
//! on, so a process never waits on a slow orchestrator, and a record lost to overflow is
//! replaced by the next one. The orchestrator folds them into the run's `status.json`.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::error::{IpcError, Result, check_schema};
use crate::run::{Channel, IpcContext};

/// How often a process sends a heartbeat when nothing changes.
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(200);
/// Publishers (actors + learner) the service takes.
pub const MAX_STATUS_PUBLISHERS: usize = 80;
/// Heartbeats buffered per publisher for the orchestrator.
pub const STATUS_BUFFER: usize = 16;

/// [`Heartbeat::role`] of an actor.
pub const ROLE_ACTOR: u32 = 1;
/// [`Heartbeat::role`] of the learner.
pub const ROLE_LEARNER: u32 = 2;

/// [`Heartbeat::state`]: connecting, no weights yet.
pub const STATE_STARTING: u32 = 0;
/// [`Heartbeat::state`]: acting (actor) or training (learner).
pub const STATE_RUNNING: u32 = 1;
/// [`Heartbeat::state`]: paused by the orchestrator.
pub const STATE_PAUSED: u32 = 2;
/// [`Heartbeat::state`]: told to stop, finishing.
pub const STATE_STOPPING: u32 = 3;

/// One process's heartbeat. `#[repr(C)]`, 88 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[repr(C)]
pub struct Heartbeat {
    /// [`crate::SCHEMA_VERSION`] of the sender (filled by [`StatusPublisher::send`]).
    pub schema_version: u32,
    /// [`ROLE_ACTOR`] or [`ROLE_LEARNER`].
    pub role: u32,
    /// Actor id (0 for the learner).
    pub id: u32,
    /// Life of that process (restarts count up).
    pub incarnation: u32,
    /// Operating-system process id.
    pub pid: u32,
    /// [`STATE_STARTING`], [`STATE_RUNNING`], [`STATE_PAUSED`] or [`STATE_STOPPING`].
    pub state: u32,
    /// Actor: the version it acts with. Learner: the version it last published.
    pub policy_version: u64,
    /// When this process first acted on (actor) or published (learner) `policy_version`, Unix ns.
    pub version_since_unix_ns: u64,
    /// When this record was sent, Unix ns.
    pub sent_unix_ns: u64,
    /// Actor: chunks sent. Learner: chunks used in updates.
    pub chunks: u64,
    /// Actor: robot-steps taken. Learner: robot-steps consumed by updates.
    pub samples: u64,
    /// Actor: episodes finished. Learner: PPO updates done.
    pub count: u64,
    /// Robot-steps per second over the last few seconds.
    pub samples_per_s: f32,
    /// Learner: mean policy lag of the last update's chunks (versions). Actor: 0.
    pub lag_mean: f32,
    /// Learner: largest policy lag of the last update's chunks. Actor: 0.
    pub lag_max: u32,
    /// Reserved, 0.
    pub reserved: u32,
}

/// Nanoseconds since the Unix epoch on the wall clock (0 if the clock is before it); comparable
/// between the processes of one machine. The one clock every message's timestamp is read from.
pub fn unix_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

impl Heartbeat {
    /// Checks a received record: schema version, role and state codes.
    pub fn validate(&self, schema_version: u32) -> Result<()> {
        check_schema(schema_version, self.schema_version)
            .map_err(|error| IpcError::Schema { service: "heartbeat".into(), error })?;
        let bad =
            |field, expected: u64, got: u64| IpcError::InvalidMessage { message: "heartbeat", field, expected, got };
        if !(ROLE_ACTOR..=ROLE_LEARNER).contains(&self.role) {
            return Err(bad("role (1..=2)", ROLE_ACTOR as u64, self.role as u64));
        }
        if self.state > STATE_STOPPING {
            return Err(bad("state (at most)", STATE_STOPPING as u64, self.state as u64));
        }
        Ok(())
    }
}

type Factory = PubSubFactory<ipc::Service, Heartbeat, ()>;

fn open_status(ctx: &IpcContext) -> Result<Factory> {
    ctx.check_peer_schema(Channel::Status, MessagingPattern::PublishSubscribe)?;
    let name = ctx.iox_service_name(Channel::Status)?;
    ctx.node()
        .service_builder(&name)
        .publish_subscribe::<Heartbeat>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(STATUS_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .max_publishers(MAX_STATUS_PUBLISHERS)
        .max_subscribers(4)
        .max_nodes(MAX_STATUS_PUBLISHERS + 8)
        .open_or_create_with_attributes(&ctx.schema_verifier()?)
        .map_err(|e| IpcError::ipc(format!("open service {name}"), e))
}

/// An actor's or the learner's end: sends heartbeats, at most one per period unless forced.
#[derive(Debug)]
pub struct StatusPublisher {
    schema_version: u32,
    publisher: Publisher<ipc::Service, Heartbeat, ()>,
    last_sent: Option<std::time::Instant>,
    _service: Factory,
}

impl StatusPublisher {
    /// Opens (or creates) the run's status service.
    pub fn new(ctx: &IpcContext) -> Result<Self> {
        let service = open_status(ctx)?;
        let publisher = service
            .publisher_builder()
            .create()
            .map_err(|e| IpcError::ipc(format!("create a publisher on {}", ctx.service_name(Channel::Status)), e))?;
        Ok(Self { schema_version: ctx.schema_version(), publisher, last_sent: None, _service: service })
    }

    /// Whether a heartbeat is due (none sent yet, or the period has passed).
    pub fn due(&self) -> bool {
        self.last_sent.is_none_or(|t| t.elapsed() >= HEARTBEAT_PERIOD)
    }

    /// Sends `beat` now (schema version and send time are set here).
    pub fn send(&mut self, beat: &Heartbeat) -> Result<()> {
        let beat = Heartbeat { schema_version: self.schema_version, sent_unix_ns: unix_ns(), ..*beat };
        self.publisher.send_copy(beat).map_err(|e| IpcError::ipc("send a heartbeat", e))?;
        self.last_sent = Some(std::time::Instant::now());
        Ok(())
    }

    /// Sends `beat` if one is due; `make` is only called then.
    pub fn send_if_due(&mut self, make: impl FnOnce() -> Heartbeat) -> Result<()> {
        if self.due() { self.send(&make()) } else { Ok(()) }
    }

    /// Connects subscribers that joined since the last send.
    pub fn update_connections(&self) -> Result<()> {
        self.publisher.update_connections().map_err(|e| IpcError::ipc("update the status connections", e))
    }
}

/// The orchestrator's end.
#[derive(Debug)]
pub struct StatusSubscriber {
    schema_version: u32,
    subscriber: Subscriber<ipc::Service, Heartbeat, ()>,
    _service: Factory,
}

impl StatusSubscriber {
    /// Opens (or creates) the run's status service.
    pub fn new(ctx: &IpcContext) -> Result<Self> {
        let service = open_status(ctx)?;
        let subscriber =
            service.subscriber_builder().buffer_size(STATUS_BUFFER).create().map_err(|e| {
                IpcError::ipc(format!("create a subscriber on {}", ctx.service_name(Channel::Status)), e)
            })?;
        Ok(Self { schema_version: ctx.schema_version(), subscriber, _service: service })
    }

    /// Every heartbeat waiting, in arrival order, appended to `out`. An invalid record is
    /// skipped and counted in the returned number of rejects.
    pub fn drain_into(&self, out: &mut Vec<Heartbeat>) -> Result<usize> {
        let mut rejected = 0;
        while let Some(sample) = self.subscriber.receive().map_err(|e| IpcError::ipc("receive a heartbeat", e))? {
            let beat = *sample.payload();
            match beat.validate(self.schema_version) {
                Ok(()) => out.push(beat),
                Err(_) => rejected += 1,
            }
        }
        Ok(rejected)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_and_validation() {
        assert_eq!(size_of::<Heartbeat>(), 88);
        let b = Heartbeat { schema_version: 1, role: ROLE_ACTOR, ..Default::default() };
        assert!(b.validate(1).is_ok());
        assert!(Heartbeat { role: 0, ..b }.validate(1).unwrap_err().to_string().contains("role"));
        assert!(Heartbeat { state: 9, ..b }.validate(1).unwrap_err().to_string().contains("state"));
        assert!(b.validate(2).is_err());
    }
}
