//! Times `Ppo::update` for the benchmark's shapes and prints a JSON line.
//!
//! `cargo run --release -p sitecrew-learner --example bench_update [-- RUNS]`
//!
//! Actor 48→64→64→(8 + 2), critic 96→64→64→1, ReLU, batch 8192, 10 epochs × 4 minibatches.

use sitecrew_ipc_schema::ModelDims;
use sitecrew_learner::bench::bench_update;
use sitecrew_learner::device::DeviceChoice;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let runs = match std::env::args().nth(1) {
        Some(a) => a.parse::<usize>()?,
        None => 7,
    };
    let dims = ModelDims { obs: 48, state: 96, hidden: 64, choices: 8, drive: 2 };
    let r = bench_update(dims, 8192, 10, 4, runs, DeviceChoice::Cpu, None)?;
    println!("{}", serde_json::to_string(&r)?);
    Ok(())
}
