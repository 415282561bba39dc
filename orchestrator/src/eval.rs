//! `sitecrew eval`: run policies on fixed seeds and report success, makespan, distance, idle time,
//! collisions, logic violations and returns, as a table or as one JSON object per policy.

use anyhow::{Result, bail};
use clap::Args;
use serde_json::{Map, Value, json};
use sitecrew_env::metrics::COLLISION_KINDS;
use sitecrew_env::policy::{self, BASELINES};
use sitecrew_env::{EpisodeMetrics, Scenario, TERM_NAMES};

/// Arguments of `sitecrew eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// Policy to evaluate: random, greedy or oracle; repeat it, or give `all`, for several
    /// (default: oracle, or none when --checkpoint is given).
    #[arg(long)]
    policy: Vec<String>,
    /// A training checkpoint (`runs/<run>/latest.safetensors`): evaluate the learned policy too.
    #[arg(long)]
    checkpoint: Option<std::path::PathBuf>,
    /// Embedded scenario name or path to a scenario TOML file.
    #[arg(long, default_value = "default")]
    scenario: String,
    /// Number of episodes; episode k uses seed `seed + k`.
    #[arg(long, default_value_t = 100)]
    episodes: u64,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// One JSON object per policy on stdout instead of a table.
    #[arg(long)]
    json: bool,
}

/// Runs `sitecrew eval`.
pub fn run(args: EvalArgs) -> Result<()> {
    let scenario = Scenario::load(&args.scenario)?;
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let mut names: Vec<String> = Vec::new();
    let requested = if args.policy.is_empty() && args.checkpoint.is_none() {
        vec!["oracle".to_string()]
    } else {
        args.policy.clone()
    };
    for p in &requested {
        for name in p.split(',') {
            match name {
                "all" => names.extend(BASELINES.iter().map(|s| s.to_string())),
                n if BASELINES.contains(&n) => names.push(n.to_string()),
                n => bail!("unknown policy `{n}`: expected one of {} (or all)", BASELINES.join(", ")),
            }
        }
    }
    let mut rows = Vec::new();
    if let Some(path) = &args.checkpoint {
        let ckpt = std::sync::Arc::new(crate::learned::Checkpoint::load(path)?);
        ckpt.check_fits(&scenario)?;
        let episodes = policy::run_episodes(&scenario, args.seed..args.seed + args.episodes, &|_| {
            Box::new(crate::learned::LearnedPolicy::new(ckpt.clone()))
        })?;
        let mut row = summarize("learned", &scenario, &episodes);
        row["checkpoint"] = serde_json::json!(path.display().to_string());
        row["policy_version"] = serde_json::json!(ckpt.version);
        rows.push(row);
    }
    for name in &names {
        let episodes = policy::run_episodes(&scenario, args.seed..args.seed + args.episodes, &|seed| {
            policy::baseline(name, seed).expect("name checked above")
        })?;
        rows.push(summarize(name, &scenario, &episodes));
    }
    if args.json {
        for row in &rows {
            println!("{}", serde_json::to_string(row)?);
        }
    } else {
        print_table(&scenario.name, args.episodes, &rows);
    }
    Ok(())
}

fn mean(xs: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { 0.0 } else { s / n as f64 }
}

/// The JSON summary of a policy's episodes (the keys `sitecrew eval --json` promises).
pub fn summarize(policy: &str, scenario: &Scenario, eps: &[EpisodeMetrics]) -> Value {
    let n = eps.len() as f64;
    let success: Vec<&EpisodeMetrics> = eps.iter().filter(|m| m.success()).collect();
    let mut collisions = Map::new();
    for (k, name) in COLLISION_KINDS.iter().enumerate() {
        collisions.insert(name.to_string(), json!(eps.iter().map(|m| m.collisions[k] as u64).sum::<u64>()));
    }
    let mut terms = Map::new();
    for (k, name) in TERM_NAMES.iter().enumerate() {
        terms.insert(name.to_string(), json!(mean(eps.iter().map(|m| m.team_terms()[k] as f64))));
    }
    let robots = scenario.robots.len();
    let per_robot: Vec<Value> = (0..robots)
        .map(|i| {
            let mut t = Map::new();
            for (k, name) in TERM_NAMES.iter().enumerate() {
                t.insert(name.to_string(), json!(mean(eps.iter().map(|m| m.robot_terms[i][k] as f64))));
            }
            Value::Object(t)
        })
        .collect();
    json!({
        "policy": policy,
        "scenario": scenario.name,
        "episodes": eps.len(),
        "success_rate": success.len() as f64 / n,
        "collision_rate": eps.iter().filter(|m| m.collision_count() > 0).count() as f64 / n,
        "mean_makespan_s": mean(eps.iter().map(|m| m.makespan_s as f64)),
        "mean_makespan_success_s": if success.is_empty() { Value::Null } else { json!(mean(success.iter().map(|m| m.makespan_s as f64))) },
        "mean_distance_m": mean(eps.iter().map(|m| m.distance_m as f64)),
        "distance_ratio_to_shortest": mean(eps.iter().map(|m| m.distance_ratio() as f64)),
        "idle_fraction": mean(eps.iter().map(|m| m.idle_fraction as f64)),
        "tasks_done_fraction": mean(eps.iter().map(|m| m.tasks_done as f64 / m.tasks_total.max(1) as f64)),
        "collisions": collisions,
        "logic_violations": eps.iter().map(|m| m.logic_violations() as u64).sum::<u64>(),
        "mean_return": mean(eps.iter().map(|m| m.team_return() as f64)),
        "mean_return_terms": terms,
        "mean_return_terms_per_robot": per_robot,
    })
}

fn print_table(scenario: &str, episodes: u64, rows: &[Value]) {
    println!("scenario {scenario}, {episodes} episodes");
    println!(
        "{:<8} {:>8} {:>9} {:>10} {:>10} {:>7} {:>6} {:>10} {:>9}",
        "policy", "success", "collided", "makespan", "distance", "ratio", "idle", "violations", "return"
    );
    for r in rows {
        println!(
            "{:<8} {:>7.1}% {:>8.1}% {:>9.1}s {:>9.1}m {:>7.2} {:>5.0}% {:>10} {:>9.2}",
            r["policy"].as_str().unwrap_or(""),
            100.0 * r["success_rate"].as_f64().unwrap_or(0.0),
            100.0 * r["collision_rate"].as_f64().unwrap_or(0.0),
            r["mean_makespan_s"].as_f64().unwrap_or(0.0),
            r["mean_distance_m"].as_f64().unwrap_or(0.0),
            r["distance_ratio_to_shortest"].as_f64().unwrap_or(0.0),
            100.0 * r["idle_fraction"].as_f64().unwrap_or(0.0),
            r["logic_violations"].as_u64().unwrap_or(0),
            r["mean_return"].as_f64().unwrap_or(0.0),
        );
    }
}
