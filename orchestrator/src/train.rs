//! `sitecrew train`: one learner and N actor processes on a fresh run (its own iceoryx2 prefix and
//! run directory), supervised until a budget is reached, Ctrl-C or SIGTERM, then stopped cleanly
//! and the run's shared memory removed.
//!
//! The processes are this same binary started as `sitecrew learner …` and `sitecrew actor …`
//! (hidden subcommands), each in its own process group so a terminal's Ctrl-C reaches only the
//! orchestrator, which then tells them to stop over the control channel; each dies with the
//! orchestrator (`PR_SET_PDEATHSIG`), so a SIGKILLed orchestrator leaves no process behind, only
//! shared-memory files that the next start removes.
//!
//! The supervisor loop ([`Supervisor::run`]) every 20 ms: reaps exited processes and restarts them
//! with backoff (an actor as a new incarnation, the learner from its last checkpoint), folds the
//! heartbeats into `status.json`, answers `sitecrew scale`/`swap` requests, follows
//! `metrics.jsonl` for the progress bar and the budgets.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde_json::{Value, json};
use sitecrew_env::Scenario;
use sitecrew_ipc_schema::control::{ALL_ACTORS, LEARNER};
use sitecrew_ipc_schema::status::{self, Heartbeat};
use sitecrew_ipc_schema::{
    Channel, Command as Ctl, ControlPublisher, IpcContext, ModelDims, Reply, Request, RequestClient, RequestKind,
    RequestServer, RolloutDims, StatusSubscriber, cleanup, leftover_files,
};

use sitecrew_learner::checkpoint;
use sitecrew_learner::metrics::{MetricsLine, UpdateLine};

use crate::config::{MAX_ACTORS, TrainConfig};
use crate::spawn::{self, RunShape};
use sitecrew_learner::checkpoint::write_atomic;
use sitecrew_learner::device::DeviceChoice;

/// Arguments of `sitecrew train`. Every flag overrides the same key of `--config`.
#[derive(Args, Debug, Clone, Default)]
pub struct TrainArgs {
    /// Training config (TOML; see `--print-config` for every key and its default).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print the full effective config (defaults, file and flags merged) as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Continue the run in this directory from its latest checkpoint, with its config.
    #[arg(long, value_name = "RUN_DIR")]
    pub resume: Option<PathBuf>,
    /// Embedded scenario name or path to a scenario TOML file [default: default].
    #[arg(long)]
    pub scenario: Option<String>,
    /// Actor processes [default: 2].
    #[arg(long)]
    pub actors: Option<usize>,
    /// Environments per actor [default: 32].
    #[arg(long)]
    pub envs_per_actor: Option<usize>,
    /// Steps per rollout chunk (T) [default: 32].
    #[arg(long)]
    pub steps_per_chunk: Option<usize>,
    /// Robot-steps per PPO update (the paper's T^th) [default: 6144].
    #[arg(long)]
    pub samples_per_update: Option<usize>,
    /// Hidden units of the policy and critic [default: 64].
    #[arg(long)]
    pub hidden: Option<u32>,
    /// PPO hyperparameters (TOML with the keys of the config's `[ppo]` table); replaces `[ppo]`.
    #[arg(long)]
    pub ppo_config: Option<PathBuf>,
    /// Checkpoint every this many updates [default: 10].
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// Seed of everything [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stop after this many updates (of the whole run, counting those before a resume).
    #[arg(long)]
    pub updates: Option<u64>,
    /// Stop after this many robot-steps consumed by the learner (of the whole run).
    #[arg(long)]
    pub samples: Option<u64>,
    /// Stop after this many minutes of this session (15 when no budget is given).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Stop once the success rate over the last 100 episodes reaches this.
    #[arg(long)]
    pub target_success: Option<f64>,
    /// Stop once the share of the last 100 episodes whose team r_logic return is at its maximum
    /// (every task done, no −b/−c choice) reaches this.
    #[arg(long)]
    pub target_logic: Option<f64>,
    /// Run directory (default: runs/<run id>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Let actors of other hosts join over Zenoh at this endpoint (e.g. `tcp/0.0.0.0:7447`);
    /// prints the `sitecrew join` command. With it, `--actors 0` is allowed.
    #[arg(long)]
    pub listen: Option<String>,
    /// The learner's device, `cpu` or `wgpu` (config `learner.device`) [default: cpu].
    #[arg(long, value_enum)]
    pub device: Option<DeviceChoice>,
    /// Warm start: clone this many of the oracle's episodes into the networks before PPO
    /// (config `imitate.episodes`; 0: none) [default: 0].
    #[arg(long)]
    pub imitate_episodes: Option<usize>,
    /// Test only: actor 0 writes a NaN reward into every K-th chunk.
    #[arg(long, hide = true)]
    pub inject_nan_every: Option<u64>,
}

impl TrainArgs {
    /// The defaults of `sitecrew train` for `scenario`, with `actors` actors, a time budget and a
    /// run directory (for benchmarks).
    pub fn parse_defaults(scenario: &str, actors: usize, minutes: f64, run_dir: PathBuf) -> Self {
        Self {
            scenario: Some(scenario.to_string()),
            actors: Some(actors),
            minutes: Some(minutes),
            run_dir: Some(run_dir),
            ..Self::default()
        }
    }

    /// The effective config: defaults < `--config` (or the resumed run's `config.toml`) < flags.
    pub fn effective(&self) -> Result<TrainConfig> {
        let mut cfg = match (&self.resume, &self.config) {
            (Some(_), Some(_)) => bail!("--resume takes the run's own config; leave out --config"),
            (Some(dir), None) => TrainConfig::load(&dir.join("config.toml"))
                .with_context(|| format!("cannot resume {}: its config.toml is unusable", dir.display()))?,
            (None, Some(path)) => TrainConfig::load(path)?,
            (None, None) => TrainConfig::default(),
        };
        let budget_given = self.updates.is_some()
            || self.samples.is_some()
            || self.minutes.is_some()
            || self.target_success.is_some()
            || self.target_logic.is_some();
        if self.resume.is_some() && budget_given {
            // A resumed run gets the budget of this command, not the old one.
            cfg.budget = Default::default();
        }
        macro_rules! set {
            ($($flag:ident => $($key:ident).+),* $(,)?) => {
                $(if let Some(v) = &self.$flag { cfg.$($key).+ = v.clone().into(); })*
            };
        }
        set!(scenario => scenario, actors => actors, envs_per_actor => envs_per_actor,
            steps_per_chunk => steps_per_chunk, samples_per_update => samples_per_update, hidden => hidden,
            checkpoint_every => checkpoint_every, seed => seed, listen => listen, updates => budget.updates,
            samples => budget.samples, minutes => budget.minutes, target_success => budget.target_success,
            target_logic => budget.target_logic, device => learner.device,
            imitate_episodes => imitate.episodes);
        if let Some(path) = &self.ppo_config {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            cfg.ppo = toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        }
        if !cfg.has_budget() {
            cfg.budget.minutes = Some(15.0);
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Runs `sitecrew train` and prints its summary line.
pub fn run(args: TrainArgs) -> Result<()> {
    if args.print_config {
        print!("{}", args.effective()?.to_toml()?);
        return Ok(());
    }
    let summary = train(args)?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

/// Trains until a budget is reached and returns the summary.
pub fn train(args: TrainArgs) -> Result<Value> {
    let mut cfg = args.effective()?;
    if cfg.learner.device == DeviceChoice::Wgpu && !sitecrew_learner::device::WGPU_BUILT {
        sitecrew_learner::device::open(DeviceChoice::Wgpu)?;
    }
    let scenario = Scenario::load(&cfg.scenario)?;
    // A discounted r^h is exact only with the learner's own γ.
    let shaping = scenario.rewards.shaping_gamma;
    if shaping != 1.0 && (shaping - cfg.ppo.gamma).abs() > 1e-6 {
        bail!(
            "[ppo] gamma is {} but scenario `{}` shapes its rewards with rewards.shaping_gamma = {}: set both to the same discount (or shaping_gamma to 1)",
            cfg.ppo.gamma,
            cfg.scenario,
            scenario.rewards.shaping_gamma
        );
    }
    let (model, rdims) =
        sitecrew_actor::process::dims_for(&scenario, cfg.envs_per_actor, cfg.steps_per_chunk, cfg.hidden)?;
    let per_update = cfg.samples_per_update_for(rdims.steps as usize * rdims.envs as usize * rdims.robots as usize);
    if per_update > crate::config::MAX_SAMPLES_PER_UPDATE {
        bail!(
            "config `samples_per_update`: one chunk from each of the {} actors is {per_update} robot-steps, more than \
             {}: use fewer `actors`, `envs_per_actor` or `steps_per_chunk`",
            cfg.actors,
            crate::config::MAX_SAMPLES_PER_UPDATE
        );
    }
    if per_update != cfg.samples_per_update {
        eprintln!(
            "sitecrew train: samples_per_update {} raised to {per_update}, one chunk from each of the {} actors \
             per update (with fewer, one actor's chunk waits an update and goes past the lag limit)",
            cfg.samples_per_update, cfg.actors
        );
        cfg.samples_per_update = per_update;
    }
    let run_id = format!(
        "r{:x}-{}",
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0),
        std::process::id()
    );
    // The session's time budget counts from here: a warm start spends it too.
    let started = (Instant::now(), status::unix_ns() / 1_000_000);
    let mut resume_from = match &args.resume {
        Some(dir) => Some(
            checkpoint::latest_in(dir)?
                .with_context(|| format!("cannot resume {}: it holds no checkpoint", dir.display()))?,
        ),
        None => None,
    };
    let run_dir =
        args.resume.clone().or_else(|| args.run_dir.clone()).unwrap_or_else(|| PathBuf::from("runs").join(&run_id));
    std::fs::create_dir_all(&run_dir)
        .with_context(|| format!("cannot create the run directory {}", run_dir.display()))?;
    // A resumed run was warm-started (or not) when it began.
    let warm = if resume_from.is_none() && cfg.imitate.episodes > 0 {
        if checkpoint::latest_in(&run_dir)?.is_some() {
            bail!(
                "{} holds checkpoints of another run: a warm start needs a fresh run directory (or use --resume)",
                run_dir.display()
            );
        }
        eprintln!(
            "sitecrew train: warm start, cloning {} episodes of the {} on `{}`",
            cfg.imitate.episodes, cfg.imitate.demonstrator, scenario.name
        );
        let ws = crate::imitate::warm_start(&cfg, &scenario, model, &run_dir)?;
        for (k, r) in ws.rounds.iter().enumerate() {
            let last = r.fit.last().cloned().unwrap_or_default();
            eprintln!(
                "sitecrew train: warm start round {k}: {} of {} episodes driven by the {} finished, {} robot-steps \
                 in all ({:.1} s to record, {:.1} s to fit): task choices {:.1}% as shown, drive nll {:.3}, \
                 critic explained variance {:.2}",
                r.recorded.finished,
                r.recorded.episodes,
                r.recorded.driver,
                r.rows,
                r.recorded.seconds,
                r.fit_seconds,
                100.0 * last.task_accuracy,
                last.drive_nll,
                last.explained_variance
            );
        }
        resume_from = Some(ws.checkpoint.clone());
        Some(ws)
    } else {
        None
    };
    // Leftovers of runs whose processes were all SIGKILLed.
    match sitecrew_ipc_schema::run::cleanup_stale_runs() {
        Ok(runs) if !runs.is_empty() => eprintln!("sitecrew train: removed the shared memory of dead runs {runs:?}"),
        Ok(_) => {}
        Err(e) => tracing::warn!(error = %e, "could not look for dead runs"),
    }
    write_atomic(&run_dir.join("config.toml"), cfg.to_toml()?.as_bytes())?;
    write_atomic(&run_dir.join("ppo.toml"), toml::to_string_pretty(&cfg.ppo)?.as_bytes())?;
    write_atomic(
        &run_dir.join("run.json"),
        serde_json::to_string_pretty(&json!({
            "run": run_id,
            "pid": std::process::id(),
            "scenario": scenario.name,
            "scenario_arg": cfg.scenario,
            "model": { "obs": model.obs, "state": model.state, "hidden": model.hidden,
                       "choices": model.choices, "drive": model.drive },
            "resumed_from": if warm.is_some() { None } else { resume_from.as_ref().map(|p| p.display().to_string()) },
            "warm_start": warm.as_ref().map(|w| json!({
                "demonstrator": cfg.imitate.demonstrator, "episodes": cfg.imitate.episodes,
                "dagger_rounds": cfg.imitate.dagger_rounds,
                "rows": w.rounds.last().map(|r| r.rows), "clone_success": w.clone_success })),
        }))?
        .as_bytes(),
    )?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // Ctrl-C and SIGTERM (ctrlc's `termination` feature); a second one while stopping is
        // ignored: the children are stopped and reaped anyway.
        let _ = ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst));
    }
    eprintln!(
        "sitecrew train: run {run_id} in {}, {} actors × {} envs of `{}`{}",
        run_dir.display(),
        cfg.actors,
        cfg.envs_per_actor,
        scenario.name,
        resume_from.as_ref().map(|p| format!(", resumed from {}", p.display())).unwrap_or_default()
    );
    let start = Start { resume_from, at: started.0, unix_ms: started.1 };
    let result = Supervisor::new(&cfg, &args, &scenario, &run_id, &run_dir, (model, rdims), start)
        .and_then(|mut s| s.run(&stop));
    let report = cleanup(&run_id);
    match (&result, report) {
        (_, Ok(r)) => tracing::info!(?r, "cleaned up the run's shared memory"),
        (_, Err(e)) => eprintln!("warning: cleanup of run {run_id} failed: {e}"),
    }
    if let Ok(left) = leftover_files(&run_id)
        && !left.is_empty()
    {
        eprintln!("warning: run {run_id} left {} shared-memory files: {left:?}", left.len());
    }
    result
}

/// Which process a slot holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Learner,
    Actor(u32),
    /// The learner's side of the bridge to other hosts (`--listen`).
    Bridge,
}

/// One supervised process: the child of its current incarnation, its restarts, its last
/// heartbeat.
struct Slot {
    role: Role,
    child: Option<Child>,
    incarnation: u32,
    /// Started at (this incarnation).
    started: Instant,
    /// Exit times of recent failures (for `max_restarts` within `window_s`).
    failures: VecDeque<Instant>,
    /// Failures in a row since it was last stable.
    in_a_row: u32,
    /// When to start it again after a failure.
    restart_at: Option<Instant>,
    /// Since when it is down (failure seen, new incarnation not yet heard from).
    down_since: Option<Instant>,
    /// Told to stop for good (scale down).
    retiring: bool,
    /// Given up on after too many restarts.
    given_up: bool,
    /// Stopped by the orchestrator at the end of the run.
    stopped: bool,
    restarts: u32,
    beat: Option<Heartbeat>,
    beat_at: Option<Instant>,
}

impl Slot {
    fn new(role: Role, child: Option<Child>, incarnation: u32) -> Self {
        Slot {
            role,
            child,
            incarnation,
            started: Instant::now(),
            failures: VecDeque::new(),
            in_a_row: 0,
            restart_at: None,
            down_since: None,
            retiring: false,
            given_up: false,
            stopped: false,
            restarts: 0,
            beat: None,
            beat_at: None,
        }
    }

    fn name(&self) -> String {
        match self.role {
            Role::Learner => "learner".into(),
            Role::Actor(i) => format!("actor {i}"),
            Role::Bridge => "bridge".into(),
        }
    }

    fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(|c| c.id())
    }

    fn json(&self) -> Value {
        let b = self.beat.filter(|b| b.incarnation == self.incarnation);
        let state = match (&self.child, b.map(|b| b.state)) {
            (None, _) if self.given_up => "given up",
            (None, _) if self.stopped => "stopped",
            (None, _) => "restarting",
            (Some(_), Some(status::STATE_RUNNING)) => "running",
            (Some(_), Some(status::STATE_PAUSED)) => "paused",
            (Some(_), Some(status::STATE_STOPPING)) => "stopping",
            (Some(_), _) => "starting",
        };
        let mut v = json!({
            "pid": self.pid(),
            "incarnation": self.incarnation,
            "state": state,
            "restarts": self.restarts,
            "policy_version": b.map(|b| b.policy_version),
            "policy_version_since_unix_ms": b.map(|b| b.version_since_unix_ns / 1_000_000),
            "samples": b.map(|b| b.samples),
            "samples_per_s": b.map(|b| b.samples_per_s),
            "chunks": b.map(|b| b.chunks),
            "heartbeat_age_ms": self.beat_at.filter(|_| b.is_some()).map(|t| t.elapsed().as_millis() as u64),
        });
        match self.role {
            Role::Actor(id) => {
                v["id"] = json!(id);
                v["episodes"] = json!(b.map(|b| b.count));
                v["retiring"] = json!(self.retiring);
            }
            Role::Bridge => {}
            Role::Learner => {
                v["updates"] = json!(b.map(|b| b.count));
                v["lag_mean"] = json!(b.map(|b| b.lag_mean));
                v["lag_max"] = json!(b.map(|b| b.lag_max));
            }
        }
        v
    }
}

/// The orchestrator of one run.
struct Supervisor {
    cfg: TrainConfig,
    run_id: String,
    run_dir: PathBuf,
    model: ModelDims,
    rdims: RolloutDims,
    inject_nan_every: Option<u64>,
    /// Learner flags that label `episodes.jsonl`: the reward term names and, unless roles switch,
    /// the robots' roles.
    learner_labels: Vec<String>,
    /// The orchestrator's node (its ports live as long as it).
    _ctx: IpcContext,
    control: ControlPublisher,
    status: StatusSubscriber,
    /// `None` only while it serves (its handler needs the rest of the supervisor).
    requests: Option<RequestServer>,
    learner_requests: RequestClient,
    learner: Slot,
    actors: Vec<Slot>,
    /// The bridge to other hosts, with `--listen`, and its command line.
    bridge: Option<(Slot, Vec<String>)>,
    /// Actors of joined hosts: id → last heartbeat and when it came.
    remote: std::collections::BTreeMap<u32, (Heartbeat, Instant)>,
    /// First incarnation of each actor id (a resumed run continues above the checkpoint's).
    first_incarnation: Vec<u32>,
    /// Actors wanted (changed by `scale`).
    target_actors: usize,
    next_actor_id: u32,
    /// Highest policy version the learner has published (heartbeats): a restarted learner
    /// continues above it.
    max_version: u64,
    /// Down times of restarted processes (failure seen → first heartbeat of the new one), s.
    recoveries: Vec<f64>,
    /// Restarts of all processes so far.
    restarts: u32,
    start: Instant,
    started_unix_ms: u64,
}

/// Where a session starts: the checkpoint the learner starts from (a resume or a warm start)
/// and when the session's time budget began.
struct Start {
    resume_from: Option<PathBuf>,
    at: Instant,
    unix_ms: u64,
}

impl Supervisor {
    fn new(
        cfg: &TrainConfig,
        args: &TrainArgs,
        scenario: &Scenario,
        run_id: &str,
        run_dir: &Path,
        (model, rdims): (ModelDims, RolloutDims),
        Start { resume_from, at: start, unix_ms: started_unix_ms }: Start,
    ) -> Result<Self> {
        let ctx = IpcContext::new(run_id)?;
        let control = ControlPublisher::new(&ctx)?;
        let status = StatusSubscriber::new(&ctx)?;
        let requests = RequestServer::new(&ctx, Channel::Requests)?;
        let learner_requests = RequestClient::new(&ctx, Channel::LearnerRequests)?;
        let mut labels = vec!["--term-names".to_string(), sitecrew_env::TERM_NAMES.join(",")];
        if !scenario.roles.switching {
            let roles: Vec<&str> = scenario.robots.iter().map(|r| r.role.name()).collect();
            labels.extend(["--roles".to_string(), roles.join(",")]);
        }
        let mut me = Supervisor {
            cfg: cfg.clone(),
            run_id: run_id.to_string(),
            run_dir: run_dir.to_path_buf(),
            model,
            rdims,
            inject_nan_every: args.inject_nan_every,
            learner_labels: labels,
            _ctx: ctx,
            control,
            status,
            requests: Some(requests),
            learner_requests,
            learner: Slot::new(Role::Learner, None, 0),
            actors: Vec::new(),
            bridge: None,
            remote: Default::default(),
            target_actors: cfg.actors,
            first_incarnation: Vec::new(),
            next_actor_id: 0,
            max_version: 0,
            recoveries: Vec::new(),
            restarts: 0,
            start,
            started_unix_ms,
        };
        if let Some(path) = &resume_from {
            let meta = checkpoint::read_meta(path)?;
            me.first_incarnation = (0..MAX_ACTORS as u32).map(|id| meta.counters.next_incarnation(id)).collect();
        }
        me.learner.child = Some(me.spawn_learner(resume_from.as_deref())?);
        for _ in 0..cfg.actors {
            me.add_actor()?;
        }
        if let Some(endpoint) = &cfg.listen {
            let args = me.bridge_args(endpoint)?;
            let child = spawn::start("bridge", &args, &me.run_dir.join("bridge.log"))?;
            me.bridge = Some((Slot::new(Role::Bridge, Some(child), 0), args));
        }
        Ok(me)
    }

    /// Writes the run's key (kept across a resume) and its description for joiners, and returns
    /// the bridge's command line; prints the command other hosts join with.
    fn bridge_args(&self, endpoint: &str) -> Result<Vec<String>> {
        use sitecrew_bridge::key::RunKey;
        let key_file = self.run_dir.join("run.key");
        if !key_file.exists() {
            RunKey::generate()?.write(&key_file)?;
        }
        RunKey::read(&key_file)?;
        let info = crate::join::run_info(&self.shape(), &self.cfg.scenario)?;
        let info_path = self.run_dir.join("bridge.json");
        write_atomic(&info_path, serde_json::to_string_pretty(&info)?.as_bytes())?;
        let abs = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf()).display().to_string();
        eprintln!(
            "sitecrew train: other hosts join with\n  sitecrew join --connect {} --key-file {} --actors 2",
            endpoint.replace("0.0.0.0", "<this host>"),
            abs(&key_file)
        );
        Ok(vec![
            "bridge".into(),
            "listen".into(),
            "--run".into(),
            self.run_id.clone(),
            "--endpoint".into(),
            endpoint.to_string(),
            "--key-file".into(),
            abs(&key_file),
            "--info".into(),
            abs(&info_path),
        ])
    }

    fn shape(&self) -> RunShape<'_> {
        RunShape {
            run_id: &self.run_id,
            model: self.model,
            rdims: self.rdims,
            seed: self.cfg.seed,
            chunks_in_flight: self.cfg.chunks_in_flight,
        }
    }

    fn learner_args(&self, resume: Option<&Path>) -> Vec<String> {
        let s = |v: &dyn ToString| v.to_string();
        let mut a = spawn::learner_args(&self.shape(), &self.run_dir);
        a.extend([
            "--ppo-config".into(),
            self.run_dir.join("ppo.toml").display().to_string(),
            "--samples-per-update".into(),
            s(&self.cfg.samples_per_update),
            "--checkpoint-every".into(),
            s(&self.cfg.checkpoint_every),
            "--device".into(),
            s(&self.cfg.learner.device),
        ]);
        a.extend(self.learner_labels.iter().cloned());
        if let Some(p) = resume {
            a.extend(["--resume".into(), p.display().to_string()]);
        }
        // A restarted learner (with or without a checkpoint) publishes above every version its
        // predecessor published; none was published yet at the start of a run or a resume.
        if self.max_version > 0 {
            a.extend(["--min-version".into(), s(&(self.max_version + 1))]);
        }
        // The budgets the learning rate (`anneal_lr`) and the drive's σ bound
        // (`final_max_log_std`) anneal over; a restarted learner anneals over what is left.
        let b = &self.cfg.budget;
        if let Some(m) = b.minutes {
            let end = self.started_unix_ms + (m * 60_000.0) as u64;
            a.extend(["--anneal-until-unix-ms".into(), s(&end)]);
        }
        if let Some(u) = b.updates {
            a.extend(["--anneal-until-update".into(), s(&u)]);
        }
        if let Some(n) = b.samples {
            a.extend(["--anneal-until-samples".into(), s(&n)]);
        }
        a
    }

    fn spawn_learner(&self, resume: Option<&Path>) -> Result<Child> {
        spawn::start("learner", &self.learner_args(resume), &self.run_dir.join("learner.log"))
    }

    fn spawn_actor(&self, id: u32, incarnation: u32) -> Result<Child> {
        let s = |v: &dyn ToString| v.to_string();
        let mut a = spawn::actor_args(&self.shape(), id, &self.cfg.scenario);
        a.extend(["--incarnation".into(), s(&incarnation)]);
        if id == 0
            && let Some(k) = self.inject_nan_every
        {
            a.extend(["--inject-nan-every".into(), s(&k)]);
        }
        spawn::start(&format!("actor {id}"), &a, &self.run_dir.join(format!("actor-{id}.log")))
    }

    fn add_actor(&mut self) -> Result<()> {
        let id = self.next_actor_id;
        let incarnation = self.first_incarnation.get(id as usize).copied().unwrap_or(0);
        let child = self.spawn_actor(id, incarnation)?;
        self.next_actor_id += 1;
        self.actors.push(Slot::new(Role::Actor(id), Some(child), incarnation));
        Ok(())
    }

    fn live_actors(&self) -> usize {
        self.actors.iter().filter(|a| !a.retiring && !a.given_up).count()
    }

    /// Starts or retires actors until `target_actors` are live (the newest retire first; each
    /// finishes its chunk and sends it before it exits).
    fn scale_to(&mut self, n: usize) -> Result<usize> {
        if n == 0 || n > MAX_ACTORS {
            bail!("the actor count must be within 1..={MAX_ACTORS}, got {n}");
        }
        self.target_actors = n;
        while self.live_actors() < n {
            self.add_actor()?;
        }
        let mut extra = self.live_actors().saturating_sub(n);
        for slot in self.actors.iter_mut().rev() {
            if extra == 0 {
                break;
            }
            if !slot.retiring && !slot.given_up {
                slot.retiring = true;
                if let Role::Actor(id) = slot.role {
                    self.control.send(Ctl::Stop, id)?;
                }
                extra -= 1;
            }
        }
        Ok(n)
    }

    /// Reaps exited processes; schedules restarts of the ones that failed.
    fn reap(&mut self) -> Result<()> {
        let sup = self.cfg.supervision.clone();
        let mut any_dead = false;
        let now = Instant::now();
        let bridge = self.bridge.as_mut().map(|(slot, _)| slot);
        for slot in std::iter::once(&mut self.learner).chain(self.actors.iter_mut()).chain(bridge) {
            let Some(child) = slot.child.as_mut() else { continue };
            let Ok(Some(exit)) = child.try_wait() else { continue };
            slot.child = None;
            any_dead = true;
            if slot.retiring {
                continue;
            }
            if matches!(slot.role, Role::Learner) && exit.code() == Some(sitecrew_learner::device::EXIT_DEVICE) {
                let log = self.run_dir.join("learner.log");
                let why = std::fs::read_to_string(&log).ok().and_then(|t| {
                    t.lines()
                        .rev()
                        .find(|l| l.starts_with("error: "))
                        .map(|l| l.trim_start_matches("error: ").to_string())
                });
                bail!("the learner cannot use its device: {}", why.unwrap_or_else(|| format!("see {}", log.display())));
            }
            // Anything else is a failure: the orchestrator is the only one who says stop. Failures
            // in a row (before it ever ran) back off; one after it ran restarts at once.
            if slot.started.elapsed().as_secs_f64() >= sup.stable_after_s {
                slot.in_a_row = 0;
            }
            slot.in_a_row += 1;
            slot.failures.push_back(now);
            while slot.failures.front().is_some_and(|t| now.duration_since(*t).as_secs_f64() > sup.window_s) {
                slot.failures.pop_front();
            }
            if slot.failures.len() as u32 > sup.max_restarts {
                slot.given_up = true;
                eprintln!(
                    "sitecrew train: the {} exited ({exit}) {} times within {} s — giving up on it",
                    slot.name(),
                    slot.failures.len(),
                    sup.window_s
                );
                continue;
            }
            let backoff = if slot.in_a_row <= 1 {
                sup.backoff_initial_ms
            } else {
                (sup.backoff_initial_ms.max(50) << (slot.in_a_row - 2).min(16)).min(sup.backoff_max_ms)
            };
            slot.restart_at = Some(now + Duration::from_millis(backoff));
            slot.down_since.get_or_insert(now);
            tracing::warn!(process = %slot.name(), %exit, backoff_ms = backoff, "exited; restarting");
        }
        self.actors.retain(|a| !(a.retiring && a.child.is_none()));
        if any_dead {
            // A killed process leaves its iceoryx2 node behind; remove it so its ports free
            // their slots and peers stop waiting on it.
            let _ = cleanup(&self.run_id);
        }
        if self.learner.given_up {
            bail!("the learner kept failing — see {}", self.run_dir.join("learner.log").display());
        }
        if self.bridge.as_ref().is_some_and(|(b, _)| b.given_up) {
            bail!("the bridge to other hosts kept failing — see {}", self.run_dir.join("bridge.log").display());
        }
        if self.live_actors() == 0 && self.cfg.listen.is_none() {
            bail!("every actor kept failing — see the actor logs in {}", self.run_dir.display());
        }
        Ok(())
    }

    /// Starts the processes whose restart time has come.
    fn restart_due(&mut self) -> Result<()> {
        let now = Instant::now();
        if self.learner.restart_at.is_some_and(|t| now >= t) {
            self.learner.restart_at = None;
            let ckpt = checkpoint::latest_in(&self.run_dir).ok().flatten();
            self.learner.child = Some(self.spawn_learner(ckpt.as_deref())?);
            self.learner.incarnation += 1;
            self.learner.restarts += 1;
            self.restarts += 1;
            self.learner.started = now;
            eprintln!(
                "sitecrew train: restarted the learner{}",
                ckpt.map(|p| format!(" from {}", p.display())).unwrap_or_else(|| " from scratch".into())
            );
        }
        if let Some((slot, args)) = self.bridge.as_mut()
            && slot.restart_at.is_some_and(|t| now >= t)
        {
            slot.restart_at = None;
            slot.child = Some(spawn::start("bridge", args, &self.run_dir.join("bridge.log"))?);
            slot.incarnation += 1;
            slot.restarts += 1;
            slot.started = now;
            self.restarts += 1;
        }
        for i in 0..self.actors.len() {
            if self.actors[i].restart_at.is_some_and(|t| now >= t) {
                let Role::Actor(id) = self.actors[i].role else { continue };
                let incarnation = self.actors[i].incarnation + 1;
                let child = self.spawn_actor(id, incarnation)?;
                let slot = &mut self.actors[i];
                slot.restart_at = None;
                slot.child = Some(child);
                slot.incarnation = incarnation;
                slot.restarts += 1;
                slot.started = now;
                self.restarts += 1;
            }
        }
        Ok(())
    }

    /// Folds waiting heartbeats into the slots.
    fn heartbeats(&mut self, buf: &mut Vec<Heartbeat>) -> Result<()> {
        buf.clear();
        self.status.drain_into(buf)?;
        for b in buf.iter() {
            let slot = match b.role {
                status::ROLE_LEARNER => &mut self.learner,
                _ => match self.actors.iter_mut().find(|a| a.role == Role::Actor(b.id)) {
                    Some(s) => s,
                    None => {
                        if b.id >= sitecrew_bridge::handshake::ACTOR_IDS_PER_HOST {
                            self.remote.insert(b.id, (*b, Instant::now()));
                        }
                        continue;
                    }
                },
            };
            if b.role == status::ROLE_LEARNER && b.pid == slot.pid().unwrap_or(0) {
                self.max_version = self.max_version.max(b.policy_version);
            }
            // A heartbeat of a process we no longer run (an older incarnation) is ignored.
            if Some(b.pid) != slot.pid() {
                continue;
            }
            let recovered = b.role == status::ROLE_LEARNER || b.state == status::STATE_RUNNING;
            if recovered {
                // It works: a later failure is no crash loop, so it restarts without backoff.
                slot.in_a_row = 0;
                if let Some(t) = slot.down_since.take() {
                    self.recoveries.push(t.elapsed().as_secs_f64());
                }
            }
            // The learner's incarnation is the orchestrator's count.
            slot.beat = Some(Heartbeat { incarnation: slot.incarnation, ..*b });
            slot.beat_at = Some(Instant::now());
        }
        Ok(())
    }

    /// Answers `sitecrew scale` / `swap`.
    fn serve_requests(&mut self) -> Result<()> {
        let Some(server) = self.requests.take() else { return Ok(()) };
        let served = server.serve(|kind, req| self.handle_request(kind, req));
        self.requests = Some(server);
        served?;
        Ok(())
    }

    fn handle_request(&mut self, kind: RequestKind, req: &Request) -> Reply {
        match kind {
            RequestKind::Scale => match self.scale_to(req.value as usize) {
                Ok(n) => {
                    eprintln!("sitecrew train: scaled to {n} actors");
                    Reply::done(n as u64, &format!("scaling to {n} actors"))
                }
                Err(e) => Reply::refused(&format!("{e:#}")),
            },
            RequestKind::Swap => {
                let path = req.text();
                match self.learner_requests.call(req, Duration::from_secs(10)) {
                    Ok(r) => {
                        if r.is_ok() {
                            eprintln!("sitecrew train: swapped in {path} as policy version {}", r.value);
                        }
                        r
                    }
                    Err(e) => Reply::refused(&format!("the learner did not answer: {e}")),
                }
            }
        }
    }

    fn status_json(&self, state: &str, last: Option<&UpdateLine>) -> Value {
        json!({
            "run": self.run_id,
            "run_dir": self.run_dir.display().to_string(),
            "state": state,
            "supervisor_pid": std::process::id(),
            "started_unix_ms": self.started_unix_ms,
            "updated_unix_ms": status::unix_ns() / 1_000_000,
            "elapsed_s": self.start.elapsed().as_secs_f64(),
            "scenario": self.cfg.scenario,
            "target_actors": self.target_actors,
            "learner": self.learner.json(),
            "actors": self.actors.iter().map(Slot::json).collect::<Vec<_>>(),
            "bridge": self.bridge.as_ref().map(|(b, _)| b.json()),
            "remote_actors": self.remote.iter().map(|(id, (b, at))| remote_json(*id, b, *at)).collect::<Vec<_>>(),
            "restarts": self.restarts,
            "recovery_s_max": self.recoveries.iter().copied().fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x)))),
            "last_metrics": last.map(|m| json!({
                "update": m.update, "samples": m.samples, "samples_per_s": m.samples_per_s,
                "lag_mean": m.lag_mean, "lag_max": m.lag_max, "episodes": m.episodes, "chunks": m.chunks,
            })),
        })
    }

    fn write_status(&self, state: &str, last: Option<&UpdateLine>) {
        let text = serde_json::to_string_pretty(&self.status_json(state, last)).unwrap_or_default();
        if let Err(e) = write_atomic(&self.run_dir.join("status.json"), text.as_bytes()) {
            tracing::warn!(error = %e, "could not write status.json");
        }
    }

    /// Supervises until a budget is reached or `stop` is set; then stops everything.
    fn run(&mut self, stop: &AtomicBool) -> Result<Value> {
        let metrics_path = self.run_dir.join("metrics.jsonl");
        // A resumed run's metrics continue the old file: follow only what this session adds.
        let skip = std::fs::metadata(&metrics_path).map(|m| m.len()).unwrap_or(0);
        let mut reader: Option<BufReader<std::fs::File>> = None;
        let mut last: Option<UpdateLine> = None;
        let mut beats = Vec::new();
        let mut last_status = Instant::now() - Duration::from_secs(1);
        let mut last_line = Instant::now();
        let budget = self.cfg.budget.clone();
        let bar = progress_bar(&budget);
        let outcome: Result<&'static str> = loop {
            if stop.load(Ordering::SeqCst) {
                break Ok("interrupted");
            }
            if let Err(e) = self.reap().and_then(|_| self.restart_due()) {
                break Err(e);
            }
            self.heartbeats(&mut beats)?;
            self.serve_requests()?;
            if reader.is_none()
                && let Ok(mut f) = std::fs::File::open(&metrics_path)
            {
                use std::io::Seek;
                let _ = f.seek(std::io::SeekFrom::Start(skip));
                reader = Some(BufReader::new(f));
            }
            if let Some(r) = reader.as_mut() {
                let mut line = String::new();
                while r.read_line(&mut line).unwrap_or(0) > 0 {
                    if !line.ends_with('\n') {
                        // A line the learner is still writing: read it whole next time.
                        let _ = r.seek_relative(-(line.len() as i64));
                        break;
                    }
                    if let Ok(MetricsLine::Update(m)) = serde_json::from_str::<MetricsLine>(&line) {
                        last = Some(*m);
                    }
                    line.clear();
                }
            }
            if last_status.elapsed() >= Duration::from_millis(250) {
                last_status = Instant::now();
                self.write_status("running", last.as_ref());
            }
            if let Some(m) = &last {
                let (updates, samples) = (m.update, m.samples);
                let (success, window) = (m.episodes.success_rate, m.episodes.window);
                let msg = format!(
                    "update {updates}  v{}  {:.0} samples/s  success {:.1}%  return {:.2}  actors {}",
                    m.policy_version,
                    m.samples_per_s,
                    100.0 * success,
                    m.episodes.mean_return,
                    self.live_actors(),
                );
                if bar.is_hidden() {
                    if last_line.elapsed() > Duration::from_secs(10) {
                        last_line = Instant::now();
                        eprintln!("{msg}");
                    }
                } else {
                    bar.set_message(msg);
                    bar.set_position(match (&budget.updates, &budget.samples) {
                        (Some(_), _) => updates,
                        (None, Some(_)) => samples,
                        _ => self.start.elapsed().as_secs(),
                    });
                }
                if budget.updates.is_some_and(|u| updates >= u) {
                    break Ok("update budget reached");
                }
                if budget.samples.is_some_and(|s| samples >= s) {
                    break Ok("sample budget reached");
                }
                if budget.target_success.is_some_and(|t| window >= 100 && success >= t) {
                    break Ok("target success reached");
                }
                let logic = m.episodes.logic_max_rate;
                if budget.target_logic.is_some_and(|t| window >= 100 && logic >= t) {
                    break Ok("target logic reached");
                }
            }
            if budget.minutes.is_some_and(|m| self.start.elapsed().as_secs_f64() >= m * 60.0) {
                break Ok("time budget reached");
            }
            if !bar.is_hidden() && budget.updates.is_none() && budget.samples.is_none() {
                bar.set_position(self.start.elapsed().as_secs());
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        bar.finish_and_clear();
        self.write_status("stopping", last.as_ref());
        // Stop the actors first (each finishes and sends its chunk), then the learner, which takes
        // in what they sent last before it exits.
        self.stop_all(ALL_ACTORS);
        self.stop_all(LEARNER);
        self.stop_bridge();
        self.write_status("stopped", last.as_ref());
        let why = outcome?;
        let summary = json!({
            "why": why,
            "run": self.run_id,
            "run_dir": self.run_dir.display().to_string(),
            "updates": last.as_ref().map_or(0, |m| m.update),
            "samples": last.as_ref().map_or(0, |m| m.samples),
            "elapsed_s": self.start.elapsed().as_secs_f64(),
            "episodes": last.as_ref().map(|m| &m.episodes),
            "chunks": last.as_ref().map(|m| m.chunks),
            "restarts": self.restarts,
            "recovery_s_max": self.recoveries.iter().copied().fold(0.0, f64::max),
        });
        Ok(summary)
    }

    /// Ends the bridge to other hosts (SIGTERM: it closes its Zenoh session, and the joined
    /// hosts see the run end); kills it after 5 s.
    fn stop_bridge(&mut self) {
        let Some((slot, _)) = self.bridge.as_mut() else { return };
        slot.restart_at = None;
        slot.stopped = true;
        if let Some(child) = slot.child.as_mut() {
            spawn::terminate(child, Duration::from_secs(5), "bridge");
        }
        slot.child = None;
    }

    /// Sends `Stop` to `target` and waits up to 20 s for its processes to exit; kills what is
    /// left.
    fn stop_all(&mut self, target: u32) {
        let _ = self.control.send(Ctl::Stop, target);
        let deadline = Instant::now() + Duration::from_secs(20);
        let slots: Vec<&mut Slot> =
            if target == LEARNER { vec![&mut self.learner] } else { self.actors.iter_mut().collect() };
        for slot in slots {
            slot.restart_at = None;
            slot.stopped = true;
            let name = slot.name();
            let Some(child) = slot.child.as_mut() else { continue };
            loop {
                match child.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < deadline => {
                        let _ = self.control.update_connections();
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    _ => {
                        eprintln!("warning: the {name} did not stop in time; killing it");
                        let _ = child.kill();
                        let _ = child.wait();
                        break;
                    }
                }
            }
            slot.child = None;
        }
    }
}

/// A joined host's actor in `status.json`: what its last heartbeat said; when none came for 5 s,
/// "stopped" if the last said it was stopping (scaled away, or the host ended), else "silent".
fn remote_json(id: u32, b: &Heartbeat, at: Instant) -> Value {
    let age = at.elapsed();
    let quiet = age > Duration::from_secs(5);
    let state = match b.state {
        status::STATE_STOPPING if quiet => "stopped",
        _ if quiet => "silent",
        status::STATE_RUNNING => "running",
        status::STATE_PAUSED => "paused",
        status::STATE_STOPPING => "stopping",
        _ => "starting",
    };
    json!({
        "id": id,
        "host": id / sitecrew_bridge::handshake::ACTOR_IDS_PER_HOST,
        "pid": b.pid,
        "incarnation": b.incarnation,
        "state": state,
        "policy_version": b.policy_version,
        "samples": b.samples,
        "samples_per_s": b.samples_per_s,
        "chunks": b.chunks,
        "episodes": b.count,
        "heartbeat_age_ms": age.as_millis() as u64,
    })
}

fn progress_bar(budget: &crate::config::Budget) -> ProgressBar {
    let (len, unit) = match (budget.updates, budget.samples, budget.minutes) {
        (Some(u), _, _) => (u, "updates"),
        (None, Some(s), _) => (s, "samples"),
        (None, None, Some(m)) => ((m * 60.0) as u64, "s"),
        _ => (0, ""),
    };
    let bar = ProgressBar::new(len);
    let template = format!("{{spinner}} [{{elapsed_precise}}] {{bar:30}} {{pos}}/{{len}} {unit}  {{msg}}");
    if let Ok(style) = ProgressStyle::with_template(&template) {
        bar.set_style(style);
    }
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}
