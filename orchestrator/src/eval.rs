//! `sitecrew eval`: run policies on fixed seeds and report success, makespan, distance, idle time,
//! collisions, logic violations and returns, as a table or as one JSON object per policy.
//!
//! With `--checkpoint`, the learned policy runs beside the baselines on the same seeds, and every
//! policy's makespan and distance are compared with the oracle's seed by seed
//! ([`add_oracle_ratios`]). Every rate and mean comes with its 95% confidence interval (`…_ci`:
//! Wilson for rates, percentile bootstrap for means; see [`crate::ci`]).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::{Map, Value, json};
use sitecrew_env::metrics::COLLISION_KINDS;
use sitecrew_env::policy::{self, BASELINES};
use sitecrew_env::{EpisodeMetrics, Scenario, TERM_NAMES};

/// Arguments of `sitecrew eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// Policy to evaluate: random, greedy or oracle; repeat it, or give `all`, for several
    /// (default: oracle, or all of them when --checkpoint is given).
    #[arg(long)]
    policy: Vec<String>,
    /// A training checkpoint (`runs/<run>/latest.safetensors`): evaluate the learned policy beside the
    /// baselines (the oracle always runs with it: the ratios refer to it).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Embedded scenario name or path to a scenario TOML file (default: the checkpoint's run's
    /// scenario, from the `run.json` beside it, else `default`).
    #[arg(long)]
    scenario: Option<String>,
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
    let scenario = Scenario::load(&scenario_arg(args.scenario.as_deref(), args.checkpoint.as_deref())?)?;
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    let mut names: Vec<String> = Vec::new();
    let requested = match (args.policy.is_empty(), &args.checkpoint) {
        (true, None) => vec!["oracle".to_string()],
        (true, Some(_)) => vec!["all".to_string()],
        (false, _) => args.policy.clone(),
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
    if args.checkpoint.is_some() && !names.iter().any(|n| n == "oracle") {
        names.push("oracle".to_string());
    }
    let mut seen = std::collections::HashSet::new();
    names.retain(|n| seen.insert(n.clone()));
    let mut rows = Vec::new();
    let mut runs: Vec<Vec<EpisodeMetrics>> = Vec::new();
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
        runs.push(episodes);
    }
    for name in &names {
        let episodes = policy::run_episodes(&scenario, args.seed..args.seed + args.episodes, &|seed| {
            policy::baseline(name, seed).expect("name checked above")
        })?;
        rows.push(summarize(name, &scenario, &episodes));
        runs.push(episodes);
    }
    if let Some(k) = rows.iter().position(|r| r["policy"] == "oracle") {
        let oracle = runs[k].clone();
        for (row, eps) in rows.iter_mut().zip(&runs) {
            add_oracle_ratios(row, eps, &oracle);
        }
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

/// The scenario to evaluate a checkpoint on: `--scenario` when given, else the scenario its run was
/// trained on (`scenario_arg` in the `run.json` beside the checkpoint), else `default`.
pub fn scenario_arg(given: Option<&str>, checkpoint: Option<&Path>) -> Result<String> {
    if let Some(s) = given {
        return Ok(s.to_string());
    }
    let Some(ckpt) = checkpoint else { return Ok("default".to_string()) };
    let config = ckpt.parent().unwrap_or(Path::new(".")).join("run.json");
    if !config.exists() {
        return Ok("default".to_string());
    }
    let text = std::fs::read_to_string(&config).with_context(|| format!("cannot read {}", config.display()))?;
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not a run configuration", config.display()))?;
    let Some(s) = v.get("scenario_arg").and_then(Value::as_str) else {
        bail!("{}: no string `scenario_arg` (give --scenario)", config.display());
    };
    eprintln!("scenario `{s}` (from {}; --scenario overrides it)", config.display());
    Ok(s.to_string())
}

/// Adds `makespan_ratio_to_oracle` and `distance_ratio_to_oracle` to a policy's summary: the mean
/// over the seeds where both it and the oracle succeeded of its makespan (metres driven) over the
/// oracle's on the same seed, `null` when there is no such seed; and `ratio_to_oracle_episodes`,
/// the number of those seeds.
pub fn add_oracle_ratios(row: &mut Value, eps: &[EpisodeMetrics], oracle: &[EpisodeMetrics]) {
    let both: Vec<(&EpisodeMetrics, &EpisodeMetrics)> =
        eps.iter().zip(oracle).filter(|(m, o)| m.success() && o.success()).collect();
    let ratios = |f: &dyn Fn(&EpisodeMetrics) -> f32| -> Vec<f64> {
        both.iter().filter(|(_, o)| f(o) > 0.0).map(|(m, o)| f(m) as f64 / f(o) as f64).collect()
    };
    for (key, rs) in [
        ("makespan_ratio_to_oracle", ratios(&|m| m.makespan_s)),
        ("distance_ratio_to_oracle", ratios(&|m| m.distance_m)),
    ] {
        row[key] = if rs.is_empty() { Value::Null } else { json!(mean(rs.iter().copied())) };
        row[format!("{key}_ci")] = mean_ci(&rs);
    }
    row["ratio_to_oracle_episodes"] = json!(both.len());
}

/// `[lo, hi]` of the 95% bootstrap interval of the mean, `null` without values.
fn mean_ci(xs: &[f64]) -> Value {
    crate::ci::bootstrap_mean(xs).map_or(Value::Null, |(lo, hi)| json!([lo, hi]))
}

/// `[lo, hi]` of the 95% Wilson interval of `k` in `n`.
fn rate_ci(k: usize, n: usize) -> Value {
    let (lo, hi) = crate::ci::wilson(k, n);
    json!([lo, hi])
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
    let of = |f: &dyn Fn(&EpisodeMetrics) -> f64| -> Vec<f64> { eps.iter().map(f).collect() };
    let collided = eps.iter().filter(|m| m.collision_count() > 0).count();
    let makespan_success: Vec<f64> = success.iter().map(|m| m.makespan_s as f64).collect();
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
        "success_rate_ci": rate_ci(success.len(), eps.len()),
        "collision_rate": collided as f64 / n,
        "collision_rate_ci": rate_ci(collided, eps.len()),
        "mean_makespan_s": mean(eps.iter().map(|m| m.makespan_s as f64)),
        "mean_makespan_s_ci": mean_ci(&of(&|m| m.makespan_s as f64)),
        "mean_makespan_success_s": if success.is_empty() { Value::Null } else { json!(mean(makespan_success.iter().copied())) },
        "mean_makespan_success_s_ci": mean_ci(&makespan_success),
        "mean_distance_m": mean(eps.iter().map(|m| m.distance_m as f64)),
        "mean_distance_m_ci": mean_ci(&of(&|m| m.distance_m as f64)),
        "mean_contacts": mean(eps.iter().map(|m| m.collision_count() as f64)),
        "mean_contacts_ci": mean_ci(&of(&|m| m.collision_count() as f64)),
        "mean_idle_distance_m": mean(eps.iter().map(|m| m.idle_distance_m as f64)),
        "distance_ratio_to_shortest": mean(eps.iter().map(|m| m.distance_ratio() as f64)),
        "idle_fraction": mean(eps.iter().map(|m| m.idle_fraction as f64)),
        "tasks_done_fraction": mean(eps.iter().map(|m| m.tasks_done as f64 / m.tasks_total.max(1) as f64)),
        "collisions": collisions,
        "logic_violations": eps.iter().map(|m| m.logic_violations() as u64).sum::<u64>(),
        "protective_stops": eps.iter().map(|m| m.protective_stops as u64).sum::<u64>(),
        "lane_gate_stops": eps.iter().map(|m| m.lane_gate_stops as u64).sum::<u64>(),
        "mean_return": mean(eps.iter().map(|m| m.team_return() as f64)),
        "mean_return_ci": mean_ci(&of(&|m| m.team_return() as f64)),
        "mean_return_terms": terms,
        "mean_return_terms_per_robot": per_robot,
    })
}

fn print_table(scenario: &str, episodes: u64, rows: &[Value]) {
    println!("scenario {scenario}, {episodes} episodes");
    let with_ratios = rows.iter().any(|r| r.get("makespan_ratio_to_oracle").is_some());
    let ratio = |v: &Value| v.as_f64().map_or("—".to_string(), |x| format!("{x:.2}"));
    print!(
        "{:<8} {:>8} {:>9} {:>10} {:>10} {:>7} {:>6} {:>10} {:>9} {:>11}",
        "policy",
        "success",
        "collided",
        "makespan",
        "distance",
        "d/short",
        "idle",
        "violations",
        "return",
        "col r/w/o/m"
    );
    println!("{}", if with_ratios { format!(" {:>9} {:>9}", "mk/oracle", "d/oracle") } else { String::new() });
    for r in rows {
        let kinds: Vec<String> =
            COLLISION_KINDS.iter().map(|k| r["collisions"][k].as_u64().unwrap_or(0).to_string()).collect();
        print!(
            "{:<8} {:>7.1}% {:>8.1}% {:>9.1}s {:>9.1}m {:>7.2} {:>5.0}% {:>10} {:>9.2} {:>11}",
            r["policy"].as_str().unwrap_or(""),
            100.0 * r["success_rate"].as_f64().unwrap_or(0.0),
            100.0 * r["collision_rate"].as_f64().unwrap_or(0.0),
            r["mean_makespan_s"].as_f64().unwrap_or(0.0),
            r["mean_distance_m"].as_f64().unwrap_or(0.0),
            r["distance_ratio_to_shortest"].as_f64().unwrap_or(0.0),
            100.0 * r["idle_fraction"].as_f64().unwrap_or(0.0),
            r["logic_violations"].as_u64().unwrap_or(0),
            r["mean_return"].as_f64().unwrap_or(0.0),
            kinds.join("/"),
        );
        if with_ratios {
            print!(" {:>9} {:>9}", ratio(&r["makespan_ratio_to_oracle"]), ratio(&r["distance_ratio_to_oracle"]));
        }
        println!();
    }
    if with_ratios {
        println!("mk/oracle, d/oracle: makespan and distance over the oracle's, on the seeds both succeeded");
    }
    println!("95% confidence intervals (Wilson for rates, bootstrap for means):");
    let ci = |v: &Value, scale: f64, digits: usize| match (
        v.get(0).and_then(Value::as_f64),
        v.get(1).and_then(Value::as_f64),
    ) {
        (Some(lo), Some(hi)) => format!("{:.*}–{:.*}", digits, lo * scale, digits, hi * scale),
        _ => "—".to_string(),
    };
    print!(
        "{:<8} {:>13} {:>13} {:>13} {:>11} {:>15}",
        "policy", "success %", "collided %", "makespan s", "distance m", "return"
    );
    println!("{}", if with_ratios { format!(" {:>11} {:>11}", "mk/oracle", "d/oracle") } else { String::new() });
    for r in rows {
        print!(
            "{:<8} {:>13} {:>13} {:>13} {:>11} {:>15}",
            r["policy"].as_str().unwrap_or(""),
            ci(&r["success_rate_ci"], 100.0, 1),
            ci(&r["collision_rate_ci"], 100.0, 1),
            ci(&r["mean_makespan_s_ci"], 1.0, 1),
            ci(&r["mean_distance_m_ci"], 1.0, 1),
            ci(&r["mean_return_ci"], 1.0, 2),
        );
        if with_ratios {
            print!(
                " {:>11} {:>11}",
                ci(&r["makespan_ratio_to_oracle_ci"], 1.0, 2),
                ci(&r["distance_ratio_to_oracle_ci"], 1.0, 2)
            );
        }
        println!();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sitecrew_env::EndReason;

    fn ep(end: EndReason, makespan_s: f32, distance_m: f32) -> EpisodeMetrics {
        EpisodeMetrics { end, makespan_s, distance_m, ..EpisodeMetrics::default() }
    }

    #[test]
    fn ratios_pair_the_seeds_both_policies_solved() {
        let oracle =
            [ep(EndReason::Done, 10.0, 4.0), ep(EndReason::Done, 20.0, 8.0), ep(EndReason::Timeout, 120.0, 9.0)];
        // Seed 0: 1.5× and 2×; seed 1 failed here, seed 2 failed for the oracle: neither counts.
        let mine = [ep(EndReason::Done, 15.0, 8.0), ep(EndReason::Collision, 5.0, 1.0), ep(EndReason::Done, 30.0, 3.0)];
        let mut row = json!({});
        add_oracle_ratios(&mut row, &mine, &oracle);
        assert_eq!(row["makespan_ratio_to_oracle"], 1.5);
        assert_eq!(row["distance_ratio_to_oracle"], 2.0);
        assert_eq!(row["makespan_ratio_to_oracle_ci"], json!([1.5, 1.5]));
        assert_eq!(row["ratio_to_oracle_episodes"], 1);
        add_oracle_ratios(&mut row, &oracle, &oracle);
        assert_eq!(row["makespan_ratio_to_oracle"], 1.0);
        assert_eq!(row["ratio_to_oracle_episodes"], 2);
        let failed: Vec<EpisodeMetrics> = (0..3).map(|_| ep(EndReason::Timeout, 120.0, 1.0)).collect();
        add_oracle_ratios(&mut row, &failed, &oracle);
        assert!(row["makespan_ratio_to_oracle"].is_null() && row["distance_ratio_to_oracle"].is_null());
        assert!(row["makespan_ratio_to_oracle_ci"].is_null());
        assert_eq!(row["ratio_to_oracle_episodes"], 0);
    }

    #[test]
    fn summaries_carry_intervals_around_their_estimates() {
        let scenario = Scenario::embedded("default").unwrap();
        let eps: Vec<EpisodeMetrics> = (0..40)
            .map(|i| {
                let (end, makespan_s, distance_m) = if i % 4 == 0 {
                    (EndReason::Collision, 120.0, 3.0)
                } else {
                    (EndReason::Done, 30.0 + i as f32, 10.0)
                };
                let mut m = EpisodeMetrics { end, makespan_s, distance_m, ..EpisodeMetrics::new(3, 3) };
                m.robot_terms[0][0] = i as f32;
                m
            })
            .collect();
        let row = summarize("x", &scenario, &eps);
        for (est, ci) in [
            ("success_rate", "success_rate_ci"),
            ("collision_rate", "collision_rate_ci"),
            ("mean_makespan_s", "mean_makespan_s_ci"),
            ("mean_distance_m", "mean_distance_m_ci"),
            ("mean_return", "mean_return_ci"),
        ] {
            let (v, lo, hi) = (row[est].as_f64().unwrap(), row[ci][0].as_f64().unwrap(), row[ci][1].as_f64().unwrap());
            assert!(lo <= v && v <= hi && lo < hi, "{est}: {v} not in [{lo}, {hi}]");
        }
        assert_eq!(row["success_rate"], 0.75);
    }

    #[test]
    fn the_scenario_of_a_checkpoint_comes_from_its_run() {
        let dir = std::env::temp_dir().join(format!("sitecrew-eval-scenario-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ckpt = dir.join("latest.safetensors");
        assert_eq!(scenario_arg(None, Some(&ckpt)).unwrap(), "default");
        assert_eq!(scenario_arg(Some("site-large"), Some(&ckpt)).unwrap(), "site-large");
        std::fs::write(dir.join("run.json"), r#"{"scenario_arg": "paper-simplified"}"#).unwrap();
        assert_eq!(scenario_arg(None, Some(&ckpt)).unwrap(), "paper-simplified");
        std::fs::write(dir.join("run.json"), "{").unwrap();
        let err = format!("{:#}", scenario_arg(None, Some(&ckpt)).unwrap_err());
        assert!(err.contains("run.json"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
