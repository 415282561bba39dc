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

/// The sending side of a wake-up event: every port that sends on a channel has one, and a
/// process that must wake its own waiting thread from another (the bridge, when something
/// arrives from the link) makes one of its own there.
#[derive(Debug)]
pub struct Wake {
    notifier: Notifier<ipc::Service>,
    _service: EventFactory<ipc::Service>,
}

impl Wake {
    /// A notifier on `channel`'s event (one of the `…Ready` channels).
    pub fn new(ctx: &IpcContext, channel: Channel) -> Result<Self> {
        let service = open_event(ctx, channel)?;
        let notifier = service
            .notifier_builder()
            .create()
            .map_err(|e| IpcError::ipc(format!("create a notifier on {}", ctx.service_name(channel)), e))?;
        Ok(Self { notifier, _service: service })
    }

    /// Wakes every listener; returns how many were notified.
    pub fn notify(&self) -> Result<usize> {
        self.notifier.notify().map_err(|e| IpcError::ipc("notify listeners", e))
    }
}

/// The waiting side of a wake-up event (attach it to a [`WaitSet`] to wait on several at once).
#[derive(Debug)]
pub struct WakeListener {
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
            // A signal cut the wait short (SIGCONT after SIGSTOP, SIGCHLD, …): look again. A
            // process that stops on a signal notes it in a flag of its own, and every wait here
            // is short.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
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

/// One iceoryx2 WaitSet over several event listeners, created once and waited on many times
/// (its signal handling off: SIGINT and SIGTERM keep their actions). Attach the listeners with
/// [`WaitSet::attach`].
#[derive(Debug)]
pub struct WaitSet {
    inner: iceoryx2::waitset::WaitSet<ipc::Service>,
}

impl WaitSet {
    /// An empty wait set.
    pub fn new() -> Result<Self> {
        let inner = WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| IpcError::ipc("create a wait set", e))?;
        Ok(Self { inner })
    }

    /// A [`Waiter`] on `listeners` (e.g. [`crate::RolloutSubscriber::wake`]).
    pub fn attach<'a>(&'a self, listeners: &[&'a WakeListener]) -> Result<Waiter<'a>> {
        let guards = listeners
            .iter()
            .map(|l| self.inner.attach_notification(&l.listener))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| IpcError::ipc("attach a listener to a wait set", e))?;
        Ok(Waiter { set: self, guards, listeners: listeners.to_vec() })
    }
}

/// Listeners attached to a [`WaitSet`].
pub struct Waiter<'a> {
    set: &'a WaitSet,
    guards: Vec<iceoryx2::waitset::WaitSetGuard<'a, 'a, ipc::Service>>,
    listeners: Vec<&'a WakeListener>,
}

impl std::fmt::Debug for Waiter<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Waiter").field("listeners", &self.listeners.len()).finish()
    }
}

impl Waiter<'_> {
    /// Sleeps until `ready()` holds (checked first, then after every notification on any of the
    /// listeners) or `timeout` passes; returns whether it holds. The notifications that woke it
    /// are taken, so a stale one costs one more check only.
    pub fn wait_until(&self, timeout: Duration, ready: impl FnMut() -> Result<bool>) -> Result<bool> {
        until(timeout, ready, |left| {
            let mut failed = None;
            let woke = |id: WaitSetAttachmentId<ipc::Service>| {
                for (guard, l) in self.guards.iter().zip(&self.listeners) {
                    if id.has_event_from(guard)
                        && let Err(e) = l.listener.try_wait(|_| {})
                    {
                        failed = Some(e);
                    }
                }
                CallbackProgression::Continue
            };
            match self.set.inner.wait_and_process_once_with_timeout(woke, left) {
                Ok(iceoryx2::waitset::WaitSetRunResult::TerminationRequest) => return Err(IpcError::Interrupted),
                // A signal cut the wait short (as in `WakeListener::wait_until`): look again.
                Ok(_) => {}
                Err(e) => return Err(IpcError::ipc("wait on a wait set", e)),
            }
            match failed {
                Some(e) => Err(IpcError::ipc("take a notification", e)),
                None => Ok(()),
            }
        })
    }
}
