//! # sitecrew
//!
//! The command users run: it trains (`train` starts one learner and N actor processes that talk
//! over iceoryx2 shared memory), lists scenarios, evaluates the baselines and learned checkpoints,
//! renders an episode as SVG, plots a run's training curves and benchmarks; `join` brings the
//! actors of another host into a run (`train --listen`). The actor, learner and bridge processes
//! are this same binary started with the hidden `actor`, `learner` and `bridge` subcommands.
//!
//! It receives command-line arguments and scenario files, and produces tables or JSON on stdout
//! and pictures on disk.

mod bench;
mod ci;
mod config;
mod eval;
mod imitate;
mod join;
mod learned;
mod ops;
mod plot;
mod render;
mod spawn;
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
    /// List the embedded scenarios, or draw a new random site (`scenarios new`).
    Scenarios {
        #[command(subcommand)]
        what: Option<ScenariosWhat>,
    },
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
    /// Run actors on this host for a run whose learner is on another (`train --listen`).
    Join(join::JoinArgs),
    /// Show a run's processes, policy versions and rates.
    Status(ops::StatusArgs),
    /// Add or remove actor processes of a running training.
    Scale(ops::ScaleArgs),
    /// Publish a checkpoint's policy into a running training's actors.
    Swap(ops::SwapArgs),
    /// An actor process (started by `train`).
    #[command(hide = true)]
    Actor(sitecrew_actor::ActorArgs),
    /// One side of the bridge between hosts (started by `train --listen` and `join`).
    #[command(hide = true)]
    Bridge {
        #[command(subcommand)]
        side: join::BridgeCmd,
    },
    /// The learner process (started by `train`).
    #[command(hide = true)]
    Learner(sitecrew_learner::args::LearnerArgs),
}

fn main() {
    // Output piped into `head` and the like: end quietly when the reader goes away, as Unix
    // tools do, instead of panicking on the broken pipe.
    // SAFETY: setting a signal's disposition to its default before any thread is started.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    let cli = Cli::parse();
    // Zenoh's own log stays quiet (its failures come back as our errors, with its message),
    // except, on the learner's side of the bridge, the handshake failures it logs at debug: a
    // host that presented a wrong key.
    let default_filter = match &cli.command {
        Command::Bridge { side: join::BridgeCmd::Listen(_) } => {
            "warn,zenoh=off,zenoh_transport=off,zenoh_transport::unicast::establishment::accept=debug"
        }
        _ => "warn,zenoh=off,zenoh_transport=off",
    };
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_filter)))
        .with_writer(std::io::stderr)
        .init();
    if let Err(err) = run(cli) {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}

/// `sitecrew scenarios` subcommands.
#[derive(Subcommand)]
enum ScenariosWhat {
    /// Write a random valid site that the oracle solves (≥ 99% of 200 seeded episodes).
    New(NewSiteArgs),
}

/// Arguments of `sitecrew scenarios new`.
#[derive(clap::Args)]
struct NewSiteArgs {
    /// Seed of the drawing (the next seeds are tried until the oracle solves the site).
    #[arg(long)]
    seed: u64,
    /// Robots: one of each role, then deliverymen, bricklayers and inspectors in turn (3..=12).
    #[arg(long, default_value_t = 4)]
    robots: usize,
    /// Bricks (1..=16).
    #[arg(long, default_value_t = 2)]
    bricks: u32,
    /// Moving obstacles: a walking worker, then forklifts (0..=3).
    #[arg(long, default_value_t = 1)]
    moving: usize,
    /// Where to write the TOML (stdout without it).
    #[arg(long)]
    out: Option<std::path::PathBuf>,
}

fn new_site(args: NewSiteArgs) -> Result<()> {
    use anyhow::Context;
    let spec = sitecrew_env::generate::SiteSpec { robots: args.robots, bricks: args.bricks, moving: args.moving };
    let (text, seed, rate) = sitecrew_env::generate::solvable_site(args.seed, spec, 200, 0.99, 50)?;
    match &args.out {
        Some(path) => {
            std::fs::write(path, &text).with_context(|| format!("cannot write {}", path.display()))?;
            eprintln!(
                "wrote {} (drawn from seed {seed}; the oracle solves {:.0}% of 200 episodes)",
                path.display(),
                100.0 * rate
            );
        }
        None => print!("{text}"),
    }
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Scenarios { what: Some(ScenariosWhat::New(args)) } => new_site(args),
        Command::Scenarios { what: None } => {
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
        Command::Join(args) => join::join(args),
        Command::Bridge { side } => join::bridge(side),
        Command::Status(args) => ops::status(args),
        Command::Scale(args) => ops::scale(args),
        Command::Swap(args) => ops::swap(args),
        Command::Actor(args) => {
            let report = sitecrew_actor::process::run(&args)?;
            println!("{}", report.json(&args));
            Ok(())
        }
        Command::Learner(args) => match sitecrew_learner::process::run(&args) {
            Err(e @ sitecrew_learner::LearnerError::Device(_)) => {
                eprintln!("error: {e}");
                std::process::exit(sitecrew_learner::device::EXIT_DEVICE);
            }
            other => Ok(other?),
        },
    }
}
