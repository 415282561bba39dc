//! The learner process: gathers `samples_per_update` (the paper's T^th) robot-steps of rollout
//! chunks from shared memory, runs a PPO update, publishes the new weights over the same bus,
//! writes one JSON line of metrics per update and a checkpoint every `checkpoint_every` updates.
//!
//! **Accounting.** Every chunk is identified by `(actor id, incarnation, sequence number)`;
//! [`Accounting`] counts the chunks received, used, dropped for policy lag, rejected as invalid,
//! duplicated or missing, and the metrics line reports them, so "sent = received = used" can be
//! checked from outside.
//!
//! **Policy lag.** A chunk whose oldest step was acted by weights more than `max_lag` versions
//! behind the current ones is dropped (and counted); the lag of the used ones is reported.
//!
//! **GAE** runs here, in [`crate::ppo::Ppo::update`], with the current critic on the chunk's critic
//! inputs (`state`, and `next_state` after the last step), rather than on the actor with its value
//! copy as the paper does: the learner's critic is the newest, and with value normalization the
//! values must be denormalized with the current statistics anyway.

use std::collections::{HashMap, VecDeque};
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Args;
use serde_json::json;
use sitecrew_ipc_schema::{
    ChunkHeader, Command, ControlSubscriber, EpisodeStat, EpisodeSubscriber, IpcContext, IpcError, ModelDims,
    RolloutChunk, RolloutDims, RolloutSubscriber, SeqCheck, SeqTracker, StatusPublisher, WeightsPublisher, status,
};

use crate::LearnerError;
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
}

/// Chunk accounting by `(actor id, incarnation, sequence number)`.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Accounting {
    /// Chunks received with a valid header.
    pub received: u64,
    /// Chunks that went into an update.
    pub used: u64,
    /// Chunks dropped for policy lag.
    pub dropped_lag: u64,
    /// Chunks refused as invalid (header, layout or non-finite values).
    pub rejected: u64,
    /// Chunks received twice.
    pub duplicates: u64,
    /// Chunks missing in a sequence (sum of gap sizes).
    pub missing: u64,
    /// Restarts of actors seen (new incarnations).
    pub incarnations: u64,
    /// Chunks received after the stop command, or gathered for an update that never ran.
    pub unused_at_stop: u64,
}

impl Accounting {
    /// Counts a received chunk by its `(actor, incarnation, seq)`; false for a duplicate, which
    /// must not be used.
    fn observe(&mut self, seqs: &mut SeqTracker, header: &ChunkHeader) -> bool {
        match seqs.observe(header) {
            SeqCheck::InOrder => {}
            SeqCheck::NewIncarnation => self.incarnations += 1,
            SeqCheck::Duplicate { .. } => {
                self.duplicates += 1;
                return false;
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
            "incarnations": self.incarnations, "unused_at_stop": self.unused_at_stop,
        })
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

/// Runs the learner until the orchestrator says stop.
pub fn run(args: &LearnerArgs) -> Result<(), LearnerError> {
    let model =
        ModelDims { obs: args.obs, state: args.state, hidden: args.hidden, choices: args.choices, drive: args.drive };
    let rdims = RolloutDims {
        steps: args.steps,
        envs: args.envs,
        robots: args.robots,
        obs: args.obs,
        state: args.state,
        choices: args.choices,
        drive: args.drive,
        terms: args.terms,
    };
    let config = match &args.ppo_config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| LearnerError::Io { path: path.clone(), message: e.to_string() })?;
            toml::from_str::<PpoConfig>(&text)
                .map_err(|e| LearnerError::Io { path: path.clone(), message: e.to_string() })?
        }
        None => PpoConfig::default(),
    };
    config.validate()?;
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
    let mut ppo = Ppo::new(model, config.clone(), args.seed)?;
    let mut weights = WeightsPublisher::new(&ctx, model).map_err(ipc)?;
    weights.publish(ppo.version(), &ppo.weights()).map_err(ipc)?;
    let rollouts = RolloutSubscriber::new(&ctx, rdims, args.buffer).map_err(ipc)?;
    let episodes = EpisodeSubscriber::new(&ctx).map_err(ipc)?;
    let control = ControlSubscriber::new(&ctx).map_err(ipc)?;
    let mut beat = LearnerBeat::new(&ctx, ppo.version())?;
    let per_chunk = (args.steps * args.envs * args.robots) as usize;
    let chunks_per_update = args.samples_per_update.div_ceil(per_chunk).max(1);
    let mut acct = Accounting::default();
    let mut seqs = SeqTracker::new();
    let mut window = EpisodeWindow { recent: VecDeque::with_capacity(EpisodeWindow::LEN), total: 0 };
    // The batch under construction: each accepted chunk is copied into its column block at once,
    // releasing its shared memory.
    let mut batch = empty_batch(&rdims, chunks_per_update);
    let mut filled = 0usize;
    let mut deferred: Vec<RolloutChunk> = Vec::new();
    let mut stat_buf = Vec::new();
    let start = Instant::now();
    let mut samples_total: u64 = 0;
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
            // iceoryx2 lends two chunks per connection: once every actor's two are held, or
            // nothing new came for a while, take held chunks over the quota.
            let relax = force_relax || idle_since.elapsed() > Duration::from_millis(50) || held.len() >= 2 * publishers;
            if let Some(k) = held.iter().position(|c| relax || taken.get(&key(c)).copied().unwrap_or(0) < quota) {
                let chunk = held.remove(k);
                force_relax = false;
                let lag = ppo.version().saturating_sub(chunk.header().policy_version_min);
                if lag > config.max_lag {
                    acct.dropped_lag += 1;
                } else {
                    *taken.entry(key(&chunk)).or_default() += 1;
                    lags.push(lag);
                    fill_batch(&mut batch, filled, chunks_per_update, &chunk, &rdims);
                    filled += 1;
                }
                continue;
            }
            weights.update_connections().map_err(ipc)?;
            drain_episodes(&episodes, &mut stat_buf, &mut window, &mut episode_log)?;
            beat.tick(ppo.version(), acct.used, samples_total, last_lag)?;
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
                    tracing::warn!(error = %e, "rejected a rollout chunk");
                    continue;
                }
            };
            idle_since = Instant::now();
            let h = *chunk.header();
            if !acct.observe(&mut seqs, &h) {
                continue;
            }
            if !chunk.payload().iter().all(|v| v.is_finite()) {
                acct.rejected += 1;
                tracing::warn!(actor = h.actor_id, seq = h.seq, "rejected a chunk with a non-finite value");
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
        samples_total += batch.len() as u64;
        if !lags.is_empty() {
            last_lag = (lags.iter().sum::<u64>() / lags.len() as u64, *lags.iter().max().unwrap_or(&0));
        }
        drain_episodes(&episodes, &mut stat_buf, &mut window, &mut episode_log)?;
        beat.tick(ppo.version(), acct.used, samples_total, last_lag)?;
        let elapsed = start.elapsed().as_secs_f64();
        let line = json!({
            "update": ppo.version(),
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
        if args.checkpoint_every > 0 && ppo.version().is_multiple_of(args.checkpoint_every) {
            checkpoint(&ppo, &args.run_dir)?;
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
    checkpoint(&ppo, &args.run_dir)?;
    drain_episodes(&episodes, &mut stat_buf, &mut window, &mut episode_log)?;
    episode_log.flush()?;
    let line = json!({ "final": true, "policy_version": ppo.version(), "chunks": acct.json() });
    writeln!(metrics, "{line}").map_err(|e| LearnerError::Io { path: metrics_path.clone(), message: e.to_string() })?;
    tracing::info!(version = ppo.version(), "learner stopped");
    Ok(())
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

    fn tick(&mut self, version: u64, chunks: u64, samples: u64, lag: (u64, u64)) -> Result<(), LearnerError> {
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
            count: version,
            lag_mean: lag.0 as f32,
            lag_max: lag.1 as u32,
            ..self.beat
        };
        self.publisher.send(&self.beat).map_err(ipc)
    }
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
) -> Result<(), LearnerError> {
    buf.clear();
    sub.drain_into(buf).map_err(ipc)?;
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

/// Writes `checkpoint-<version>.bin` (everything needed to resume) and `latest.bin` beside it.
fn checkpoint(ppo: &Ppo, dir: &std::path::Path) -> Result<(), LearnerError> {
    let bytes = ppo.state_bytes()?;
    for name in [format!("checkpoint-{:06}.bin", ppo.version()), "latest.bin".to_string()] {
        let path = dir.join(&name);
        let tmp = dir.join(format!("{name}.tmp"));
        std::fs::write(&tmp, &bytes)
            .and_then(|_| std::fs::rename(&tmp, &path))
            .map_err(|e| LearnerError::Io { path: path.clone(), message: e.to_string() })?;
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
pub fn fill_batch(b: &mut Batch, k: usize, chunks: usize, chunk: &RolloutChunk, d: &RolloutDims) {
    let (t_n, e_n, r_n) = (d.steps as usize, d.envs as usize, d.robots as usize);
    let per = e_n * r_n;
    let cols = per * chunks;
    let (o, s, c, dr) = (d.obs as usize, d.state as usize, d.choices as usize, d.drive as usize);
    let a = chunk.arrays();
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
            let done = a.done[t * e_n + e] != 0.0;
            let trunc = a.truncated[t * e_n + e] != 0.0;
            for r in 0..r_n {
                let row = row0 + e * r_n + r;
                b.done[row] = done;
                b.truncated[row] = trunc;
                b.version[row] = version;
                if trunc {
                    // The env reset right after a truncation, so the state after it is the new
                    // episode's: bootstrap from the last state of the old one instead.
                    let (lo, hi) = (row * s, (row + 1) * s);
                    let (state, next) = (&b.state[lo..hi], &mut b.next_state[lo..hi]);
                    next.copy_from_slice(state);
                }
            }
        }
    }
}
