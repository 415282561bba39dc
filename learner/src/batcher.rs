//! The batcher: takes rollout chunks off the bus, admits them (sender, sequence, payload checks
//! of [`crate::gather`]) and fills the next update's batch.
//!
//! iceoryx2 hands out the chunks of the first connection that has data, so a fast actor could
//! starve the others: each actor (incarnation) gets a quota per update, and its chunks beyond it
//! are *held* (still borrowed, which makes iceoryx2 serve the other connections) for the next
//! update — unless nothing else arrives for a while, or every connection has lent its two chunks.
//!
//! It receives chunks ([`RolloutSubscriber`]) and the learner's policy version; it produces a
//! full [`Batch`] with the policy lags of its chunks, and the chunk [`Accounting`].

use std::collections::HashMap;
use std::time::{Duration, Instant};

use sitecrew_ipc_schema::{IpcError, RolloutChunk, RolloutDims, RolloutSubscriber};

use crate::gather::{Accounting, Invalid, Senders, Seqs, check_chunk, empty_batch, fill_batch, started_by_the_run};
use crate::ppo::Batch;

/// Without a new chunk for this long, held chunks over their quota are taken.
const RELAX_AFTER: Duration = Duration::from_millis(50);

/// What one look at the bus found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Looked {
    /// A message was taken (admitted and held, or counted and released).
    Took,
    /// Nothing waits.
    Nothing,
}

/// Gathers chunks into update batches (see the module doc).
#[derive(Debug)]
pub struct Batcher {
    rdims: RolloutDims,
    chunks_per_update: usize,
    max_lag: u64,
    batch: Batch,
    /// Chunks in `batch` so far.
    filled: usize,
    /// Admitted chunks not in a batch yet, oldest first.
    held: Vec<RolloutChunk>,
    /// Chunks each (actor, incarnation) put into this batch.
    taken: HashMap<(u32, u32), usize>,
    quota: usize,
    publishers: usize,
    idle_since: Instant,
    force_relax: bool,
    lags: Vec<u64>,
    /// Every chunk's fate.
    pub acct: Accounting,
    /// Every actor's place in its sequence.
    pub seqs: Seqs,
    senders: Senders,
}

impl Batcher {
    /// A batcher for batches of `chunks_per_update` chunks of `rdims`, dropping chunks more than
    /// `max_lag` versions old; `acct` and `seqs` go on from a checkpoint's.
    pub fn new(rdims: RolloutDims, chunks_per_update: usize, max_lag: u64, acct: Accounting, seqs: Seqs) -> Self {
        Batcher {
            rdims,
            chunks_per_update,
            max_lag,
            batch: empty_batch(&rdims, chunks_per_update),
            filled: 0,
            held: Vec::new(),
            taken: HashMap::new(),
            quota: chunks_per_update,
            publishers: 1,
            idle_since: Instant::now(),
            force_relax: false,
            lags: Vec::with_capacity(chunks_per_update),
            acct,
            seqs,
            senders: Senders::default(),
        }
    }

    /// Starts gathering the next batch, with `publishers` connections on the bus. The quota
    /// shares the batch among the actors that fed the last one, or the connections if there are
    /// more of them (a bridge is one connection for all of its host's actors).
    pub fn start(&mut self, publishers: usize) {
        self.publishers = publishers.max(1);
        self.quota = self.chunks_per_update.div_ceil(self.publishers.max(self.taken.len()));
        self.taken.clear();
        self.lags.clear();
        self.idle_since = Instant::now();
        self.force_relax = false;
    }

    /// Whether the batch is full.
    pub fn is_full(&self) -> bool {
        self.filled >= self.chunks_per_update
    }

    /// Chunks admitted but not in a batch.
    pub fn held(&self) -> usize {
        self.held.len()
    }

    /// Puts one held chunk under its actor's quota (or, relaxed, any) into the batch — or drops
    /// it for lag, or as acted by a version above `version`; false when none may go now.
    pub fn place_one(&mut self, version: u64) -> bool {
        let relax =
            self.force_relax || self.idle_since.elapsed() > RELAX_AFTER || self.held.len() >= 2 * self.publishers;
        let Some(k) =
            self.held.iter().position(|c| relax || self.taken.get(&key(c)).copied().unwrap_or(0) < self.quota)
        else {
            return false;
        };
        let chunk = self.held.remove(k);
        self.force_relax = false;
        let h = chunk.header();
        if h.policy_version_max > version {
            self.acct.ahead += 1;
            tracing::warn!(
                actor = h.actor_id,
                seq = h.seq,
                "dropped a chunk acted by a version this learner has not reached"
            );
            return true;
        }
        let lag = version.saturating_sub(h.policy_version_min);
        if lag > self.max_lag {
            self.acct.dropped_lag += 1;
        } else {
            *self.taken.entry(key(&chunk)).or_default() += 1;
            self.lags.push(lag);
            fill_batch(&mut self.batch, self.filled, self.chunks_per_update, &chunk.arrays(), &self.rdims);
            self.filled += 1;
        }
        true
    }

    /// Takes the next message off the bus: a chunk that passes is held, anything else is
    /// counted and released.
    pub fn look(&mut self, rollouts: &RolloutSubscriber) -> Looked {
        match rollouts.receive() {
            Ok(Some(chunk)) => {
                self.idle_since = Instant::now();
                self.admit(chunk, rollouts);
                Looked::Took
            }
            Ok(None) => Looked::Nothing,
            // Every connection with data has lent its two chunks: the held ones must go first.
            Err(IpcError::BorrowLimit) => {
                self.force_relax = true;
                Looked::Took
            }
            Err(e) => {
                self.reject_header(&e);
                Looked::Took
            }
        }
    }

    /// Takes in what else waits on every connection (before an update): invalid messages are
    /// counted and released now, chunks are held for the next batch. iceoryx2 serves the first
    /// connection with data, and the actors' connections have data whenever a gather starts, so
    /// without this a publisher behind them would wait until the run ends. Bounded, so that a
    /// publisher that sends as fast as it is drained cannot hold the update back.
    pub fn take_waiting(&mut self, rollouts: &RolloutSubscriber) {
        for _ in 0..4 * self.publishers + 8 {
            match rollouts.receive() {
                Ok(Some(chunk)) => self.admit(chunk, rollouts),
                Ok(None) | Err(IpcError::BorrowLimit) => break,
                Err(e) => self.reject_header(&e),
            }
        }
    }

    /// The full batch and the policy lags of its chunks; its chunks count as used, and the next
    /// batch starts empty.
    pub fn take_batch(&mut self) -> (&Batch, &[u64]) {
        self.acct.used += self.filled as u64;
        self.filled = 0;
        (&self.batch, &self.lags)
    }

    /// At the stop: what was admitted but never used counts as unused at stop.
    pub fn stop(&mut self) {
        self.acct.unused_at_stop += (self.filled + self.held.len()) as u64;
        self.filled = 0;
        self.held.clear();
    }

    /// Counts a chunk the bus check refused (schema, layout, size, header).
    fn reject_header(&mut self, e: &IpcError) {
        self.acct.rejected += 1;
        self.acct.rejected_header += 1;
        tracing::warn!(error = %e, "rejected a rollout chunk");
    }

    /// Holds a chunk that passed the bus check — unless another publisher speaks for its actor
    /// ([`Senders`]), it repeats a sequence number, or its payload could not have come from an
    /// actor ([`check_chunk`]): then it is counted and released.
    fn admit(&mut self, chunk: RolloutChunk, rollouts: &RolloutSubscriber) {
        let h = *chunk.header();
        let acct = &mut self.acct;
        let trusted = |p| rollouts.publisher_pid(p).is_some_and(started_by_the_run);
        if !self.senders.admit(&h, chunk.publisher(), |p| rollouts.is_live(p), trusted) {
            acct.rejected += 1;
            acct.rejected_sender += 1;
            tracing::warn!(
                actor = h.actor_id,
                incarnation = h.incarnation,
                "rejected a chunk from a sender that does not speak for its actor"
            );
            return;
        }
        if !acct.observe(&mut self.seqs, &h) {
            return;
        }
        if let Err(why) = check_chunk(&chunk.arrays(), &h) {
            acct.rejected += 1;
            match why {
                Invalid::NonFinite => acct.rejected_non_finite += 1,
                Invalid::Action(_) => acct.rejected_action += 1,
                Invalid::Version(_) => acct.rejected_version += 1,
            }
            tracing::warn!(actor = h.actor_id, seq = h.seq, "rejected a rollout chunk with {why}");
            return;
        }
        self.held.push(chunk);
    }
}

fn key(c: &RolloutChunk) -> (u32, u32) {
    (c.header().actor_id, c.header().incarnation)
}
