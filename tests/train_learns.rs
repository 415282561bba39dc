//! Learning, with real processes (one learner, two actors) on two cores:
//! - on `paper-simplified` (the paper's experiment, no action masking), within 5 minutes of wall
//!   time, the team's r_logic episode return is at its maximum — every task done, no choice out
//!   of order or without a task — in at least 90% of the last 100 episodes;
//! - on `default`, after 1,500 updates (about 5 minutes), the learned policy, run
//!   deterministically on 100 seeds it never trained on, succeeds in at least 80% of them and
//!   schedules faster than the greedy rule.
//!
//! The two share the two cores, so they take turns.

use crate::common;

use serde_json::Value;
use std::time::Instant;

/// `sitecrew eval` of `checkpoint` beside the baseline `policy` on 100 unseen seeds of the
/// default site: the learned row and the baseline's.
fn eval_beside(checkpoint: &std::path::Path, policy: &str) -> (Value, Value) {
    let (ok, out, err) = common::sitecrew(&[
        "eval",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--policy",
        policy,
        "--episodes",
        "100",
        "--seed",
        "900000",
        "--json",
    ]);
    assert!(ok, "eval failed: {err}");
    let rows: Vec<Value> =
        out.lines().filter(|l| l.starts_with('{')).map(|l| serde_json::from_str(l).unwrap()).collect();
    let row = |p: &str| rows.iter().find(|r| r["policy"] == p).cloned().unwrap_or_else(|| panic!("no {p} row: {out}"));
    (row("learned"), row(policy))
}

#[test]
fn default_site_is_learned_within_1500_updates_on_unseen_seeds() {
    let _cores = common::alone();
    let dir = common::run_dir("learns-default");
    let start = Instant::now();
    // A fixed budget, not a training-success target: training episodes reach 97% success within
    // 15 s, long before the policy run without sampling is as good. The budget counts updates,
    // not minutes, so that a slower machine trains as far: after 600 updates (2 minutes on the
    // 2-core boxes) one run in three stopped at 63–65% on unseen seeds, its robots parked a
    // few centimetres outside a goal's tolerance (the drive's σ still ≈ 0.6 there, the mean
    // command not yet precise); after 1,200, 88–98% in three runs (204–243 s).
    // (10 minutes is a backstop: the learning rate anneals over the budget that ends first.)
    let s =
        common::train(&["--actors", "2", "--updates", "1500", "--minutes", "10", "--run-dir", dir.to_str().unwrap()]);
    let trained = start.elapsed().as_secs_f64();
    assert_eq!(s["why"], "update budget reached", "took {trained:.0} s: {s}");
    let (learned, greedy) = eval_beside(&dir.join("latest.safetensors"), "greedy");
    let success = learned["success_rate"].as_f64().unwrap();
    assert!(success >= 0.8, "unseen-seed success {success} after {trained:.0} s: {learned}");
    let (mk, mk_greedy) =
        (learned["makespan_ratio_to_oracle"].as_f64().unwrap(), greedy["makespan_ratio_to_oracle"].as_f64().unwrap());
    assert!(mk < mk_greedy, "makespan {mk}× the oracle's, greedy {mk_greedy}×: {learned}");
    assert!(common::leftovers(s["run"].as_str().unwrap()).is_empty());
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn paper_simplified_schedule_is_learned_within_five_minutes() {
    let _cores = common::alone();
    let dir = common::run_dir("learns");
    let start = Instant::now();
    let s = common::train(&[
        "--scenario",
        "paper-simplified",
        "--actors",
        "2",
        "--minutes",
        "4.5",
        "--target-logic",
        "0.9",
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    let wall = start.elapsed().as_secs_f64();
    let e = &s["episodes"];
    assert_eq!(s["why"], "target logic reached", "not learned in time: {s}");
    assert!(wall < 300.0, "took {wall:.0} s");
    assert_eq!(e["window"], 100, "{s}");
    assert!(e["logic_max_rate"].as_f64().unwrap() >= 0.9, "{s}");
    // Random choices start far below: the first update's episodes broke the schedule.
    let first =
        common::json_lines(&dir.join("metrics.jsonl")).into_iter().find(|m| m["update"] == 1).expect("update 1");
    assert!(first["episodes"]["logic_max_rate"].as_f64().unwrap() < 0.5, "{first}");
    assert!(common::leftovers(s["run"].as_str().unwrap()).is_empty());
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn a_warm_start_clones_the_oracle_into_the_first_checkpoint() {
    let _cores = common::alone();
    let dir = common::run_dir("warm-start");
    // Shorter fits than the default 8,000 steps, to keep the test short (2 × 3 fits of ~7 s).
    let config = common::run_dir("warm-start-config").with_extension("toml");
    std::fs::write(&config, "[imitate]\nepisodes = 32\nsteps = 3000\n").unwrap();
    let s =
        common::train(&["--config", config.to_str().unwrap(), "--updates", "2", "--run-dir", dir.to_str().unwrap()]);
    assert_eq!(s["why"], "update budget reached", "{s}");
    let ws: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("imitation.json")).unwrap()).unwrap();
    let rounds = ws["rounds"].as_array().unwrap();
    assert_eq!(rounds[0]["recorded"]["kept"], 32, "the oracle finishes every default episode: {ws}");
    assert_eq!(rounds[1]["recorded"]["driver"], "clone", "{ws}");
    let end_of = |round: &Value| round["fit"].as_array().unwrap().last().unwrap().clone();
    // The critic fits the oracle's returns; the clone's own episodes (collisions among them)
    // are harder to predict.
    let fitted = end_of(&rounds[0]);
    assert!(fitted["explained_variance"].as_f64().unwrap() >= 0.9, "{fitted}");
    let last = end_of(rounds.last().unwrap());
    assert!(last["task_accuracy"].as_f64().unwrap() >= 0.95, "{last}");
    assert!(last["explained_variance"].as_f64().unwrap() >= 0.3, "{last}");
    let run: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).unwrap()).unwrap();
    assert_eq!(run["warm_start"]["episodes"], 32, "{run}");
    // The learner started from the clone: its first update is the clone's next version.
    let first = common::json_lines(&dir.join("metrics.jsonl")).into_iter().find(|m| m.get("update").is_some()).unwrap();
    assert_eq!(first["update"], 1, "{first}");
    // The clone alone, run deterministically on seeds it was never shown, finishes episodes that
    // a fresh network (the random policy's 0%) does not.
    let (learned, _) = eval_beside(&dir.join("checkpoint-000000.safetensors"), "random");
    let success = learned["success_rate"].as_f64().unwrap();
    assert!(success >= 0.2, "the clone's unseen-seed success is {success}: {learned}");
    assert!(common::leftovers(s["run"].as_str().unwrap()).is_empty());
    // A warm start needs a fresh run directory.
    let (ok, _, err) =
        common::sitecrew(&["train", "--imitate-episodes", "4", "--updates", "1", "--run-dir", dir.to_str().unwrap()]);
    assert!(!ok && err.contains("fresh run directory"), "{err}");
    std::fs::remove_dir_all(dir).ok();
    std::fs::remove_file(config).ok();
}
