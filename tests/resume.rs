//! `sitecrew train --resume RUN_DIR`, with real processes: a run of N updates, stopped, resumed to
//! N + M goes on from its checkpoint — the learner publishes the checkpoint's version first and
//! continues versions, update and sample counters and metrics.jsonl; the resumed actors are new
//! incarnations, so no chunk is counted twice. Bitwise equality of N + M updates in one go and
//! N, save, load, M is shown for the learner state in `learner/tests/resume.rs`; see
//! docs/architecture.md#checkpoints for why whole runs are compared by continuity instead.

use crate::common;

#[test]
fn a_resumed_run_continues_where_it_stopped() {
    let _cores = common::beside();
    let dir = common::run_dir("resume");
    let d = dir.to_str().unwrap();
    let first = common::train(&[
        "--scenario",
        "paper-simplified",
        "--actors",
        "1",
        "--envs-per-actor",
        "8",
        "--updates",
        "6",
        "--checkpoint-every",
        "3",
        "--run-dir",
        d,
    ]);
    assert_eq!(first["why"], "update budget reached", "{first}");
    let before = common::json_lines(&dir.join("metrics.jsonl"));
    let last_final = before.iter().rev().find(|m| m["final"] == true).unwrap().clone();
    let v1 = last_final["policy_version"].as_u64().unwrap();
    let last_update = before.iter().rev().find(|m| m.get("update").is_some()).unwrap().clone();

    let second = common::train(&["--resume", d, "--updates", "12"]);
    assert_eq!(second["why"], "update budget reached", "{second}");
    let after = common::json_lines(&dir.join("metrics.jsonl"));
    let new: Vec<&serde_json::Value> = after[before.len()..].iter().filter(|m| m.get("update").is_some()).collect();
    assert!(!new.is_empty(), "the resumed run wrote no update");
    // The checkpoint written at the stop was the latest: the first update after it is the next one.
    assert_eq!(new[0]["policy_version"].as_u64().unwrap(), v1 + 1, "{}", new[0]);
    assert_eq!(new[0]["update"], last_update["update"].as_u64().unwrap() + 1, "{}", new[0]);
    assert!(new[0]["samples"].as_u64().unwrap() > last_update["samples"].as_u64().unwrap(), "samples restarted");
    assert!(new.last().unwrap()["update"].as_u64().unwrap() >= 12);
    let c = &second["chunks"];
    assert_eq!((c["duplicates"].as_u64(), c["rejected"].as_u64()), (Some(0), Some(0)), "{c}");
    // The resumed actor is a new incarnation of actor 0.
    let reports: Vec<serde_json::Value> =
        common::json_lines(&dir.join("actor-0.log")).into_iter().filter(|l| l.get("chunks_sent").is_some()).collect();
    assert_eq!(reports.len(), 2, "{reports:?}");
    assert!(reports[1]["incarnation"].as_u64().unwrap() > reports[0]["incarnation"].as_u64().unwrap(), "{reports:?}");
    assert!(common::leftovers(second["run"].as_str().unwrap()).is_empty());

    // What cannot be resumed is refused by name.
    let (ok, _, err) = common::sitecrew(&["train", "--resume", "/nonexistent-run"]);
    assert!(!ok && err.contains("/nonexistent-run"), "{err}");
    let empty = common::run_dir("resume-empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("config.toml"), "").unwrap();
    let (ok, _, err) = common::sitecrew(&["train", "--resume", empty.to_str().unwrap()]);
    assert!(!ok && err.contains("no checkpoint"), "{err}");
    let (ok, _, err) = common::sitecrew(&["train", "--resume", d, "--config", "x.toml"]);
    assert!(!ok && err.contains("--resume"), "{err}");
    std::fs::remove_dir_all(dir).ok();
    std::fs::remove_dir_all(empty).ok();
}
