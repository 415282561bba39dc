//! Chaos, with real processes on two cores: while `paper-simplified` trains, a random actor is
//! SIGKILLed every 2 s for 30 s. The supervisor restarts each within 1 s (as a new incarnation),
//! the learner never waits more than 1 s for its chunks, no torn or duplicated chunk is accepted,
//! and the policy ends as good as a run with the same budget and no kills was after as many
//! updates (tolerance below). A killed actor's episodes in progress are lost and its successor
//! begins all of its environments afresh; and under a budget in minutes the learning rate
//! anneals over wall time, so the run slowed by kills is later in its schedule at any update.
//! What is asserted is that the run has caught up by the end of the budget; what the kills cost
//! an update while they last is measured on unseen seeds by `scripts/kill_study.py`.

use crate::common;

use std::time::{Duration, Instant};

/// Budget of both runs: the 30 s of kills and as long again, so that both runs reach the flat
/// end of paper-simplified's curve. At 36 s a slow machine compared them in its steep middle
/// (about 100 updates), where one run each differs by more than the tolerance, kills or not.
const MINUTES: &str = "1.0";
/// The chaos run's share of episodes that follow the schedule may be this much below the quiet
/// run's at the same update: the killed actors' episodes restart.
const TOLERANCE: f64 = 0.15;

/// The share of the last episodes that followed the schedule, as the learner logged it at its
/// update `update` (or its last before it), and that update.
fn logic_rate_at(dir: &std::path::Path, update: u64) -> (f64, u64) {
    common::json_lines(&dir.join("metrics.jsonl"))
        .iter()
        .filter_map(|m| Some((m["update"].as_u64()?, m["episodes"]["logic_max_rate"].as_f64()?)))
        .rev()
        .find(|&(u, _)| u <= update)
        .map(|(u, rate)| (rate, u))
        .unwrap_or((0.0, 0))
}

#[test]
fn killing_actors_costs_nothing() {
    let _cores = common::alone();
    // The quiet run.
    let quiet_dir = common::run_dir("quiet");
    let quiet = common::train(&[
        "--scenario",
        "paper-simplified",
        "--actors",
        "2",
        "--minutes",
        MINUTES,
        "--run-dir",
        quiet_dir.to_str().unwrap(),
    ]);

    let dir = common::run_dir("chaos");
    let (child, _) = common::start_run(&dir, 2, &["--minutes", MINUTES]);
    let mut rng = 0x2545_F491_4F6C_DD1Du64;
    let mut kills = 0;
    let mut worst_back = 0.0f64;
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(30) {
        let t0 = Instant::now();
        let s = common::status(&dir).expect("status");
        let running: Vec<&serde_json::Value> =
            s["actors"].as_array().unwrap().iter().filter(|a| a["state"] == "running").collect();
        if !running.is_empty() {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let a = running[(rng % running.len() as u64) as usize];
            let (id, inc, pid) = (a["id"].clone(), a["incarnation"].as_u64().unwrap(), a["pid"].as_u64().unwrap());
            // SAFETY: a signal to a process of this test's run.
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
            let killed = Instant::now();
            kills += 1;
            // Back: the same actor id, a newer incarnation, acting.
            common::wait_status(&dir, 5.0, "the killed actor back", |s| {
                s["actors"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|a| a["id"] == id && a["incarnation"].as_u64().unwrap() > inc && a["state"] == "running")
            });
            worst_back = worst_back.max(killed.elapsed().as_secs_f64());
        }
        std::thread::sleep(Duration::from_secs(2).saturating_sub(t0.elapsed()));
    }
    let s = common::wait_status(&dir, 60.0, "the run to end", |s| s["state"] != "running");
    let summary = common::terminate(child);
    let _ = s;

    assert!(kills >= 12, "only {kills} kills");
    // Measured from outside, with the status file's 250 ms refresh and a status call's latency.
    assert!(worst_back < 1.5, "an actor took {worst_back:.2} s to come back (seen from outside)");
    // Measured by the supervisor: exit seen → first heartbeat of the new incarnation acting.
    let recovery = summary["recovery_s_max"].as_f64().unwrap();
    assert!(recovery < 1.0, "an actor took {recovery:.2} s to come back: {summary}");
    assert!(summary["restarts"].as_u64().unwrap() >= kills, "{summary}");
    let metrics = common::json_lines(&dir.join("metrics.jsonl"));
    let stall = metrics.iter().filter_map(|m| m["gather_s"].as_f64()).fold(0.0, f64::max);
    assert!(stall < 1.0, "the learner waited {stall:.2} s for chunks");
    let c = &summary["chunks"];
    assert_eq!(c["duplicates"], 0, "{c}");
    assert_eq!(c["missing"], 0, "{c}");
    assert_eq!(c["rejected"], 0, "{c}");
    assert!(c["incarnations"].as_u64().unwrap() >= kills, "{c}");
    // Compared at the same update: on a slow machine a third of the collection is a good
    // part of the learning curve.
    let last = |s: &serde_json::Value| s["updates"].as_u64().unwrap_or(0);
    let at = last(&summary).min(last(&quiet));
    let ((x, ux), (q, uq)) = (logic_rate_at(&dir, at), logic_rate_at(&quiet_dir, at));
    eprintln!(
        "at update {at}: quiet {q:.2} (update {uq}) vs chaos {x:.2} (update {ux}) after {kills} kills, worst back {worst_back:.2} s, recovery {recovery:.2} s, stall {stall:.2} s"
    );
    assert!(at > 0 && ux > 0 && uq > 0, "no update to compare at: {summary} / {quiet}");
    assert!(x >= q - TOLERANCE, "at update {at}: with kills {x:.2}, without {q:.2}");
    assert!(common::leftovers(summary["run"].as_str().unwrap()).is_empty());
    std::fs::remove_dir_all(dir).ok();
    std::fs::remove_dir_all(quiet_dir).ok();
}
