//! The learner process: gathers `samples_per_update` (the paper's T^th) robot-steps of rollout
//! chunks from shared memory, runs a PPO update, publishes the new weights over the same bus,
//! writes one JSON line of metrics per update and a checkpoint every `checkpoint_every` updates.
//!
//! **Accounting** ([`crate::gather`]): every chunk is identified by `(actor id, incarnation,
//! sequence number)` and counted; the metrics line reports the counts, so "sent = received =
//! used" can be checked from outside.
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

use std::collections::VecDeque;
use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use sitecrew_ipc_schema::{
    Channel, Command, ControlSubscriber, EpisodeStat, EpisodeSubscriber, IpcContext, ModelDims, Reply, RequestKind,
    RequestServer, RolloutSubscriber, StatusPublisher, WaitSet, WeightsPublisher, status,
};

use crate::args::LearnerArgs;
use crate::batcher::{Batcher, Looked};
use crate::checkpoint::{self, Counters};
use crate::gather::{Accounting, Seqs};
use crate::metrics::{ChunkCounts, EpisodeLine, EpisodeSummary, FinalLine, MetricsLine, RobotLine, UpdateLine};
use crate::ppo::{Ppo, PpoConfig};
use crate::sink::sink;
use crate::{LearnerError, ipc};

use sitecrew_ipc_schema::control::LEARNER as LEARNER_TARGET;

/// The share of the run's budget left, for the learning rate's annealing: the smallest share
/// left of each budget given (time, updates, samples), each counted from where this learner
/// started; 1 without a budget.
#[derive(Debug, Clone, Copy)]
struct BudgetLeft {
    /// `(start, end)` of each budget: unix ms, updates, samples.
    spans: [Option<(f64, f64)>; 3],
}

impl BudgetLeft {
    /// Budgets ending at `ends` and counted from `starts` (unix ms, updates, samples).
    fn new(starts: [u64; 3], ends: [Option<u64>; 3]) -> Self {
        let span = |k: usize| ends[k].map(|e| (starts[k] as f64, e as f64));
        Self { spans: [span(0), span(1), span(2)] }
    }

    /// The share left at `now` = (unix ms, updates, samples), in [0, 1].
    fn at(&self, now: [u64; 3]) -> f64 {
        let mut left: f64 = 1.0;
        for (span, now) in self.spans.iter().zip(now) {
            if let Some((start, end)) = *span {
                let share = if end > start { (end - now as f64) / (end - start) } else { 0.0 };
                left = left.min(share.clamp(0.0, 1.0));
            }
        }
        left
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

    fn summary(&self) -> EpisodeSummary {
        let n = self.recent.len().max(1) as f64;
        let mean = |f: &dyn Fn(&EpisodeStat) -> f64| self.recent.iter().map(f).sum::<f64>() / n;
        let robots = self.recent.back().map_or(0, |s| s.n_robots as usize);
        let terms = self.recent.back().map_or(0, |s| s.n_terms as usize);
        let per_robot: Vec<Vec<f64>> = (0..robots)
            .map(|i| (0..terms).map(|k| mean(&|s: &EpisodeStat| s.robot_return(i, k) as f64)).collect())
            .collect();
        EpisodeSummary {
            episodes: self.total,
            window: self.recent.len() as u64,
            success_rate: mean(&|s| s.success as f64),
            collision_rate: mean(&|s| (s.collisions.iter().sum::<u32>() > 0) as u32 as f64),
            logic_max_rate: mean(&|s| (s.tasks_done == s.tasks_total && s.logic_violations() == 0) as u32 as f64),
            mean_return: mean(&|s| s.team_return as f64),
            mean_makespan_s: mean(&|s| s.makespan_s as f64),
            mean_distance_m: mean(&|s| s.distance_m as f64),
            idle_fraction: mean(&|s| s.idle_fraction as f64),
            logic_violations: mean(&|s| s.logic_violations() as f64),
            robot_term_returns: per_robot,
        }
    }
}

/// Runs the learner until the orchestrator says stop.
pub fn run(args: &LearnerArgs) -> Result<(), LearnerError> {
    if args.sink {
        return sink(args);
    }
    let (model, rdims) = args.dims()?;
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
    let requests = RequestServer::new(&ctx, Channel::LearnerRequests).map_err(ipc)?;
    // One wait for a chunk, a control record or a swap request, whichever comes first.
    let waitset = WaitSet::new().map_err(ipc)?;
    let waiter = waitset.attach(&[rollouts.wake(), control.wake(), requests.wake()]).map_err(ipc)?;
    let per_chunk = (args.steps * args.envs * args.robots) as usize;
    let chunks_per_update = args.samples_per_update.div_ceil(per_chunk).max(1);
    let mut acct = restored.chunks;
    acct.unused_at_stop += restored.held_chunks;
    let mut batcher = Batcher::new(rdims, chunks_per_update, config.max_lag, acct, Seqs::restore(&restored.seqs));
    let mut window = EpisodeWindow { recent: VecDeque::with_capacity(EpisodeWindow::LEN), total: restored.episodes };
    let mut stat_buf = Vec::new();
    let start = Instant::now();
    let elapsed_before = restored.elapsed_ms as f64 / 1e3;
    let mut samples_total = restored.samples;
    // PPO updates done in this run (the policy version also counts swaps and restarts).
    let mut updates = restored.updates;
    let mut last_lag = (0u64, 0u64);
    let budget_left = BudgetLeft::new(
        [status::unix_ns() / 1_000_000, updates, samples_total],
        [args.anneal_until_unix_ms, args.anneal_until_update, args.anneal_until_samples],
    );
    tracing::info!(run = %args.run, chunks_per_update, "learner ready");
    'outer: loop {
        // Gather (the batcher), between the control, swap and episode checks.
        let gather_start = Instant::now();
        batcher.start(rollouts.publishers());
        while !batcher.is_full() {
            if control.latest_for(LEARNER_TARGET).map_err(ipc)? == Some(Command::Stop) {
                break 'outer;
            }
            if let Some(swapped) = serve_swaps(&requests, &ppo)? {
                ppo = swapped;
                weights.publish(ppo.version(), &ppo.weights()).map_err(ipc)?;
                beat.tick(ppo.version(), updates, batcher.acct.used, samples_total, last_lag)?;
            }
            if batcher.place_one(ppo.version()) {
                continue;
            }
            weights.update_connections().map_err(ipc)?;
            drain_episodes(&episodes, &mut stat_buf, &mut window, &mut episode_log, &mut batcher.acct)?;
            beat.tick(ppo.version(), updates, batcher.acct.used, samples_total, last_lag)?;
            if batcher.look(&rollouts) == Looked::Nothing {
                // Woken at once by a chunk, a control record or a swap request; at the latest
                // when the next heartbeat is due.
                waiter
                    .wait_until(status::HEARTBEAT_PERIOD / 2, || {
                        Ok(rollouts.has_chunks()? || control.has_records()? || requests.has_requests()?)
                    })
                    .map_err(ipc)?;
            }
        }
        batcher.take_waiting(&rollouts);
        let gather_s = gather_start.elapsed().as_secs_f64();
        // Update.
        let (batch, lags) = batcher.take_batch();
        let update_start = Instant::now();
        ppo.set_budget_left(budget_left.at([status::unix_ns() / 1_000_000, updates, samples_total]));
        let stats = ppo.update(batch)?;
        let update_s = update_start.elapsed().as_secs_f64();
        weights.publish(ppo.version(), &ppo.weights()).map_err(ipc)?;
        updates += 1;
        samples_total += batch.len() as u64;
        if !lags.is_empty() {
            last_lag = (lags.iter().sum::<u64>() / lags.len() as u64, *lags.iter().max().unwrap_or(&0));
        }
        drain_episodes(&episodes, &mut stat_buf, &mut window, &mut episode_log, &mut batcher.acct)?;
        beat.tick(ppo.version(), updates, batcher.acct.used, samples_total, last_lag)?;
        let elapsed = elapsed_before + start.elapsed().as_secs_f64();
        let line = MetricsLine::Update(Box::new(UpdateLine {
            update: updates,
            policy_version: ppo.version(),
            elapsed_s: elapsed,
            samples: samples_total,
            samples_per_s: samples_total as f64 / elapsed.max(1e-9),
            gather_s,
            update_s,
            lag_mean: last_lag.0,
            lag_max: last_lag.1,
            stats,
            chunks: ChunkCounts::from(&batcher.acct),
            episodes: window.summary(),
        }));
        write_line(&mut metrics, &metrics_path, &line)?;
        episode_log.flush()?;
        if args.checkpoint_every > 0 && updates.is_multiple_of(args.checkpoint_every) {
            let counters =
                counters(updates, samples_total, elapsed, window.total, batcher.acct, batcher.held(), &batcher.seqs);
            checkpoint::save_in(&args.run_dir, &ppo.to_checkpoint(counters)?)?;
        }
    }
    // The actors have stopped (the orchestrator stops them first): account for what they sent
    // last, so that sent = received holds.
    batcher.stop();
    let (acct, seqs) = (&mut batcher.acct, &mut batcher.seqs);
    let mut quiet = Instant::now();
    while quiet.elapsed() < Duration::from_millis(200) {
        match rollouts.receive() {
            Ok(Some(chunk)) => {
                if acct.observe(seqs, chunk.header()) {
                    acct.unused_at_stop += 1;
                }
                quiet = Instant::now();
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(5)),
            Err(_) => acct.rejected += 1,
        }
    }
    let elapsed = elapsed_before + start.elapsed().as_secs_f64();
    let counters = counters(updates, samples_total, elapsed, window.total, *acct, 0, seqs);
    checkpoint::save_in(&args.run_dir, &ppo.to_checkpoint(counters)?)?;
    drain_episodes(&episodes, &mut stat_buf, &mut window, &mut episode_log, acct)?;
    episode_log.flush()?;
    let line = MetricsLine::Final(FinalLine {
        is_final: true,
        policy_version: ppo.version(),
        chunks: ChunkCounts::from(&*acct),
    });
    write_line(&mut metrics, &metrics_path, &line)?;
    tracing::info!(version = ppo.version(), "learner stopped");
    Ok(())
}

/// Answers the orchestrator's swap requests: a checkpoint whose layout fits the running model
/// replaces the learner's state (weights, Adam moments, value normalization; the running PPO
/// config stays) as the next version, which the caller publishes; one that does not fit is
/// refused with the reason, and the running policy stays.
fn serve_swaps(requests: &RequestServer, ppo: &Ppo) -> Result<Option<Ppo>, LearnerError> {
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

/// Appends `line` as one JSON line to `out` (the file at `path`).
fn write_line(out: &mut impl Write, path: &std::path::Path, line: &impl serde::Serialize) -> Result<(), LearnerError> {
    let io = |message: String| LearnerError::Io { path: path.to_path_buf(), message };
    let text = serde_json::to_string(line).map_err(|e| io(e.to_string()))?;
    writeln!(out, "{text}").map_err(|e| io(e.to_string()))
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
    fn line(&self, s: &EpisodeStat) -> EpisodeLine {
        let end_reason = match s.end_reason {
            sitecrew_ipc_schema::stats::END_DONE => "done",
            sitecrew_ipc_schema::stats::END_COLLISION => "collision",
            sitecrew_ipc_schema::stats::END_TIMEOUT => "timeout",
            _ => "running",
        };
        let robots = (0..s.n_robots as usize)
            .map(|i| RobotLine {
                robot: i as u32,
                role: self.roles.get(i).cloned(),
                returns: (0..s.n_terms as usize)
                    .map(|k| {
                        let name = self.term_names.get(k).cloned().unwrap_or_else(|| format!("term{k}"));
                        (name, s.robot_return(i, k))
                    })
                    .collect(),
            })
            .collect();
        EpisodeLine {
            actor: s.actor_id,
            incarnation: s.incarnation,
            env: s.env,
            episode: s.episode,
            policy_version: s.policy_version,
            success: s.success != 0,
            end_reason: end_reason.into(),
            steps: s.steps,
            duration_s: s.duration_s,
            makespan_s: s.makespan_s,
            distance_m: s.distance_m,
            distance_ratio: s.distance_ratio,
            idle_fraction: s.idle_fraction,
            tasks_done: s.tasks_done,
            tasks_total: s.tasks_total,
            collisions: COLLISION_KINDS.iter().zip(s.collisions).map(|(k, n)| (k.to_string(), n)).collect(),
            protective_stops: s.protective_stops,
            logic_violations: s.logic_violations(),
            wrong_order: s.wrong_order,
            no_task: s.no_task,
            team_return: s.team_return,
            robots,
        }
    }

    fn append(&mut self, s: &EpisodeStat) -> Result<(), LearnerError> {
        let line = self.line(s);
        write_line(&mut self.out, &self.path, &line)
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
        return Ok((Ppo::new_on(model, file_config.unwrap_or_default(), args.seed, args.device)?, Counters::default()));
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
    let ppo = Ppo::from_checkpoint_on(&ckpt, args.device)?;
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

#[cfg(test)]
mod tests {
    use super::BudgetLeft;

    #[test]
    fn the_share_left_is_the_smallest_of_the_budgets() {
        assert_eq!(BudgetLeft::new([0; 3], [None; 3]).at([5, 5, 5]), 1.0, "no budget: no annealing");
        // 10 s of time from t = 1000 ms, 100 updates from update 20 (a resumed run).
        let b = BudgetLeft::new([1000, 20, 0], [Some(11_000), Some(120), None]);
        assert_eq!(b.at([1000, 20, 7]), 1.0);
        assert_eq!(b.at([6000, 30, 7]), 0.5, "time is half spent, updates only a tenth");
        assert_eq!(b.at([2000, 95, 7]), 0.25, "updates three quarters spent");
        assert_eq!(b.at([20_000, 200, 7]), 0.0, "past the end: 0, not negative");
        // A budget already spent when the learner starts.
        assert_eq!(BudgetLeft::new([50, 0, 0], [Some(40), None, None]).at([60, 0, 0]), 0.0);
    }
}
