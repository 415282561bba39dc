//! Policy weights, learner → actors: every tensor of [`ModelDims::tensors`], in order, as one
//! `[f32]` behind a [`WeightsHeader`].
//!
//! Latest wins: the service keeps safe overflow on (a slow actor never holds the learner back;
//! older versions in its buffer are overwritten) and a history of 1, so an actor that joins late
//! gets the newest weights when the learner next publishes or calls
//! [`WeightsPublisher::update_connections`] (iceoryx2 0.10 delivers history from the publisher's
//! side, on its next send or connection update; the learner calls it in its loop). Every publish
//! also notifies the `weights-ready` event, so actors sleep in
//! [`WeightsSubscriber::wait_timeout`] instead of polling.

use std::time::Duration;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::error::{IpcError, Result, check_schema};
use crate::model::ModelDims;
use crate::run::{Channel, IpcContext};
use crate::status::unix_ns;
use crate::wake::{Wake, WakeListener};

/// Subscribers (actors plus the orchestrator and spares) the weights service takes.
pub const MAX_WEIGHTS_SUBSCRIBERS: usize = 68;

/// The header of a weights message. `#[repr(C)]`, 64 bytes, no padding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct WeightsHeader {
    /// [`crate::SCHEMA_VERSION`] of the learner.
    pub schema_version: u32,
    /// Reserved, 0.
    pub flags: u32,
    /// Policy version (number of PPO updates behind these weights).
    pub version: u64,
    /// [`ModelDims::layout_hash`].
    pub layout_hash: u64,
    /// Floats in the payload ([`ModelDims::actor_len`]: the policy's tensors; the critic stays
    /// with the learner).
    pub len: u64,
    /// When the learner sent it: nanoseconds since the Unix epoch (wall clock), set just before
    /// the send, for measuring how long a hot swap takes.
    pub published_unix_ns: u64,
    /// Network shapes.
    pub dims: ModelDims,
    /// Reserved, 0 (where padding would be: every byte is a field, see [`crate::wire`]).
    pub reserved: u32,
}

impl Default for WeightsHeader {
    fn default() -> Self {
        Self {
            schema_version: 0,
            flags: 0,
            version: 0,
            layout_hash: 0,
            len: 0,
            published_unix_ns: 0,
            dims: ModelDims { obs: 0, state: 0, hidden: 0, choices: 0, drive: 0 },
            reserved: 0,
        }
    }
}

type Factory = PubSubFactory<ipc::Service, [f32], WeightsHeader>;

fn open_weights(ctx: &IpcContext) -> Result<Factory> {
    ctx.check_peer_schema(Channel::Weights, MessagingPattern::PublishSubscribe)?;
    let name = ctx.iox_service_name(Channel::Weights)?;
    ctx.node()
        .service_builder(&name)
        .publish_subscribe::<[f32]>()
        .user_header::<WeightsHeader>()
        .enable_safe_overflow(true)
        .history_size(1)
        .subscriber_max_buffer_size(2)
        // An actor holds the weights it acts with while `latest` holds the newest so far and
        // receives one more: three at once.
        .subscriber_max_borrowed_samples(3)
        .max_publishers(2)
        .max_subscribers(MAX_WEIGHTS_SUBSCRIBERS)
        .max_nodes(MAX_WEIGHTS_SUBSCRIBERS + 8)
        .open_or_create_with_attributes(&ctx.schema_verifier()?)
        .map_err(|e| IpcError::ipc(format!("open service {name}"), e))
}

/// Checks a weights header against what this end expects.
pub fn validate_weights(
    schema_version: u32,
    dims: &ModelDims,
    header: &WeightsHeader,
    payload_len: usize,
) -> Result<()> {
    check_schema(schema_version, header.schema_version)
        .map_err(|error| IpcError::Schema { service: "weights header".into(), error })?;
    let bad = |field, expected: u64, got: u64| IpcError::InvalidMessage { message: "weights", field, expected, got };
    let ours = [dims.obs, dims.state, dims.hidden, dims.choices, dims.drive];
    let theirs = [header.dims.obs, header.dims.state, header.dims.hidden, header.dims.choices, header.dims.drive];
    let names = ["dims.obs", "dims.state", "dims.hidden", "dims.choices", "dims.drive"];
    for ((name, a), b) in names.into_iter().zip(ours).zip(theirs) {
        if a != b {
            return Err(bad(name, a as u64, b as u64));
        }
    }
    if header.layout_hash != dims.layout_hash() {
        return Err(bad("layout_hash", dims.layout_hash(), header.layout_hash));
    }
    let len = dims.actor_len() as u64;
    if header.len != len {
        return Err(bad("len", len, header.len));
    }
    if payload_len as u64 != len {
        return Err(bad("payload length", len, payload_len as u64));
    }
    Ok(())
}

/// The learner's end of the weights service.
#[derive(Debug)]
pub struct WeightsPublisher {
    dims: ModelDims,
    schema_version: u32,
    publisher: Publisher<ipc::Service, [f32], WeightsHeader>,
    service: Factory,
    wake: Wake,
    subscribers_seen: usize,
}

impl WeightsPublisher {
    /// Opens (or creates) the run's weights service for networks of `dims`.
    pub fn new(ctx: &IpcContext, dims: ModelDims) -> Result<Self> {
        let service = open_weights(ctx)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(dims.actor_len())
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| IpcError::ipc(format!("create a publisher on {}", ctx.service_name(Channel::Weights)), e))?;
        let wake = Wake::new(ctx, Channel::WeightsReady)?;
        Ok(Self { dims, schema_version: ctx.schema_version(), publisher, service, wake, subscribers_seen: 0 })
    }

    /// The network shapes.
    pub fn dims(&self) -> &ModelDims {
        &self.dims
    }

    /// Publishes the policy of `weights` as `version` and wakes the actors; returns how many
    /// subscribers got it. `weights` is the policy's tensors ([`ModelDims::actor_len`] floats) or
    /// the learner's whole flat ([`ModelDims::total_len`]), whose critic tensors (they follow the
    /// actor's) are left out.
    pub fn publish(&mut self, version: u64, weights: &[f32]) -> Result<usize> {
        let len = self.dims.actor_len();
        let weights = if weights.len() == self.dims.total_len() { &weights[..len] } else { weights };
        if weights.len() != len {
            return Err(IpcError::InvalidMessage {
                message: "weights to publish",
                field: "length",
                expected: len as u64,
                got: weights.len() as u64,
            });
        }
        self.publish_with(version, |out| out.copy_from_slice(weights))
    }

    /// Publishes `version`, letting `fill` write the policy's [`ModelDims::actor_len`] floats
    /// straight into shared memory (zero-filled first).
    pub fn publish_with(&mut self, version: u64, fill: impl FnOnce(&mut [f32])) -> Result<usize> {
        let len = self.dims.actor_len();
        let mut sample = self.publisher.loan_slice(len).map_err(|e| IpcError::ipc("loan a weights message", e))?;
        *sample.user_header_mut() = WeightsHeader {
            schema_version: self.schema_version,
            flags: 0,
            version,
            layout_hash: self.dims.layout_hash(),
            len: len as u64,
            published_unix_ns: 0,
            dims: self.dims,
            reserved: 0,
        };
        fill(sample.payload_mut());
        sample.user_header_mut().published_unix_ns = unix_ns();
        let receivers = sample.send().map_err(|e| IpcError::ipc(format!("send weights version {version}"), e))?;
        self.subscribers_seen = self.subscribers();
        self.wake.notify()?;
        Ok(receivers)
    }

    /// Connects subscribers that joined since the last call or publish, hands them the latest
    /// weights (history) and wakes them. Cheap when nobody joined; call it in the learner's loop.
    /// Returns whether new subscribers were seen.
    pub fn update_connections(&mut self) -> Result<bool> {
        self.publisher.update_connections().map_err(|e| IpcError::ipc("update the weights connections", e))?;
        let now = self.subscribers();
        let joined = now > self.subscribers_seen;
        self.subscribers_seen = now;
        if joined {
            self.wake.notify()?;
        }
        Ok(joined)
    }

    /// Subscribers of the weights service now.
    pub fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }
}

/// An actor's end of the weights service.
#[derive(Debug)]
pub struct WeightsSubscriber {
    dims: ModelDims,
    schema_version: u32,
    subscriber: Subscriber<ipc::Service, [f32], WeightsHeader>,
    wake: WakeListener,
    _service: Factory,
}

impl WeightsSubscriber {
    /// Opens (or creates) the run's weights service, expecting networks of `dims`.
    pub fn new(ctx: &IpcContext, dims: ModelDims) -> Result<Self> {
        let service = open_weights(ctx)?;
        let subscriber =
            service.subscriber_builder().buffer_size(2).history_request(1).create().map_err(|e| {
                IpcError::ipc(format!("create a subscriber on {}", ctx.service_name(Channel::Weights)), e)
            })?;
        let wake = WakeListener::new(ctx, Channel::WeightsReady)?;
        Ok(Self { dims, schema_version: ctx.schema_version(), subscriber, wake, _service: service })
    }

    /// The newest weights waiting, older ones dropped; `None` when nothing new arrived. Weights of
    /// another shape or schema version are an error naming the field (expected and got).
    pub fn latest(&self) -> Result<Option<WeightsSample>> {
        let mut newest = None;
        while let Some(sample) = self.subscriber.receive().map_err(|e| IpcError::ipc("receive weights", e))? {
            newest = Some(sample);
        }
        let Some(sample) = newest else { return Ok(None) };
        validate_weights(self.schema_version, &self.dims, sample.user_header(), sample.payload().len())?;
        Ok(Some(WeightsSample { sample }))
    }

    /// Whether weights are waiting.
    pub fn has_new(&self) -> Result<bool> {
        self.subscriber.has_samples().map_err(|e| IpcError::ipc("look for weights", e))
    }

    /// Sleeps until weights are waiting (woken by the learner's event) or `timeout` passes;
    /// returns whether some are waiting.
    pub fn wait_timeout(&self, timeout: Duration) -> Result<bool> {
        self.wake.wait_until(timeout, || self.has_new())
    }
}

/// Received weights; hold the shared memory until dropped (copy them into the network, drop).
#[derive(Debug)]
pub struct WeightsSample {
    sample: Sample<ipc::Service, [f32], WeightsHeader>,
}

impl WeightsSample {
    /// The header (validated).
    pub fn header(&self) -> &WeightsHeader {
        self.sample.user_header()
    }

    /// Its version.
    pub fn version(&self) -> u64 {
        self.sample.user_header().version
    }

    /// The flat parameters, in [`ModelDims::tensors`] order.
    pub fn weights(&self) -> &[f32] {
        self.sample.payload()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_64_bytes_and_the_clock_runs() {
        assert_eq!(size_of::<WeightsHeader>(), 64);
        let (a, b) = (unix_ns(), unix_ns());
        assert!(a > 1_600_000_000_000_000_000 && b >= a, "{a} {b}");
    }
}
