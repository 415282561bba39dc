//! `sitecrew train`: one learner and N actor processes on a fresh run (its own iceoryx2 prefix and
//! run directory), supervised until a budget is reached or Ctrl-C, then stopped cleanly and the
//! run's shared memory removed.
//!
//! The processes are this same binary started as `sitecrew learner …` and `sitecrew actor …`
//! (hidden subcommands), each in its own process group so a terminal's Ctrl-C reaches only the
//! orchestrator, which then tells them to stop over the control channel.

use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::{Value, json};
use sitecrew_env::Scenario;
use sitecrew_ipc_schema::control::{ALL_ACTORS, LEARNER};
use sitecrew_ipc_schema::{Command as Ctl, ControlPublisher, IpcContext, cleanup, leftover_files};

/// Arguments of `sitecrew train`.
#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// Embedded scenario name or path to a scenario TOML file.
    #[arg(long, default_value = "default")]
    pub scenario: String,
    /// Actor processes.
    #[arg(long, default_value_t = 2)]
    pub actors: usize,
    /// Environments per actor.
    #[arg(long, default_value_t = 32)]
    pub envs_per_actor: usize,
    /// Steps per rollout chunk (T).
    #[arg(long, default_value_t = 32)]
    pub steps_per_chunk: usize,
    /// Robot-steps per PPO update (the paper's T^th).
    #[arg(long, default_value_t = 6144)]
    pub samples_per_update: usize,
    /// Hidden units of the policy and critic.
    #[arg(long, default_value_t = 64)]
    pub hidden: u32,
    /// PPO configuration file (TOML, keys of the learner's `PpoConfig`).
    #[arg(long)]
    pub ppo_config: Option<PathBuf>,
    /// Checkpoint every this many updates.
    #[arg(long, default_value_t = 10)]
    pub checkpoint_every: u64,
    /// Seed of everything.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stop after this many updates.
    #[arg(long)]
    pub updates: Option<u64>,
    /// Stop after this many robot-steps consumed by the learner.
    #[arg(long)]
    pub samples: Option<u64>,
    /// Stop after this many minutes (15 when no budget is given).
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
}

/// A started child process and what it is.
struct Proc {
    name: String,
    child: Child,
}

impl TrainArgs {
    /// The defaults of `sitecrew train` for `scenario`, with `actors` actors, a time budget and a
    /// run directory (for benchmarks).
    pub fn parse_defaults(scenario: &str, actors: usize, minutes: f64, run_dir: PathBuf) -> Self {
        use clap::Parser;
        #[derive(Parser)]
        struct Wrap {
            #[command(flatten)]
            args: TrainArgs,
        }
        let mut args = Wrap::parse_from(["train"]).args;
        args.scenario = scenario.to_string();
        args.actors = actors;
        args.minutes = Some(minutes);
        args.run_dir = Some(run_dir);
        args
    }
}

/// Runs `sitecrew train` and prints its summary line.
pub fn run(args: TrainArgs) -> Result<()> {
    let summary = train(args)?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

/// Trains until a budget is reached and returns the summary.
pub fn train(mut args: TrainArgs) -> Result<Value> {
    if args.updates.is_none()
        && args.samples.is_none()
        && args.minutes.is_none()
        && args.target_success.is_none()
        && args.target_logic.is_none()
    {
        args.minutes = Some(15.0);
    }
    if args.actors == 0 {
        bail!("--actors must be at least 1");
    }
    let scenario = Scenario::load(&args.scenario)?;
    let (model, rdims) =
        sitecrew_actor::process::dims_for(&scenario, args.envs_per_actor, args.steps_per_chunk, args.hidden)?;
    let run_id = format!(
        "r{:x}-{}",
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0),
        std::process::id()
    );
    let run_dir = args.run_dir.clone().unwrap_or_else(|| PathBuf::from("runs").join(&run_id));
    std::fs::create_dir_all(&run_dir)
        .with_context(|| format!("cannot create the run directory {}", run_dir.display()))?;
    let config = json!({
        "run": run_id,
        "scenario": scenario.name,
        "scenario_arg": args.scenario,
        "actors": args.actors,
        "envs_per_actor": args.envs_per_actor,
        "steps_per_chunk": args.steps_per_chunk,
        "samples_per_update": args.samples_per_update,
        "hidden": args.hidden,
        "seed": args.seed,
        "ppo_config": args.ppo_config,
        "checkpoint_every": args.checkpoint_every,
        "budget": {
            "updates": args.updates, "samples": args.samples, "minutes": args.minutes,
            "target_success": args.target_success, "target_logic": args.target_logic,
        },
        "model": { "obs": model.obs, "state": model.state, "hidden": model.hidden, "choices": model.choices, "drive": model.drive },
    });
    std::fs::write(run_dir.join("config.json"), serde_json::to_string_pretty(&config)?)
        .with_context(|| format!("cannot write {}", run_dir.join("config.json").display()))?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // A second Ctrl-C while stopping is ignored; the children are stopped and reaped anyway.
        let _ = ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst));
    }
    eprintln!(
        "sitecrew train: run {run_id} in {}, {} actors × {} envs of `{}`",
        run_dir.display(),
        args.actors,
        args.envs_per_actor,
        scenario.name
    );
    let result = supervise(&args, &run_id, &run_dir, model, rdims, &stop);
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

/// Sends `Stop` to `target` and waits up to 20 s for `procs` to exit; kills what is left.
fn stop_all(control: &mut ControlPublisher, procs: Vec<&mut Proc>, target: u32) {
    let _ = control.send(Ctl::Stop, target);
    let deadline = Instant::now() + Duration::from_secs(20);
    for p in procs {
        loop {
            match p.child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if Instant::now() < deadline => {
                    let _ = control.update_connections();
                    std::thread::sleep(Duration::from_millis(20));
                }
                _ => {
                    eprintln!("warning: the {} did not stop in time; killing it", p.name);
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                    break;
                }
            }
        }
    }
}

fn spawn(name: &str, args: &[String], log: &Path) -> Result<Proc> {
    let exe = std::env::current_exe().context("cannot find the sitecrew executable")?;
    let file = std::fs::File::create(log).with_context(|| format!("cannot create {}", log.display()))?;
    let child = Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file)
        .process_group(0)
        .spawn()
        .with_context(|| format!("cannot start the {name}"))?;
    Ok(Proc { name: name.to_string(), child })
}

fn supervise(
    args: &TrainArgs,
    run_id: &str,
    run_dir: &Path,
    model: sitecrew_ipc_schema::ModelDims,
    rdims: sitecrew_ipc_schema::RolloutDims,
    stop: &AtomicBool,
) -> Result<Value> {
    let ctx = IpcContext::new(run_id)?;
    let mut control = ControlPublisher::new(&ctx)?;
    let s = |v: &dyn ToString| v.to_string();
    let mut learner_args: Vec<String> = vec![
        "learner".into(),
        "--run".into(),
        run_id.into(),
        "--run-dir".into(),
        run_dir.display().to_string(),
        "--samples-per-update".into(),
        s(&args.samples_per_update),
        "--checkpoint-every".into(),
        s(&args.checkpoint_every),
        "--seed".into(),
        s(&args.seed),
        "--obs".into(),
        s(&model.obs),
        "--state".into(),
        s(&model.state),
        "--hidden".into(),
        s(&model.hidden),
        "--choices".into(),
        s(&model.choices),
        "--drive".into(),
        s(&model.drive),
        "--steps".into(),
        s(&rdims.steps),
        "--envs".into(),
        s(&rdims.envs),
        "--robots".into(),
        s(&rdims.robots),
        "--terms".into(),
        s(&rdims.terms),
    ];
    if let Some(p) = &args.ppo_config {
        learner_args.extend(["--ppo-config".into(), p.display().to_string()]);
    }
    // Labels of episodes.jsonl: the env's reward term names and, unless roles switch, the roles.
    learner_args.extend(["--term-names".into(), sitecrew_env::TERM_NAMES.join(",")]);
    let scenario = Scenario::load(&args.scenario)?;
    if !scenario.roles.switching {
        let roles: Vec<&str> = scenario.robots.iter().map(|r| r.role.name()).collect();
        learner_args.extend(["--roles".into(), roles.join(",")]);
    }
    let mut procs = vec![spawn("learner", &learner_args, &run_dir.join("learner.log"))?];
    for i in 0..args.actors {
        let a = vec![
            "actor".into(),
            "--run".into(),
            run_id.into(),
            "--actor-id".into(),
            s(&i),
            "--scenario".into(),
            args.scenario.clone(),
            "--envs".into(),
            s(&args.envs_per_actor),
            "--steps".into(),
            s(&args.steps_per_chunk),
            "--hidden".into(),
            s(&args.hidden),
            "--seed".into(),
            s(&(args.seed.wrapping_mul(1000) + i as u64)),
        ];
        procs.push(spawn(&format!("actor {i}"), &a, &run_dir.join(format!("actor-{i}.log")))?);
    }
    let start = Instant::now();
    let metrics_path = run_dir.join("metrics.jsonl");
    let mut reader: Option<BufReader<std::fs::File>> = None;
    let mut last: Option<Value> = None;
    let mut last_print = Instant::now();
    let outcome: Result<&'static str> = loop {
        if stop.load(Ordering::SeqCst) {
            break Ok("interrupted");
        }
        if let Some(p) = procs.iter_mut().find_map(|p| match p.child.try_wait() {
            Ok(Some(status)) => Some((p.name.clone(), status)),
            _ => None,
        }) {
            break Err(anyhow::anyhow!("the {} exited ({}) — see its log in {}", p.0, p.1, run_dir.display()));
        }
        if reader.is_none() {
            reader = std::fs::File::open(&metrics_path).ok().map(BufReader::new);
        }
        if let Some(r) = reader.as_mut() {
            let mut line = String::new();
            while r.read_line(&mut line).unwrap_or(0) > 0 {
                if let Ok(v) = serde_json::from_str::<Value>(&line)
                    && v.get("update").is_some()
                {
                    last = Some(v);
                }
                line.clear();
            }
        }
        if let Some(m) = &last {
            let updates = m["update"].as_u64().unwrap_or(0);
            let samples = m["samples"].as_u64().unwrap_or(0);
            let success = m["episodes"]["success_rate"].as_f64().unwrap_or(0.0);
            let window = m["episodes"]["window"].as_u64().unwrap_or(0);
            if last_print.elapsed() > Duration::from_secs(5) {
                last_print = Instant::now();
                eprintln!(
                    "update {updates:>5}  samples {samples:>10}  {:>8.0} samples/s  success {:>5.1}%  return {:>8.2}  episodes {}",
                    m["samples_per_s"].as_f64().unwrap_or(0.0),
                    100.0 * success,
                    m["episodes"]["mean_return"].as_f64().unwrap_or(0.0),
                    m["episodes"]["episodes"].as_u64().unwrap_or(0),
                );
            }
            if args.updates.is_some_and(|u| updates >= u) {
                break Ok("update budget reached");
            }
            if args.samples.is_some_and(|s| samples >= s) {
                break Ok("sample budget reached");
            }
            if args.target_success.is_some_and(|t| window >= 100 && success >= t) {
                break Ok("target success reached");
            }
            let logic = m["episodes"]["logic_max_rate"].as_f64().unwrap_or(0.0);
            if args.target_logic.is_some_and(|t| window >= 100 && logic >= t) {
                break Ok("target logic reached");
            }
        }
        if args.minutes.is_some_and(|m| start.elapsed().as_secs_f64() >= m * 60.0) {
            break Ok("time budget reached");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    // Stop the actors first (each finishes and sends its chunk), then the learner, which takes
    // in what they sent last before it exits.
    let (actors, learner): (Vec<&mut Proc>, Vec<&mut Proc>) = procs.iter_mut().partition(|p| p.name != "learner");
    stop_all(&mut control, actors, ALL_ACTORS);
    stop_all(&mut control, learner, LEARNER);
    let why = outcome?;
    let summary = last.map(|m| {
        json!({
            "why": why,
            "run": run_id,
            "run_dir": run_dir.display().to_string(),
            "updates": m["update"],
            "samples": m["samples"],
            "elapsed_s": start.elapsed().as_secs_f64(),
            "episodes": m["episodes"],
            "chunks": m["chunks"],
        })
    });
    Ok(summary.unwrap_or_else(|| json!({ "why": why, "run": run_id, "updates": 0 })))
}
