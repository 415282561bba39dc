//! `sitecrew bench`: throughput measurements.
//!
//! - `bench env`: agent-steps per second of the simulator with random actions. Every thread steps
//!   its own [`VecEnv`] of `--envs` environments (threads over environments); the figure is the
//!   median over `--repeats` timed windows of all threads together.
//! - `bench learner`: PPO sample-passes per second (batch × epochs ÷ update time) of the learner's
//!   update for given network shapes, median over runs.
//! - `bench train`: the whole training loop (`sitecrew train` with real processes) for a while,
//!   reporting env frames per second consumed by the learner.

use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use serde_json::json;
use sitecrew_env::policy::Policy;
use sitecrew_env::policy::random::RandomPolicy;
use sitecrew_env::{Actions, Buffers, Scenario, VecEnv};

/// What to measure.
#[derive(Subcommand)]
pub enum BenchWhat {
    /// Agent-steps per second of the simulator with random actions, threads over envs.
    Env(EnvBenchArgs),
    /// PPO sample-passes per second of the learner's update.
    Learner(LearnerBenchArgs),
    /// Env frames per second of the whole training loop (real processes).
    Train(TrainBenchArgs),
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

/// Runs `sitecrew bench`.
pub fn run(what: BenchWhat) -> Result<()> {
    match what {
        BenchWhat::Env(args) => bench_env(args),
        BenchWhat::Learner(args) => bench_learner(args),
        BenchWhat::Train(args) => bench_train(args),
    }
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
    let r = sitecrew_learner::ppo::bench_update(dims, args.batch, args.epochs, args.minibatches, args.runs)?;
    if args.json {
        let mut v = serde_json::to_value(&r)?;
        v["bench"] = json!("learner");
        println!("{}", serde_json::to_string(&v)?);
    } else {
        println!(
            "learner: {:.0} sample-passes/s, {:.1} ms per update (median of {}), batch {} × {} epochs × {} minibatches",
            r.sample_passes_per_s, r.update_ms_p50, args.runs, args.batch, args.epochs, args.minibatches
        );
    }
    Ok(())
}

fn bench_train(args: TrainBenchArgs) -> Result<()> {
    if !args.seconds.is_finite() || args.seconds <= 0.0 {
        bail!("--seconds must be positive");
    }
    let dir = std::env::temp_dir().join(format!("sitecrew-bench-train-{}", std::process::id()));
    let train = crate::train::TrainArgs::parse_defaults(&args.scenario, args.actors, args.seconds / 60.0, dir.clone());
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
        "seconds": elapsed,
        "samples": samples,
        "robot_steps_per_s": samples / elapsed,
        "frames_per_s": frames_per_s,
        "updates": summary["updates"],
        "chunks": summary["chunks"],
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
