//! `sitecrew bench`: throughput measurements.
//!
//! - `bench env`: agent-steps per second of the simulator with random actions. Every thread steps
//!   its own [`VecEnv`] of `--envs` environments (threads over environments); the figure is the
//!   median over `--repeats` timed windows of all threads together.
//! - `bench learner`: PPO sample-passes per second (batch × epochs ÷ update time) of the learner's
//!   update for given network shapes, median over runs; with `--updates N`, N updates on a real
//!   batch stream and the drift of the update time from the first to the last tenth.
//! - `bench train`: the whole training loop (`sitecrew train` with real processes) for a while,
//!   reporting env frames per second consumed by the learner.
//! - `bench collect`: rollout collection through iceoryx2 (2 real actor processes into the
//!   learner's `--sink` mode) ÷ the same envs and policy stepped in this process without IPC
//!   (one thread per actor, plain local buffers of the same layout), in interleaved windows.
//! - `bench swap`: hot-swap latency, from the sink publishing a weights version to every actor
//!   acting on it.
//! - `bench bridge`: rollout collection through the Zenoh bridge (a joined host's actors on a bus
//!   of their own, `sitecrew join` over loopback into a sink behind `sitecrew bridge listen`) ÷
//!   the same actors on the sink's own bus, in alternating windows.
//!
//! A bench of processes (`collect`, `swap`, `bridge`) that gets SIGINT, SIGTERM or SIGHUP ends
//! with an error instead of figures, after stopping its processes and removing its runs' files.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use serde_json::json;
use sitecrew_actor::process::{Acting, ActorError, Stepper};
use sitecrew_env::policy::Policy;
use sitecrew_env::policy::random::RandomPolicy;
use sitecrew_env::{Actions, Buffers, Scenario, VecEnv};
use sitecrew_ipc_schema::control::{ALL_ACTORS, LEARNER};
use sitecrew_ipc_schema::unix_ns;
use sitecrew_ipc_schema::{Command as Ctl, ControlPublisher, EpisodeStat, IpcContext, ModelDims, RolloutDims};
use sitecrew_learner::device::DeviceChoice;
use sitecrew_learner::ppo::LossHead;

use crate::spawn::{self, RunShape, actor_seed};

/// What to measure.
#[derive(Subcommand)]
pub enum BenchWhat {
    /// Agent-steps per second of the simulator with random actions, threads over envs.
    Env(EnvBenchArgs),
    /// PPO sample-passes per second of the learner's update.
    Learner(LearnerBenchArgs),
    /// Env frames per second of the whole training loop (real processes).
    Train(TrainBenchArgs),
    /// Collection through iceoryx2 (actor processes → sink) ÷ the same loop without IPC.
    Collect(CollectBenchArgs),
    /// Hot-swap latency: weights published → every actor acting on them.
    Swap(SwapBenchArgs),
    /// Collection through the Zenoh bridge (a joined host over loopback) ÷ the same on one bus.
    Bridge(CollectBenchArgs),
}

/// Arguments of `sitecrew bench learner`.
#[derive(Args)]
pub struct LearnerBenchArgs {
    /// Actor input length.
    #[arg(long, default_value_t = 48)]
    obs: u32,
    /// Critic input length.
    #[arg(long, default_value_t = 96)]
    state: u32,
    /// Hidden units.
    #[arg(long, default_value_t = 64)]
    hidden: u32,
    /// Task choices.
    #[arg(long, default_value_t = 8)]
    choices: u32,
    /// Drive action dimensions.
    #[arg(long, default_value_t = 2)]
    drive: u32,
    /// Samples per update.
    #[arg(long, default_value_t = 8192)]
    batch: usize,
    /// Epochs per update.
    #[arg(long, default_value_t = 10)]
    epochs: usize,
    /// Minibatches per epoch.
    #[arg(long, default_value_t = 4)]
    minibatches: usize,
    /// Timed updates (after one warm-up).
    #[arg(long, default_value_t = 7)]
    runs: usize,
    /// Long-run mode: this many updates on a real batch stream instead of a synthetic batch —
    /// the scenario's environments stepped in this process with the learner's newest weights, as
    /// one actor would — reporting whether the update time drifts (first and last tenth).
    /// The network shapes then come from the scenario; `--batch` is the samples per update.
    #[arg(long)]
    updates: Option<usize>,
    /// The learner's device: `cpu` or `wgpu` (a build with `--features wgpu`).
    #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
    device: DeviceChoice,
    /// The loss head, `host` or `tensor` [default: the device's, host on the CPU].
    #[arg(long, value_parser = ["host", "tensor"])]
    loss_head: Option<String>,
    /// Scenario of the long-run mode (embedded name or TOML file).
    #[arg(long, default_value = "default")]
    scenario: String,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// Arguments of `sitecrew bench train`.
#[derive(Args)]
pub struct TrainBenchArgs {
    /// Embedded scenario name or path to a scenario TOML file.
    #[arg(long, default_value = "default")]
    scenario: String,
    /// Seconds to train.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Actor processes.
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// The learner's device: `cpu` or `wgpu` (a build with `--features wgpu`).
    #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
    device: DeviceChoice,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// Arguments of `sitecrew bench env`.
#[derive(Args)]
pub struct EnvBenchArgs {
    /// Embedded scenario name or path to a scenario TOML file.
    #[arg(long, default_value = "default")]
    scenario: String,
    /// Environments per thread.
    #[arg(long, default_value_t = 256)]
    envs: usize,
    /// Threads (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// Timed windows; the median is reported.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Seconds per timed window.
    #[arg(long, default_value_t = 1.0)]
    window_s: f64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// Arguments of `sitecrew bench collect` and `sitecrew bench bridge` (windows taken in turns).
#[derive(Args)]
pub struct CollectBenchArgs {
    #[command(flatten)]
    bus: BusArgs,
    /// Seconds of timed windows, both sides together (warm-up and pauses come on top).
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Timed windows per side; the medians are compared.
    #[arg(long, default_value_t = 10)]
    windows: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// What `bench collect`, `swap` and `bridge` run: the actors' sizes and seed.
#[derive(Args)]
pub struct BusArgs {
    /// Embedded scenario name or path to a scenario TOML file.
    #[arg(long, default_value = "default")]
    scenario: String,
    /// Environments per actor.
    #[arg(long, default_value_t = 32)]
    envs_per_actor: usize,
    /// Steps per rollout chunk (T).
    #[arg(long, default_value_t = 32)]
    steps: usize,
    /// Actor processes (and, for `collect`, threads of the loop without IPC).
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Seed (as `sitecrew train --seed`).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Each actor's flow-control window (as the `chunks_in_flight` of `sitecrew train`).
    #[arg(long, default_value_t = 1)]
    chunks_in_flight: u64,
}

impl BusArgs {
    /// The scenario and the model and chunk dims of its actors; refuses sizes of zero.
    fn dims(&self) -> Result<(Scenario, ModelDims, RolloutDims)> {
        if self.envs_per_actor == 0 || self.steps == 0 || self.actors == 0 || self.chunks_in_flight == 0 {
            bail!("--envs-per-actor, --steps, --actors and --chunks-in-flight must be at least 1");
        }
        let scenario = Scenario::load(&self.scenario)?;
        let (model, rdims) = sitecrew_actor::process::dims_for(&scenario, self.envs_per_actor, self.steps, 64)?;
        Ok((scenario, model, rdims))
    }
}

/// Arguments of `sitecrew bench swap`.
#[derive(Args)]
pub struct SwapBenchArgs {
    #[command(flatten)]
    bus: BusArgs,
    /// Seconds to run (the first second is warm-up).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// The sink publishes a new weights version every this many milliseconds.
    #[arg(long, default_value_t = 20.0)]
    publish_every_ms: f64,
    /// The actors on a joined host: the weights reach them through the Zenoh bridge (loopback),
    /// as `train --listen` and `sitecrew join` carry them; both ends read one clock.
    #[arg(long)]
    remote: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

/// Runs `sitecrew bench`.
pub fn run(what: BenchWhat) -> Result<()> {
    match what {
        BenchWhat::Env(args) => bench_env(args),
        BenchWhat::Learner(args) => bench_learner(args),
        // `train` stops on a signal by itself.
        BenchWhat::Train(args) => bench_train(args),
        BenchWhat::Collect(args) => {
            watch_signals();
            bench_collect(args)
        }
        BenchWhat::Swap(args) => {
            watch_signals();
            bench_swap(args)
        }
        BenchWhat::Bridge(args) => {
            watch_signals();
            bench_bridge(args)
        }
    }
}

/// Set by SIGINT, SIGTERM or SIGHUP during a bench of processes: its waits end in an error, and
/// its buses, dropped on the way out, stop their processes and remove their runs' files.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

fn watch_signals() {
    if let Err(e) = ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::SeqCst)) {
        eprintln!("sitecrew bench: no signal handler ({e}); a bench killed leaves its runs' files to the next one");
    }
}

/// An error once a signal came.
fn check_interrupted() -> Result<()> {
    if INTERRUPTED.load(Ordering::SeqCst) {
        bail!("interrupted by a signal: the bench's processes are stopped and its runs' shared memory removed");
    }
    Ok(())
}

fn bench_env(args: EnvBenchArgs) -> Result<()> {
    let scenario = Scenario::load(&args.scenario)?;
    if args.envs == 0 || args.repeats == 0 || args.window_s <= 0.0 {
        bail!("--envs, --repeats and --window-s must be positive");
    }
    let threads =
        args.threads.unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)).max(1);
    let site = std::sync::Arc::new(sitecrew_env::Site::new(scenario.clone())?);
    let agents_per_step = args.envs * scenario.robots.len();
    let window = Duration::from_secs_f64(args.window_s);
    // Each thread reports its step count per window; windows are aligned by a barrier.
    let barrier = std::sync::Barrier::new(threads);
    let per_window: Vec<Vec<(u64, f64)>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let site = site.clone();
                let barrier = &barrier;
                s.spawn(move || {
                    let mut env = VecEnv::from_site(site, args.envs, 1000 + t as u64);
                    let dims = env.dims();
                    let mut buf = Buffers::new(&dims);
                    let mut choice = vec![0u32; dims.agents()];
                    let mut drive = vec![0f32; dims.agents() * dims.drive];
                    let mut policy = RandomPolicy::new(t as u64);
                    env.reset(&mut buf.out()).expect("buffers sized from dims");
                    let mut step = |env: &mut VecEnv, buf: &mut Buffers| {
                        policy.act(env, buf, &mut choice, &mut drive);
                        env.step(Actions { choice: &choice, drive: &drive }, &mut buf.out())
                            .expect("buffers sized from dims");
                    };
                    // Warm-up: a few hundred steps so episodes are spread over their phases.
                    for _ in 0..200 {
                        step(&mut env, &mut buf);
                    }
                    let mut out = Vec::with_capacity(args.repeats);
                    for _ in 0..args.repeats {
                        barrier.wait();
                        let start = Instant::now();
                        let mut steps = 0u64;
                        while start.elapsed() < window {
                            step(&mut env, &mut buf);
                            steps += 1;
                        }
                        out.push((steps, start.elapsed().as_secs_f64()));
                    }
                    out
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("bench thread panicked")).collect()
    });
    let mut rates: Vec<f64> = (0..args.repeats)
        .map(|w| per_window.iter().map(|th| th[w].0 as f64 * agents_per_step as f64 / th[w].1).sum())
        .collect();
    rates.sort_by(f64::total_cmp);
    let median = rates[rates.len() / 2];
    let env_steps = median / scenario.robots.len() as f64;
    if args.json {
        println!(
            "{}",
            serde_json::to_string(&json!({
                "bench": "env",
                "scenario": scenario.name,
                "threads": threads,
                "envs_per_thread": args.envs,
                "robots": scenario.robots.len(),
                "rays": scenario.rays(),
                "agent_steps_per_s": median,
                "env_steps_per_s": env_steps,
                "windows_agent_steps_per_s": rates,
            }))?
        );
    } else {
        println!(
            "{}: {:.0} agent-steps/s ({:.0} env-steps/s), {threads} threads × {} envs, median of {} windows",
            scenario.name, median, env_steps, args.envs, args.repeats
        );
    }
    Ok(())
}

fn bench_learner(args: LearnerBenchArgs) -> Result<()> {
    let dims = sitecrew_ipc_schema::ModelDims {
        obs: args.obs,
        state: args.state,
        hidden: args.hidden,
        choices: args.choices,
        drive: args.drive,
    };
    if args.batch == 0 || args.epochs == 0 || args.minibatches == 0 || args.runs == 0 {
        bail!("--batch, --epochs, --minibatches and --runs must be positive");
    }
    if let Some(updates) = args.updates {
        return bench_learner_stream(&args, updates);
    }
    let head = args.loss_head.as_deref().map(|h| if h == "host" { LossHead::Host } else { LossHead::Tensor });
    let r = sitecrew_learner::bench::bench_update(
        dims,
        args.batch,
        args.epochs,
        args.minibatches,
        args.runs,
        args.device,
        head,
    )?;
    if args.json {
        let mut v = serde_json::to_value(&r)?;
        v["bench"] = json!("learner");
        println!("{}", serde_json::to_string(&v)?);
    } else {
        println!(
            "learner: {:.0} sample-passes/s, {:.1} ms per update (median of {}), batch {} × {} epochs × {} minibatches, {} ({} head)",
            r.sample_passes_per_s,
            r.update_ms_p50,
            args.runs,
            args.batch,
            args.epochs,
            args.minibatches,
            r.adapter,
            r.loss_head
        );
    }
    Ok(())
}

fn bench_train(args: TrainBenchArgs) -> Result<()> {
    if !args.seconds.is_finite() || args.seconds <= 0.0 {
        bail!("--seconds must be positive");
    }
    let dir = std::env::temp_dir().join(format!("sitecrew-bench-train-{}", std::process::id()));
    let mut train =
        crate::train::TrainArgs::parse_defaults(&args.scenario, args.actors, args.seconds / 60.0, dir.clone());
    train.device = Some(args.device);
    let summary = crate::train::train(train)?;
    let scenario = Scenario::load(&args.scenario)?;
    let robots = scenario.robots.len() as f64;
    let samples = summary["samples"].as_f64().unwrap_or(0.0);
    let elapsed = summary["elapsed_s"].as_f64().unwrap_or(f64::NAN);
    let frames_per_s = samples / robots / elapsed;
    let out = json!({
        "bench": "train",
        "scenario": scenario.name,
        "actors": args.actors,
        "device": args.device.to_string(),
        "seconds": elapsed,
        "samples": samples,
        "robot_steps_per_s": samples / elapsed,
        "frames_per_s": frames_per_s,
        "updates": summary["updates"],
        "chunks": summary["chunks"],
        "run": summary["run"],
    });
    let _ = std::fs::remove_dir_all(&dir);
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!(
            "train: {frames_per_s:.0} env frames/s consumed by the learner ({} s, {} actors)",
            elapsed.round(),
            args.actors
        );
    }
    Ok(())
}

/// The bus of a benchmark: the learner in `--sink` mode and `actors` actor processes (`sitecrew
/// actor`, started as `sitecrew train` starts them) on a fresh run prefix, with a control
/// publisher. Dropping it kills what still runs and removes the run's shared memory and files.
struct Bus {
    run_id: String,
    dir: std::path::PathBuf,
    sink: Option<std::process::Child>,
    actors: Vec<std::process::Child>,
    /// Other processes of the bench on this bus (a bridge, a joined host): name, process, log.
    others: Vec<(String, std::process::Child, std::path::PathBuf)>,
    /// The bench's own ports; dropped before the run's files are removed.
    ipc: Option<(ControlPublisher, IpcContext)>,
}

/// What the sink wrote when it stopped (`sink.json`).
struct SinkReport {
    chunks: serde_json::Value,
    /// `(actor, seq, unix ns)` of every valid chunk, in arrival order.
    arrivals: Vec<(u64, u64, u64)>,
    /// `(version, unix ns)` of every weights version published after the first.
    published: Vec<(u64, u64)>,
}

impl Bus {
    #[allow(clippy::too_many_arguments)]
    fn start(
        name: &str,
        scenario: &str,
        model: ModelDims,
        rdims: RolloutDims,
        actors: usize,
        seed: u64,
        chunks_in_flight: u64,
        publish_every_ms: Option<f64>,
        swap_logs: bool,
    ) -> Result<Self> {
        // A bench SIGKILLed before it could clean up left its run's files behind.
        if let Ok(runs) = sitecrew_ipc_schema::run::cleanup_stale_runs()
            && !runs.is_empty()
        {
            eprintln!("sitecrew bench: removed the shared memory of dead runs {runs:?}");
        }
        let run_id = format!("{name}{:x}-{}", unix_ns() / 1_000_000 % (1 << 32), std::process::id());
        let dir = std::env::temp_dir().join(format!("sitecrew-bench-{run_id}"));
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let ctx = IpcContext::new(&run_id)?;
        let control = ControlPublisher::new(&ctx)?;
        let shape = RunShape { run_id: &run_id, model, rdims, seed, chunks_in_flight };
        let mut bus = Self {
            run_id: run_id.clone(),
            dir: dir.clone(),
            sink: None,
            actors: Vec::new(),
            others: Vec::new(),
            ipc: Some((control, ctx)),
        };
        let mut sink_args = spawn::learner_args(&shape, &dir);
        sink_args.push("--sink".into());
        if let Some(ms) = publish_every_ms {
            sink_args.extend(["--publish-every-ms".into(), ms.to_string()]);
        }
        bus.sink = Some(spawn::start("sink", &sink_args, &dir.join("learner.log"))?);
        for i in 0..actors as u32 {
            let mut a = spawn::actor_args(&shape, i, scenario);
            if swap_logs {
                a.extend(["--swap-log".into(), dir.join(format!("swap-{i}.json")).display().to_string()]);
            }
            bus.actors.push(spawn::start(&format!("actor {i}"), &a, &dir.join(format!("actor-{i}.log")))?);
        }
        Ok(bus)
    }

    /// Lets a joined host feed this bus's sink, as `train --listen` and `sitecrew join` do on two
    /// machines: the learner's side of the bridge (`sitecrew bridge listen` on a free loopback
    /// port, with a fresh run key) and `sitecrew join` with `b.actors` actors on a bus of its own.
    fn join_host(&mut self, b: &BusArgs, model: ModelDims, rdims: RolloutDims, join_args: &[String]) -> Result<()> {
        let key_file = self.dir.join("run.key");
        sitecrew_bridge::key::RunKey::generate()?.write(&key_file)?;
        let shape = RunShape { run_id: &self.run_id, model, rdims, seed: b.seed, chunks_in_flight: b.chunks_in_flight };
        let info = crate::join::run_info(&shape, &b.scenario)?;
        let info_path = self.dir.join("bridge.json");
        std::fs::write(&info_path, serde_json::to_string_pretty(&info)?)
            .with_context(|| format!("cannot write {}", info_path.display()))?;
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let path = |p: &std::path::Path| p.display().to_string();
        let listen: Vec<String> = ["bridge", "listen", "--run", &self.run_id, "--endpoint", &endpoint]
            .into_iter()
            .map(String::from)
            .chain(["--key-file".into(), path(&key_file), "--info".into(), path(&info_path)])
            .collect();
        let log = self.dir.join("bridge.log");
        self.others.push(("bridge".into(), spawn::start("bridge", &listen, &log)?, log));
        // The joined host asks to join once: wait until the learner's side listens.
        let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
        let deadline = Instant::now() + Duration::from_secs(20);
        while std::net::TcpStream::connect_timeout(&addr, Duration::from_millis(100)).is_err() {
            self.check_alive()?;
            if Instant::now() > deadline {
                bail!("the learner's side of the bridge did not listen on {endpoint} within 20 s");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let join: Vec<String> =
            ["join", "--connect", &endpoint, "--actors", &b.actors.to_string(), "--host-name", "bench"]
                .into_iter()
                .map(String::from)
                .chain(["--key-file".into(), path(&key_file), "--run-dir".into(), path(&self.dir.join("host"))])
                .chain(join_args.iter().cloned())
                .collect();
        let log = self.dir.join("join.log");
        self.others.push(("joined host".into(), spawn::start("joined host", &join, &log)?, log));
        Ok(())
    }

    /// Fails if a process has exited (naming it and its log).
    fn check_alive(&mut self) -> Result<()> {
        check_interrupted()?;
        let dir = self.dir.display().to_string();
        if let Some(Ok(Some(st))) = self.sink.as_mut().map(|c| c.try_wait()) {
            bail!("the sink exited ({st}): {}", log_tail(&self.dir.join("learner.log")).unwrap_or(dir));
        }
        for (i, c) in self.actors.iter_mut().enumerate() {
            if let Ok(Some(st)) = c.try_wait() {
                bail!("actor {i} exited ({st}): {}", log_tail(&self.dir.join(format!("actor-{i}.log"))).unwrap_or(dir));
            }
        }
        for (name, c, log) in self.others.iter_mut() {
            if let Ok(Some(st)) = c.try_wait() {
                bail!("the {name} exited ({st}): {}", log_tail(log).unwrap_or(dir));
            }
        }
        Ok(())
    }

    /// CPU time (ns) used so far by the actors and by the sink, every thread.
    fn cpu_ns(&self) -> (u64, u64) {
        (self.actors.iter().map(|c| proc_cpu_ns(c.id())).sum(), self.sink.as_ref().map_or(0, |c| proc_cpu_ns(c.id())))
    }

    fn control(&mut self) -> Result<&mut ControlPublisher> {
        self.ipc.as_mut().map(|(c, _)| c).context("the bench's control publisher is gone")
    }

    /// Sends `command` to every actor.
    fn actors_do(&mut self, command: Ctl) -> Result<()> {
        self.control()?.send(command, ALL_ACTORS)?;
        Ok(())
    }

    /// Sleeps `d`, keeping the control connections up to date and watching the processes.
    fn sleep(&mut self, d: Duration) -> Result<()> {
        sleep_all(&mut [self], d)
    }

    /// Stops the actors, then the sink (which takes in their last chunks), and reads its report.
    /// On an error, what still runs is killed when the bus is dropped.
    fn stop(&mut self) -> Result<SinkReport> {
        self.check_alive()?;
        // A joined host stops its own actors and its bridge, then the learner's side stops.
        for (name, c, _) in self.others.iter_mut().rev() {
            spawn::terminate(c, Duration::from_secs(20), name);
        }
        self.others.clear();
        self.actors_do(Ctl::Stop)?;
        let control = self.ipc.as_ref().map(|(c, _)| c);
        for (i, c) in self.actors.iter_mut().enumerate() {
            wait_exit(c, control, &format!("actor {i}"), &self.dir.join(format!("actor-{i}.log")))?;
        }
        self.actors.clear();
        self.control()?.send(Ctl::Stop, LEARNER)?;
        let control = self.ipc.as_ref().map(|(c, _)| c);
        if let Some(c) = self.sink.as_mut() {
            wait_exit(c, control, "sink", &self.dir.join("learner.log"))?;
        }
        self.sink = None;
        let path = self.dir.join("sink.json");
        let text = std::fs::read_to_string(&path).with_context(|| format!("the sink wrote no {}", path.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
        let rows = |key: &str| -> Vec<Vec<u64>> {
            v[key].as_array().map_or(Vec::new(), |a| {
                a.iter()
                    .map(|x| x.as_array().map_or(Vec::new(), |x| x.iter().filter_map(|n| n.as_u64()).collect()))
                    .collect()
            })
        };
        let arrivals = rows("arrivals").into_iter().filter(|t| t.len() == 3).map(|t| (t[0], t[1], t[2])).collect();
        let published = rows("published").into_iter().filter(|t| t.len() == 2).map(|t| (t[0], t[1])).collect();
        Ok(SinkReport { chunks: v["chunks"].clone(), arrivals, published })
    }
}

/// Waits up to 20 s for a process told to stop; a failure names it and shows its log.
fn wait_exit(
    c: &mut std::process::Child,
    control: Option<&ControlPublisher>,
    name: &str,
    log: &std::path::Path,
) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        check_interrupted()?;
        match c.try_wait()? {
            Some(st) if st.success() => return Ok(()),
            Some(st) => {
                bail!("the {name} failed ({st}): {}", log_tail(log).unwrap_or_else(|| log.display().to_string()))
            }
            None if Instant::now() > deadline => bail!("the {name} did not stop within 20 s"),
            None => {
                if let Some(c) = control {
                    let _ = c.update_connections();
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    }
}

impl Drop for Bus {
    fn drop(&mut self) {
        // A joined host's `join` stops its actors and bridge and removes its own bus when told to
        // stop (killed, it would leave that bus's files); what is left here is killed.
        for (name, c, _) in self.others.iter_mut().rev() {
            spawn::terminate(c, Duration::from_secs(10), name);
        }
        for c in self.actors.iter_mut().chain(self.sink.as_mut()) {
            let _ = c.kill();
            let _ = c.wait();
        }
        self.ipc = None;
        if let Err(e) = sitecrew_ipc_schema::cleanup(&self.run_id) {
            eprintln!("warning: cleanup of run {} failed: {e}", self.run_id);
        }
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// CPU time (ns) of every thread of process `pid` so far, from `/proc/<pid>/task/*/schedstat`
/// (0 when unreadable, e.g. not on Linux).
fn proc_cpu_ns(pid: u32) -> u64 {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return 0 };
    tasks.flatten().map(|t| schedstat_ns(&t.path().join("schedstat"))).sum()
}

/// The first field of a `schedstat` file: nanoseconds on a CPU.
fn schedstat_ns(path: &std::path::Path) -> u64 {
    std::fs::read_to_string(path).ok().and_then(|s| s.split_whitespace().next()?.parse().ok()).unwrap_or(0)
}

/// CPU time (ns) so far of the bridge's two sides on `link`: the learner's side (the listen
/// process) and the joined host's bridge (the child of `join` that runs `bridge`); 0 for a side
/// not found.
fn bridge_cpu_ns(link: &Bus) -> [u64; 2] {
    let pid = |name: &str| link.others.iter().find(|o| o.0 == name).map(|o| o.1.id());
    let listen = pid("bridge").map_or(0, proc_cpu_ns);
    let remote = pid("joined host").map_or(0, |join| {
        child_pids(join)
            .into_iter()
            .filter(|c| {
                let cmdline = std::fs::read(format!("/proc/{c}/cmdline")).unwrap_or_default();
                cmdline.split(|&b| b == 0).nth(1) == Some(b"bridge")
            })
            .map(proc_cpu_ns)
            .sum()
    });
    [listen, remote]
}

/// The processes whose parent is `pid`: from its threads' `/proc/<pid>/task/<tid>/children`
/// (each lists the children that thread started) where the kernel has them, else from every
/// process's `/proc/<n>/stat`.
fn child_pids(pid: u32) -> Vec<u32> {
    if !std::path::Path::new(&format!("/proc/{pid}/task/{pid}/children")).exists() {
        return child_pids_by_stat(pid);
    }
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return Vec::new() };
    tasks
        .flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("children")).ok())
        .flat_map(|c| c.split_whitespace().filter_map(|c| c.parse().ok()).collect::<Vec<u32>>())
        .collect()
}

/// [`child_pids`] from every process's `/proc/<n>/stat`.
fn child_pids_by_stat(pid: u32) -> Vec<u32> {
    let Ok(procs) = std::fs::read_dir("/proc") else { return Vec::new() };
    procs
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|n| {
            // `pid (comm) state ppid …`: the comm may hold spaces, so read after its `)`.
            let stat = std::fs::read_to_string(format!("/proc/{n}/stat")).unwrap_or_default();
            let ppid = stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(1)?.parse::<u32>().ok());
            ppid == Some(pid)
        })
        .collect()
}

/// The 1-minute load average (NaN when unreadable): how busy the machine was.
fn loadavg() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(f64::NAN)
}

/// The last lines of a process log, for an error message.
fn log_tail(path: &std::path::Path) -> Option<String> {
    let text = std::fs::read_to_string(path).ok()?;
    let lines: Vec<&str> = text.lines().collect();
    Some(format!("{}:\n{}", path.display(), lines[lines.len().saturating_sub(8)..].join("\n")))
}

/// [`Acting`] without IPC: the initial weights in a local buffer, never swapped; episodes counted.
struct LocalActing {
    weights: Vec<f32>,
    version: u64,
    episodes: u64,
}

impl Acting for LocalActing {
    fn refresh(&mut self) -> Result<(), ActorError> {
        Ok(())
    }

    fn version(&self) -> u64 {
        self.version
    }

    fn weights(&self) -> &[f32] {
        &self.weights
    }

    fn episode(&mut self, stat: &EpisodeStat) -> Result<(), ActorError> {
        std::hint::black_box(stat);
        self.episodes += 1;
        Ok(())
    }
}

/// The long-run mode of `bench learner`: `updates` PPO updates, each on `--batch` robot-steps
/// freshly collected (32 envs × 32 steps per chunk) with the weights of the update before.
fn bench_learner_stream(args: &LearnerBenchArgs, updates: usize) -> Result<()> {
    use sitecrew_learner::gather::{empty_batch, fill_batch};
    use sitecrew_learner::ppo::{Ppo, PpoConfig};
    if updates < 10 {
        bail!("--updates: give at least 10 (the figures compare the first and last tenth)");
    }
    let scenario = Scenario::load(&args.scenario).with_context(|| format!("--scenario {}", args.scenario))?;
    let (envs, steps) = (32, 32);
    let (model, rdims) = sitecrew_actor::process::dims_for(&scenario, envs, steps, args.hidden)?;
    let config = PpoConfig { epochs: args.epochs, minibatches: args.minibatches, ..PpoConfig::default() };
    let mut ppo = Ppo::new_on(model, config, 0, args.device)?;
    let mut stepper = Stepper::new(scenario.clone(), envs, steps, args.hidden, actor_seed(0, 0), 0, 0)?;
    let layout = sitecrew_ipc_schema::RolloutLayout::new(rdims)?;
    let mut buf = vec![0.0f32; layout.len()];
    let chunks = args.batch.div_ceil(stepper.robot_steps_per_chunk()).max(1);
    let mut batch = empty_batch(&rdims, chunks);
    let mut acting = LocalActing { weights: ppo.weights(), version: 0, episodes: 0 };
    let (mut update_ms, mut collect_ms) = (Vec::with_capacity(updates), 0.0);
    for _ in 0..updates {
        let t0 = Instant::now();
        for k in 0..chunks {
            stepper.fill(&mut layout.arrays_mut(&mut buf), &mut acting)?;
            fill_batch(&mut batch, k, chunks, &layout.arrays(&buf), &rdims);
        }
        collect_ms += t0.elapsed().as_secs_f64() * 1e3;
        let st = ppo.update(&batch)?;
        update_ms.push(st.time_total_ms);
        (acting.weights, acting.version) = (ppo.weights(), ppo.version());
    }
    let tenth = updates / 10;
    let (first, last) = (median(&update_ms[..tenth]), median(&update_ms[updates - tenth..]));
    let deciles: Vec<f64> = (0..10).map(|d| median(&update_ms[d * tenth..(d + 1) * tenth])).collect();
    let out = json!({
        "bench": "learner-stream",
        "scenario": scenario.name,
        "updates": updates,
        "batch": batch.len(),
        "epochs": args.epochs,
        "minibatches": args.minibatches,
        "dims": [model.obs, model.state, model.hidden, model.choices, model.drive],
        "update_ms_first_tenth": first,
        "update_ms_last_tenth": last,
        "drift": last / first - 1.0,
        "update_ms_deciles": deciles,
        "collect_ms_mean": collect_ms / updates as f64,
    });
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!(
            "learner on {}: {updates} updates of {} samples, {:.1} ms per update in the first tenth, {:.1} ms in the last ({:+.1}%)",
            scenario.name,
            batch.len(),
            first,
            last,
            100.0 * (last / first - 1.0)
        );
    }
    Ok(())
}

/// One side of the no-IPC loop: a stepper, its acting and a local chunk buffer.
struct Local {
    stepper: Stepper,
    acting: LocalActing,
    buf: Vec<f32>,
}

/// What one window of the no-IPC loop did.
struct LocalWindow {
    /// Robot-steps per second, every thread together.
    rate: f64,
    /// Robot-steps per CPU second.
    per_cpu_s: f64,
    /// Mean seconds per chunk.
    chunk_s: f64,
}

/// Runs every local side on its own thread for `window`, whole chunks only.
fn local_window(locals: &mut [Local], window: Duration) -> Result<LocalWindow> {
    let results: Vec<Result<(u64, f64, u64), ActorError>> = std::thread::scope(|s| {
        let handles: Vec<_> = locals
            .iter_mut()
            .map(|l| {
                s.spawn(move || {
                    let layout = sitecrew_ipc_schema::RolloutLayout::new(l.stepper.rollout_dims())?;
                    let me = std::path::Path::new("/proc/thread-self/schedstat");
                    let cpu0 = schedstat_ns(me);
                    let start = Instant::now();
                    let mut chunks = 0u64;
                    while start.elapsed() < window {
                        l.stepper.fill(&mut layout.arrays_mut(&mut l.buf), &mut l.acting)?;
                        std::hint::black_box(&l.buf);
                        chunks += 1;
                    }
                    Ok((chunks, start.elapsed().as_secs_f64(), schedstat_ns(me).saturating_sub(cpu0)))
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().expect("a bench thread panicked")).collect()
    });
    let per_chunk = locals.first().map_or(0, |l| l.stepper.robot_steps_per_chunk()) as f64;
    let (mut rate, mut chunk_s, mut steps, mut cpu_ns) = (0.0, 0.0, 0.0, 0u64);
    for r in &results {
        let (chunks, secs, cpu) = r.as_ref().map_err(|e| anyhow::anyhow!("local stepping: {e}"))?;
        rate += *chunks as f64 * per_chunk / secs;
        chunk_s += secs / (*chunks).max(1) as f64 / results.len() as f64;
        steps += *chunks as f64 * per_chunk;
        cpu_ns += cpu;
    }
    Ok(LocalWindow { rate, per_cpu_s: steps / (cpu_ns as f64 * 1e-9), chunk_s })
}

fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// The nearest-rank `q` quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

fn bench_collect(args: CollectBenchArgs) -> Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0) || args.windows == 0 {
        bail!("--seconds and --windows must be positive");
    }
    let (scenario, model, rdims) = args.bus.dims()?;
    let robots = scenario.robots.len();
    let window = Duration::from_secs_f64(args.seconds / (2 * args.windows) as f64);
    // The no-IPC side: the same envs (seeds of actors 0, 1, …), the sink's initial weights.
    let weights =
        sitecrew_learner::ppo::Ppo::new(model, sitecrew_learner::ppo::PpoConfig::default(), args.bus.seed)?.weights();
    let layout = sitecrew_ipc_schema::RolloutLayout::new(rdims)?;
    let mut locals = (0..args.bus.actors)
        .map(|i| {
            let stepper = Stepper::new(
                scenario.clone(),
                args.bus.envs_per_actor,
                args.bus.steps,
                model.hidden,
                actor_seed(args.bus.seed, i as u32),
                i as u32,
                0,
            )?;
            Ok(Local {
                stepper,
                acting: LocalActing { weights: weights.clone(), version: 0, episodes: 0 },
                buf: vec![0.0; layout.len()],
            })
        })
        .collect::<Result<Vec<_>, ActorError>>()?;
    let b = &args.bus;
    let mut bus = Bus::start("bc", &b.scenario, model, rdims, b.actors, b.seed, b.chunks_in_flight, None, false)?;
    // Warm-up of both sides; the local one also gives the chunk time, which bounds how long an
    // actor takes to notice a pause (it looks between chunks).
    bus.sleep(Duration::from_secs_f64(1.5).max(window))?;
    bus.actors_do(Ctl::Pause)?;
    bus.sleep(Duration::from_millis(200))?;
    let load_before = loadavg();
    let chunk_s = local_window(&mut locals, window.min(Duration::from_millis(500)))?.chunk_s;
    let settle = Duration::from_secs_f64((3.0 * chunk_s).max(0.05));
    let (mut local_rates, mut local_cpu) = (Vec::new(), Vec::new());
    // Per IPC window: resume time, pause time, settled time (every actor idle again), CPU ns.
    let mut ipc_spans = Vec::new();
    for _ in 0..args.windows {
        let l = local_window(&mut locals, window)?;
        local_rates.push(l.rate);
        local_cpu.push(l.per_cpu_s);
        let cpu0 = bus.cpu_ns();
        let from = unix_ns();
        bus.actors_do(Ctl::Resume)?;
        bus.sleep(window)?;
        let to = unix_ns();
        bus.actors_do(Ctl::Pause)?;
        bus.sleep(settle)?;
        let cpu1 = bus.cpu_ns();
        ipc_spans.push((from, to, unix_ns(), cpu1.0.saturating_sub(cpu0.0), cpu1.1.saturating_sub(cpu0.1)));
    }
    let load_after = loadavg();
    let sink = bus.stop()?;
    let per_chunk = (rdims.steps * rdims.envs * rdims.robots) as f64;
    let (mut ipc_rates, mut ipc_cpu) = (Vec::new(), Vec::new());
    let sink_share = ipc_spans.iter().map(|s| s.4).sum::<u64>() as f64
        / ipc_spans.iter().map(|s| s.3 + s.4).sum::<u64>().max(1) as f64;
    let actors: Vec<u64> = (0..args.bus.actors as u64).collect();
    for (w, &(from, to, settled, actors_ns, sink_ns)) in ipc_spans.iter().enumerate() {
        let cpu_ns = actors_ns + sink_ns;
        // Actors start fresh chunks on resume and finish the one in hand after the pause: the
        // CPU of the span went into the chunks that arrived in it.
        let all = sink.arrivals.iter().filter(|x| (from..=settled).contains(&x.2)).count();
        ipc_cpu.push(all as f64 * per_chunk / (cpu_ns as f64 * 1e-9));
        let rate =
            window_rate(&sink.arrivals, &actors, (from, to), per_chunk).with_context(|| format!("IPC window {w}"))?;
        ipc_rates.push(rate);
    }
    let (ipc, local) = (median(&ipc_rates), median(&local_rates));
    let paired: Vec<f64> = ipc_rates.iter().zip(&local_rates).map(|(i, l)| i / l).collect();
    let cpu_ratio = median(&ipc_cpu) / median(&local_cpu);
    let out = json!({
        "bench": "collect",
        "run": bus.run_id,
        "scenario": scenario.name,
        "actors": args.bus.actors,
        "envs_per_actor": args.bus.envs_per_actor,
        "steps": args.bus.steps,
        "robots": robots,
        "window_s": window.as_secs_f64(),
        "chunk_bytes": layout.bytes(),
        "ratio": ipc / local,
        "ipc_robot_steps_per_s": ipc,
        "ipc_env_frames_per_s": ipc / robots as f64,
        "local_robot_steps_per_s": local,
        "local_env_frames_per_s": local / robots as f64,
        "windows_ipc_robot_steps_per_s": ipc_rates,
        "windows_local_robot_steps_per_s": local_rates,
        "windows_ratio": paired,
        "median_windows_ratio": median(&paired),
        "cpu_ratio": cpu_ratio,
        "ipc_robot_steps_per_cpu_s": median(&ipc_cpu),
        "local_robot_steps_per_cpu_s": median(&local_cpu),
        "sink_cpu_share": sink_share,
        "local_chunk_ms": chunk_s * 1e3,
        "loadavg": [load_before, load_after],
        "chunks": sink.chunks,
    });
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!(
            "collect: ratio {:.3} (per CPU second {cpu_ratio:.3}) — through iceoryx2 {:.0} env frames/s ({:.0} robot-steps/s), without IPC {:.0} ({:.0}); {} actors × {} envs, median of {} windows of {:.1} s",
            ipc / local,
            ipc / robots as f64,
            ipc,
            local / robots as f64,
            local,
            args.bus.actors,
            args.bus.envs_per_actor,
            args.windows,
            window.as_secs_f64()
        );
    }
    Ok(())
}

/// Robot-steps per second of the actors that sent chunks in `[from, to]` (Unix ns), from the
/// sink's arrival times: per actor, the chunks after its first over the time from its first
/// arrival to its last, summed over `actors`. Fails when an actor sent fewer than 3.
fn window_rate(arrivals: &[(u64, u64, u64)], actors: &[u64], (from, to): (u64, u64), per_chunk: f64) -> Result<f64> {
    let mut rate = 0.0;
    for &a in actors {
        let t: Vec<u64> = arrivals.iter().filter(|x| x.0 == a && (from..=to).contains(&x.2)).map(|x| x.2).collect();
        if t.len() < 3 {
            bail!(
                "actor {a} sent {} chunks in a window of {:.2} s; give more --seconds",
                t.len(),
                (to - from) as f64 * 1e-9
            );
        }
        rate += (t.len() - 1) as f64 * per_chunk / ((t[t.len() - 1] - t[0]) as f64 * 1e-9);
    }
    Ok(rate)
}

/// Sleeps `d`, keeping every bus's control connections up to date and watching its processes.
fn sleep_all(buses: &mut [&mut Bus], d: Duration) -> Result<()> {
    let end = Instant::now() + d;
    loop {
        for b in buses.iter_mut() {
            b.check_alive()?;
            b.control()?.update_connections()?;
        }
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(());
        }
        std::thread::sleep(left.min(Duration::from_millis(20)));
    }
}

fn bench_bridge(args: CollectBenchArgs) -> Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0) || args.windows == 0 {
        bail!("--seconds and --windows must be positive");
    }
    let (scenario, model, rdims) = args.bus.dims()?;
    let robots = scenario.robots.len() as f64;
    let window = Duration::from_secs_f64(args.seconds / (2 * args.windows) as f64);
    let b = &args.bus;
    // Two buses that share nothing but this process: the local one (sink and actors), and the
    // bridge's (a sink whose actors are a joined host's, on a bus of their own).
    let mut local = Bus::start("bl", &b.scenario, model, rdims, b.actors, b.seed, b.chunks_in_flight, None, false)?;
    let mut link = Bus::start("bb", &b.scenario, model, rdims, 0, b.seed, b.chunks_in_flight, None, false)?;
    link.join_host(b, model, rdims, &[])?;
    // Warm-up of both sides (the joined host's handshake and actors' start included), then both
    // pause; an actor finishes the chunk in hand first.
    let settle = Duration::from_millis(300);
    sleep_all(&mut [&mut local, &mut link], Duration::from_secs(5))?;
    local.actors_do(Ctl::Pause)?;
    link.actors_do(Ctl::Pause)?;
    sleep_all(&mut [&mut local, &mut link], settle)?;
    let load_before = loadavg();
    let (bridge_cpu_before, timed_from) = (bridge_cpu_ns(&link), unix_ns());
    // Per side, the (resume, pause) times of its windows; the sides take turns, and which goes
    // first alternates.
    let mut spans: [Vec<(u64, u64)>; 2] = [Vec::new(), Vec::new()];
    for w in 0..args.windows {
        for side in if w % 2 == 0 { [0, 1] } else { [1, 0] } {
            let mut buses = [&mut local, &mut link];
            let from = unix_ns();
            buses[side].actors_do(Ctl::Resume)?;
            sleep_all(&mut buses, window)?;
            let to = unix_ns();
            buses[side].actors_do(Ctl::Pause)?;
            sleep_all(&mut buses, settle)?;
            spans[side].push((from, to));
        }
    }
    let load_after = loadavg();
    let bridge_cpu_after = bridge_cpu_ns(&link);
    let run = link.run_id.clone();
    let sinks = [local.stop()?, link.stop()?];
    // What `join` said when it ended (its bus, files it left): the last JSON line of its log.
    let join_log = std::fs::read_to_string(link.dir.join("join.log")).unwrap_or_default();
    let joined: serde_json::Value = join_log
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .context("the joined host wrote no report when it ended")?;
    let layout = sitecrew_ipc_schema::RolloutLayout::new(rdims)?;
    let per_chunk = (rdims.steps * rdims.envs * rdims.robots) as f64;
    let mut rates: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    for side in 0..2 {
        let mut ids: Vec<u64> = sinks[side].arrivals.iter().map(|x| x.0).collect();
        ids.sort_unstable();
        ids.dedup();
        if ids.len() != b.actors {
            bail!("the {} sink heard from actors {ids:?}, not {} of them", ["local", "bridge"][side], b.actors);
        }
        for (w, &span) in spans[side].iter().enumerate() {
            let rate = window_rate(&sinks[side].arrivals, &ids, span, per_chunk)
                .with_context(|| format!("{} window {w}", ["local", "bridge"][side]))?;
            rates[side].push(rate / robots);
        }
    }
    let (local_fps, bridge_fps) = (median(&rates[0]), median(&rates[1]));
    let paired: Vec<f64> = rates[1].iter().zip(&rates[0]).map(|(b, l)| b / l).collect();
    let bytes_per_frame = layout.bytes() as f64 / (rdims.steps * rdims.envs) as f64;
    // Both sides' CPU over the timed part, per chunk that crossed meanwhile (the paused side's
    // idle loop included).
    let crossed = sinks[1].arrivals.iter().filter(|a| a.2 >= timed_from).count();
    let [learner_side, joined_side] = [0, 1].map(|i| {
        let ns = bridge_cpu_after[i].saturating_sub(bridge_cpu_before[i]);
        (crossed > 0 && ns > 0).then(|| ns as f64 / 1e6 / crossed as f64)
    });
    let bridge_cpu_ms_per_chunk = learner_side.zip(joined_side).map(|(a, b)| a + b);
    let out = json!({
        "bench": "bridge",
        "run": run,
        "scenario": scenario.name,
        "actors": b.actors,
        "envs_per_actor": b.envs_per_actor,
        "steps": b.steps,
        "chunks_in_flight": b.chunks_in_flight,
        "robots": scenario.robots.len(),
        "window_s": window.as_secs_f64(),
        "chunk_bytes": layout.bytes(),
        "bytes_per_frame": bytes_per_frame,
        "ratio": bridge_fps / local_fps,
        "frames_per_s_bridge": bridge_fps,
        "frames_per_s_local": local_fps,
        "link_mbit_per_s": bridge_fps * bytes_per_frame * 8e-6,
        "bridge_cpu_ms_per_chunk": bridge_cpu_ms_per_chunk,
        "bridge_cpu_ms_per_chunk_learner_side": learner_side,
        "bridge_cpu_ms_per_chunk_joined_side": joined_side,
        "windows_frames_per_s_bridge": rates[1],
        "windows_frames_per_s_local": rates[0],
        "windows_ratio": paired,
        "median_windows_ratio": median(&paired),
        "loadavg": [load_before, load_after],
        "chunks_local": sinks[0].chunks,
        "chunks_bridge": sinks[1].chunks,
        "local_run": local.run_id,
        "joined_host": joined,
    });
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!(
            "bridge: ratio {:.3} — through the Zenoh bridge {bridge_fps:.0} env frames/s ({:.0} Mbit/s), on one bus {local_fps:.0}; {} actors × {} envs, median of {} windows of {:.1} s",
            bridge_fps / local_fps,
            bridge_fps * bytes_per_frame * 8e-6,
            b.actors,
            b.envs_per_actor,
            args.windows,
            window.as_secs_f64()
        );
    }
    Ok(())
}

fn bench_swap(args: SwapBenchArgs) -> Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 1.0) {
        bail!("--seconds must be more than 1 (the first second is warm-up)");
    }
    if !(args.publish_every_ms.is_finite() && args.publish_every_ms > 0.0) {
        bail!("--publish-every-ms must be positive");
    }
    let (scenario, model, rdims) = args.bus.dims()?;
    let load_before = loadavg();
    let b = &args.bus;
    let local_actors = if args.remote { 0 } else { b.actors };
    let mut bus = Bus::start(
        "bs",
        &b.scenario,
        model,
        rdims,
        local_actors,
        b.seed,
        b.chunks_in_flight,
        Some(args.publish_every_ms),
        true,
    )?;
    // Actor ids and the directory of their swap logs: the bus's own, or a joined host's.
    let (ids, logs): (Vec<u64>, std::path::PathBuf) = if args.remote {
        let logs = bus.dir.join("host-swap");
        std::fs::create_dir_all(&logs).with_context(|| format!("cannot create {}", logs.display()))?;
        let join_args = ["--swap-logs".to_string(), logs.display().to_string()];
        bus.join_host(b, model, rdims, &join_args)?;
        // The first joined host's actors (the listen side numbers hosts from 1).
        let base = u64::from(sitecrew_ipc_schema::ACTOR_IDS_PER_HOST);
        ((base..base + b.actors as u64).collect(), logs)
    } else {
        ((0..b.actors as u64).collect(), bus.dir.clone())
    };
    bus.sleep(Duration::from_secs_f64(args.seconds))?;
    let load_after = loadavg();
    let stop_ns = unix_ns();
    let sink = bus.stop()?;
    // Per actor: version → (published by the header, first acted); and its mean time per step.
    let mut first: Vec<std::collections::HashMap<u64, (u64, u64)>> = Vec::new();
    let mut step_ms = Vec::new();
    for i in &ids {
        let path = logs.join(format!("swap-{i}.json"));
        let text = std::fs::read_to_string(&path).with_context(|| format!("actor {i} wrote no {}", path.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
        let steps = v["steps"].as_f64().unwrap_or(0.0);
        step_ms.push(v["acting_s"].as_f64().unwrap_or(f64::NAN) * 1e3 / steps.max(1.0));
        let map = v["first_acted"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|p| Some((p.get(0)?.as_u64()?, (p.get(1)?.as_u64()?, p.get(2)?.as_u64()?))))
                    .collect()
            })
            .unwrap_or_default();
        first.push(map);
    }
    // Versions the sink published once every actor was acting (+ 1 s of warm-up), and not in
    // the last 100 ms before the stop. Latency: the last actor's first step on it − the publish
    // time in its header.
    let ready = first.iter().map(|m| m.values().map(|t| t.1).min().unwrap_or(u64::MAX)).max().unwrap_or(u64::MAX);
    let (lo, hi) = (ready.saturating_add(1_000_000_000), stop_ns.saturating_sub(100_000_000));
    let mut lat = Vec::new();
    let mut skipped = 0u64;
    for &(v, _) in sink.published.iter().filter(|p| (lo..hi).contains(&p.1)) {
        match first.iter().map(|m| m.get(&v).copied()).collect::<Option<Vec<(u64, u64)>>>() {
            Some(times) => {
                let published = times[0].0;
                if times.iter().any(|t| t.0 != published) {
                    bail!("the actors saw different publish times for weights version {v}");
                }
                let last = times.iter().map(|t| t.1).max().unwrap_or(published);
                lat.push(last.saturating_sub(published) as f64 * 1e-6);
            }
            None => skipped += 1,
        }
    }
    if lat.is_empty() {
        bail!("no weights version was acted on by every actor after the warm-up; give more --seconds");
    }
    lat.sort_by(f64::total_cmp);
    let env_step_ms = step_ms.iter().sum::<f64>() / step_ms.len() as f64;
    let (p50, p99) = (quantile(&lat, 0.5), quantile(&lat, 0.99));
    let out = json!({
        "bench": "swap",
        "run": bus.run_id,
        "remote": args.remote,
        "scenario": scenario.name,
        "actors": args.bus.actors,
        "envs_per_actor": args.bus.envs_per_actor,
        "publish_every_ms": args.publish_every_ms,
        "versions": lat.len(),
        "skipped": skipped,
        "p50_ms": p50,
        "p90_ms": quantile(&lat, 0.9),
        "p99_ms": p99,
        "max_ms": lat[lat.len() - 1],
        "mean_ms": lat.iter().sum::<f64>() / lat.len() as f64,
        "env_step_ms": env_step_ms,
        "actor_step_ms": step_ms,
        "target_p99_ms": 1.0 + env_step_ms,
        "loadavg": [load_before, load_after],
        "chunks": sink.chunks,
    });
    if args.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!(
            "swap: publish → every actor acting: p50 {p50:.3} ms, p99 {p99:.3} ms over {} versions ({skipped} skipped); env step {env_step_ms:.3} ms, target p99 ≤ {:.3} ms",
            lat.len(),
            1.0 + env_step_ms
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_childs_pid_is_found_both_ways() {
        let mut child = std::process::Command::new("sleep").arg("5").spawn().expect("sleep runs");
        let me = std::process::id();
        assert!(child_pids(me).contains(&child.id()));
        assert!(child_pids_by_stat(me).contains(&child.id()));
        assert!(!child_pids_by_stat(child.id()).contains(&me));
        let _ = child.kill();
        let _ = child.wait();
    }
}
