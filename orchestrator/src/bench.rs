//! `sitecrew bench`: throughput measurements.
//!
//! `bench env`: agent-steps per second of the simulator with random actions. Every thread steps
//! its own [`VecEnv`] of `--envs` environments (threads over environments); the figure is the
//! median over `--repeats` timed windows of all threads together.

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
