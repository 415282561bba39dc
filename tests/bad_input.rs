//! Bad input reaches real processes and is refused with a clear error, and nothing is lost:
//! a NaN in a rollout chunk is rejected and counted while training goes on; an actor of another
//! IPC schema version is refused naming both versions while the run goes on; two runs at once on
//! one machine never see each other.

use crate::common;

#[test]
fn a_nan_in_a_chunk_is_rejected_counted_and_training_goes_on() {
    let _cores = common::beside();
    let dir = common::run_dir("nan");
    let s = common::train(&[
        "--scenario",
        "paper-simplified",
        "--actors",
        "2",
        "--envs-per-actor",
        "8",
        "--updates",
        "12",
        "--inject-nan-every",
        "3",
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(s["why"], "update budget reached", "{s}");
    let c = &common::final_chunks(&dir);
    let rejected = c["rejected"].as_u64().unwrap();
    assert!(rejected >= 3, "{c}");
    // Rejected chunks are received (in sequence) but never used.
    let get = |k: &str| c[k].as_u64().unwrap();
    assert_eq!(get("used") + get("dropped_lag") + get("unused_at_stop") + rejected, get("received"), "{c}");
    assert_eq!((get("duplicates"), get("missing")), (0, 0), "{c}");
    let log = std::fs::read_to_string(dir.join("learner.log")).unwrap();
    assert!(log.contains("non-finite"), "{log}");
    assert!(common::leftovers(s["run"].as_str().unwrap()).is_empty());
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn a_peer_of_another_schema_version_is_refused_and_the_run_goes_on() {
    let _cores = common::beside();
    let dir = common::run_dir("schema");
    let (child, s) = common::start_run(&dir, 1, &["--minutes", "2"]);
    let run = s["run"].as_str().unwrap().to_string();
    let (ok, _, err) = common::sitecrew(&[
        "actor",
        "--run",
        &run,
        "--actor-id",
        "7",
        "--scenario",
        "paper-simplified",
        "--schema-version",
        "99",
        "--connect-timeout-s",
        "5",
    ]);
    let ours = sitecrew_ipc_schema_version();
    assert!(!ok, "an actor of schema 99 was accepted");
    assert!(err.contains("schema version 99") && err.contains(&format!("schema version {ours}")), "{err}");
    let v = s["learner"]["policy_version"].as_u64().unwrap();
    let s = common::wait_status(&dir, 30.0, "training going on", |s| {
        s["learner"]["policy_version"].as_u64().unwrap() > v + 2
    });
    assert_eq!(s["restarts"], 0, "{s}");
    let summary = common::terminate(child);
    assert_eq!(summary["chunks"]["rejected"], 0, "{summary}");
    assert!(common::leftovers(&run).is_empty());
    std::fs::remove_dir_all(dir).ok();
}

/// The schema version the binary speaks, from its own error text of a mismatch (the tests do not
/// link the IPC crate).
fn sitecrew_ipc_schema_version() -> u32 {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../ipc_schema/src/lib.rs")).unwrap();
    let line = text.lines().find(|l| l.starts_with("pub const SCHEMA_VERSION")).unwrap();
    line.trim_end_matches(';').rsplit(' ').next().unwrap().parse().unwrap()
}

#[test]
fn two_runs_at_once_never_see_each_other() {
    let _cores = common::beside();
    let (a, b) = (common::run_dir("twin-a"), common::run_dir("twin-b"));
    let args = |d: &std::path::Path| {
        vec![
            "--scenario".to_string(),
            "paper-simplified".into(),
            "--actors".into(),
            "1".into(),
            "--envs-per-actor".into(),
            "8".into(),
            "--updates".into(),
            "8".into(),
            "--run-dir".into(),
            d.to_str().unwrap().into(),
        ]
    };
    let (args_a, args_b) = (args(&a), args(&b));
    let ca = common::spawn_train(&args_a.iter().map(String::as_str).collect::<Vec<_>>());
    let cb = common::spawn_train(&args_b.iter().map(String::as_str).collect::<Vec<_>>());
    let (oa, ob) = (ca.wait_with_output().unwrap(), cb.wait_with_output().unwrap());
    for (o, d) in [(&oa, &a), (&ob, &b)] {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let c = &common::final_chunks(d);
        // Each learner heard exactly its own one actor: no restart seen, no gap, no stranger.
        assert_eq!(
            (c["duplicates"].as_u64(), c["missing"].as_u64(), c["incarnations"].as_u64()),
            (Some(0), Some(0), Some(0)),
            "{c}"
        );
        let sent: u64 =
            common::json_lines(&d.join("actor-0.log")).iter().filter_map(|l| l["chunks_sent"].as_u64()).sum();
        assert_eq!(c["received"].as_u64().unwrap(), sent, "{c}");
    }
    let id = |d: &std::path::Path| -> String {
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d.join("run.json")).unwrap()).unwrap();
        v["run"].as_str().unwrap().to_string()
    };
    assert_ne!(id(&a), id(&b));
    assert!(common::leftovers(&id(&a)).is_empty() && common::leftovers(&id(&b)).is_empty());
    std::fs::remove_dir_all(a).ok();
    std::fs::remove_dir_all(b).ok();
}
