//! `sitecrew-actor`: one actor process (usually started by `sitecrew train`).

use clap::Parser;
use tracing_subscriber::EnvFilter;

/// Step environments, act with the latest weights, stream rollouts to the learner.
#[derive(Parser)]
#[command(name = "sitecrew-actor", version)]
struct Cli {
    #[command(flatten)]
    args: sitecrew_actor::ActorArgs,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn")))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let report = sitecrew_actor::process::run(&cli.args)?;
    println!("{}", report.json(&cli.args));
    Ok(())
}
