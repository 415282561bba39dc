//! Rollout chunks, actors → learner: `T` steps of `E` environments of `R` robots in ONE `[f32]`
//! payload behind a [`ChunkHeader`].
//!
//! **Layout.** [`RolloutLayout::new`] computes, from [`RolloutDims`], the offset and length of
//! every array ([`Field`]) in the payload, in this order, each row-major with the step outermost:
//!
//! | field | shape | meaning |
//! |---|---|---|
//! | `obs` | T×E×R×obs | actor input per robot |
//! | `state` | T×E×state | the environment's centralized state, once per environment |
//! | `mask` | T×E×R×choices | allowed task choices, 0/1 |
//! | `choice` | T×E×R | task choice index taken |
//! | `drive` | T×E×R×drive | drive action taken (pre-squash sample) |
//! | `logp` | T×E×R | log π(choice, drive) under the behaviour policy |
//! | `reward` | T×E×R | total reward of the step |
//! | `done` | T×E | terminated after the step, 0/1 |
//! | `truncated` | T×E | truncated after the step, 0/1 |
//! | `policy_version` | T | weights version that acted at the step |
//! | `steered` | T×E×R | 1 where the drive command moved the robot, 0 where the simulator ignored it (serving, parked, no goal) |
//! | `next_state` | E×state | the centralized state after step T (the GAE bootstrap's) |
//!
//! No values: the learner computes them with its current critic (from `state` and `next_state`),
//! so the actor never runs the critic. The critic's input for robot `i` is its environment's
//! state followed by a one-hot of `i` ([`critic_inputs`]); the chunk carries the state once per
//! environment and the learner builds the robots' rows, so the robots' shared state crosses the
//! bus and the network once, not `R` times.
//!
//! **Everything is f32.** Choice indices, 0/1 flags and policy versions are small integers, which
//! f32 holds exactly up to 2²⁴ = 16 777 216 (choices and flags never come near; policy versions
//! beyond that lose exactness in the per-step array, while the header's `policy_version_min/max`
//! stay exact u64). Readers convert with `as u32` / `!= 0.0`.
//!
//! **Zero copy.** [`RolloutPublisher::loan`] hands out the chunk in shared memory; the actor's
//! environments write into its arrays in place ([`RolloutChunkMut::arrays_mut`]), and
//! [`RolloutChunkMut::send`] only passes an offset. The learner reads the same memory through
//! [`RolloutChunk`].
//!
//! **Lossless by default.** The service has safe overflow off and publishers use
//! `BackpressureStrategy::RetryUntilDelivered`: when a subscriber's buffer is full, `send` waits
//! until the learner has taken a chunk (it stops waiting if the subscriber goes away).
//!
//! **The handshake.** iceoryx2 0.10 only waits for a subscriber whose side of the connection is
//! open: until the subscriber has run its own connection update, a publisher that finds the buffer
//! full *drops* the chunk (`NoConnectedReceiverAndBufferIsFull`; `send` counts 0 for it), and a
//! chunk sent while no subscriber exists reaches nobody. So an actor calls
//! [`RolloutPublisher::wait_for_subscribers`] before its first chunk: it wakes the learner through
//! `rollouts-ready` and waits for an acknowledgement on `rollouts-ack`, which
//! [`RolloutSubscriber`] publishes for every publisher only after its connection update has
//! opened the connection to it. After that, nothing is lost. [`SeqTracker`] finds gaps by
//! sequence number.
//!
//! **Flow control.** A subscriber also acknowledges every chunk it takes out of its buffer
//! ([`AckKind::Taken`], with the chunk's publisher and `seq`), and
//! [`RolloutPublisher::in_flight`] counts the chunks sent but not yet taken. An actor starts a
//! chunk only when its previous one has been taken ([`RolloutPublisher::wait_in_flight`]), so it
//! fills the chunk during the learner's update with the newest weights and the learner takes it at
//! its next gather: a policy lag of one update. Without it the actor fills chunks ahead of the
//! learner, each waiting in the buffer for its turn, and PPO learns from data several updates
//! old.

use std::cell::{Cell, RefCell};
use std::collections::{HashMap, HashSet};
use std::ops::Range;
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::error::{IpcError, Result, check_schema};
use crate::run::{Channel, IpcContext};
use crate::wake::{Wake, WakeListener};

/// Sizes of a rollout chunk. All fields are u32 so the struct can sit in a message header.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, ZeroCopySend)]
#[repr(C)]
pub struct RolloutDims {
    /// Steps per chunk (T).
    pub steps: u32,
    /// Environments of the actor's `VecEnv` (E).
    pub envs: u32,
    /// Robots per environment (R).
    pub robots: u32,
    /// Observation length per robot.
    pub obs: u32,
    /// Centralized state length per environment (the critic's input without the robot's
    /// one-hot: see [`RolloutDims::critic_width`]).
    pub state: u32,
    /// Task choices (K candidates + wait).
    pub choices: u32,
    /// Drive action dimensions.
    pub drive: u32,
    /// Reward terms of the env (in the episode stats; no chunk array holds them).
    pub terms: u32,
}

impl RolloutDims {
    /// The critic's input length per robot: the environment's state and a one-hot of the robot.
    pub fn critic_width(&self) -> usize {
        self.state as usize + self.robots as usize
    }

    /// The fields with their names, in header order.
    pub fn named(&self) -> [(&'static str, u32); 8] {
        [
            ("dims.steps", self.steps),
            ("dims.envs", self.envs),
            ("dims.robots", self.robots),
            ("dims.obs", self.obs),
            ("dims.state", self.state),
            ("dims.choices", self.choices),
            ("dims.drive", self.drive),
            ("dims.terms", self.terms),
        ]
    }
}

/// Writes each robot's critic input: its environment's centralized state (`envs` states of
/// equal length, one after the other), then its one-hot index, `envs × robots` rows in all.
pub fn critic_inputs(states: &[f32], envs: usize, robots: usize, out: &mut [f32]) {
    let s = states.len() / envs.max(1);
    let width = s + robots;
    debug_assert_eq!(out.len(), envs * robots * width);
    for e in 0..envs {
        for i in 0..robots {
            let row = &mut out[(e * robots + i) * width..(e * robots + i + 1) * width];
            row[..s].copy_from_slice(&states[e * s..(e + 1) * s]);
            row[s..].fill(0.0);
            row[s + i] = 1.0;
        }
    }
}

/// One array of a rollout chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Field {
    /// Observations, T×E×R×obs.
    Obs,
    /// Centralized states, T×E×state.
    State,
    /// Action masks, T×E×R×choices.
    Mask,
    /// Task choice indices, T×E×R.
    Choice,
    /// Drive actions, T×E×R×drive.
    Drive,
    /// Log-probabilities of the actions taken, T×E×R.
    LogProb,
    /// Total rewards, T×E×R.
    Reward,
    /// Terminated flags, T×E.
    Done,
    /// Truncated flags, T×E.
    Truncated,
    /// Policy version per step, T.
    PolicyVersion,
    /// Whether the drive command took effect, T×E×R (0/1). Where it did not (the robot was
    /// serving, parked, or had no goal in the paper mode), the drive is no part of the action:
    /// `logp` holds the task choice's log-probability alone and the learner leaves the drive
    /// out of the ratio and the gradient.
    Steered,
    /// Centralized states after the last step, E×state.
    NextState,
}

impl Field {
    /// Every field, in payload order.
    pub const ALL: [Field; 12] = [
        Field::Obs,
        Field::State,
        Field::Mask,
        Field::Choice,
        Field::Drive,
        Field::LogProb,
        Field::Reward,
        Field::Done,
        Field::Truncated,
        Field::PolicyVersion,
        Field::Steered,
        Field::NextState,
    ];

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Field::Obs => "obs",
            Field::State => "state",
            Field::Mask => "mask",
            Field::Choice => "choice",
            Field::Drive => "drive",
            Field::LogProb => "logp",
            Field::Reward => "reward",
            Field::Done => "done",
            Field::Truncated => "truncated",
            Field::PolicyVersion => "policy_version",
            Field::Steered => "steered",
            Field::NextState => "next_state",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// Floats a chunk may hold (4 GiB); larger dims are refused.
pub const MAX_CHUNK_FLOATS: usize = 1 << 30;

/// The largest flow-control window an actor may be given: chunks sent and not yet taken
/// ([`RolloutPublisher::wait_in_flight`]).
pub const MAX_CHUNKS_IN_FLIGHT: u64 = 16;

/// Offsets and lengths of every array in a chunk's payload; both ends compute it from the dims.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RolloutLayout {
    dims: RolloutDims,
    /// Rows (steps) of each field: T, or 1 for `next_state`.
    rows: [usize; 12],
    /// Elements per row of each field.
    per_row: [usize; 12],
    /// Start of each field, and the total at the end.
    offsets: [usize; 13],
}

impl RolloutLayout {
    /// The layout of `dims`. Steps, envs, robots, obs, state and choices must be at least 1
    /// (drive and terms may be 0), and the chunk at most [`MAX_CHUNK_FLOATS`].
    pub fn new(dims: RolloutDims) -> Result<Self> {
        for (name, v) in &dims.named()[..6] {
            if *v == 0 {
                return Err(IpcError::InvalidDims { reason: format!("{name} is 0") });
            }
        }
        let d = |v: u32| v as u64;
        let (t, e, r) = (d(dims.steps), d(dims.envs), d(dims.robots));
        let er = e * r;
        let rows_per = |f: Field| -> (u64, u64) {
            match f {
                Field::Obs => (t, er * d(dims.obs)),
                Field::State => (t, e * d(dims.state)),
                Field::Mask => (t, er * d(dims.choices)),
                Field::Choice | Field::LogProb | Field::Reward | Field::Steered => (t, er),
                Field::Drive => (t, er * d(dims.drive)),
                Field::Done | Field::Truncated => (t, e),
                Field::PolicyVersion => (t, 1),
                Field::NextState => (1, e * d(dims.state)),
            }
        };
        let mut total: u64 = 0;
        let mut rows = [0; 12];
        let mut per_row = [0; 12];
        let mut offsets = [0; 13];
        for f in Field::ALL {
            let (nr, np) = rows_per(f);
            offsets[f.index()] = total as usize;
            total += nr * np;
            if total > MAX_CHUNK_FLOATS as u64 {
                return Err(IpcError::InvalidDims {
                    reason: format!("a chunk of {dims:?} holds more than {MAX_CHUNK_FLOATS} floats"),
                });
            }
            rows[f.index()] = nr as usize;
            per_row[f.index()] = np as usize;
        }
        offsets[12] = total as usize;
        Ok(Self { dims, rows, per_row, offsets })
    }

    /// The dims it was computed from.
    pub fn dims(&self) -> RolloutDims {
        self.dims
    }

    /// Floats in the payload.
    pub fn len(&self) -> usize {
        self.offsets[12]
    }

    /// Whether the payload is empty (never, for valid dims).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes of the payload.
    pub fn bytes(&self) -> usize {
        self.len() * size_of::<f32>()
    }

    /// Where `field` lies in the payload.
    pub fn range(&self, field: Field) -> Range<usize> {
        let i = field.index();
        self.offsets[i]..self.offsets[i + 1]
    }

    /// Rows of `field`: T, or 1 for [`Field::NextState`].
    pub fn rows(&self, field: Field) -> usize {
        self.rows[field.index()]
    }

    /// Elements per step (row) of `field`, e.g. E×R×obs for [`Field::Obs`].
    pub fn per_step(&self, field: Field) -> usize {
        self.per_row[field.index()]
    }

    /// Where step `t` of `field` lies in the payload (`t` < [`Self::rows`]).
    pub fn step_range(&self, field: Field, t: usize) -> Range<usize> {
        let n = self.per_step(field);
        let start = self.offsets[field.index()] + t * n;
        start..start + n
    }

    /// A hash of the layout (FNV-1a over the dims and the field names in order), carried in every
    /// chunk header so a receiver can refuse chunks of another shape.
    pub fn hash(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h ^= b as u64;
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        for (_, v) in self.dims.named() {
            eat(&v.to_le_bytes());
        }
        for f in Field::ALL {
            eat(f.name().as_bytes());
        }
        h
    }

    /// The arrays of a payload of this layout (`payload.len()` must equal [`Self::len`]).
    pub fn arrays<'a>(&self, payload: &'a [f32]) -> RolloutArrays<'a> {
        let mut rest = payload;
        let mut take = |f: Field| {
            let (head, tail) = rest.split_at(self.range(f).len());
            rest = tail;
            head
        };
        RolloutArrays {
            obs: take(Field::Obs),
            state: take(Field::State),
            mask: take(Field::Mask),
            choice: take(Field::Choice),
            drive: take(Field::Drive),
            logp: take(Field::LogProb),
            reward: take(Field::Reward),
            done: take(Field::Done),
            truncated: take(Field::Truncated),
            policy_version: take(Field::PolicyVersion),
            steered: take(Field::Steered),
            next_state: take(Field::NextState),
        }
    }

    /// The arrays of a payload of this layout, mutable and disjoint (`payload.len()` must equal
    /// [`Self::len`]).
    pub fn arrays_mut<'a>(&self, payload: &'a mut [f32]) -> RolloutArraysMut<'a> {
        let mut rest = payload;
        let mut take = |f: Field| {
            let (head, tail) = std::mem::take(&mut rest).split_at_mut(self.range(f).len());
            rest = tail;
            head
        };
        RolloutArraysMut {
            layout: *self,
            obs: take(Field::Obs),
            state: take(Field::State),
            mask: take(Field::Mask),
            choice: take(Field::Choice),
            drive: take(Field::Drive),
            logp: take(Field::LogProb),
            reward: take(Field::Reward),
            done: take(Field::Done),
            truncated: take(Field::Truncated),
            policy_version: take(Field::PolicyVersion),
            steered: take(Field::Steered),
            next_state: take(Field::NextState),
        }
    }

    /// Checks a received header and payload length against this layout, field by field; the
    /// error names the first field that differs.
    pub fn validate(&self, schema_version: u32, header: &ChunkHeader, payload_len: usize) -> Result<()> {
        check_schema(schema_version, header.schema_version)
            .map_err(|error| IpcError::Schema { service: "rollout chunk header".into(), error })?;
        let bad = |field, expected: u64, got: u64| IpcError::InvalidMessage {
            message: "rollout chunk",
            field,
            expected,
            got,
        };
        for ((field, ours), (_, theirs)) in self.dims.named().into_iter().zip(header.dims.named()) {
            if ours != theirs {
                return Err(bad(field, ours as u64, theirs as u64));
            }
        }
        if header.layout_hash != self.hash() {
            return Err(bad("layout_hash", self.hash(), header.layout_hash));
        }
        if header.payload_len != self.len() as u64 {
            return Err(bad("payload_len", self.len() as u64, header.payload_len));
        }
        if payload_len != self.len() {
            return Err(bad("payload length", self.len() as u64, payload_len as u64));
        }
        if header.policy_version_min > header.policy_version_max {
            return Err(bad("policy_version_min", header.policy_version_max, header.policy_version_min));
        }
        Ok(())
    }
}

/// Read-only views of every array of a chunk (see the table in [`crate::rollout`]).
#[derive(Debug, Clone, Copy)]
#[allow(missing_docs)]
pub struct RolloutArrays<'a> {
    pub obs: &'a [f32],
    pub state: &'a [f32],
    pub mask: &'a [f32],
    pub choice: &'a [f32],
    pub drive: &'a [f32],
    pub logp: &'a [f32],
    pub reward: &'a [f32],
    pub done: &'a [f32],
    pub truncated: &'a [f32],
    pub policy_version: &'a [f32],
    pub steered: &'a [f32],
    pub next_state: &'a [f32],
}

/// Mutable, disjoint views of every array of a chunk, for writing in place.
#[derive(Debug)]
#[allow(missing_docs)]
pub struct RolloutArraysMut<'a> {
    layout: RolloutLayout,
    pub obs: &'a mut [f32],
    pub state: &'a mut [f32],
    pub mask: &'a mut [f32],
    pub choice: &'a mut [f32],
    pub drive: &'a mut [f32],
    pub logp: &'a mut [f32],
    pub reward: &'a mut [f32],
    pub done: &'a mut [f32],
    pub truncated: &'a mut [f32],
    pub policy_version: &'a mut [f32],
    pub steered: &'a mut [f32],
    pub next_state: &'a mut [f32],
}

/// Mutable views of one step of every step-indexed array (what one `VecEnv::step` and one policy
/// forward pass write).
#[derive(Debug)]
#[allow(missing_docs)]
pub struct StepMut<'s> {
    pub obs: &'s mut [f32],
    pub state: &'s mut [f32],
    pub mask: &'s mut [f32],
    pub choice: &'s mut [f32],
    pub drive: &'s mut [f32],
    pub logp: &'s mut [f32],
    pub reward: &'s mut [f32],
    pub done: &'s mut [f32],
    pub truncated: &'s mut [f32],
    pub policy_version: &'s mut f32,
    pub steered: &'s mut [f32],
}

impl RolloutArraysMut<'_> {
    /// Step `t` (< T) of every step-indexed array.
    pub fn step(&mut self, t: usize) -> StepMut<'_> {
        let l = self.layout;
        let at = |f: Field| {
            let n = l.per_step(f);
            t * n..(t + 1) * n
        };
        StepMut {
            obs: &mut self.obs[at(Field::Obs)],
            state: &mut self.state[at(Field::State)],
            mask: &mut self.mask[at(Field::Mask)],
            choice: &mut self.choice[at(Field::Choice)],
            drive: &mut self.drive[at(Field::Drive)],
            logp: &mut self.logp[at(Field::LogProb)],
            reward: &mut self.reward[at(Field::Reward)],
            done: &mut self.done[at(Field::Done)],
            truncated: &mut self.truncated[at(Field::Truncated)],
            policy_version: &mut self.policy_version[t],
            steered: &mut self.steered[at(Field::Steered)],
        }
    }
}

/// The per-chunk user header. `#[repr(C)]`, no padding (88 bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
pub struct ChunkHeader {
    /// [`crate::SCHEMA_VERSION`] of the sender.
    pub schema_version: u32,
    /// Which actor sent it.
    pub actor_id: u32,
    /// Which life of that actor (bumped on every restart), so a restarted actor's `seq` starting
    /// over is not a duplicate.
    pub incarnation: u32,
    /// Reserved, 0.
    pub flags: u32,
    /// Per (actor, incarnation) sequence number, from 0, one per chunk sent.
    pub seq: u64,
    /// Lowest policy version of the chunk's steps.
    pub policy_version_min: u64,
    /// Highest policy version of the chunk's steps.
    pub policy_version_max: u64,
    /// Floats in the payload.
    pub payload_len: u64,
    /// [`RolloutLayout::hash`].
    pub layout_hash: u64,
    /// The dims of the chunk.
    pub dims: RolloutDims,
}

/// Service-level settings of the rollout service; every process of a run must use the same.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RolloutOptions {
    /// Actors (publishers) the service takes.
    pub max_publishers: usize,
    /// Subscribers (the learner, a monitor).
    pub max_subscribers: usize,
    /// Largest subscriber buffer, in chunks per actor.
    pub max_buffer: usize,
    /// Safe overflow off + `RetryUntilDelivered` (true, the default) or safe overflow on: a slow
    /// learner loses the oldest chunks and actors never wait (for measurements only).
    pub lossless: bool,
}

impl Default for RolloutOptions {
    fn default() -> Self {
        Self { max_publishers: 64, max_subscribers: 2, max_buffer: 16, lossless: true }
    }
}

type Factory = PubSubFactory<ipc::Service, [f32], ChunkHeader>;

/// What a [`RolloutAck`] acknowledges ([`RolloutAck::kind`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum AckKind {
    /// The subscriber has opened its connection to the publisher.
    Connected = 0,
    /// The subscriber has taken the publisher's chunk `seq` out of its buffer.
    Taken = 1,
}

/// "Subscriber `subscriber_id` has opened its connection to publisher `publisher_id`", or "has
/// taken its chunk `seq`" (the iceoryx2 port ids, as two u64 halves each). 48 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[repr(C)]
pub struct RolloutAck {
    /// [`crate::SCHEMA_VERSION`] of the learner.
    pub schema_version: u32,
    /// An [`AckKind`].
    pub kind: u32,
    /// Low half of the publisher's port id.
    pub publisher_lo: u64,
    /// High half of the publisher's port id.
    pub publisher_hi: u64,
    /// Low half of the subscriber's port id.
    pub subscriber_lo: u64,
    /// High half of the subscriber's port id.
    pub subscriber_hi: u64,
    /// With [`AckKind::Taken`]: the `seq` of the chunk taken.
    pub seq: u64,
}

fn halves(v: u128) -> (u64, u64) {
    (v as u64, (v >> 64) as u64)
}

fn join(lo: u64, hi: u64) -> u128 {
    (hi as u128) << 64 | lo as u128
}

/// Acks an actor's ack subscriber can hold before the oldest is overwritten.
const ACK_BUFFER: usize = 256;

type AckFactory = PubSubFactory<ipc::Service, RolloutAck, ()>;

fn open_acks(ctx: &IpcContext, options: &RolloutOptions) -> Result<AckFactory> {
    ctx.check_peer_schema(Channel::RolloutsAck, MessagingPattern::PublishSubscribe)?;
    let name = ctx.iox_service_name(Channel::RolloutsAck)?;
    ctx.node()
        .service_builder(&name)
        .publish_subscribe::<RolloutAck>()
        .enable_safe_overflow(true)
        .history_size(0)
        .subscriber_max_buffer_size(ACK_BUFFER)
        .subscriber_max_borrowed_samples(1)
        .max_publishers(options.max_subscribers)
        .max_subscribers(options.max_publishers)
        .max_nodes(options.max_publishers + options.max_subscribers + 8)
        .open_or_create_with_attributes(&ctx.schema_verifier()?)
        .map_err(|e| IpcError::ipc(format!("open service {name}"), e))
}

fn open_rollouts(ctx: &IpcContext, options: &RolloutOptions) -> Result<Factory> {
    ctx.check_peer_schema(Channel::Rollouts, MessagingPattern::PublishSubscribe)?;
    let name = ctx.iox_service_name(Channel::Rollouts)?;
    ctx.node()
        .service_builder(&name)
        .publish_subscribe::<[f32]>()
        .user_header::<ChunkHeader>()
        .enable_safe_overflow(!options.lossless)
        .history_size(0)
        .subscriber_max_buffer_size(options.max_buffer)
        .subscriber_max_borrowed_samples(2)
        .max_publishers(options.max_publishers)
        .max_subscribers(options.max_subscribers)
        .max_nodes(options.max_publishers + options.max_subscribers + 8)
        .open_or_create_with_attributes(&ctx.schema_verifier()?)
        .map_err(|e| IpcError::ipc(format!("open service {name}"), e))
}

/// An actor's end of the rollout service.
#[derive(Debug)]
pub struct RolloutPublisher {
    layout: RolloutLayout,
    template: ChunkHeader,
    next_seq: u64,
    publisher: Publisher<ipc::Service, [f32], ChunkHeader>,
    service: Factory,
    wake: Wake,
    acks: Subscriber<ipc::Service, RolloutAck, ()>,
    acked_by: HashSet<u128>,
    /// Chunks before this seq are settled: taken, or sent to a subscriber that is gone.
    settled: u64,
    /// Forwarded chunks ([`Self::forward`]) not yet settled.
    forwarded_in_flight: u64,
    /// Taken acks for this publisher since [`Self::settled_forwards`] last ran.
    taken_acks: u64,
    /// A subscriber connected anew since [`Self::settled_forwards`] last ran.
    reconnected: bool,
    /// The seqs written off when a subscriber connected anew, not yet asked for
    /// ([`Self::take_written_off`]).
    written_off: Option<Range<u64>>,
    _ack_service: AckFactory,
}

impl RolloutPublisher {
    /// Opens (or creates) the run's rollout service with the default [`RolloutOptions`].
    pub fn new(ctx: &IpcContext, dims: RolloutDims, actor_id: u32, incarnation: u32) -> Result<Self> {
        Self::with_options(ctx, dims, actor_id, incarnation, RolloutOptions::default())
    }

    /// Opens (or creates) the run's rollout service with `options`.
    pub fn with_options(
        ctx: &IpcContext,
        dims: RolloutDims,
        actor_id: u32,
        incarnation: u32,
        options: RolloutOptions,
    ) -> Result<Self> {
        let layout = RolloutLayout::new(dims)?;
        // The ack subscriber exists before the publisher, so no ack for it can come too early.
        let ack_service = open_acks(ctx, &options)?;
        let acks = ack_service.subscriber_builder().buffer_size(ACK_BUFFER).create().map_err(|e| {
            IpcError::ipc(format!("create a subscriber on {}", ctx.service_name(Channel::RolloutsAck)), e)
        })?;
        let service = open_rollouts(ctx, &options)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(layout.len())
            .allocation_strategy(AllocationStrategy::Static)
            .backpressure_strategy(if options.lossless {
                BackpressureStrategy::RetryUntilDelivered
            } else {
                BackpressureStrategy::DiscardData
            })
            // A chunk being filled, and one sent again meanwhile (`resend`).
            .max_loaned_samples(2)
            .create()
            .map_err(|e| IpcError::ipc(format!("create a publisher on {}", ctx.service_name(Channel::Rollouts)), e))?;
        let wake = Wake::new(ctx, Channel::RolloutsReady)?;
        let template = ChunkHeader {
            schema_version: ctx.schema_version(),
            actor_id,
            incarnation,
            flags: 0,
            seq: 0,
            policy_version_min: 0,
            policy_version_max: 0,
            payload_len: layout.len() as u64,
            layout_hash: layout.hash(),
            dims,
        };
        Ok(Self {
            layout,
            template,
            next_seq: 0,
            publisher,
            service,
            wake,
            acks,
            acked_by: HashSet::new(),
            settled: 0,
            forwarded_in_flight: 0,
            taken_acks: 0,
            reconnected: false,
            written_off: None,
            _ack_service: ack_service,
        })
    }

    /// The layout of its chunks.
    pub fn layout(&self) -> &RolloutLayout {
        &self.layout
    }

    /// The sequence number the next chunk gets.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Subscribers of the rollout service now.
    pub fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    /// Reads the acks waiting: connections opened, chunks taken. A subscriber that connects anew
    /// (a restarted learner) settles every chunk sent before: whatever the last one did not take
    /// died with it.
    fn drain_acks(&mut self) -> Result<()> {
        let me = self.publisher.id().value();
        while let Some(ack) = self.acks.receive().map_err(|e| IpcError::ipc("receive a rollout ack", e))? {
            if join(ack.publisher_lo, ack.publisher_hi) != me {
                continue;
            }
            if ack.kind == AckKind::Taken as u32 {
                self.settled = self.settled.max(ack.seq.saturating_add(1).min(self.next_seq));
                self.taken_acks += 1;
            } else if self.acked_by.insert(join(ack.subscriber_lo, ack.subscriber_hi)) {
                if self.settled < self.next_seq {
                    let from = self.written_off.take().map_or(self.settled, |r| r.start.min(self.settled));
                    self.written_off = Some(from..self.next_seq);
                }
                self.settled = self.next_seq;
                self.reconnected = true;
            }
        }
        Ok(())
    }

    /// For a forwarding publisher ([`Self::forward`]): how many forwarded chunks have been
    /// settled since the last call — taken out of the subscriber's buffer (in the order they were
    /// forwarded: one subscriber's buffer is a queue), or, when a subscriber connected anew (a
    /// restarted learner), every one in flight: whatever the last one did not take died with it.
    pub fn settled_forwards(&mut self) -> Result<u64> {
        self.drain_acks()?;
        let n = if self.reconnected { self.forwarded_in_flight } else { self.taken_acks.min(self.forwarded_in_flight) };
        self.forwarded_in_flight -= n;
        self.taken_acks = 0;
        self.reconnected = false;
        Ok(n)
    }

    /// The seqs of chunks that were in flight when a subscriber connected anew (a restarted
    /// learner or bridge) and were written off then, since the last call: the last subscriber
    /// may have died holding them. A sender that kept copies can send them again
    /// ([`Self::resend`]).
    pub fn take_written_off(&mut self) -> Result<Option<Range<u64>>> {
        self.drain_acks()?;
        Ok(self.written_off.take())
    }

    /// Sends again a chunk this publisher sent before (`header` as it went out, its payload
    /// copied then, see [`RolloutChunkMut::send_keeping`]); the sequence does not move. Returns
    /// how many subscribers got it.
    pub fn resend(&mut self, header: &ChunkHeader, payload: &[f32]) -> Result<usize> {
        self.layout.validate(self.template.schema_version, header, payload.len())?;
        let sample = self
            .publisher
            .loan_slice_uninit(self.layout.len())
            .map_err(|e| IpcError::ipc("loan a rollout chunk", e))?;
        // SAFETY: as in `loan_for_overwrite`: mapped, zero-filled shared memory only ever
        // written with f32 values.
        let mut sample = unsafe { sample.assume_init() };
        sample.payload_mut().copy_from_slice(payload);
        *sample.user_header_mut() = *header;
        let receivers =
            sample.send().map_err(|e| IpcError::ipc(format!("send rollout chunk {} again", header.seq), e))?;
        self.wake.notify()?;
        Ok(receivers)
    }

    /// Chunks sent that no subscriber has taken out of its buffer yet.
    pub fn in_flight(&mut self) -> Result<u64> {
        self.drain_acks()?;
        Ok(self.next_seq - self.settled)
    }

    /// Waits until at most `max` chunks are in flight ([`Self::in_flight`]) or `timeout` passes;
    /// returns whether they are. Call it before filling the next chunk.
    pub fn wait_in_flight(&mut self, max: u64, timeout: Duration) -> Result<bool> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.in_flight()? <= max {
                return Ok(true);
            }
            if Instant::now() >= deadline {
                return Ok(false);
            }
            std::thread::sleep(Duration::from_micros(500));
        }
    }

    /// Subscribers that have acknowledged their connection to this publisher and still exist.
    pub fn connected_subscribers(&mut self) -> Result<usize> {
        self.drain_acks()?;
        let mut alive = HashSet::new();
        self.service.dynamic_config().list_subscribers(|d| {
            alive.insert(d.subscriber_id.value());
            CallbackProgression::Continue
        });
        self.acked_by.retain(|id| alive.contains(id));
        Ok(self.acked_by.len())
    }

    /// Waits until at least `n` subscribers have opened their connection to this publisher (the
    /// handshake of [`crate::rollout`]), waking the learner meanwhile. Call it before the first
    /// chunk and after a learner restart; from then on no chunk is lost.
    pub fn wait_for_subscribers(&mut self, n: usize, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.connected_subscribers()? >= n {
                return self
                    .publisher
                    .update_connections()
                    .map_err(|e| IpcError::ipc("connect to the rollout subscribers", e));
            }
            if Instant::now() >= deadline {
                return Err(IpcError::Timeout { what: format!("{n} connected rollout subscriber(s)") });
            }
            self.wake.notify()?;
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Loans the next chunk in shared memory, zero-filled, its header filled (seq included).
    pub fn loan(&mut self) -> Result<RolloutChunkMut<'_>> {
        let mut sample =
            self.publisher.loan_slice(self.layout.len()).map_err(|e| IpcError::ipc("loan a rollout chunk", e))?;
        *sample.user_header_mut() = ChunkHeader { seq: self.next_seq, ..self.template };
        Ok(RolloutChunkMut { sample, owner: self })
    }

    /// Loans the next chunk like [`Self::loan`] but without zero-filling it (2 MB of writes per
    /// chunk of the default run): its payload holds what an earlier chunk left there (zeros at
    /// first). For a writer that overwrites every float, as the actor does.
    pub fn loan_for_overwrite(&mut self) -> Result<RolloutChunkMut<'_>> {
        let sample = self
            .publisher
            .loan_slice_uninit(self.layout.len())
            .map_err(|e| IpcError::ipc("loan a rollout chunk", e))?;
        // SAFETY: the payload is mapped shared memory of the service's data segment, created
        // zero-filled by the OS and only ever written with f32 values since, so every element is
        // initialized, and every bit pattern is a valid f32.
        let mut sample = unsafe { sample.assume_init() };
        *sample.user_header_mut() = ChunkHeader { seq: self.next_seq, ..self.template };
        Ok(RolloutChunkMut { sample, owner: self })
    }
}

impl RolloutPublisher {
    /// Passes on a chunk another process sent (a bridge from another host's bus): `header` and
    /// the payload's bytes exactly as they came, the sender's actor, incarnation, `seq` and
    /// policy versions kept, so the learner's accounting sees the actor that filled it. The
    /// header is checked against this end's layout first (an error names the first field that
    /// differs). Returns how many subscribers got it: 0 when none was connected, and the caller
    /// keeps the bytes to pass on again once one is ([`Self::wait_for_subscribers`]).
    ///
    /// The payload may come in pieces (`payload`, in order: the slices of a network buffer), and
    /// is copied straight into the loaned chunk.
    ///
    /// This publisher's own sequence does not move: a forwarding publisher carries many actors'
    /// sequences, and the learner checks each of them.
    pub fn forward(&mut self, header: &ChunkHeader, payload: &[&[u8]]) -> Result<usize> {
        let bytes: usize = payload.iter().map(|p| p.len()).sum();
        self.layout.validate(self.template.schema_version, header, bytes / size_of::<f32>())?;
        let sample = self
            .publisher
            .loan_slice_uninit(self.layout.len())
            .map_err(|e| IpcError::ipc("loan a rollout chunk", e))?;
        // SAFETY: as in `loan_for_overwrite`: mapped, zero-filled shared memory only ever
        // written with f32 values.
        let mut sample = unsafe { sample.assume_init() };
        if !crate::wire::f32s_from_parts(payload, sample.payload_mut()) {
            return Err(IpcError::InvalidMessage {
                message: "forwarded rollout chunk",
                field: "payload bytes",
                expected: self.layout.bytes() as u64,
                got: bytes as u64,
            });
        }
        *sample.user_header_mut() = *header;
        let seq = header.seq;
        let receivers = sample
            .send()
            .map_err(|e| IpcError::ipc(format!("forward rollout chunk {seq} of actor {}", header.actor_id), e))?;
        if receivers > 0 {
            self.forwarded_in_flight += 1;
        }
        self.wake.notify()?;
        Ok(receivers)
    }
}

/// A loaned chunk: write the arrays in place, then [`send`](Self::send) it. Dropping it unsent
/// returns the memory and uses no sequence number.
#[derive(Debug)]
pub struct RolloutChunkMut<'p> {
    sample: SampleMut<ipc::Service, [f32], ChunkHeader>,
    owner: &'p mut RolloutPublisher,
}

impl RolloutChunkMut<'_> {
    /// Its header.
    pub fn header(&self) -> &ChunkHeader {
        self.sample.user_header()
    }

    /// Its header, mutable. The identity fields (schema version, dims, hash, length) are filled;
    /// changing them makes the receiver refuse the chunk.
    pub fn header_mut(&mut self) -> &mut ChunkHeader {
        self.sample.user_header_mut()
    }

    /// The layout.
    pub fn layout(&self) -> &RolloutLayout {
        &self.owner.layout
    }

    /// The whole payload.
    pub fn payload(&self) -> &[f32] {
        self.sample.payload()
    }

    /// The whole payload, mutable.
    pub fn payload_mut(&mut self) -> &mut [f32] {
        self.sample.payload_mut()
    }

    /// Mutable views of every array.
    pub fn arrays_mut(&mut self) -> RolloutArraysMut<'_> {
        let layout = self.owner.layout;
        layout.arrays_mut(self.sample.payload_mut())
    }

    /// Rollout subscribers connected to this publisher now (see
    /// [`RolloutPublisher::connected_subscribers`]).
    pub fn connected_subscribers(&mut self) -> Result<usize> {
        self.owner.connected_subscribers()
    }

    /// [`RolloutPublisher::take_written_off`], while holding this chunk.
    pub fn take_written_off(&mut self) -> Result<Option<Range<u64>>> {
        self.owner.take_written_off()
    }

    /// [`RolloutPublisher::resend`], while holding this chunk (it goes before this one).
    pub fn resend(&mut self, header: &ChunkHeader, payload: &[f32]) -> Result<usize> {
        self.owner.resend(header, payload)
    }

    /// Waits for `n` connected subscribers, as [`RolloutPublisher::wait_for_subscribers`] does,
    /// holding this chunk meanwhile: a chunk filled while the learner was away is sent to the
    /// next one.
    pub fn wait_for_subscribers(&mut self, n: usize, timeout: Duration) -> Result<()> {
        self.owner.wait_for_subscribers(n, timeout)
    }

    /// Sends it: sets `policy_version_min/max` from the per-step `policy_version` array, passes
    /// the chunk to every subscriber (waiting while a lossless subscriber's buffer is full), wakes
    /// the learner, and returns how many subscribers got it. A chunk that reached nobody (the
    /// learner went away while `send` waited for room) uses no sequence number: the next chunk
    /// takes it, so the learner's sequence shows no gap for what it never received.
    pub fn send(self) -> Result<usize> {
        self.send_keeping(None).map(|(receivers, _)| receivers)
    }

    /// [`Self::send`], and with `copy` a copy of the payload kept in it (its allocation reused)
    /// before the chunk goes; returns the header as sent too. With both, the chunk can be sent
    /// again ([`RolloutPublisher::resend`]).
    pub fn send_keeping(mut self, copy: Option<&mut Vec<f32>>) -> Result<(usize, ChunkHeader)> {
        if let Some(copy) = copy {
            copy.clear();
            copy.extend_from_slice(self.sample.payload());
        }
        let layout = self.owner.layout;
        let versions = &self.sample.payload()[layout.range(Field::PolicyVersion)];
        let (lo, hi) = versions.iter().fold((u64::MAX, 0u64), |(lo, hi), &v| (lo.min(v as u64), hi.max(v as u64)));
        let header = self.sample.user_header_mut();
        header.policy_version_min = lo;
        header.policy_version_max = hi;
        let sent = *header;
        let seq = header.seq;
        let receivers = self.sample.send().map_err(|e| IpcError::ipc(format!("send rollout chunk {seq}"), e))?;
        if receivers > 0 {
            self.owner.next_seq = seq + 1;
        }
        self.owner.wake.notify()?;
        Ok((receivers, sent))
    }
}

/// The learner's end of the rollout service.
#[derive(Debug)]
pub struct RolloutSubscriber {
    layout: RolloutLayout,
    schema_version: u32,
    subscriber: Subscriber<ipc::Service, [f32], ChunkHeader>,
    service: Factory,
    wake: WakeListener,
    ack: Publisher<ipc::Service, RolloutAck, ()>,
    acked: RefCell<HashSet<u128>>,
    receives: Cell<u32>,
    last_connect: Cell<Instant>,
    /// Taken acks are sent by the receiver ([`RolloutSubscriber::ack_taken`]), not on receipt.
    defer_taken: Cell<bool>,
    _ack_service: AckFactory,
}

/// [`RolloutSubscriber::receive`] runs the handshake at least every this many calls.
const CONNECT_EVERY: u32 = 64;
/// …and at least this often while chunks keep coming.
const CONNECT_PERIOD: Duration = Duration::from_millis(5);

impl RolloutSubscriber {
    /// Opens (or creates) the run's rollout service with the default [`RolloutOptions`]; `buffer`
    /// is how many chunks per actor may wait (1 ..= `max_buffer`).
    pub fn new(ctx: &IpcContext, dims: RolloutDims, buffer: usize) -> Result<Self> {
        Self::with_options(ctx, dims, buffer, RolloutOptions::default())
    }

    /// Opens (or creates) the run's rollout service with `options`.
    pub fn with_options(ctx: &IpcContext, dims: RolloutDims, buffer: usize, options: RolloutOptions) -> Result<Self> {
        let layout = RolloutLayout::new(dims)?;
        let service = open_rollouts(ctx, &options)?;
        let subscriber =
            service.subscriber_builder().buffer_size(buffer).create().map_err(|e| {
                IpcError::ipc(format!("create a subscriber on {}", ctx.service_name(Channel::Rollouts)), e)
            })?;
        let wake = WakeListener::new(ctx, Channel::RolloutsReady)?;
        let ack_service = open_acks(ctx, &options)?;
        let ack = ack_service.publisher_builder().create().map_err(|e| {
            IpcError::ipc(format!("create a publisher on {}", ctx.service_name(Channel::RolloutsAck)), e)
        })?;
        let sub = Self {
            layout,
            schema_version: ctx.schema_version(),
            subscriber,
            service,
            wake,
            ack,
            acked: RefCell::new(HashSet::new()),
            receives: Cell::new(0),
            last_connect: Cell::new(Instant::now()),
            defer_taken: Cell::new(false),
            _ack_service: ack_service,
        };
        sub.connect()?;
        Ok(sub)
    }

    /// Opens the connections to every publisher registered now and acknowledges the new ones
    /// (the handshake of [`crate::rollout`]). `receive`, `has_chunks` and `wait_timeout` call it.
    pub fn connect(&self) -> Result<()> {
        // Listed before the update, so every listed publisher is connected after it.
        let mut ids = Vec::new();
        self.service.dynamic_config().list_publishers(|d| {
            ids.push(d.publisher_id.value());
            CallbackProgression::Continue
        });
        self.subscriber.update_connections().map_err(|e| IpcError::ipc("connect to the rollout publishers", e))?;
        self.last_connect.set(Instant::now());
        let mut acked = self.acked.borrow_mut();
        acked.retain(|id| ids.contains(id));
        for id in ids {
            if acked.insert(id) {
                self.send_ack(AckKind::Connected, id, 0)?;
            }
        }
        Ok(())
    }

    fn send_ack(&self, kind: AckKind, publisher: u128, seq: u64) -> Result<()> {
        let (publisher_lo, publisher_hi) = halves(publisher);
        let (subscriber_lo, subscriber_hi) = halves(self.subscriber.id().value());
        let ack = RolloutAck {
            schema_version: self.schema_version,
            kind: kind as u32,
            publisher_lo,
            publisher_hi,
            subscriber_lo,
            subscriber_hi,
            seq,
        };
        self.ack.send_copy(ack).map_err(|e| IpcError::ipc("send a rollout ack", e))?;
        Ok(())
    }

    /// The layout it expects.
    pub fn layout(&self) -> &RolloutLayout {
        &self.layout
    }

    /// Publishers (actors) of the rollout service now.
    pub fn publishers(&self) -> usize {
        self.service.dynamic_config().number_of_publishers()
    }

    /// Whether the publisher `id` ([`RolloutChunk::publisher`]) is registered on the rollout
    /// service now (its process has not ended, or iceoryx2 has not yet noticed that it did).
    pub fn is_live(&self, id: u128) -> bool {
        self.with_publisher(id, |_| ()).is_some()
    }

    /// The id of the process that registered publisher `id` ([`RolloutChunk::publisher`]), read
    /// from iceoryx2's record of its node (the sender does not write it); `None` when the
    /// publisher is not registered now.
    pub fn publisher_pid(&self, id: u128) -> Option<u32> {
        self.with_publisher(id, |d| d.node_id.pid::<ipc::Service>().ok().and_then(|p| u32::try_from(p.value()).ok()))
            .flatten()
    }

    /// `f` of the registered publisher `id`, if there is one.
    fn with_publisher<R>(
        &self,
        id: u128,
        f: impl FnOnce(&iceoryx2::service::dynamic_config::publish_subscribe::PublisherDetails) -> R,
    ) -> Option<R> {
        let (mut f, mut out) = (Some(f), None);
        self.service.dynamic_config().list_publishers(|d| {
            if d.publisher_id.value() != id {
                return CallbackProgression::Continue;
            }
            out = f.take().map(|f| f(d));
            CallbackProgression::Stop
        });
        out
    }

    /// The next chunk, if one is waiting. A chunk whose header disagrees with this end's layout or
    /// schema version is released and returned as an error naming the field.
    pub fn receive(&self) -> Result<Option<RolloutChunk>> {
        let n = self.receives.get().wrapping_add(1);
        self.receives.set(n);
        // Also by time: while chunks keep arriving, a new (or restarted) actor waits for its ack.
        if n.is_multiple_of(CONNECT_EVERY) || self.last_connect.get().elapsed() >= CONNECT_PERIOD {
            self.connect()?;
        }
        let received = self.subscriber.receive().map_err(|e| match e {
            iceoryx2::port::ReceiveError::ExceedsMaxBorrows => IpcError::BorrowLimit,
            e => IpcError::ipc("receive a rollout chunk", e),
        })?;
        let Some(sample) = received else {
            self.connect()?;
            return Ok(None);
        };
        // Taken out of the buffer, whatever its content: the actor may start its next chunk —
        // unless its acks are deferred, for a chunk that passes the check.
        let checked = self.layout.validate(self.schema_version, sample.user_header(), sample.payload().len());
        if !self.defer_taken.get() || checked.is_err() {
            self.send_ack(AckKind::Taken, sample.header().publisher_id().value(), sample.user_header().seq)?;
        }
        checked?;
        Ok(Some(RolloutChunk { sample, layout: self.layout }))
    }

    /// From now on [`Self::receive`] does not acknowledge a chunk as taken (one that fails the
    /// check still is): the receiver calls [`Self::ack_taken`] when the chunk has really been
    /// taken further on. A joined host's bridge does, once the learner has taken the chunk, so
    /// its actors' flow control reaches across the link and a chunk never waits in its buffer.
    pub fn defer_taken_acks(&self) {
        self.defer_taken.set(true);
    }

    /// Acknowledges chunk `seq` of `publisher` as taken (see [`Self::defer_taken_acks`]).
    pub fn ack_taken(&self, publisher: u128, seq: u64) -> Result<()> {
        self.send_ack(AckKind::Taken, publisher, seq)
    }

    /// Whether a chunk is waiting.
    pub fn has_chunks(&self) -> Result<bool> {
        self.connect()?;
        self.subscriber.has_samples().map_err(|e| IpcError::ipc("look for rollout chunks", e))
    }

    /// Sleeps until a chunk is waiting (woken by the actors' event) or `timeout` passes; returns
    /// whether one is waiting.
    pub fn wait_timeout(&self, timeout: Duration) -> Result<bool> {
        self.wake.wait_until(timeout, || self.has_chunks())
    }

    /// The event the actors notify with every chunk (for a [`crate::WaitSet`]).
    pub fn wake(&self) -> &WakeListener {
        &self.wake
    }
}

/// A received chunk; holds the shared memory until dropped.
#[derive(Debug)]
pub struct RolloutChunk {
    sample: Sample<ipc::Service, [f32], ChunkHeader>,
    layout: RolloutLayout,
}

impl RolloutChunk {
    /// Its header (validated).
    pub fn header(&self) -> &ChunkHeader {
        self.sample.user_header()
    }

    /// The iceoryx2 id of the publisher (port) that sent it. iceoryx2 writes it, not the sender,
    /// so it tells apart two processes that put the same actor id in their headers.
    pub fn publisher(&self) -> u128 {
        self.sample.header().publisher_id().value()
    }

    /// The whole payload.
    pub fn payload(&self) -> &[f32] {
        self.sample.payload()
    }

    /// The whole payload as bytes (see [`crate::wire`]).
    pub fn payload_bytes(&self) -> &[u8] {
        crate::wire::f32_bytes(self.sample.payload())
    }

    /// One array.
    pub fn field(&self, field: Field) -> &[f32] {
        &self.sample.payload()[self.layout.range(field)]
    }

    /// Every array.
    pub fn arrays(&self) -> RolloutArrays<'_> {
        self.layout.arrays(self.sample.payload())
    }

    /// The layout.
    pub fn layout(&self) -> &RolloutLayout {
        &self.layout
    }
}

/// What [`SeqTracker::observe`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqCheck {
    /// The next chunk of a known (actor, incarnation), or the first one seen.
    InOrder,
    /// Chunks `expected .. got` are missing.
    Gap {
        /// The seq that should have come.
        expected: u64,
        /// The seq that came.
        got: u64,
    },
    /// A seq seen before (or older).
    Duplicate {
        /// The seq that should have come.
        expected: u64,
        /// The seq that came.
        got: u64,
    },
    /// A new incarnation of an actor (restarted); counting starts over.
    NewIncarnation,
}

/// Follows the sequence numbers of every actor to find lost or repeated chunks.
#[derive(Debug, Clone, Default)]
pub struct SeqTracker {
    next: HashMap<u32, (u32, u64)>,
}

impl SeqTracker {
    /// An empty tracker.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records a chunk header and says how it fits.
    pub fn observe(&mut self, header: &ChunkHeader) -> SeqCheck {
        let got = header.seq;
        let entry = self.next.entry(header.actor_id);
        match entry {
            std::collections::hash_map::Entry::Vacant(v) => {
                v.insert((header.incarnation, got + 1));
                SeqCheck::InOrder
            }
            std::collections::hash_map::Entry::Occupied(mut o) => {
                let (inc, expected) = *o.get();
                if inc != header.incarnation {
                    o.insert((header.incarnation, got + 1));
                    return SeqCheck::NewIncarnation;
                }
                if got < expected {
                    return SeqCheck::Duplicate { expected, got };
                }
                o.insert((inc, got + 1));
                if got == expected { SeqCheck::InOrder } else { SeqCheck::Gap { expected, got } }
            }
        }
    }

    /// The next seq expected from an actor.
    pub fn expected(&self, actor_id: u32) -> Option<u64> {
        self.next.get(&actor_id).map(|&(_, n)| n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> RolloutDims {
        RolloutDims { steps: 2, envs: 3, robots: 2, obs: 5, state: 7, choices: 4, drive: 2, terms: 3 }
    }

    #[test]
    fn layout_offsets_by_hand() {
        let l = RolloutLayout::new(small()).unwrap();
        // T=2, E=3, R=2: E·R = 6, T·E·R = 12.
        let expect: [(Field, usize, usize); 12] = [
            (Field::Obs, 0, 60),            // 12·5
            (Field::State, 60, 42),         // T·E·7: once per environment
            (Field::Mask, 102, 48),         // 12·4
            (Field::Choice, 150, 12),       // 12
            (Field::Drive, 162, 24),        // 12·2
            (Field::LogProb, 186, 12),      // 12
            (Field::Reward, 198, 12),       // 12
            (Field::Done, 210, 6),          // T·E
            (Field::Truncated, 216, 6),     // T·E
            (Field::PolicyVersion, 222, 2), // T
            (Field::Steered, 224, 12),      // 12
            (Field::NextState, 236, 21),    // E·7
        ];
        for (f, off, len) in expect {
            assert_eq!(l.range(f), off..off + len, "{}", f.name());
        }
        assert_eq!(l.len(), 257);
        assert_eq!(l.bytes(), 257 * 4);
        assert_eq!(l.per_step(Field::Obs), 30);
        assert_eq!(l.per_step(Field::State), 21);
        assert_eq!(l.step_range(Field::Obs, 1), 30..60);
        assert_eq!(l.step_range(Field::Done, 1), 213..216);
        assert_eq!(l.rows(Field::NextState), 1);
        assert_eq!(l.step_range(Field::PolicyVersion, 1), 223..224);
        assert_eq!(small().critic_width(), 9);
    }

    #[test]
    fn arrays_split_where_the_ranges_say() {
        let l = RolloutLayout::new(small()).unwrap();
        let mut buf: Vec<f32> = (0..l.len()).map(|i| i as f32).collect();
        {
            let mut a = l.arrays_mut(&mut buf);
            assert_eq!(a.obs.len(), 60);
            assert_eq!(a.next_state.len(), 21);
            let s = a.step(1);
            assert_eq!(s.done.len(), 3);
            assert_eq!(s.done[0], 213.0);
            *s.policy_version = -1.0;
            s.reward[0] = -2.0;
        }
        assert_eq!(buf[223], -1.0);
        assert_eq!(buf[l.step_range(Field::Reward, 1).start], -2.0);
        let a = l.arrays(&buf);
        for f in Field::ALL {
            let got = match f {
                Field::Obs => a.obs,
                Field::State => a.state,
                Field::Mask => a.mask,
                Field::Choice => a.choice,
                Field::Drive => a.drive,
                Field::LogProb => a.logp,
                Field::Reward => a.reward,
                Field::Done => a.done,
                Field::Truncated => a.truncated,
                Field::PolicyVersion => a.policy_version,
                Field::Steered => a.steered,
                Field::NextState => a.next_state,
            };
            assert_eq!(got, &buf[l.range(f)], "{}", f.name());
        }
    }

    #[test]
    fn critic_inputs_are_each_robots_state_and_one_hot() {
        let states = [1.0, 2.0, 3.0, 4.0]; // two environments of state length 2
        let mut out = [9.0; 2 * 3 * 5];
        critic_inputs(&states, 2, 3, &mut out);
        #[rustfmt::skip]
        let want = [
            1.0, 2.0, 1.0, 0.0, 0.0,  1.0, 2.0, 0.0, 1.0, 0.0,  1.0, 2.0, 0.0, 0.0, 1.0,
            3.0, 4.0, 1.0, 0.0, 0.0,  3.0, 4.0, 0.0, 1.0, 0.0,  3.0, 4.0, 0.0, 0.0, 1.0,
        ];
        assert_eq!(out, want);
    }

    #[test]
    fn zero_dims_are_refused_and_hash_tracks_dims() {
        let e = RolloutLayout::new(RolloutDims { robots: 0, ..small() }).unwrap_err();
        assert!(e.to_string().contains("dims.robots"), "{e}");
        let a = RolloutLayout::new(small()).unwrap();
        let b = RolloutLayout::new(RolloutDims { terms: 4, ..small() }).unwrap();
        assert_ne!(a.hash(), b.hash());
        assert_eq!(size_of::<ChunkHeader>(), 88);
    }

    #[test]
    fn validate_names_the_field() {
        let l = RolloutLayout::new(small()).unwrap();
        let good = ChunkHeader {
            schema_version: 1,
            payload_len: l.len() as u64,
            layout_hash: l.hash(),
            dims: small(),
            ..ChunkHeader::default()
        };
        assert!(l.validate(1, &good, l.len()).is_ok());
        let cases = [
            (ChunkHeader { dims: RolloutDims { obs: 6, ..small() }, ..good }, l.len(), "dims.obs"),
            (ChunkHeader { layout_hash: 7, ..good }, l.len(), "layout_hash"),
            (ChunkHeader { payload_len: 3, ..good }, l.len(), "payload_len"),
            (good, l.len() - 1, "payload length"),
            (ChunkHeader { policy_version_min: 5, policy_version_max: 4, ..good }, l.len(), "policy_version_min"),
        ];
        for (h, len, field) in cases {
            match l.validate(1, &h, len) {
                Err(IpcError::InvalidMessage { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
        }
        let e = l.validate(1, &ChunkHeader { schema_version: 9, ..good }, l.len()).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("schema version 1") && msg.contains("schema version 9"), "{msg}");
    }

    #[test]
    fn seq_tracker_finds_gaps_and_duplicates() {
        let h = |actor_id, incarnation, seq| ChunkHeader { actor_id, incarnation, seq, ..ChunkHeader::default() };
        let mut t = SeqTracker::new();
        assert_eq!(t.observe(&h(1, 0, 0)), SeqCheck::InOrder);
        assert_eq!(t.observe(&h(1, 0, 1)), SeqCheck::InOrder);
        assert_eq!(t.observe(&h(2, 0, 0)), SeqCheck::InOrder);
        assert_eq!(t.observe(&h(1, 0, 3)), SeqCheck::Gap { expected: 2, got: 3 });
        assert_eq!(t.observe(&h(1, 0, 3)), SeqCheck::Duplicate { expected: 4, got: 3 });
        assert_eq!(t.observe(&h(1, 1, 0)), SeqCheck::NewIncarnation);
        assert_eq!(t.expected(1), Some(1));
    }
}
