//! The actor process: steps a `VecEnv`, acts with the latest weights, and writes every step
//! straight into a loaned iceoryx2 rollout chunk.
//!
//! One chunk is `T` steps of every robot of every environment. For each step `t`:
//! 1. if newer weights have arrived, switch to them (hot swap) — steps are tagged with the version
//!    that acted;
//! 2. one batched forward pass of the policy over every robot reads `obs[t]` in place from the
//!    chunk; the kernel samples the task choice and drive action and writes them and their
//!    log-probability into the chunk;
//! 3. the environments step and write the next observation into `obs[t + 1]` of the same chunk
//!    (no intermediate copy; only the observation after the last step goes to a local buffer, it
//!    becomes `obs[0]` of the next chunk), the critic input into `state[t + 1]`, the rewards
//!    into `reward[t]` and whether each drive command moved its robot into `steered[t]`; where
//!    it did not, the drive's term leaves `logp[t]`;
//! 4. finished episodes are published as [`EpisodeStat`]s (with every robot's return per term).
//!
//! After `T` steps the critic input after the last step goes into `next_state` (the GAE
//! bootstrap's), and the chunk is sent. The actor never runs the critic: the learner computes
//! every value with its current one. The critic input of a robot is its environment's global
//! state followed by the robot's one-hot index (agent-specific global state, as MAPPO does).
//!
//! The stepping of one chunk is [`Stepper::fill`]; it writes into any payload of the chunk
//! layout, so `sitecrew bench collect` runs the very same code into local buffers to compare.
//! Hot swaps are timed for `sitecrew bench swap` with the hidden `--swap-log FILE`.

use std::time::{Duration, Instant};

use clap::Args;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use sitecrew_env::{Actions, EndReason, EpisodeMetrics, N_TERMS, Scenario, StepOut, VecEnv};
use sitecrew_ipc_schema::rollout::RolloutArraysMut;
use sitecrew_ipc_schema::stats::{END_COLLISION, END_DONE, END_TIMEOUT};
use sitecrew_ipc_schema::unix_ns;
use sitecrew_ipc_schema::{
    ChunkHeader, Command, ControlSubscriber, EpisodePublisher, EpisodeStat, IpcContext, IpcError, MAX_ROBOTS,
    MAX_TERMS, ModelDims, RolloutDims, RolloutPublisher, StatusPublisher, Tensor, WeightsSample, WeightsSubscriber,
    status,
};

use crate::kernel::{self, KernelError, Scratch};

/// Command-line arguments of an actor process.
#[derive(Args, Debug, Clone)]
pub struct ActorArgs {
    /// Run id: the iceoryx2 prefix and service names of the run.
    #[arg(long)]
    pub run: String,
    /// This actor's id within the run.
    #[arg(long)]
    pub actor_id: u32,
    /// How many times this actor id has been started (restarts count up).
    #[arg(long, default_value_t = 0)]
    pub incarnation: u32,
    /// Embedded scenario name or path to a scenario TOML file.
    #[arg(long, default_value = "default")]
    pub scenario: String,
    /// Environments stepped together.
    #[arg(long, default_value_t = 32)]
    pub envs: usize,
    /// Steps per rollout chunk (T).
    #[arg(long, default_value_t = 32)]
    pub steps: usize,
    /// Hidden units of the policy and critic (must match the learner's).
    #[arg(long, default_value_t = 64)]
    pub hidden: u32,
    /// Seed of the environments and of action sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// How long to wait for the learner (its rollout subscription and first weights), seconds.
    #[arg(long, default_value_t = 60.0)]
    pub connect_timeout_s: f64,
    /// Chunks sent but not yet taken by the learner at which the actor waits before filling the
    /// next (flow control; with 1 the learner reads steps at most one update old).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=sitecrew_ipc_schema::MAX_CHUNKS_IN_FLIGHT))]
    pub chunks_in_flight: u64,
    /// Test only: write a NaN reward into every K-th chunk before sending it (the learner must
    /// reject and count it, and training go on).
    #[arg(long, hide = true)]
    pub inject_nan_every: Option<u64>,
    /// Test only: announce this IPC schema version instead of ours (the peers must refuse).
    #[arg(long, hide = true)]
    pub schema_version: Option<u32>,
    /// Write, when stopped, when each weights version first acted to this file (`bench swap`).
    #[arg(long, hide = true)]
    pub swap_log: Option<std::path::PathBuf>,
    /// Keep a copy of each chunk in flight and send it again when the learner's end of the bus
    /// connects anew before taking it (`sitecrew join` asks for it: there the end is a bridge,
    /// and one killed may have held the chunk; the learner drops a copy it already had).
    #[arg(long, hide = true)]
    pub keep_in_flight: bool,
}

/// What went wrong in an actor.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The scenario or a buffer was refused.
    #[error(transparent)]
    Env(#[from] sitecrew_env::EnvError),
    /// The scenario did not load.
    #[error(transparent)]
    Scenario(#[from] sitecrew_env::ScenarioError),
    /// The shared-memory bus failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// The inference kernel refused a buffer.
    #[error(transparent)]
    Kernel(#[from] KernelError),
    /// The learner did not show up in time.
    #[error("no {what} from the learner within {seconds} s")]
    Timeout {
        /// What was awaited.
        what: &'static str,
        /// How long.
        seconds: f64,
    },
    /// Arguments that cannot work.
    #[error("{0}")]
    Args(String),
}

/// What an actor did before it stopped.
#[derive(Debug, Clone, Default)]
pub struct ActorReport {
    /// Chunks sent.
    pub chunks: u64,
    /// Environment steps taken (of the whole `VecEnv`).
    pub steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Weight versions switched to after the first.
    pub swaps: u64,
    /// Chunks that reached no learner (it died while the send waited for room): discarded,
    /// their sequence number reused.
    pub undelivered: u64,
    /// Times the actor gave up waiting for the learner to take its chunks in flight (a learner
    /// that died, or one slower than [`IN_FLIGHT_PATIENCE`]) and filled the next one anyway.
    pub flow_timeouts: u64,
    /// Chunks sent again (`--keep-in-flight`).
    pub resent: u64,
}

/// The chunks in flight an actor keeps with `--keep-in-flight`: the last `cap` sent, each as it
/// went out, oldest first.
struct InFlightCopies {
    cap: usize,
    chunks: std::collections::VecDeque<(ChunkHeader, Vec<f32>)>,
}

impl InFlightCopies {
    /// A buffer to copy the next chunk into (the oldest copy's, once `cap` are kept).
    fn buffer(&mut self) -> Vec<f32> {
        if self.chunks.len() >= self.cap {
            self.chunks.pop_front().map(|c| c.1).unwrap_or_default()
        } else {
            Vec::new()
        }
    }

    /// Keeps the copy of a chunk just sent.
    fn keep(&mut self, header: ChunkHeader, payload: Vec<f32>) {
        self.chunks.push_back((header, payload));
    }

    /// Sends again, oldest first, the copies of chunks the publisher wrote off (`written_off`).
    fn resend(
        &self,
        written_off: Option<std::ops::Range<u64>>,
        mut send: impl FnMut(&ChunkHeader, &[f32]) -> Result<usize, IpcError>,
        report: &mut ActorReport,
    ) -> Result<(), IpcError> {
        let Some(range) = written_off else { return Ok(()) };
        for (header, payload) in self.chunks.iter().filter(|c| range.contains(&c.0.seq)) {
            if send(header, payload)? > 0 {
                report.resent += 1;
                tracing::info!(seq = header.seq, "sent a chunk again that the learner's end may have lost");
            }
        }
        Ok(())
    }
}

/// How long an actor waits for the learner to take its chunks in flight before it fills the next
/// one anyway.
pub const IN_FLIGHT_PATIENCE: Duration = Duration::from_secs(2);

impl ActorReport {
    /// One JSON line for the actor's log: what it sent, for the run's accounting.
    pub fn json(&self, args: &ActorArgs) -> String {
        format!(
            "{{\"actor\":{},\"incarnation\":{},\"chunks_sent\":{},\"undelivered\":{},\"flow_timeouts\":{},\"resent\":{},\"steps\":{},\"episodes\":{},\"swaps\":{}}}",
            args.actor_id,
            args.incarnation,
            self.chunks,
            self.undelivered,
            self.flow_timeouts,
            self.resent,
            self.steps,
            self.episodes,
            self.swaps
        )
    }
}

/// The dims of the model and of the rollout chunks for a scenario.
pub fn dims_for(
    scenario: &Scenario,
    envs: usize,
    steps: usize,
    hidden: u32,
) -> Result<(ModelDims, RolloutDims), ActorError> {
    let site = sitecrew_env::Site::new(scenario.clone())?;
    let d = sitecrew_env::Dims::new(scenario, site.topology.len(), envs);
    let to_u32 =
        |v: usize, what: &str| u32::try_from(v).map_err(|_| ActorError::Args(format!("{what} {v} is too large")));
    let rollout = RolloutDims {
        steps: to_u32(steps, "steps")?,
        envs: to_u32(envs, "envs")?,
        robots: to_u32(d.n_robots, "robots")?,
        obs: to_u32(d.obs, "obs")?,
        state: to_u32(d.state, "state")?,
        choices: to_u32(d.choices, "choices")?,
        drive: to_u32(d.drive, "drive")?,
        terms: N_TERMS as u32,
    };
    // The critic reads each robot's row: the environment's state and the robot's one-hot.
    let model = ModelDims {
        obs: rollout.obs,
        state: to_u32(rollout.critic_width(), "state")?,
        hidden,
        choices: rollout.choices,
        drive: rollout.drive,
    };
    Ok((model, rollout))
}

// Every robot's every return fits an episode stat: a scenario has at most the env's MAX_ROBOTS
// robots and N_TERMS terms, so none is cut off.
const _: () = assert!(sitecrew_env::MAX_ROBOTS <= MAX_ROBOTS && N_TERMS <= MAX_TERMS);
// The simulator clips drive commands where the likelihood of `logp` puts its bounds.
const _: () = assert!(sitecrew_env::DRIVE_LIMIT == sitecrew_ipc_schema::drive::LIMIT);

/// Fills an [`EpisodeStat`] from an episode's metrics.
pub fn episode_stat(
    m: &EpisodeMetrics,
    actor_id: u32,
    incarnation: u32,
    env: usize,
    version: u64,
    episode: u64,
) -> EpisodeStat {
    let mut s = EpisodeStat {
        actor_id,
        incarnation,
        env: env as u32,
        success: m.success() as u32,
        end_reason: match m.end {
            EndReason::Done => END_DONE,
            EndReason::Collision => END_COLLISION,
            _ => END_TIMEOUT,
        },
        n_robots: m.robot_terms.len() as u32,
        n_terms: N_TERMS as u32,
        steps: m.steps,
        tasks_done: m.tasks_done,
        tasks_total: m.tasks_total,
        wrong_order: m.wrong_order,
        no_task: m.no_task,
        collisions: m.collisions,
        protective_stops: m.protective_stops + m.lane_gate_stops,
        policy_version: version,
        episode,
        makespan_s: m.makespan_s,
        duration_s: m.duration_s,
        distance_m: m.distance_m,
        distance_ratio: m.distance_ratio(),
        idle_fraction: m.idle_fraction,
        team_return: m.team_return(),
        ..EpisodeStat::default()
    };
    for (i, terms) in m.robot_terms.iter().enumerate() {
        for (k, v) in terms.iter().enumerate() {
            s.set_robot_return(i, k, *v);
        }
    }
    s
}

/// Runs an actor until the orchestrator says stop (or the learner goes away and never returns).
pub fn run(args: &ActorArgs) -> Result<ActorReport, ActorError> {
    let started = Instant::now();
    let scenario = Scenario::load(&args.scenario)?;
    let mut stepper =
        Stepper::new(scenario, args.envs, args.steps, args.hidden, args.seed, args.actor_id, args.incarnation)?;
    let (model, rdims) = (stepper.model(), stepper.rollout_dims());
    let timeout = Duration::from_secs_f64(args.connect_timeout_s.max(0.1));
    let envs_ready = started.elapsed();

    let mut ctx = IpcContext::new(&args.run)?;
    if let Some(v) = args.schema_version {
        ctx = ctx.with_schema_version(v);
    }
    let mut rollouts = RolloutPublisher::new(&ctx, rdims, args.actor_id, args.incarnation)?;
    let weights_sub = WeightsSubscriber::new(&ctx, model)?;
    let episodes = EpisodePublisher::new(&ctx)?;
    let control = ControlSubscriber::new(&ctx)?;
    let mut beat = Beat::new(&ctx, args, (rdims.envs * rdims.robots) as u64)?;
    beat.send(status::STATE_STARTING, 0, &ActorReport::default())?;
    let ports_ready = started.elapsed();
    rollouts.wait_for_subscribers(1, timeout)?;
    let connected = started.elapsed();
    let Some(weights) = first_weights(&weights_sub, &control, args.actor_id, timeout)? else {
        return Ok(ActorReport::default());
    };
    tracing::info!(
        actor = args.actor_id,
        incarnation = args.incarnation,
        version = weights.version(),
        envs_ready_ms = envs_ready.as_millis() as u64,
        ports_ready_ms = ports_ready.as_millis() as u64,
        connected_ms = connected.as_millis() as u64,
        acting_ms = started.elapsed().as_millis() as u64,
        "acting"
    );
    let mut acting = IpcActing {
        sub: &weights_sub,
        current: weights,
        episodes: &episodes,
        swaps: 0,
        log: args.swap_log.as_ref().map(|_| Vec::with_capacity(1 << 14)),
    };
    let mut report = ActorReport::default();
    let mut kept =
        args.keep_in_flight.then(|| InFlightCopies { cap: args.chunks_in_flight as usize, chunks: Default::default() });
    let mut paused = false;
    let mut acting_s = 0.0;
    loop {
        match control.latest_for(args.actor_id)? {
            Some(Command::Stop) => break,
            Some(Command::Pause) => paused = true,
            Some(Command::Resume) => paused = false,
            None => {}
        }
        (report.steps, report.episodes) = (stepper.steps, stepper.episodes);
        beat.tick(
            if paused { status::STATE_PAUSED } else { status::STATE_RUNNING },
            acting.current.version(),
            &report,
        )?;
        if paused {
            control.wait_timeout(Duration::from_millis(50))?;
            continue;
        }
        // Flow control: the next chunk is filled once the learner has taken enough of the last
        // ones, so it acts with weights at most one update older than the learner's when read.
        // A learner that died takes nothing; after a while the actor fills its next chunk and
        // holds it for the one that comes next (below).
        let wait_start = Instant::now();
        let mut stop = false;
        while !rollouts.wait_in_flight(args.chunks_in_flight - 1, Duration::from_millis(50))? {
            if stop_while_waiting(&control, &mut beat, args, acting.current.version(), &report)? {
                stop = true;
                break;
            }
            if wait_start.elapsed() > IN_FLIGHT_PATIENCE {
                report.flow_timeouts += 1;
                break;
            }
        }
        if stop {
            break;
        }
        let chunk_start = Instant::now();
        let mut chunk = rollouts.loan_for_overwrite()?;
        stepper.fill(&mut chunk.arrays_mut(), &mut acting)?;
        if args.inject_nan_every.is_some_and(|k| k > 0 && (report.chunks + 1).is_multiple_of(k)) {
            chunk.arrays_mut().reward[0] = f32::NAN;
            tracing::warn!(actor = args.actor_id, chunk = report.chunks, "injected a NaN reward (test flag)");
        }
        // Never to nobody: with no learner connected (it died, and the supervisor is starting
        // the next one), hold the chunk and wait, as under backpressure.
        while chunk.connected_subscribers()? == 0 {
            if stop_while_waiting(&control, &mut beat, args, acting.current.version(), &report)? {
                stop = true;
                break;
            }
            match chunk.wait_for_subscribers(1, Duration::from_millis(100)) {
                Ok(()) | Err(IpcError::Timeout { .. }) => {}
                Err(e) => return Err(e.into()),
            }
        }
        if stop {
            break;
        }
        // Copies of chunks a new end of the bus wrote off (whenever it connected) go before
        // this one.
        let mut copy = None;
        if let Some(kept) = kept.as_mut() {
            let written_off = chunk.take_written_off()?;
            kept.resend(written_off, |h, p| chunk.resend(h, p), &mut report)?;
            copy = Some(kept.buffer());
        }
        let (receivers, header) = chunk.send_keeping(copy.as_mut())?;
        if let (Some(kept), Some(copy)) = (kept.as_mut(), copy)
            && receivers > 0
        {
            kept.keep(header, copy);
        }
        if receivers == 0 {
            report.undelivered += 1;
            tracing::warn!(actor = args.actor_id, "a chunk reached no learner (it went away during the send)");
        } else {
            report.chunks += 1;
        }
        acting_s += chunk_start.elapsed().as_secs_f64();
    }
    report.steps = stepper.steps;
    report.episodes = stepper.episodes;
    report.swaps = acting.swaps;
    if let (Some(path), Some(log)) = (&args.swap_log, &acting.log) {
        write_swap_log(path, args, &report, acting_s, log)?;
    }
    beat.send(status::STATE_STOPPING, acting.current.version(), &report)?;
    tracing::info!(actor = args.actor_id, chunks = report.chunks, "stopped");
    Ok(report)
}

/// The actor's heartbeats: sent every [`status::HEARTBEAT_PERIOD`] and at once when the policy
/// version changes, with the rate of robot-steps since the previous one.
/// One round of a wait in the actor loop: whether a Stop came; otherwise the heartbeat goes on.
fn stop_while_waiting(
    control: &ControlSubscriber,
    beat: &mut Beat,
    args: &ActorArgs,
    version: u64,
    report: &ActorReport,
) -> Result<bool, ActorError> {
    if control.latest_for(args.actor_id)? == Some(Command::Stop) {
        return Ok(true);
    }
    beat.tick(status::STATE_RUNNING, version, report)?;
    Ok(false)
}

struct Beat {
    publisher: StatusPublisher,
    template: status::Heartbeat,
    robots_per_step: u64,
    since: (Instant, u64),
}

impl Beat {
    fn new(ctx: &IpcContext, args: &ActorArgs, robots_per_step: u64) -> Result<Self, ActorError> {
        let template = status::Heartbeat {
            role: status::ROLE_ACTOR,
            id: args.actor_id,
            incarnation: args.incarnation,
            pid: std::process::id(),
            ..Default::default()
        };
        Ok(Self { publisher: StatusPublisher::new(ctx)?, template, robots_per_step, since: (Instant::now(), 0) })
    }

    /// Sends a heartbeat if one is due or the version changed.
    fn tick(&mut self, state: u32, version: u64, report: &ActorReport) -> Result<(), ActorError> {
        if version != self.template.policy_version || state != self.template.state || self.publisher.due() {
            self.send(state, version, report)?;
        }
        Ok(())
    }

    fn send(&mut self, state: u32, version: u64, report: &ActorReport) -> Result<(), ActorError> {
        if version != self.template.policy_version || self.template.version_since_unix_ns == 0 {
            self.template.version_since_unix_ns = status::unix_ns();
        }
        let samples = report.steps * self.robots_per_step;
        let dt = self.since.0.elapsed().as_secs_f64();
        let rate = if dt > 0.0 { (samples - self.since.1) as f64 / dt } else { 0.0 };
        self.since = (Instant::now(), samples);
        self.template = status::Heartbeat {
            state,
            policy_version: version,
            chunks: report.chunks,
            samples,
            count: report.episodes,
            samples_per_s: rate as f32,
            ..self.template
        };
        self.publisher.send(&self.template)?;
        Ok(())
    }
}

/// Waits for the first weights; `None` when told to stop first.
fn first_weights(
    weights: &WeightsSubscriber,
    control: &ControlSubscriber,
    actor_id: u32,
    timeout: Duration,
) -> Result<Option<WeightsSample>, ActorError> {
    let start = Instant::now();
    loop {
        if let Some(w) = weights.latest()? {
            return Ok(Some(w));
        }
        if control.latest_for(actor_id)? == Some(Command::Stop) {
            return Ok(None);
        }
        if start.elapsed() > timeout {
            return Err(ActorError::Timeout { what: "weights", seconds: timeout.as_secs_f64() });
        }
        weights.wait_timeout(Duration::from_millis(20))?;
    }
}

/// What [`Stepper::fill`] asks of the process around it: the weights to act with, and where
/// finished episodes go. The actor process reads both from iceoryx2; a benchmark without IPC
/// keeps fixed weights in a local buffer.
pub trait Acting {
    /// Called before every step: switch to newer weights if some have arrived (hot swap).
    fn refresh(&mut self) -> Result<(), ActorError>;
    /// The version of the weights acting now.
    fn version(&self) -> u64;
    /// The weights acting now (a whole weights message, [`ModelDims::tensors`] order).
    fn weights(&self) -> &[f32];
    /// An episode finished during the last step.
    fn episode(&mut self, stat: &EpisodeStat) -> Result<(), ActorError>;
}

/// An actor's environments, sampler and buffers: it fills rollout chunks, one after the other,
/// into any payload of its [`RolloutLayout`](sitecrew_ipc_schema::RolloutLayout) — a loaned
/// shared-memory chunk or a local `Vec<f32>`.
pub struct Stepper {
    model: ModelDims,
    rdims: RolloutDims,
    actor_id: u32,
    incarnation: u32,
    env: VecEnv,
    rng: Pcg64Mcg,
    scratch: Scratch,
    obs_last: Vec<f32>,
    /// The environments' centralized states after the last step.
    env_state: Vec<f32>,
    /// Reward terms of the last step (the episode stats carry their sums).
    terms: Vec<f32>,
    mask: Vec<u8>,
    terminated: Vec<u8>,
    truncated: Vec<u8>,
    /// Whether each robot's drive command moved it in the last step.
    steered: Vec<u8>,
    choice: Vec<u32>,
    /// `Σ log p(drive)` of the last sampled drive commands.
    drive_logp: Vec<f32>,
    logits: Vec<f32>,
    mean: Vec<f32>,
    /// Environment steps taken.
    pub steps: u64,
    /// Episodes finished.
    pub episodes: u64,
}

impl Stepper {
    /// `envs` environments of `scenario` with chunks of `steps` steps, seeded as actor
    /// `actor_id` (life `incarnation`) of a run with `seed` is; the environments are reset.
    pub fn new(
        scenario: Scenario,
        envs: usize,
        steps: usize,
        hidden: u32,
        seed: u64,
        actor_id: u32,
        incarnation: u32,
    ) -> Result<Self, ActorError> {
        if envs == 0 || steps == 0 {
            return Err(ActorError::Args("--envs and --steps must be at least 1".into()));
        }
        let (model, rdims) = dims_for(&scenario, envs, steps, hidden)?;
        let seed = seed ^ ((actor_id as u64) << 32) ^ ((incarnation as u64) << 48);
        let mut env = VecEnv::new(scenario, envs, seed)?;
        let d = env.dims();
        let n = d.agents();
        let mut obs_last = vec![0.0; n * d.obs];
        let mut env_state = vec![0.0; d.num_envs * d.state];
        let mut mask = vec![0; n * d.choices];
        let mut terminated = vec![0; d.num_envs];
        let mut truncated = vec![0; d.num_envs];
        let mut steered = vec![0; n];
        env.reset(&mut StepOut {
            obs: &mut obs_last,
            state: &mut env_state,
            mask: &mut mask,
            reward: &mut vec![0.0; n],
            terms: &mut vec![0.0; n * N_TERMS],
            terminated: &mut terminated,
            truncated: &mut truncated,
            steered: &mut steered,
        })?;
        Ok(Self {
            model,
            rdims,
            actor_id,
            incarnation,
            env,
            rng: Pcg64Mcg::seed_from_u64(seed ^ 0xA5A5_5A5A),
            scratch: Scratch::new(),
            obs_last,
            env_state,
            terms: vec![0.0; n * N_TERMS],
            mask,
            terminated,
            truncated,
            steered,
            choice: vec![0; n],
            drive_logp: vec![0.0; n],
            logits: vec![0.0; n * d.choices],
            mean: vec![0.0; n * d.drive],
            steps: 0,
            episodes: 0,
        })
    }

    /// The network shapes.
    pub fn model(&self) -> ModelDims {
        self.model
    }

    /// The chunk shapes.
    pub fn rollout_dims(&self) -> RolloutDims {
        self.rdims
    }

    /// Robot-steps in one chunk (T × E × R).
    pub fn robot_steps_per_chunk(&self) -> usize {
        (self.rdims.steps * self.rdims.envs * self.rdims.robots) as usize
    }

    /// Steps the environments `T` times, writing every array of `a` (see the module
    /// documentation); `a` must have this stepper's layout.
    pub fn fill(&mut self, a: &mut RolloutArraysMut<'_>, acting: &mut impl Acting) -> Result<(), ActorError> {
        let d = self.env.dims();
        let (n, e_n, t_n) = (d.agents(), d.num_envs, self.rdims.steps as usize);
        let (o, si, c, dr) = (d.obs, d.state, d.choices, d.drive);
        let log_std_range = self.model.tensor(Tensor::LogStd).range();
        let Self {
            model,
            env,
            rng,
            scratch,
            obs_last,
            env_state,
            terms,
            mask,
            terminated,
            truncated,
            steered,
            drive_logp,
            ..
        } = self;
        a.obs[..n * o].copy_from_slice(obs_last);
        a.state[..e_n * si].copy_from_slice(env_state);
        for (dst, &m) in a.mask[..n * c].iter_mut().zip(mask.iter()) {
            *dst = m as f32;
        }
        for t in 0..t_n {
            acting.refresh()?;
            a.policy_version[t] = acting.version() as f32;
            let w = acting.weights();
            let rows = t * n..(t + 1) * n;
            kernel::forward(
                model,
                w,
                &a.obs[t * n * o..(t + 1) * n * o],
                n,
                scratch,
                &mut self.logits,
                &mut self.mean,
            )?;
            kernel::sample(
                model,
                &self.logits,
                &self.mean,
                &w[log_std_range.clone()],
                mask,
                rng,
                &mut self.choice,
                &mut a.drive[t * n * dr..(t + 1) * n * dr],
                &mut a.logp[rows.clone()],
                drive_logp,
            )?;
            for (dst, &ch) in a.choice[rows.clone()].iter_mut().zip(&self.choice) {
                *dst = ch as f32;
            }
            let next_obs: &mut [f32] =
                if t + 1 < t_n { &mut a.obs[(t + 1) * n * o..(t + 2) * n * o] } else { &mut obs_last[..] };
            env.step(
                Actions { choice: &self.choice, drive: &a.drive[t * n * dr..(t + 1) * n * dr] },
                &mut StepOut {
                    obs: next_obs,
                    state: env_state,
                    mask,
                    reward: &mut a.reward[rows.clone()],
                    terms,
                    terminated,
                    truncated,
                    steered,
                },
            )?;
            // The drive is part of the action where it moved the robot; elsewhere the step's
            // log-probability is the task choice's alone.
            for (((lp, dst), &s), &dlp) in a.logp[rows.clone()]
                .iter_mut()
                .zip(&mut a.steered[rows.clone()])
                .zip(steered.iter())
                .zip(drive_logp.iter())
            {
                *dst = s as f32;
                if s != 0 {
                    *lp += dlp;
                }
            }
            for (dst, &f) in a.done[t * e_n..(t + 1) * e_n].iter_mut().zip(terminated.iter()) {
                *dst = f as f32;
            }
            for (dst, &f) in a.truncated[t * e_n..(t + 1) * e_n].iter_mut().zip(truncated.iter()) {
                *dst = f as f32;
            }
            if t + 1 < t_n {
                a.state[(t + 1) * e_n * si..(t + 2) * e_n * si].copy_from_slice(env_state);
                for (dst, &m) in a.mask[(t + 1) * n * c..(t + 2) * n * c].iter_mut().zip(mask.iter()) {
                    *dst = m as f32;
                }
            }
            for &e in env.finished() {
                let stat = episode_stat(
                    env.last_episode(e),
                    self.actor_id,
                    self.incarnation,
                    e,
                    acting.version(),
                    self.episodes,
                );
                acting.episode(&stat)?;
                self.episodes += 1;
            }
            self.steps += 1;
        }
        a.next_state.copy_from_slice(env_state);
        Ok(())
    }
}

/// The actor process's [`Acting`]: weights from the learner over iceoryx2 (hot swaps between
/// steps), episodes to the episode service.
struct IpcActing<'a> {
    sub: &'a WeightsSubscriber,
    current: WeightsSample,
    episodes: &'a EpisodePublisher,
    swaps: u64,
    /// `(version, unix ns the learner published it, unix ns it first acted)` per swap, when
    /// `--swap-log` asks for it.
    log: Option<Vec<(u64, u64, u64)>>,
}

impl Acting for IpcActing<'_> {
    fn refresh(&mut self) -> Result<(), ActorError> {
        if self.sub.has_new()?
            && let Some(w) = self.sub.latest()?
        {
            if w.version() != self.current.version() {
                self.swaps += 1;
                if let Some(log) = &mut self.log {
                    log.push((w.version(), w.header().published_unix_ns, unix_ns()));
                }
            }
            self.current = w;
        }
        Ok(())
    }

    fn version(&self) -> u64 {
        self.current.version()
    }

    fn weights(&self) -> &[f32] {
        self.current.weights()
    }

    fn episode(&mut self, stat: &EpisodeStat) -> Result<(), ActorError> {
        self.episodes.send(stat)?;
        Ok(())
    }
}

/// Writes the `--swap-log` file: one JSON object with the steps taken, the time spent acting
/// (loaning, stepping and sending chunks; pauses excluded) and, for each weights version after
/// the first, `[version, published unix ns (from its header), unix ns of its first step]`.
fn write_swap_log(
    path: &std::path::Path,
    args: &ActorArgs,
    report: &ActorReport,
    acting_s: f64,
    log: &[(u64, u64, u64)],
) -> Result<(), ActorError> {
    let mut text = format!(
        "{{\"actor\":{},\"steps\":{},\"chunks\":{},\"acting_s\":{acting_s},\"first_acted\":[",
        args.actor_id, report.steps, report.chunks
    );
    for (i, (v, published, acted)) in log.iter().enumerate() {
        text.push_str(&format!("{}[{v},{published},{acted}]", if i > 0 { "," } else { "" }));
    }
    text.push_str("]}\n");
    std::fs::write(path, text).map_err(|e| ActorError::Args(format!("cannot write --swap-log {}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use sitecrew_ipc_schema::{Field, RolloutLayout};

    /// Fixed weights, no IPC; counts what the stepper asks for.
    struct Fixed {
        weights: Vec<f32>,
        refreshes: u64,
        episodes: u64,
    }

    impl Acting for Fixed {
        fn refresh(&mut self) -> Result<(), ActorError> {
            self.refreshes += 1;
            Ok(())
        }
        fn version(&self) -> u64 {
            7
        }
        fn weights(&self) -> &[f32] {
            &self.weights
        }
        fn episode(&mut self, _: &EpisodeStat) -> Result<(), ActorError> {
            self.episodes += 1;
            Ok(())
        }
    }

    /// `loan_for_overwrite` hands out chunks with stale contents: `fill` must write every float
    /// of the layout, every time.
    #[test]
    fn fill_writes_every_float_of_the_chunk() {
        let scenario = Scenario::load("default").unwrap();
        let mut st = Stepper::new(scenario, 3, 4, 16, 5, 1, 0).unwrap();
        let layout = RolloutLayout::new(st.rollout_dims()).unwrap();
        let weights = (0..st.model().total_len()).map(|i| 0.05 * (i as f32 * 0.37).sin()).collect();
        let mut acting = Fixed { weights, refreshes: 0, episodes: 0 };
        let mut buf = vec![f32::NAN; layout.len()];
        for round in 1..=3 {
            buf.fill(f32::NAN);
            st.fill(&mut layout.arrays_mut(&mut buf), &mut acting).unwrap();
            let left: Vec<&str> = Field::ALL
                .iter()
                .filter(|f| buf[layout.range(**f)].iter().any(|v| v.is_nan()))
                .map(|f| f.name())
                .collect();
            assert!(left.is_empty(), "round {round}: fields not written: {left:?}");
            assert!(buf[layout.range(Field::PolicyVersion)].iter().all(|&v| v == 7.0));
        }
        // One refresh per step (hot swaps only between steps), steps counted.
        assert_eq!((acting.refreshes, st.steps), (12, 12));
        assert_eq!(st.robot_steps_per_chunk(), 4 * 3 * 3);
    }
}
