//! The learner process: gathers `samples_per_update` (the paper's T^th) robot-steps of rollout
//! chunks from shared memory, runs a PPO update, publishes the new weights over the same bus,
//! writes one JSON line of metrics per update and a checkpoint every `checkpoint_every` updates.
//!
//! **Accounting.** Every chunk is identified by `(actor id, incarnation, sequence number)`;
//! [`Accounting`] counts the chunks received, used, dropped for policy lag, rejected as invalid,
//! duplicated or missing, and the metrics line reports them, so "sent = received = used" can be
//! checked from outside.
//!
//! **Resume** (`--resume FILE`, see [`crate::checkpoint`]): the learner starts from a checkpoint
//! instead of fresh weights — its dims must equal the arguments' (every mismatch is named), and a
//! `--ppo-config` given as well must equal the checkpoint's. It publishes the checkpoint's weights
//! under the checkpoint's version first, continues the version sequence, the sample and chunk
//! counters and every actor's place in its chunk sequence, and appends to `metrics.jsonl`. No
//! chunk is counted twice: actors never resend one, and a resent one would be a duplicate of the
//! restored sequence. Chunks the previous learner received after its last checkpoint are lost with
//! it and show up as `lost_with_learner`, not as `missing`; chunks it held unused at the checkpoint, as `unused_at_stop`; steps
//! acted with weights it published after the checkpoint (versions the resumed learner has not
//! reached) are dropped and counted as `ahead`. Actor processes started anew for a resumed run
//! must get a new incarnation ([`crate::checkpoint::Counters::next_incarnation`]): one that reuses
//! a seen incarnation restarts its sequence at 0 and its chunks would count as duplicates.
//!
//! **Policy lag.** A chunk whose oldest step was acted by weights more than `max_lag` versions
//! behind the current ones is dropped (and counted); the lag of the used ones is reported.
//!
//! **GAE** runs here, in [`crate::ppo::Ppo::update`], with the current critic on the chunk's critic
//! inputs (`state`, and `next_state` after the last step), rather than on the actor with its value
//! copy as the paper does: the learner's critic is the newest, and with value normalization the
//! values must be denormalized with the current statistics anyway.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Args;
use serde::{Deserialize, Serialize};
use serde_json::json;
use sitecrew_ipc_schema::{
    Channel, ChunkHeader, Command, ControlSubscriber, EpisodeStat, EpisodeSubscriber, IpcContext, IpcError, ModelDims,
    Reply, RequestKind, RequestServer, RolloutArrays, RolloutChunk, RolloutDims, RolloutSubscriber, SeqCheck,
    SeqTracker, StatusPublisher, WeightsPublisher, status,
};

use crate::LearnerError;
use crate::checkpoint::{self, Counters, SeqEntry};
use crate::ppo::{Batch, Ppo, PpoConfig};

use sitecrew_ipc_schema::control::LEARNER as LEARNER_TARGET;

/// Command-line arguments of the learner process.
#[derive(Args, Debug, Clone)]
pub struct LearnerArgs {
    /// Run id: the iceoryx2 prefix and service names of the run.
    #[arg(long)]
    pub run: String,
    /// Directory for metrics and checkpoints.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// PPO configuration (TOML); defaults when absent.
    #[arg(long)]
    pub ppo_config: Option<PathBuf>,
    /// Robot-steps per update (T^th).
    #[arg(long, default_value_t = 8192)]
    pub samples_per_update: usize,
    /// Write a checkpoint every this many updates (0: only at the end).
    #[arg(long, default_value_t = 10)]
    pub checkpoint_every: u64,
    /// Seed of the initial weights and minibatch shuffling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Rollout chunk buffer of the subscription.
    /// Small, so actors feel backpressure before their chunks grow stale.
    #[arg(long, default_value_t = 2)]
    pub buffer: usize,
    /// Observation length per robot.
    #[arg(long)]
    pub obs: u32,
    /// Critic input length per robot.
    #[arg(long)]
    pub state: u32,
    /// Hidden units.
    #[arg(long, default_value_t = 64)]
    pub hidden: u32,
    /// Task choices.
    #[arg(long)]
    pub choices: u32,
    /// Drive action dimensions.
    #[arg(long, default_value_t = 2)]
    pub drive: u32,
    /// Steps per rollout chunk.
    #[arg(long)]
    pub steps: u32,
    /// Environments per actor.
    #[arg(long)]
    pub envs: u32,
    /// Robots per environment.
    #[arg(long)]
    pub robots: u32,
    /// Reward terms.
    #[arg(long, default_value_t = 8)]
    pub terms: u32,
    /// Names of the reward terms, for `episodes.jsonl` (comma-separated; `term<k>` when absent).
    #[arg(long, value_delimiter = ',')]
    pub term_names: Vec<String>,
    /// Roles of the robots, for `episodes.jsonl` (comma-separated; left out when absent).
    #[arg(long, value_delimiter = ',')]
    pub roles: Vec<String>,
    /// Start from this checkpoint (a `.safetensors` file the learner wrote) instead of fresh
    /// weights: version, Adam state, value normalization, RNG and counters continue from it.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Publish at least this version (a restarted learner: the orchestrator passes one more than
    /// the highest version the previous learner published), so versions never go back.
    #[arg(long, default_value_t = 0)]
    pub min_version: u64,
    /// Benchmark mode (`sitecrew bench collect|swap`): no PPO; publish the initial weights, then
    /// only receive, validate, account and release chunks (see [`sink`]).
    #[arg(long, hide = true)]
    pub sink: bool,
    /// With `--sink`: publish the weights again as a new version every this many milliseconds.
    #[arg(long, hide = true)]
    pub publish_every_ms: Option<f64>,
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
    /// Episode stats refused as invalid (schema, counts out of range, non-finite values).
    pub episodes_rejected: u64,
    /// Chunks received twice.
    pub duplicates: u64,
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
    fn observe(&mut self, seqs: &mut Seqs, header: &ChunkHeader) -> bool {
        let (check, first_since_restore) = seqs.observe(header);
        match check {
            SeqCheck::InOrder => {}
            SeqCheck::NewIncarnation => self.incarnations += 1,
            SeqCheck::Duplicate { .. } => {
                self.duplicates += 1;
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

    fn json(&self) -> serde_json::Value {
        json!({
            "received": self.received, "used": self.used, "dropped_lag": self.dropped_lag,
            "rejected": self.rejected, "duplicates": self.duplicates, "missing": self.missing,
            "incarnations": self.incarnations, "unused_at_stop": self.unused_at_stop, "ahead": self.ahead,
            "lost_with_learner": self.lost_with_learner,
            "rejected_by_reason": {
                "header": self.rejected_header, "non_finite": self.rejected_non_finite,
                "action": self.rejected_action, "version": self.rejected_version,
            },
            "episodes_rejected": self.episodes_rejected,
        })
    }
}

/// A [`SeqTracker`] whose state can be saved in a checkpoint and restored from it.
#[derive(Debug, Default)]
struct Seqs {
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

    fn entries(&self) -> Vec<SeqEntry> {
        self.next.iter().map(|(&actor, &(incarnation, next))| SeqEntry { actor, incarnation, next }).collect()
    }

    /// A tracker that expects `next` from each actor incarnation of `entries`.
    fn restore(entries: &[SeqEntry]) -> Self {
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

/// A rolling window of finished episodes, for the metrics line.
struct EpisodeWindow {
    recent: VecDeque<EpisodeStat>,
    total: u64,
}

impl EpisodeWindow {
    const LEN: usize = 100;

    fn push(&mut self, s: EpisodeStat) {
        self.total += 1;
        if self.recent.len() == Self::LEN {
            self.recent.pop_front();
        }
        self.recent.push_back(s);
    }

    fn summary(&self) -> serde_json::Value {
        let n = self.recent.len().max(1) as f64;
        let mean = |f: &dyn Fn(&EpisodeStat) -> f64| self.recent.iter().map(f).sum::<f64>() / n;
        let robots = self.recent.back().map_or(0, |s| s.n_robots as usize);
        let terms = self.recent.back().map_or(0, |s| s.n_terms as usize);
        let per_robot: Vec<Vec<f64>> = (0..robots)
            .map(|i| (0..terms).map(|k| mean(&|s: &EpisodeStat| s.robot_return(i, k) as f64)).collect())
            .collect();
        json!({
            "episodes": self.total,
            "window": self.recent.len(),
            "success_rate": mean(&|s| s.success as f64),
            "collision_rate": mean(&|s| (s.collisions.iter().sum::<u32>() > 0) as u32 as f64),
            // The schedule understood: every task done, no −b/−c choice (team r_logic at its maximum).
            "logic_max_rate": mean(&|s| (s.tasks_done == s.tasks_total && s.logic_violations() == 0) as u32 as f64),
            "mean_return": mean(&|s| s.team_return as f64),
            "mean_makespan_s": mean(&|s| s.makespan_s as f64),
            "mean_distance_m": mean(&|s| s.distance_m as f64),
            "idle_fraction": mean(&|s| s.idle_fraction as f64),
            "logic_violations": mean(&|s| s.logic_violations() as f64),
            "robot_term_returns": per_robot,
        })
    }
}

impl LearnerArgs {
    /// The model and rollout-chunk dims the arguments describe.
    pub fn dims(&self) -> (ModelDims, RolloutDims) {
        let model = ModelDims {
            obs: self.obs,
            state: self.state,
            hidden: self.hidden,
            choices: self.choices,
            drive: self.drive,
        };
        let rdims = RolloutDims {
            steps: self.steps,
            envs: self.envs,
            robots: self.robots,
            obs: self.obs,
            state: self.state,
            choices: self.choices,
            drive: self.drive,
            terms: self.terms,
        };
        (model, rdims)
    }
}

/// Runs the learner until the orchestrator says stop.
pub fn run(args: &LearnerArgs) -> Result<(), LearnerError> {
    if args.sink {
        return sink(args);
    }
    let (model, rdims) = args.dims();
    let file_config = match &args.ppo_config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| LearnerError::Io { path: path.clone(), message: e.to_string() })?;
            let config = toml::from_str::<PpoConfig>(&text)
                .map_err(|e| LearnerError::Io { path: path.clone(), message: e.to_string() })?;
            config.validate()?;
            Some(config)
        }
        None => None,
    };
    // Fresh, or from a checkpoint (validated before anything else is opened).
    let (mut ppo, restored) = start(args, model, file_config)?;
    if args.min_version > ppo.version() {
        tracing::info!(from = ppo.version(), to = args.min_version, "continuing the version sequence");
        ppo.set_version(args.min_version);
    }
    let config = ppo.config.clone();
    std::fs::create_dir_all(&args.run_dir)
        .map_err(|e| LearnerError::Io { path: args.run_dir.clone(), message: e.to_string() })?;
    let metrics_path = args.run_dir.join("metrics.jsonl");
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(|e| LearnerError::Io { path: metrics_path.clone(), message: e.to_string() })?;

    let mut episode_log = EpisodeLog::open(args)?;

    let ctx = IpcContext::new(&args.run).map_err(ipc)?;
    let mut weights = WeightsPublisher::new(&ctx, model).map_err(ipc)?;
    weights.publish(ppo.version(), &ppo.weights()).map_err(ipc)?;
    let rollouts = RolloutSubscriber::new(&ctx, rdims, args.buffer).map_err(ipc)?;
    let episodes = EpisodeSubscriber::new(&ctx).map_err(ipc)?;
    let control = ControlSubscriber::new(&ctx).map_err(ipc)?;
    let mut beat = LearnerBeat::new(&ctx, ppo.version())?;
    let mut requests = RequestServer::new(&ctx, Channel::LearnerRequests).map_err(ipc)?;
    let per_chunk = (args.steps * args.envs * args.robots) as usize;
    let chunks_per_update = args.samples_per_update.div_ceil(per_chunk).max(1);
    let mut acct = restored.chunks;
    acct.unused_at_stop += restored.held_chunks;
    let mut seqs = Seqs::restore(&restored.seqs);
    let mut window = EpisodeWindow { recent: VecDeque::with_capacity(EpisodeWindow::LEN), total: restored.episodes };
    // The batch under construction: each accepted chunk is copied into its column block at once,
    // releasing its shared memory.
    let mut batch = empty_batch(&rdims, chunks_per_update);
    let mut filled = 0usize;
    let mut deferred: Vec<RolloutChunk> = Vec::new();
    let mut stat_buf = Vec::new();
    let start = Instant::now();
    let elapsed_before = restored.elapsed_ms as f64 / 1e3;
    let mut samples_total = restored.samples;
    // PPO updates done in this run (the policy version also counts swaps and restarts).
    let mut updates = restored.updates;
    let mut last_lag = (0u64, 0u64);
    tracing::info!(run = %args.run, chunks_per_update, "learner ready");
    'outer: loop {
        // Gather. iceoryx2 hands out the chunks of the first connection that has data, so a fast
        // actor could starve the others: each actor (incarnation) gets a quota per update, and
        // its chunks beyond it wait (still borrowed, which makes iceoryx2 serve the other
        // connections) for the next update — unless nothing else arrives for a while.
        let gather_start = Instant::now();
        let mut lags = Vec::with_capacity(chunks_per_update);
        let publishers = rollouts.publishers().max(1);
        let quota = chunks_per_update.div_ceil(publishers);
        let mut taken: HashMap<(u32, u32), usize> = HashMap::new();
        let mut idle_since = Instant::now();
        let mut held = std::mem::take(&mut deferred);
        let mut force_relax = false;
        while filled < chunks_per_update {
            if control.latest_for(LEARNER_TARGET).map_err(ipc)? == Some(Command::Stop) {
                deferred = held;
                break 'outer;
            }
            if let Some(swapped) = serve_swaps(&mut requests, &ppo)? {
                ppo = swapped;
                weights.publish(ppo.version(), &ppo.weights()).map_err(ipc)?;
                beat.tick(ppo.version(), updates, acct.used, samples_total, last_lag)?;
            }
            // iceoryx2 lends two chunks per connection: once every actor's two are held, or
            // nothing new came for a while, take held chunks over the quota.
            let relax = force_relax || idle_since.elapsed() > Duration::from_millis(50) || held.len() >= 2 * publishers;
            if let Some(k) = held.iter().position(|c| relax || taken.get(&key(c)).copied().unwrap_or(0) < quota) {
                let chunk = held.remove(k);
                force_relax = false;
                if chunk.header().policy_version_max > ppo.version() {
                    acct.ahead += 1;
                    tracing::warn!(
                        actor = chunk.header().actor_id,
                        seq = chunk.header().seq,
                        "dropped a chunk acted by a version this learner has not reached"
                    );
                    continue;
                }
                let lag = ppo.version().saturating_sub(chunk.header().policy_version_min);
                if lag > config.max_lag {
                    acct.dropped_lag += 1;
                } else {
                    *taken.entry(key(&chunk)).or_default() += 1;
                    lags.push(lag);
                    fill_batch(&mut batch, filled, chunks_per_update, &chunk.arrays(), &rdims);
                    filled += 1;
                }
                continue;
            }
            weights.update_connections().map_err(ipc)?;
            drain_episodes(&episodes, &mut stat_buf, &mut window, &mut episode_log, &mut acct)?;
            beat.tick(ppo.version(), updates, acct.used, samples_total, last_lag)?;
            let chunk = match rollouts.receive() {
                Ok(Some(c)) => c,
                Ok(None) => {
                    rollouts.wait_timeout(Duration::from_millis(10)).map_err(ipc)?;
                    continue;
                }
                // Every connection with data has lent its two chunks: the held ones must go first.
                Err(IpcError::BorrowLimit) => {
                    force_relax = true;
                    continue;
                }
                Err(e) => {
                    acct.rejected += 1;
                    acct.rejected_header += 1;
                    tracing::warn!(error = %e, "rejected a rollout chunk");
                    continue;
                }
            };
            idle_since = Instant::now();
            let h = *chunk.header();
            if !acct.observe(&mut seqs, &h) {
                continue;
            }
            if let Err(why) = check_chunk(&chunk.arrays(), &h) {
                acct.rejected += 1;
                match why {
                    Invalid::NonFinite => acct.rejected_non_finite += 1,
                    Invalid::Action(_) => acct.rejected_action += 1,
                    Invalid::Version(_) => acct.rejected_version += 1,
                }
                tracing::warn!(actor = h.actor_id, seq = h.seq, "rejected a rollout chunk with {why}");
                continue;
            }
            held.push(chunk);
        }
        deferred = held;
        let gather_s = gather_start.elapsed().as_secs_f64();
        // Update.
        acct.used += filled as u64;
        filled = 0;
        let update_start = Instant::now();
        let stats = ppo.update(&batch)?;
        let update_s = update_start.elapsed().as_secs_f64();
        weights.publish(ppo.version(), &ppo.weights()).map_err(ipc)?;
        updates += 1;
        samples_total += batch.len() as u64;
        if !lags.is_empty() {
            last_lag = (lags.iter().sum::<u64>() / lags.len() as u64, *lags.iter().max().unwrap_or(&0));
        }
        drain_episodes(&episodes, &mut stat_buf, &mut window, &mut episode_log, &mut acct)?;
        beat.tick(ppo.version(), updates, acct.used, samples_total, last_lag)?;
        let elapsed = elapsed_before + start.elapsed().as_secs_f64();
        let line = json!({
            "update": updates,
            "policy_version": ppo.version(),
            "elapsed_s": elapsed,
            "samples": samples_total,
            "samples_per_s": samples_total as f64 / elapsed.max(1e-9),
            "gather_s": gather_s,
            "update_s": update_s,
            "lag_mean": last_lag.0,
            "lag_max": last_lag.1,
            "stats": serde_json::to_value(&stats).unwrap_or(serde_json::Value::Null),
            "chunks": acct.json(),
            "episodes": window.summary(),
        });
        writeln!(metrics, "{line}")
            .map_err(|e| LearnerError::Io { path: metrics_path.clone(), message: e.to_string() })?;
        episode_log.flush()?;
        if args.checkpoint_every > 0 && updates.is_multiple_of(args.checkpoint_every) {
            let counters = counters(updates, samples_total, elapsed, window.total, acct, deferred.len(), &seqs);
            checkpoint::save_in(&args.run_dir, &ppo.to_checkpoint(counters)?)?;
        }
    }
    // The actors have stopped (the orchestrator stops them first): account for what they sent
    // last, so that sent = received holds.
    acct.unused_at_stop += (filled + deferred.len()) as u64;
    deferred.clear();
    let mut quiet = Instant::now();
    while quiet.elapsed() < Duration::from_millis(200) {
        match rollouts.receive() {
            Ok(Some(chunk)) => {
                if acct.observe(&mut seqs, chunk.header()) {
                    acct.unused_at_stop += 1;
                }
                quiet = Instant::now();
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(5)),
            Err(_) => acct.rejected += 1,
        }
    }
    let elapsed = elapsed_before + start.elapsed().as_secs_f64();
    let counters = counters(updates, samples_total, elapsed, window.total, acct, 0, &seqs);
    checkpoint::save_in(&args.run_dir, &ppo.to_checkpoint(counters)?)?;
    drain_episodes(&episodes, &mut stat_buf, &mut window, &mut episode_log, &mut acct)?;
    episode_log.flush()?;
    let line = json!({ "final": true, "policy_version": ppo.version(), "chunks": acct.json() });
    writeln!(metrics, "{line}").map_err(|e| LearnerError::Io { path: metrics_path.clone(), message: e.to_string() })?;
    tracing::info!(version = ppo.version(), "learner stopped");
    Ok(())
}

/// Answers the orchestrator's swap requests: a checkpoint whose layout fits the running model
/// replaces the learner's state (weights, Adam moments, value normalization; the running PPO
/// config stays) as the next version, which the caller publishes; one that does not fit is
/// refused with the reason, and the running policy stays.
fn serve_swaps(requests: &mut RequestServer, ppo: &Ppo) -> Result<Option<Ppo>, LearnerError> {
    let mut swapped = None;
    requests
        .serve(|kind, req| match kind {
            RequestKind::Swap => {
                let path = PathBuf::from(req.text());
                let loaded = checkpoint::read(&path).and_then(|mut ckpt| {
                    checkpoint::check_dims(&path, &ckpt.meta, &ppo.dims())?;
                    ckpt.meta.config = ppo.config.clone();
                    Ppo::from_checkpoint(&ckpt)
                });
                match loaded {
                    Ok(mut new) => {
                        let from = new.version();
                        new.set_version(ppo.version() + 1);
                        let v = new.version();
                        tracing::info!(path = %path.display(), from, version = v, "swapped in a checkpoint");
                        swapped = Some(new);
                        Reply::done(v, &format!("the learner publishes {} (its version {from})", path.display()))
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "refused a swap");
                        Reply::refused(&e.to_string())
                    }
                }
            }
            other => Reply::refused(&format!("the learner does not serve {other:?} requests")),
        })
        .map_err(ipc)?;
    Ok(swapped)
}

/// The learner's heartbeats: every [`status::HEARTBEAT_PERIOD`] and at once after a publish.
struct LearnerBeat {
    publisher: StatusPublisher,
    beat: status::Heartbeat,
    since: (Instant, u64),
}

impl LearnerBeat {
    fn new(ctx: &IpcContext, version: u64) -> Result<Self, LearnerError> {
        let beat = status::Heartbeat {
            role: status::ROLE_LEARNER,
            pid: std::process::id(),
            state: status::STATE_RUNNING,
            policy_version: version,
            version_since_unix_ns: status::unix_ns(),
            ..Default::default()
        };
        let mut me = Self { publisher: StatusPublisher::new(ctx).map_err(ipc)?, beat, since: (Instant::now(), 0) };
        me.publisher.send(&me.beat).map_err(ipc)?;
        Ok(me)
    }

    fn tick(
        &mut self,
        version: u64,
        updates: u64,
        chunks: u64,
        samples: u64,
        lag: (u64, u64),
    ) -> Result<(), LearnerError> {
        if version == self.beat.policy_version && !self.publisher.due() {
            return Ok(());
        }
        if version != self.beat.policy_version {
            self.beat.version_since_unix_ns = status::unix_ns();
        }
        let dt = self.since.0.elapsed().as_secs_f64();
        let rate = if dt > 0.0 { samples.saturating_sub(self.since.1) as f64 / dt } else { 0.0 };
        // The rate over at least a second, so it does not jump with every update.
        if dt >= 1.0 {
            self.since = (Instant::now(), samples);
            self.beat.samples_per_s = rate as f32;
        }
        self.beat = status::Heartbeat {
            policy_version: version,
            chunks,
            samples,
            count: updates,
            lag_mean: lag.0 as f32,
            lag_max: lag.1 as u32,
            ..self.beat
        };
        self.publisher.send(&self.beat).map_err(ipc)
    }
}

/// The benchmark sink (`--sink`): the learner's end of the bus without PPO. It publishes the
/// initial weights of a fresh [`Ppo`] once (and, with `--publish-every-ms`, the same weights again
/// as version 1, 2, … on that period), then receives every chunk, validates its header (as
/// [`RolloutSubscriber::receive`] does), accounts it by `(actor, incarnation, seq)` and checks that
/// every value is finite, as the learner does, and releases it at once. Episodes are drained.
/// When told to stop it writes `sink.json` to the run directory: the accounting, the arrival time
/// (Unix ns) of every chunk by actor and seq, and the publish time of every weights version.
pub fn sink(args: &LearnerArgs) -> Result<(), LearnerError> {
    let (model, rdims) = args.dims();
    let period = match args.publish_every_ms {
        Some(ms) if !(ms.is_finite() && ms > 0.0) => {
            return Err(LearnerError::Config { key: "publish-every-ms", reason: format!("{ms} is not positive") });
        }
        Some(ms) => Some(Duration::from_secs_f64(ms / 1000.0)),
        None => None,
    };
    std::fs::create_dir_all(&args.run_dir)
        .map_err(|e| LearnerError::Io { path: args.run_dir.clone(), message: e.to_string() })?;
    let ctx = IpcContext::new(&args.run).map_err(ipc)?;
    let initial = Ppo::new(model, PpoConfig::default(), args.seed)?.weights();
    let mut weights = WeightsPublisher::new(&ctx, model).map_err(ipc)?;
    let mut version = 0u64;
    weights.publish(version, &initial).map_err(ipc)?;
    let mut published = Vec::new();
    let rollouts = RolloutSubscriber::new(&ctx, rdims, args.buffer).map_err(ipc)?;
    let episodes = EpisodeSubscriber::new(&ctx).map_err(ipc)?;
    let control = ControlSubscriber::new(&ctx).map_err(ipc)?;
    let mut acct = Accounting::default();
    let mut seqs = Seqs::restore(&[]);
    let mut arrivals: Vec<(u32, u64, u64)> = Vec::with_capacity(1 << 16);
    let mut stat_buf = Vec::new();
    let mut n_episodes = 0u64;
    let mut next_publish = period.map(|p| Instant::now() + p);
    tracing::info!(run = %args.run, "sink ready");
    let mut receive = |acct: &mut Accounting, arrivals: &mut Vec<(u32, u64, u64)>| -> Result<bool, LearnerError> {
        let chunk = match rollouts.receive() {
            Ok(Some(c)) => c,
            Ok(None) => return Ok(false),
            Err(e) => {
                acct.rejected += 1;
                tracing::warn!(error = %e, "rejected a rollout chunk");
                return Ok(true);
            }
        };
        let now = sitecrew_ipc_schema::weights::unix_ns();
        let h = *chunk.header();
        if acct.observe(&mut seqs, &h) {
            if all_finite(chunk.payload()) {
                arrivals.push((h.actor_id, h.seq, now));
            } else {
                acct.rejected += 1;
                tracing::warn!(actor = h.actor_id, seq = h.seq, "rejected a chunk with a non-finite value");
            }
        }
        Ok(true)
    };
    loop {
        if control.latest_for(LEARNER_TARGET).map_err(ipc)? == Some(Command::Stop) {
            break;
        }
        if let (Some(p), Some(at)) = (period, next_publish.as_mut())
            && Instant::now() >= *at
        {
            version += 1;
            weights.publish(version, &initial).map_err(ipc)?;
            published.push((version, sitecrew_ipc_schema::weights::unix_ns()));
            *at += p;
            // Behind by more than a period (the machine was busy): skip the missed slots.
            if *at < Instant::now() {
                *at = Instant::now() + p;
            }
        }
        weights.update_connections().map_err(ipc)?;
        stat_buf.clear();
        n_episodes += episodes.drain_into(&mut stat_buf).map_err(ipc)?.0 as u64;
        if !receive(&mut acct, &mut arrivals)? {
            let wait = next_publish
                .map_or(Duration::from_millis(10), |at| at.saturating_duration_since(Instant::now()))
                .min(Duration::from_millis(10));
            rollouts.wait_timeout(wait).map_err(ipc)?;
        }
    }
    // The actors have stopped: take in what they sent last, so that sent = received holds.
    let mut quiet = Instant::now();
    while quiet.elapsed() < Duration::from_millis(200) {
        if receive(&mut acct, &mut arrivals)? {
            quiet = Instant::now();
        } else {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    acct.used = arrivals.len() as u64;
    let out = json!({
        "sink": true,
        "chunks": acct.json(),
        "episodes": n_episodes,
        "robot_steps_per_chunk": rdims.steps * rdims.envs * rdims.robots,
        "arrivals": arrivals.iter().map(|&(a, s, t)| [a as u64, s, t]).collect::<Vec<_>>(),
        "published": published.iter().map(|&(v, t)| [v, t]).collect::<Vec<_>>(),
    });
    let path = args.run_dir.join("sink.json");
    std::fs::write(&path, format!("{out}\n")).map_err(|e| LearnerError::Io { path, message: e.to_string() })?;
    tracing::info!(chunks = arrivals.len(), versions = version, "sink stopped");
    Ok(())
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

/// Who sent a chunk: `(actor id, incarnation)`.
fn key(c: &RolloutChunk) -> (u32, u32) {
    (c.header().actor_id, c.header().incarnation)
}

fn ipc(e: IpcError) -> LearnerError {
    LearnerError::Ipc(e.to_string())
}

fn drain_episodes(
    sub: &EpisodeSubscriber,
    buf: &mut Vec<EpisodeStat>,
    window: &mut EpisodeWindow,
    log: &mut EpisodeLog,
    acct: &mut Accounting,
) -> Result<(), LearnerError> {
    buf.clear();
    let (_, dropped) = sub.drain_into(buf).map_err(ipc)?;
    if dropped > 0 {
        acct.episodes_rejected += dropped as u64;
        tracing::warn!(dropped, "rejected invalid episode stats");
    }
    for s in buf.drain(..) {
        log.append(&s)?;
        window.push(s);
    }
    Ok(())
}

/// Contact kinds in the order of [`EpisodeStat::collisions`] (the env's `COLLISION_KINDS`).
pub const COLLISION_KINDS: [&str; 4] = ["robot", "wall", "obstacle", "moving"];

/// `episodes.jsonl` in the run directory: one JSON line per finished episode as it reached the
/// learner, buffered and flushed once per update (and at stop).
struct EpisodeLog {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    term_names: Vec<String>,
    roles: Vec<String>,
}

impl EpisodeLog {
    fn open(args: &LearnerArgs) -> Result<Self, LearnerError> {
        let path = args.run_dir.join("episodes.jsonl");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| LearnerError::Io { path: path.clone(), message: e.to_string() })?;
        Ok(Self {
            path,
            out: std::io::BufWriter::with_capacity(1 << 16, file),
            term_names: args.term_names.clone(),
            roles: args.roles.clone(),
        })
    }

    /// The line of one episode: who ran it, how it ended, and each robot's return per term.
    fn line(&self, s: &EpisodeStat) -> serde_json::Value {
        let end_reason = match s.end_reason {
            sitecrew_ipc_schema::stats::END_DONE => "done",
            sitecrew_ipc_schema::stats::END_COLLISION => "collision",
            sitecrew_ipc_schema::stats::END_TIMEOUT => "timeout",
            _ => "running",
        };
        let collisions: serde_json::Map<String, serde_json::Value> =
            COLLISION_KINDS.iter().zip(s.collisions).map(|(k, n)| (k.to_string(), json!(n))).collect();
        let robots: Vec<serde_json::Value> = (0..s.n_robots as usize)
            .map(|i| {
                let returns: serde_json::Map<String, serde_json::Value> = (0..s.n_terms as usize)
                    .map(|k| {
                        let name = self.term_names.get(k).cloned().unwrap_or_else(|| format!("term{k}"));
                        (name, json!(s.robot_return(i, k)))
                    })
                    .collect();
                match self.roles.get(i) {
                    Some(role) => json!({ "robot": i, "role": role, "returns": returns }),
                    None => json!({ "robot": i, "returns": returns }),
                }
            })
            .collect();
        json!({
            "actor": s.actor_id,
            "incarnation": s.incarnation,
            "env": s.env,
            "episode": s.episode,
            "policy_version": s.policy_version,
            "success": s.success != 0,
            "end_reason": end_reason,
            "steps": s.steps,
            "duration_s": s.duration_s,
            "makespan_s": s.makespan_s,
            "distance_m": s.distance_m,
            "distance_ratio": s.distance_ratio,
            "idle_fraction": s.idle_fraction,
            "tasks_done": s.tasks_done,
            "tasks_total": s.tasks_total,
            "collisions": collisions,
            "logic_violations": s.logic_violations(),
            "wrong_order": s.wrong_order,
            "no_task": s.no_task,
            "team_return": s.team_return,
            "robots": robots,
        })
    }

    fn append(&mut self, s: &EpisodeStat) -> Result<(), LearnerError> {
        let line = self.line(s);
        writeln!(self.out, "{line}").map_err(|e| LearnerError::Io { path: self.path.clone(), message: e.to_string() })
    }

    fn flush(&mut self) -> Result<(), LearnerError> {
        self.out.flush().map_err(|e| LearnerError::Io { path: self.path.clone(), message: e.to_string() })
    }
}

/// A fresh learner, or the one `--resume` names, checked against the arguments; with the
/// counters to continue.
fn start(
    args: &LearnerArgs,
    model: ModelDims,
    file_config: Option<PpoConfig>,
) -> Result<(Ppo, Counters), LearnerError> {
    let Some(path) = &args.resume else {
        return Ok((Ppo::new(model, file_config.unwrap_or_default(), args.seed)?, Counters::default()));
    };
    let ckpt = checkpoint::read(path)?;
    checkpoint::check_dims(path, &ckpt.meta, &model)?;
    if let Some(config) = &file_config
        && *config != ckpt.meta.config
    {
        let keys = config_differences(config, &ckpt.meta.config);
        return Err(LearnerError::Checkpoint {
            path: path.clone(),
            what: format!(
                "--ppo-config differs from the checkpoint's PPO config in {}: an exact resume continues with the \
                 checkpoint's",
                keys.join(", ")
            ),
        });
    }
    if args.seed != ckpt.meta.rng_seed {
        tracing::info!(
            seed = args.seed,
            checkpoint_seed = ckpt.meta.rng_seed,
            "--seed ignored: the checkpoint's continues"
        );
    }
    let ppo = Ppo::from_checkpoint(&ckpt)?;
    tracing::info!(checkpoint = %path.display(), version = ppo.version(), "resuming");
    Ok((ppo, ckpt.meta.counters))
}

/// The keys whose values differ between two configs.
fn config_differences(a: &PpoConfig, b: &PpoConfig) -> Vec<String> {
    let (a, b) = (serde_json::to_value(a).unwrap_or_default(), serde_json::to_value(b).unwrap_or_default());
    match (a.as_object(), b.as_object()) {
        (Some(a), Some(b)) => a
            .iter()
            .filter(|(k, v)| b.get(*k) != Some(v))
            .map(|(k, v)| format!("`{k}` ({v} given, {} in the checkpoint)", b[k]))
            .collect(),
        _ => vec!["(unknown)".into()],
    }
}

/// The counters a checkpoint saves.
fn counters(
    updates: u64,
    samples: u64,
    elapsed_s: f64,
    episodes: u64,
    chunks: Accounting,
    held: usize,
    seqs: &Seqs,
) -> Counters {
    Counters {
        updates,
        samples,
        elapsed_ms: (elapsed_s * 1e3).round() as u64,
        episodes,
        chunks,
        held_chunks: held as u64,
        seqs: seqs.entries(),
    }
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
    let (o, s, c, dr) = (d.obs as usize, d.state as usize, d.choices as usize, d.drive as usize);
    Batch {
        steps: t_n,
        envs: cols,
        obs: vec![0.0; n * o],
        state: vec![0.0; n * s],
        next_state: vec![0.0; n * s],
        mask: vec![0; n * c],
        task: vec![0; n],
        drive: vec![0.0; n * dr],
        logp: vec![0.0; n],
        reward: vec![0.0; n],
        done: vec![false; n],
        truncated: vec![false; n],
        version: vec![0; n],
    }
}

/// Copies chunk `chunk` into column block `k` of a batch made by [`empty_batch`] for `chunks`.
pub fn fill_batch(b: &mut Batch, k: usize, chunks: usize, a: &RolloutArrays<'_>, d: &RolloutDims) {
    let (t_n, e_n, r_n) = (d.steps as usize, d.envs as usize, d.robots as usize);
    let per = e_n * r_n;
    let cols = per * chunks;
    let (o, s, c, dr) = (d.obs as usize, d.state as usize, d.choices as usize, d.drive as usize);
    for t in 0..t_n {
        let row0 = t * cols + k * per;
        let src = t * per;
        b.obs[row0 * o..(row0 + per) * o].copy_from_slice(&a.obs[src * o..(src + per) * o]);
        b.state[row0 * s..(row0 + per) * s].copy_from_slice(&a.state[src * s..(src + per) * s]);
        // The state after step t: the next step's, or the chunk's `next_state` after the last.
        let next = if t + 1 < t_n { &a.state[(src + per) * s..(src + 2 * per) * s] } else { a.next_state };
        b.next_state[row0 * s..(row0 + per) * s].copy_from_slice(next);
        for (dst, &m) in b.mask[row0 * c..(row0 + per) * c].iter_mut().zip(&a.mask[src * c..(src + per) * c]) {
            *dst = (m != 0.0) as u8;
        }
        for (dst, &ch) in b.task[row0..row0 + per].iter_mut().zip(&a.choice[src..src + per]) {
            *dst = ch as u32;
        }
        b.drive[row0 * dr..(row0 + per) * dr].copy_from_slice(&a.drive[src * dr..(src + per) * dr]);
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
        let cases: [(Spoil, Invalid); 9] = [
            (|a| a.state[0] = f32::NAN, Invalid::NonFinite),
            (|a| a.reward[3] = f32::INFINITY, Invalid::NonFinite),
            (|a| a.choice[1] = 3.0, Invalid::Action("choice")),
            (|a| a.choice[1] = -1.0, Invalid::Action("choice")),
            (|a| a.choice[1] = 0.5, Invalid::Action("choice")),
            (|a| a.mask[3 + 2] = 0.0, Invalid::Action("choice (masked)")),
            (|a| a.truncated[1] = 2.0, Invalid::Action("done/truncated")),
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
            for (i, s) in a.state.iter_mut().enumerate() {
                *s = i as f32;
            }
        }
        let mut b = empty_batch(&d, 1);
        fill_batch(&mut b, 0, 1, &layout.arrays(&buf), &d);
        // Rows are time-major: row = t·2 + env.
        assert_eq!(b.done, [false, false, true, false, false, true]);
        assert_eq!(b.truncated, [false, false, true, false, false, false]);
        // next_state is the following step's state, not rewritten at the timeout.
        assert_eq!(&b.next_state[2 * 2..3 * 2], &b.state[4 * 2..5 * 2]);
        // GAE: the timed-out row's return is its reward alone, whatever the critic says next.
        let values = [0.0; 6];
        let next_values = [7.0; 6];
        let rewards = [1.0, 1.0, 2.0, 1.0, 1.0, 3.0];
        let (_, ret) = crate::ppo::compute_gae(&rewards, &values, &next_values, &b.done, &b.truncated, 0.9, 0.8, 3, 2);
        assert_eq!(ret[2], 2.0);
        assert_eq!(ret[5], 3.0);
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
}
