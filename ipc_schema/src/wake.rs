//! Event services that wake a waiting receiver instead of letting it poll.

use std::time::{Duration, Instant};

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;

use crate::error::{IpcError, Result};
use crate::run::{Channel, IpcContext};

/// Listeners and notifiers one event service of a run takes (every actor, the learner, the
/// orchestrator and some spare).
pub(crate) const MAX_EVENT_PORTS: usize = 256;

fn open_event(ctx: &IpcContext, channel: Channel) -> Result<EventFactory<ipc::Service>> {
    ctx.check_peer_schema(channel, MessagingPattern::Event)?;
    let name = ctx.iox_service_name(channel)?;
    ctx.node()
        .service_builder(&name)
        .event()
        .max_listeners(MAX_EVENT_PORTS)
        .max_notifiers(MAX_EVENT_PORTS)
        .max_nodes(MAX_EVENT_PORTS)
        .open_or_create_with_attributes(&ctx.schema_verifier()?)
        .map_err(|e| IpcError::ipc(format!("open event service {name}"), e))
}

/// The sending side of a wake-up event.
#[derive(Debug)]
pub(crate) struct Wake {
    notifier: Notifier<ipc::Service>,
    _service: EventFactory<ipc::Service>,
}

impl Wake {
    pub(crate) fn new(ctx: &IpcContext, channel: Channel) -> Result<Self> {
        let service = open_event(ctx, channel)?;
        let notifier = service
            .notifier_builder()
            .create()
            .map_err(|e| IpcError::ipc(format!("create a notifier on {}", ctx.service_name(channel)), e))?;
        Ok(Self { notifier, _service: service })
    }

    /// Wakes every listener; returns how many were notified.
    pub(crate) fn notify(&self) -> Result<usize> {
        self.notifier.notify().map_err(|e| IpcError::ipc("notify listeners", e))
    }
}

/// The waiting side of a wake-up event.
#[derive(Debug)]
pub(crate) struct WakeListener {
    listener: Listener<ipc::Service>,
    _service: EventFactory<ipc::Service>,
}

impl WakeListener {
    pub(crate) fn new(ctx: &IpcContext, channel: Channel) -> Result<Self> {
        let service = open_event(ctx, channel)?;
        let listener = service
            .listener_builder()
            .create()
            .map_err(|e| IpcError::ipc(format!("create a listener on {}", ctx.service_name(channel)), e))?;
        Ok(Self { listener, _service: service })
    }

    /// Sleeps until `ready()` holds (checked first, then after every notification) or `timeout`
    /// passes; returns whether it holds. Stale notifications only cost one more check.
    pub(crate) fn wait_until(&self, timeout: Duration, mut ready: impl FnMut() -> Result<bool>) -> Result<bool> {
        let deadline = Instant::now() + timeout;
        loop {
            if ready()? {
                return Ok(true);
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(false);
            }
            match self.listener.timed_wait(|_| {}, left) {
                Ok(_) => {}
                Err(ListenerWaitError::InterruptSignal) => return Err(IpcError::Interrupted),
                Err(e) => return Err(IpcError::ipc("wait on a listener", e)),
            }
        }
    }
}
