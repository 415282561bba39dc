//! Learning, with real processes (one learner, two actors) on two cores: on `paper-simplified`
//! (the paper's experiment, no action masking), within 5 minutes of wall time, the team's r_logic
//! episode return is at its maximum — every task done, no choice out of order or without a task —
//! in at least 90% of the last 100 episodes.

mod common;

use std::time::Instant;

#[test]
fn paper_simplified_schedule_is_learned_within_five_minutes() {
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
