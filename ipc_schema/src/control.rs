//! The orchestrator's control channel: stop, pause, resume.
//!
//! Publish-subscribe of a small fixed [`Control`] record, plus the `control-ready` event so a
//! paused process sleeps until the next command. Commands are state changes and the latest one
//! is the state, so the service keeps safe overflow on (the orchestrator never waits on a stuck
//! process) and a history of 1 (a process that joins late learns the current state when the
//! orchestrator next sends or calls [`ControlPublisher::update_connections`]). The simplest robust
//! choice: no request-response, no acknowledgement; the orchestrator confirms a stop by reaping
//! the processes.

use std::time::Duration;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::error::{IpcError, Result, check_schema};
use crate::run::{Channel, IpcContext};
use crate::wake::{Wake, WakeListener};

/// `target` value that addresses every process.
pub const ALL_TARGETS: u32 = u32::MAX;
/// Target of a control record meant for every actor (ids below this) but not the learner.
pub const ALL_ACTORS: u32 = u32::MAX - 2;
/// Target id of the learner.
pub const LEARNER: u32 = u32::MAX - 1;

/// Subscribers the control service takes.
pub const MAX_CONTROL_SUBSCRIBERS: usize = 72;

/// A control command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Command {
    /// Finish the current chunk, drop the ports and exit.
    Stop = 1,
    /// Stop stepping until [`Command::Resume`].
    Pause = 2,
    /// Step again.
    Resume = 3,
}

impl Command {
    /// The command of a wire code.
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Command::Stop),
            2 => Some(Command::Pause),
            3 => Some(Command::Resume),
            _ => None,
        }
    }
}

/// The wire record. `#[repr(C)]`, 24 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
pub struct Control {
    /// [`crate::SCHEMA_VERSION`] of the orchestrator.
    pub schema_version: u32,
    /// [`Command`] code (Stop = 1, Pause = 2, Resume = 3).
    pub command: u32,
    /// Sequence number, from 1.
    pub seq: u64,
    /// Actor id it is meant for, or [`ALL_TARGETS`].
    pub target: u32,
    /// Reserved, 0.
    pub reserved: u32,
}

impl Control {
    /// Whether it addresses `actor_id`.
    pub fn is_for(&self, actor_id: u32) -> bool {
        self.target == ALL_TARGETS || self.target == actor_id || (self.target == ALL_ACTORS && actor_id < ALL_ACTORS)
    }

    /// Its command; an unknown code is an error.
    pub fn command(&self) -> Result<Command> {
        Command::from_code(self.command).ok_or(IpcError::InvalidMessage {
            message: "control",
            field: "command (1..=3)",
            expected: 1,
            got: self.command as u64,
        })
    }
}

type Factory = PubSubFactory<ipc::Service, Control, ()>;

fn open_control(ctx: &IpcContext) -> Result<Factory> {
    ctx.check_peer_schema(Channel::Control, MessagingPattern::PublishSubscribe)?;
    let name = ctx.iox_service_name(Channel::Control)?;
    ctx.node()
        .service_builder(&name)
        .publish_subscribe::<Control>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(8)
        .subscriber_max_borrowed_samples(2)
        .max_publishers(2)
        .max_subscribers(MAX_CONTROL_SUBSCRIBERS)
        .max_nodes(MAX_CONTROL_SUBSCRIBERS + 8)
        .open_or_create_with_attributes(&ctx.schema_verifier()?)
        .map_err(|e| IpcError::ipc(format!("open service {name}"), e))
}

/// The orchestrator's end.
#[derive(Debug)]
pub struct ControlPublisher {
    schema_version: u32,
    seq: u64,
    publisher: Publisher<ipc::Service, Control, ()>,
    wake: Wake,
    _service: Factory,
}

impl ControlPublisher {
    /// Opens (or creates) the run's control service.
    pub fn new(ctx: &IpcContext) -> Result<Self> {
        let service = open_control(ctx)?;
        let publisher = service
            .publisher_builder()
            .create()
            .map_err(|e| IpcError::ipc(format!("create a publisher on {}", ctx.service_name(Channel::Control)), e))?;
        let wake = Wake::new(ctx, Channel::ControlReady)?;
        Ok(Self { schema_version: ctx.schema_version(), seq: 0, publisher, wake, _service: service })
    }

    /// Sends `command` to `target` (an actor id or [`ALL_TARGETS`]) and wakes the listeners;
    /// returns its sequence number.
    pub fn send(&mut self, command: Command, target: u32) -> Result<u64> {
        self.seq += 1;
        let msg = Control {
            schema_version: self.schema_version,
            command: command as u32,
            seq: self.seq,
            target,
            reserved: 0,
        };
        self.publisher.send_copy(msg).map_err(|e| IpcError::ipc(format!("send control {command:?}"), e))?;
        self.wake.notify()?;
        Ok(self.seq)
    }

    /// Connects late subscribers and hands them the last command (history).
    pub fn update_connections(&self) -> Result<()> {
        self.publisher.update_connections().map_err(|e| IpcError::ipc("update the control connections", e))?;
        self.wake.notify()?;
        Ok(())
    }
}

/// A process's end: actors, the learner.
#[derive(Debug)]
pub struct ControlSubscriber {
    schema_version: u32,
    subscriber: Subscriber<ipc::Service, Control, ()>,
    wake: WakeListener,
    _service: Factory,
}

impl ControlSubscriber {
    /// Opens (or creates) the run's control service.
    pub fn new(ctx: &IpcContext) -> Result<Self> {
        let service = open_control(ctx)?;
        let subscriber = service
            .subscriber_builder()
            .create()
            .map_err(|e| IpcError::ipc(format!("create a subscriber on {}", ctx.service_name(Channel::Control)), e))?;
        let wake = WakeListener::new(ctx, Channel::ControlReady)?;
        Ok(Self { schema_version: ctx.schema_version(), subscriber, wake, _service: service })
    }

    /// The next control record waiting, if any (schema version checked).
    pub fn receive(&self) -> Result<Option<Control>> {
        let Some(sample) = self.subscriber.receive().map_err(|e| IpcError::ipc("receive control", e))? else {
            return Ok(None);
        };
        let msg = *sample.payload();
        check_schema(self.schema_version, msg.schema_version)
            .map_err(|error| IpcError::Schema { service: "control record".into(), error })?;
        Ok(Some(msg))
    }

    /// Every waiting record for `actor_id`, reduced to the latest command (the state); `None`
    /// when none is waiting.
    pub fn latest_for(&self, actor_id: u32) -> Result<Option<Command>> {
        let mut latest = None;
        while let Some(msg) = self.receive()? {
            if msg.is_for(actor_id) {
                latest = Some(msg.command()?);
            }
        }
        Ok(latest)
    }

    /// Whether a record is waiting.
    pub fn has_records(&self) -> Result<bool> {
        self.subscriber.has_samples().map_err(|e| IpcError::ipc("look for control records", e))
    }

    /// The event the orchestrator notifies with every record (for a [`crate::WaitSet`]).
    pub fn wake(&self) -> &WakeListener {
        &self.wake
    }

    /// Sleeps until a record is waiting (woken by the orchestrator's event) or `timeout` passes.
    pub fn wait_timeout(&self, timeout: Duration) -> Result<bool> {
        self.wake.wait_until(timeout, || {
            self.subscriber.has_samples().map_err(|e| IpcError::ipc("look for control records", e))
        })
    }
}
