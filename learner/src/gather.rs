//! Gathering: what the learner does with each rollout chunk before an update. Every chunk is
//! identified by `(actor id, incarnation, sequence number)`; [`Accounting`] counts the chunks
//! received, used, dropped for policy lag, rejected as invalid (by reason), duplicated, missing or
//! lost with a killed learner, so "sent = received = used" can be checked from outside;
//! [`Seqs`] keeps every actor's place in its sequence (saved in checkpoints); [`check_chunk`]
//! checks everything in a payload that a batch and an update rely on; [`fill_batch`] copies an
//! accepted chunk into the time-major [`Batch`] of the next update, building each robot's critic
//! input from the state its chunk carries once per environment.
//!
//! It receives chunk headers and payloads ([`RolloutArrays`]); it produces counts and batches.

use std::collections::{BTreeMap, HashMap};

use serde::{Deserialize, Serialize};
use sitecrew_ipc_schema::{ChunkHeader, RolloutArrays, RolloutDims, SeqCheck, SeqTracker, critic_inputs};

use crate::ppo::Batch;

/// Where one actor (incarnation) stood in its chunk sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeqEntry {
    /// Actor id.
    pub actor: u32,
    /// Its incarnation last seen.
    pub incarnation: u32,
    /// The next sequence number expected from it (≥ 1: one past the last chunk received).
    pub next: u64,
}

/// Chunk accounting by `(actor id, incarnation, sequence number)`. Saved in checkpoints (a field
/// missing from an older checkpoint reads as 0).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Accounting {
    /// Chunks received with a valid header.
    pub received: u64,
    /// Chunks that went into an update.
    pub used: u64,
    /// Chunks dropped for policy lag.
    pub dropped_lag: u64,
    /// Chunks refused as invalid: the sum of the `rejected_*` reasons.
    pub rejected: u64,
    /// … of them refused by the bus check (schema, layout, size, header).
    pub rejected_header: u64,
    /// … of them with a NaN or infinity anywhere.
    pub rejected_non_finite: u64,
    /// … of them with a task choice out of range or forbidden by its own mask, or a mask or
    /// done/truncated flag other than 0 or 1.
    pub rejected_action: u64,
    /// … of them with a per-step policy version that is not a whole number within the header's
    /// range.
    pub rejected_version: u64,
    /// … of them sent under an actor id whose chunks come from another publisher, or by a
    /// process the run did not start (see [`Senders`]).
    pub rejected_sender: u64,
    /// Episode stats refused as invalid (schema, counts out of range, non-finite values).
    pub episodes_rejected: u64,
    /// Chunks received twice.
    pub duplicates: u64,
    /// A joined host's chunks received again, which its bridge sent again from its spool after
    /// a bridge started anew (it cannot know which ones the learner had): dropped, as
    /// duplicates are, and counted apart from them.
    pub resent: u64,
    /// Chunks missing in a sequence (sum of gap sizes).
    pub missing: u64,
    /// Chunks a previous learner received after its last checkpoint and died with: the gap
    /// between the checkpoint's place in an actor's sequence and that actor's first chunk to
    /// the learner resumed from it. They were delivered (an actor sends only to a connected
    /// learner); their update died with the process.
    pub lost_with_learner: u64,
    /// Restarts of actors seen (new incarnations).
    pub incarnations: u64,
    /// Chunks received after the stop command, or gathered for an update that never ran.
    pub unused_at_stop: u64,
    /// Chunks acted (in part) by a policy version the learner has not reached — weights a
    /// previous learner published after its last checkpoint: dropped.
    pub ahead: u64,
}

impl Accounting {
    /// Counts a received chunk by its `(actor, incarnation, seq)`; false for a duplicate, which
    /// must not be used.
    pub fn observe(&mut self, seqs: &mut Seqs, header: &ChunkHeader) -> bool {
        let (check, first_since_restore) = seqs.observe(header);
        match check {
            SeqCheck::InOrder => {}
            SeqCheck::NewIncarnation => self.incarnations += 1,
            SeqCheck::Duplicate { .. } => {
                if sitecrew_ipc_schema::is_remote_actor(header.actor_id) {
                    self.resent += 1;
                } else {
                    self.duplicates += 1;
                }
                return false;
            }
            SeqCheck::Gap { expected, got } if first_since_restore => {
                self.lost_with_learner += got.saturating_sub(expected)
            }
            SeqCheck::Gap { expected, got } => self.missing += got.saturating_sub(expected),
        }
        self.received += 1;
        true
    }
}

/// A [`SeqTracker`] whose state can be saved in a checkpoint and restored from it.
#[derive(Debug, Default)]
pub struct Seqs {
    tracker: SeqTracker,
    /// What the tracker holds: actor → (incarnation, next seq).
    next: BTreeMap<u32, (u32, u64)>,
    /// Actor incarnations restored from a checkpoint whose first chunk since has not come yet.
    restored: BTreeMap<u32, u32>,
}

impl Seqs {
    /// The check of `header`'s place in its sequence, and whether it is the first chunk of an
    /// actor incarnation restored from a checkpoint.
    fn observe(&mut self, header: &ChunkHeader) -> (SeqCheck, bool) {
        let check = self.tracker.observe(header);
        if !matches!(check, SeqCheck::Duplicate { .. }) {
            self.next.insert(header.actor_id, (header.incarnation, header.seq + 1));
        }
        let first = match self.restored.get(&header.actor_id) {
            Some(&inc) if inc == header.incarnation && !matches!(check, SeqCheck::Duplicate { .. }) => {
                self.restored.remove(&header.actor_id);
                true
            }
            Some(&inc) if inc < header.incarnation => {
                self.restored.remove(&header.actor_id);
                false
            }
            _ => false,
        };
        (check, first)
    }

    pub fn entries(&self) -> Vec<SeqEntry> {
        self.next.iter().map(|(&actor, &(incarnation, next))| SeqEntry { actor, incarnation, next }).collect()
    }

    /// A tracker that expects `next` from each actor incarnation of `entries`.
    pub fn restore(entries: &[SeqEntry]) -> Self {
        let mut seqs = Self::default();
        for e in entries {
            let last = ChunkHeader {
                actor_id: e.actor,
                incarnation: e.incarnation,
                seq: e.next.saturating_sub(1),
                ..ChunkHeader::default()
            };
            seqs.observe(&last);
            seqs.restored.insert(e.actor, e.incarnation);
        }
        seqs
    }
}

/// Which publisher speaks for each actor id. An actor's chunks all come from its one iceoryx2
/// publisher (the id iceoryx2 stamps on every sample, which the sender cannot choose); a restarted
/// actor is a new process, so a new publisher, with a higher incarnation. A publisher is bound to
/// an actor id only when its process is one the run started — a sibling of this process (a
/// child of the same supervisor), its parent, or itself ([`started_by_the_run`]) — and the id is
/// new, or the bound publisher is gone from the service and the incarnation is not lower: a
/// restarted actor, or a remote actor whose chunks come through a bridge started anew. Chunks from the bound publisher are admitted. Everything else — another process of
/// the same user claiming an id, a second process reusing a live actor's id, a forged restart
/// of an actor that died and is not back yet, an incarnation going back — is refused before it
/// can touch that actor's sequence accounting.
#[derive(Debug, Default)]
pub struct Senders {
    /// actor id → (incarnation, publisher id).
    bound: HashMap<u32, (u32, u128)>,
}

impl Senders {
    /// Whether a chunk of `header` from `publisher` may be counted; `live` says whether a
    /// publisher is still registered, `trusted` whether a publisher's process is one the run
    /// started (asked only before binding). Admitting rebinds the actor id to `publisher`.
    pub fn admit(
        &mut self,
        header: &ChunkHeader,
        publisher: u128,
        live: impl Fn(u128) -> bool,
        trusted: impl Fn(u128) -> bool,
    ) -> bool {
        let (actor, inc) = (header.actor_id, header.incarnation);
        let ok = match self.bound.get(&actor) {
            Some(&(_, p)) if p == publisher => true,
            None => trusted(publisher),
            // A restarted actor (a higher incarnation), or the same actor through a bridge that
            // was started anew (the same incarnation from the run's new bridge publisher).
            Some(&(bound_inc, p)) => inc >= bound_inc && !live(p) && trusted(publisher),
        };
        if ok {
            self.bound.insert(actor, (inc, publisher));
        }
        ok
    }
}

/// Whether process `pid` is one this run started: this process, its parent (a test or tool that
/// runs the learner), or a sibling (the supervisor's other children: actors, the bridge).
pub fn started_by_the_run(pid: u32) -> bool {
    let me = std::process::id();
    let parent = std::os::unix::process::parent_id();
    pid == me || pid == parent || parent_of(pid) == Some(parent)
}

/// The parent of process `pid`, from `/proc/<pid>/stat` (whose second field, the command name in
/// parentheses, may itself hold spaces and parentheses).
fn parent_of(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(1)?.parse().ok()
}

/// Why a chunk's payload was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Invalid {
    /// A NaN or an infinity somewhere.
    NonFinite,
    /// A task choice, mask entry or done/truncated flag that an actor cannot have written
    /// (the field named).
    Action(&'static str),
    /// A per-step policy version that is fractional or outside the header's range (the field).
    Version(&'static str),
}

impl std::fmt::Display for Invalid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Invalid::NonFinite => write!(f, "a non-finite value"),
            Invalid::Action(field) => write!(f, "an impossible {field}"),
            Invalid::Version(field) => write!(f, "a {field} outside the header's range"),
        }
    }
}

/// Checks everything in a chunk's payload that a batch and an update rely on, so that a chunk
/// that passes can never fail later: every value finite; every task choice a whole number
/// within the choices that its own mask allows; masks and flags 0 or 1; every step's policy
/// version a whole number within the header's `[policy_version_min, policy_version_max]`.
pub fn check_chunk(a: &RolloutArrays<'_>, h: &ChunkHeader) -> Result<(), Invalid> {
    let flag = |v: f32| v == 0.0 || v == 1.0;
    let all = [
        a.obs,
        a.state,
        a.mask,
        a.choice,
        a.drive,
        a.logp,
        a.reward,
        a.done,
        a.truncated,
        a.policy_version,
        a.steered,
        a.next_state,
    ];
    for x in all {
        if !all_finite(x) {
            return Err(Invalid::NonFinite);
        }
    }
    if !a.mask.iter().all(|&m| flag(m)) {
        return Err(Invalid::Action("mask"));
    }
    if !a.done.iter().chain(a.truncated).all(|&f| flag(f)) {
        return Err(Invalid::Action("done/truncated"));
    }
    if !a.steered.iter().all(|&f| flag(f)) {
        return Err(Invalid::Action("steered"));
    }
    let c = h.dims.choices as usize;
    for (row, &ch) in a.choice.iter().enumerate() {
        if ch < 0.0 || ch.fract() != 0.0 || ch as usize >= c {
            return Err(Invalid::Action("choice"));
        }
        if a.mask[row * c + ch as usize] == 0.0 {
            return Err(Invalid::Action("choice (masked)"));
        }
    }
    let (lo, hi) = (h.policy_version_min as f64, h.policy_version_max as f64);
    for &v in a.policy_version {
        let v = v as f64;
        if v.fract() != 0.0 || v < lo || v > hi {
            return Err(Invalid::Version("policy_version"));
        }
    }
    Ok(())
}

/// An empty time-major batch for `chunks` chunks of `d`: column `c` of chunk `k` is column
/// `k·E·R + c`.
pub fn empty_batch(d: &RolloutDims, chunks: usize) -> Batch {
    let (t_n, per) = (d.steps as usize, (d.envs * d.robots) as usize);
    let cols = per * chunks;
    let n = t_n * cols;
    let (o, s, c, dr) = (d.obs as usize, d.critic_width(), d.choices as usize, d.drive as usize);
    Batch {
        steps: t_n,
        envs: cols,
        obs: vec![0.0; n * o],
        state: vec![0.0; n * s],
        next_state: vec![0.0; n * s],
        mask: vec![0; n * c],
        task: vec![0; n],
        drive: vec![0.0; n * dr],
        steered: vec![false; n],
        logp: vec![0.0; n],
        reward: vec![0.0; n],
        done: vec![false; n],
        truncated: vec![false; n],
        version: vec![0; n],
    }
}

/// Copies chunk `chunk` into column block `k` of a batch made by [`empty_batch`] for `chunks`;
/// each robot's `state` and `next_state` rows are its environment's state and its one-hot
/// ([`critic_inputs`]).
pub fn fill_batch(b: &mut Batch, k: usize, chunks: usize, a: &RolloutArrays<'_>, d: &RolloutDims) {
    let (t_n, e_n, r_n) = (d.steps as usize, d.envs as usize, d.robots as usize);
    let per = e_n * r_n;
    let cols = per * chunks;
    let (o, c, dr) = (d.obs as usize, d.choices as usize, d.drive as usize);
    // The chunk holds each environment's state once; the batch holds each robot's critic input.
    let (s, w) = (d.state as usize, d.critic_width());
    for t in 0..t_n {
        let row0 = t * cols + k * per;
        let src = t * per;
        b.obs[row0 * o..(row0 + per) * o].copy_from_slice(&a.obs[src * o..(src + per) * o]);
        let state = &a.state[t * e_n * s..(t + 1) * e_n * s];
        critic_inputs(state, e_n, r_n, &mut b.state[row0 * w..(row0 + per) * w]);
        // The state after step t: the next step's, or the chunk's `next_state` after the last.
        let next = if t + 1 < t_n { &a.state[(t + 1) * e_n * s..(t + 2) * e_n * s] } else { a.next_state };
        critic_inputs(next, e_n, r_n, &mut b.next_state[row0 * w..(row0 + per) * w]);
        for (dst, &m) in b.mask[row0 * c..(row0 + per) * c].iter_mut().zip(&a.mask[src * c..(src + per) * c]) {
            *dst = (m != 0.0) as u8;
        }
        for (dst, &ch) in b.task[row0..row0 + per].iter_mut().zip(&a.choice[src..src + per]) {
            *dst = ch as u32;
        }
        b.drive[row0 * dr..(row0 + per) * dr].copy_from_slice(&a.drive[src * dr..(src + per) * dr]);
        for (dst, &f) in b.steered[row0..row0 + per].iter_mut().zip(&a.steered[src..src + per]) {
            *dst = f != 0.0;
        }
        b.logp[row0..row0 + per].copy_from_slice(&a.logp[src..src + per]);
        b.reward[row0..row0 + per].copy_from_slice(&a.reward[src..src + per]);
        let version = a.policy_version[t] as u64;
        for e in 0..e_n {
            // The time limit is part of the task, and every observation and state carries the
            // elapsed fraction of it: an episode that runs out of time has ended, nothing is
            // earned after it, and its value there is 0 (Pardo et al. 2018, "Time limits in
            // reinforcement learning"). A timeout is a termination for the return; `truncated`
            // keeps saying which it was.
            let done = a.done[t * e_n + e] != 0.0 || a.truncated[t * e_n + e] != 0.0;
            let trunc = a.truncated[t * e_n + e] != 0.0;
            for r in 0..r_n {
                let row = row0 + e * r_n + r;
                b.done[row] = done;
                b.truncated[row] = trunc;
                b.version[row] = version;
            }
        }
    }
}

/// Whether every value is finite (neither NaN nor ±∞): the same test as `f32::is_finite`,
/// branch-free so that the compiler vectorizes it, with AVX-512 or AVX2 when the CPU has them
/// (the sink reads every chunk, 1.9 MB in the default run, right after an actor on another core
/// wrote it). A value is not finite when its exponent bits are all ones; adding one to such an
/// exponent carries into the sign bit, and only then.
pub fn all_finite(xs: &[f32]) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { all_finite_avx512(xs) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2.
            return unsafe { all_finite_avx2(xs) };
        }
    }
    all_finite_portable(xs)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn all_finite_avx512(xs: &[f32]) -> bool {
    all_finite_portable(xs)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn all_finite_avx2(xs: &[f32]) -> bool {
    all_finite_portable(xs)
}

#[inline(always)]
fn all_finite_portable(xs: &[f32]) -> bool {
    const EXP: u32 = 0x7f80_0000;
    const ONE: u32 = 0x0080_0000;
    xs.chunks(8192)
        .all(|c| c.iter().fold(0u32, |acc, v| acc | (v.to_bits() & EXP).wrapping_add(ONE)) & 0x8000_0000 == 0)
}

#[cfg(test)]
mod tests {
    use super::{all_finite, empty_batch, fill_batch};
    use sitecrew_ipc_schema::{RolloutDims, RolloutLayout};

    #[test]
    fn chunks_an_actor_cannot_have_written_are_refused_whole() {
        use super::{Invalid, check_chunk};
        use sitecrew_ipc_schema::ChunkHeader;
        let d = RolloutDims { steps: 2, envs: 1, robots: 2, obs: 2, state: 2, choices: 3, drive: 1, terms: 1 };
        let layout = RolloutLayout::new(d).unwrap();
        let h = ChunkHeader {
            schema_version: 0,
            actor_id: 0,
            incarnation: 0,
            flags: 0,
            seq: 0,
            policy_version_min: 4,
            policy_version_max: 5,
            payload_len: layout.len() as u64,
            layout_hash: 0,
            dims: d,
        };
        let good = |buf: &mut Vec<f32>| {
            buf.iter_mut().for_each(|x| *x = 0.0);
            let a = layout.arrays_mut(buf);
            a.mask.fill(1.0);
            a.choice.copy_from_slice(&[0.0, 2.0, 1.0, 2.0]);
            a.policy_version.copy_from_slice(&[4.0, 5.0]);
        };
        let mut buf = vec![0.0; layout.len()];
        good(&mut buf);
        assert_eq!(check_chunk(&layout.arrays(&buf), &h), Ok(()));
        type Spoil = fn(&mut sitecrew_ipc_schema::RolloutArraysMut<'_>);
        let cases: [(Spoil, Invalid); 11] = [
            (|a| a.state[0] = f32::NAN, Invalid::NonFinite),
            (|a| a.reward[3] = f32::INFINITY, Invalid::NonFinite),
            (|a| a.choice[1] = 3.0, Invalid::Action("choice")),
            (|a| a.choice[1] = -1.0, Invalid::Action("choice")),
            (|a| a.choice[1] = 0.5, Invalid::Action("choice")),
            (|a| a.mask[3 + 2] = 0.0, Invalid::Action("choice (masked)")),
            (|a| a.truncated[1] = 2.0, Invalid::Action("done/truncated")),
            (|a| a.steered[2] = 0.5, Invalid::Action("steered")),
            (|a| a.steered[0] = f32::NAN, Invalid::NonFinite),
            (|a| a.policy_version[1] = 6.0, Invalid::Version("policy_version")),
            (|a| a.policy_version[0] = 4.5, Invalid::Version("policy_version")),
        ];
        for (k, (spoil, want)) in cases.into_iter().enumerate() {
            good(&mut buf);
            spoil(&mut layout.arrays_mut(&mut buf));
            assert_eq!(check_chunk(&layout.arrays(&buf), &h), Err(want), "case {k}");
        }
    }

    #[test]
    fn a_timeout_ends_the_return_like_a_termination() {
        // 3 steps, 2 envs of 1 robot: env 0 times out at step 1, env 1 terminates at step 2.
        let d = RolloutDims { steps: 3, envs: 2, robots: 1, obs: 2, state: 2, choices: 2, drive: 1, terms: 1 };
        let layout = RolloutLayout::new(d).unwrap();
        let mut buf = vec![0.0; layout.len()];
        {
            let a = layout.arrays_mut(&mut buf);
            a.truncated[2] = 1.0;
            a.done[2 * 2 + 1] = 1.0;
            a.steered[3] = 1.0;
            for (i, s) in a.state.iter_mut().enumerate() {
                *s = i as f32;
            }
        }
        let mut b = empty_batch(&d, 1);
        fill_batch(&mut b, 0, 1, &layout.arrays(&buf), &d);
        // Rows are time-major: row = t·2 + env.
        assert_eq!(b.done, [false, false, true, false, false, true]);
        assert_eq!(b.truncated, [false, false, true, false, false, false]);
        assert_eq!(b.steered, [false, false, false, true, false, false]);
        // next_state is the following step's state, not rewritten at the timeout (rows of the
        // state's 2 and the robot's one-hot).
        assert_eq!(&b.next_state[2 * 3..3 * 3], &b.state[4 * 3..5 * 3]);
        assert_eq!(&b.state[4 * 3..5 * 3], [8.0, 9.0, 1.0]);
        // GAE: the timed-out row's return is its reward alone, whatever the critic says next.
        let values = [0.0; 6];
        let next_values = [7.0; 6];
        let rewards = [1.0, 1.0, 2.0, 1.0, 1.0, 3.0];
        let (_, ret) = crate::ppo::compute_gae(&rewards, &values, &next_values, &b.done, &b.truncated, 0.9, 0.8, 3, 2);
        assert_eq!(ret[2], 2.0);
        assert_eq!(ret[5], 3.0);
    }

    #[test]
    fn each_robot_gets_its_environments_state_and_its_one_hot() {
        // 2 steps, 2 envs of 2 robots, state length 2; the second of two chunks in the batch.
        let d = RolloutDims { steps: 2, envs: 2, robots: 2, obs: 1, state: 2, choices: 1, drive: 1, terms: 1 };
        let layout = RolloutLayout::new(d).unwrap();
        let mut buf = vec![0.0; layout.len()];
        {
            let a = layout.arrays_mut(&mut buf);
            a.state.copy_from_slice(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
            a.next_state.copy_from_slice(&[9.0, 10.0, 11.0, 12.0]);
        }
        let mut b = empty_batch(&d, 2);
        fill_batch(&mut b, 1, 2, &layout.arrays(&buf), &d);
        let (w, cols) = (d.critic_width(), 8);
        let row = |v: &[f32], t: usize, col: usize| v[(t * cols + col) * w..(t * cols + col + 1) * w].to_vec();
        // Column block 1 starts at column 4: env 0's robots 0 and 1, then env 1's.
        assert_eq!(row(&b.state, 0, 4), [1.0, 2.0, 1.0, 0.0]);
        assert_eq!(row(&b.state, 0, 5), [1.0, 2.0, 0.0, 1.0]);
        assert_eq!(row(&b.state, 0, 7), [3.0, 4.0, 0.0, 1.0]);
        assert_eq!(row(&b.state, 1, 6), [7.0, 8.0, 1.0, 0.0]);
        assert_eq!(row(&b.next_state, 0, 7), [7.0, 8.0, 0.0, 1.0]);
        assert_eq!(row(&b.next_state, 1, 4), [9.0, 10.0, 1.0, 0.0]);
        assert_eq!(row(&b.next_state, 1, 7), [11.0, 12.0, 0.0, 1.0]);
        // Column block 0 is untouched.
        assert!(b.state[..4 * w].iter().all(|&x| x == 0.0));
    }

    #[test]
    fn all_finite_agrees_with_is_finite() {
        // Every code path this CPU runs, and the portable one.
        assert!(super::all_finite_portable(&[1.0, -2.0]) && !super::all_finite_portable(&[1.0, f32::NAN]));
        let mut xs: Vec<f32> = (0..10_000).map(|i| (i as f32 - 5000.0) * 1e30).collect();
        assert!(xs.iter().all(|v| v.is_finite()) == all_finite(&xs));
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -f32::NAN] {
            xs[7777] = bad;
            assert!(!all_finite(&xs), "{bad}");
        }
        xs[7777] = f32::MAX;
        assert!(all_finite(&xs) && all_finite(&[]) && all_finite(&[f32::MIN, -0.0, f32::MIN_POSITIVE / 2.0]));
    }

    #[test]
    fn the_run_started_this_process_and_its_parent_but_not_a_child_of_it() {
        use super::{parent_of, started_by_the_run};
        assert!(started_by_the_run(std::process::id()));
        assert!(started_by_the_run(std::os::unix::process::parent_id()));
        let mut child = std::process::Command::new("sleep").arg("5").spawn().unwrap();
        assert_eq!(parent_of(child.id()), Some(std::process::id()));
        assert!(!started_by_the_run(child.id()), "a process this one started is not a sibling");
        child.kill().unwrap();
        child.wait().unwrap();
        assert!(!started_by_the_run(u32::MAX), "no such process");
    }
}
