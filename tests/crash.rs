//! Crashes: a SIGKILLed `sitecrew train` takes its processes with it (they die with their parent)
//! and leaves only shared-memory files, which the next `sitecrew train` on the machine removes; a
//! SIGKILLed learner comes back from its checkpoint with exact chunk accounting.

use crate::common;

use std::time::{Duration, Instant};

#[test]
fn a_killed_orchestrator_leaves_nothing_the_next_start_does_not_remove() {
    // Alone: any other run starting meanwhile would remove the killed run's files first.
    let _cores = common::alone();
    let dir = common::run_dir("sigkill");
    let (mut child, s) = common::start_run(&dir, 2, &["--minutes", "2"]);
    let run = s["run"].as_str().unwrap().to_string();
    let mut pids: Vec<u64> = s["actors"].as_array().unwrap().iter().map(|a| a["pid"].as_u64().unwrap()).collect();
    pids.push(s["learner"]["pid"].as_u64().unwrap());
    child.kill().unwrap();
    child.wait().unwrap();
    let start = Instant::now();
    while pids.iter().any(|&p| common::alive(p)) && start.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(pids.iter().all(|&p| !common::alive(p)), "processes outlived their orchestrator: {pids:?}");
    assert!(!common::leftovers(&run).is_empty(), "expected the killed run's files to be left");

    // The next start on the machine removes them.
    let next = common::run_dir("sigkill-next");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_sitecrew"))
        .args(["train", "--scenario", "paper-simplified", "--actors", "1", "--envs-per-actor", "4", "--updates", "1"])
        .args(["--run-dir", next.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("removed the shared memory of dead runs") && err.contains(&run), "{err}");
    assert!(common::leftovers(&run).is_empty(), "{:?}", common::leftovers(&run));
    std::fs::remove_dir_all(dir).ok();
    std::fs::remove_dir_all(next).ok();
}

#[test]
fn a_killed_learner_comes_back_from_its_checkpoint_and_versions_go_on() {
    let _cores = common::beside();
    let dir = common::run_dir("learner-kill");
    let (child, _) = common::start_run(&dir, 2, &["--checkpoint-every", "5", "--minutes", "2"]);
    let s = common::wait_status(&dir, 60.0, "a checkpoint and two running actors", |s| {
        common::running_actors(s) == 2 && s["learner"]["policy_version"].as_u64().unwrap_or(0) >= 12
    });
    let (pid, before) = (s["learner"]["pid"].as_u64().unwrap(), s["learner"]["policy_version"].as_u64().unwrap());
    // SAFETY: a signal to a process of this test's run.
    unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    let s = common::wait_status(&dir, 20.0, "the new learner publishing", |s| {
        s["learner"]["incarnation"] == 1 && s["learner"]["policy_version"].as_u64().unwrap_or(0) > before + 3
    });
    assert_eq!(s["restarts"], 1, "{s}");
    // The actors took the new learner's versions, which went on above the old ones.
    common::wait_status(&dir, 10.0, "actors on the new learner's versions", |s| {
        s["actors"].as_array().unwrap().iter().all(|a| a["policy_version"].as_u64().unwrap_or(0) > before)
    });
    let summary = common::terminate(child);
    // The metrics of the second learner continue, with versions above the first one's.
    let metrics = common::json_lines(&dir.join("metrics.jsonl"));
    let versions: Vec<u64> =
        metrics.iter().filter(|m| m["final"] != true).filter_map(|m| m["policy_version"].as_u64()).collect();
    let restart = versions.windows(2).position(|w| w[1] <= w[0]);
    assert!(restart.is_none(), "versions went back: {versions:?}");
    let c = &summary["chunks"];
    assert_eq!(c["duplicates"], 0, "a chunk counted twice: {c}");
    // What the dead learner had received since its checkpoint is reported as lost with it; no
    // chunk was sent while no learner was there to take it.
    assert_eq!(c["missing"], 0, "chunks lost on the bus: {c}");
    assert!(c["lost_with_learner"].is_u64(), "{c}");
    assert!(common::leftovers(summary["run"].as_str().unwrap()).is_empty());
    std::fs::remove_dir_all(dir).ok();
}
