//! # sitecrew
//!
//! The command users run: it trains (`train` starts one learner and N actor processes that talk
//! over iceoryx2 shared memory), lists scenarios, evaluates the baselines and learned checkpoints,
//! renders an episode as SVG, plots a run's training curves and benchmarks. The actor and learner processes are this same binary started
//! with the hidden `actor` and `learner` subcommands.
//!
//! It receives command-line arguments and scenario files, and produces tables or JSON on stdout
//! and pictures on disk.

mod bench;
mod ci;
mod config;
mod eval;
mod learned;
mod ops;
mod plot;
mod render;
mod train;

use anyhow::Result;
use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

/// Train and evaluate teams of construction robots (bricklayer, deliveryman, inspector).
#[derive(Parser)]
#[command(name = "sitecrew", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the embedded scenarios.
    Scenarios,
    /// Evaluate baselines, or a training checkpoint beside them, on fixed seeds.
    Eval(eval::EvalArgs),
    /// Run one episode (of a baseline or a checkpoint) and draw it as an SVG picture.
    Render(render::RenderArgs),
    /// Draw a training run's curves and the paper's Fig. 3 from its run directory.
    Plot(plot::PlotArgs),
    /// Measure throughput.
    Bench {
        #[command(subcommand)]
        what: bench::BenchWhat,
    },
    /// Train a policy: one learner and N actor processes over iceoryx2 shared memory.
    Train(train::TrainArgs),
    /// Show a run's processes, policy versions and rates.
    Status(ops::StatusArgs),
    /// Add or remove actor processes of a running training.
    Scale(ops::ScaleArgs),
    /// Publish a checkpoint's policy into a running training's actors.
    Swap(ops::SwapArgs),
    /// An actor process (started by `train`).
    #[command(hide = true)]
    Actor(sitecrew_actor::ActorArgs),
    /// The learner process (started by `train`).
    #[command(hide = true)]
    Learner(sitecrew_learner::process::LearnerArgs),
}

fn main() {
    // Output piped into `head` and the like: end quietly when the reader goes away, as Unix
    // tools do, instead of panicking on the broken pipe.
    // SAFETY: setting a signal's disposition to its default before any thread is started.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn")))
        .with_writer(std::io::stderr)
        .init();
    if let Err(err) = run(Cli::parse()) {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Scenarios => {
            for (name, _) in sitecrew_env::config::EMBEDDED {
                let s = sitecrew_env::Scenario::embedded(name)?;
                let obstacles = s.site.obstacles.len();
                let moving = s.site.moving_obstacles.len();
                println!(
                    "{name:<18} {} robots, {} bricks, {obstacles} obstacles, {moving} moving — {}",
                    s.robots.len(),
                    s.schedule.bricks,
                    s.description
                );
            }
            Ok(())
        }
        Command::Eval(args) => eval::run(args),
        Command::Render(args) => render::run(args),
        Command::Plot(args) => plot::run(args),
        Command::Bench { what } => bench::run(what),
        Command::Train(args) => train::run(args),
        Command::Status(args) => ops::status(args),
        Command::Scale(args) => ops::scale(args),
        Command::Swap(args) => ops::swap(args),
        Command::Actor(args) => {
            let report = sitecrew_actor::process::run(&args)?;
            println!("{}", report.json(&args));
            Ok(())
        }
        Command::Learner(args) => Ok(sitecrew_learner::process::run(&args)?),
    }
}
