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
    pub(crate) fn wait_until(&self, timeout: Duration, ready: impl FnMut() -> Result<bool>) -> Result<bool> {
        until(timeout, ready, |left| match self.listener.timed_wait(|_| {}, left) {
            Ok(_) => Ok(()),
            Err(ListenerWaitError::InterruptSignal) => Err(IpcError::Interrupted),
            Err(e) => Err(IpcError::ipc("wait on a listener", e)),
        })
    }
}

/// Checks `ready()`, and while it does not hold and `timeout` has not passed, sleeps in
/// `wait(time left)` and checks again; returns whether it holds.
fn until(
    timeout: Duration,
    mut ready: impl FnMut() -> Result<bool>,
    mut wait: impl FnMut(Duration) -> Result<()>,
) -> Result<bool> {
    let deadline = Instant::now() + timeout;
    loop {
        if ready()? {
            return Ok(true);
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(false);
        }
        wait(left)?;
    }
}

/// Sleeps until `ready()` holds (checked first, then after every notification on any of
/// `listeners`) or `timeout` passes; returns whether it holds. One iceoryx2 WaitSet waits on
/// every listener at once (its signal handling off: SIGINT and SIGTERM keep their actions); the
/// notifications that woke it are taken, so a stale one costs one more check only.
pub(crate) fn wait_any_until(
    listeners: &[&WakeListener],
    timeout: Duration,
    ready: impl FnMut() -> Result<bool>,
) -> Result<bool> {
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| IpcError::ipc("create a wait set", e))?;
    let guards = listeners
        .iter()
        .map(|l| waitset.attach_notification(&l.listener))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| IpcError::ipc("attach a listener to a wait set", e))?;
    until(timeout, ready, |left| {
        let mut failed = None;
        let woke = |id: WaitSetAttachmentId<ipc::Service>| {
            for (guard, l) in guards.iter().zip(listeners) {
                if id.has_event_from(guard)
                    && let Err(e) = l.listener.try_wait(|_| {})
                {
                    failed = Some(e);
                }
            }
            CallbackProgression::Continue
        };
        match waitset.wait_and_process_once_with_timeout(woke, left) {
            Ok(
                iceoryx2::waitset::WaitSetRunResult::Interrupt
                | iceoryx2::waitset::WaitSetRunResult::TerminationRequest,
            ) => {
                return Err(IpcError::Interrupted);
            }
            Ok(_) => {}
            Err(e) => return Err(IpcError::ipc("wait on a wait set", e)),
        }
        match failed {
            Some(e) => Err(IpcError::ipc("take a notification", e)),
            None => Ok(()),
        }
    })
}
