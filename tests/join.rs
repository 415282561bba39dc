//! More than one machine, on one: a run with no actors of its own listens on a loopback port
//! (`train --actors 0 --listen`), and a second host — its own iceoryx2 bus, its own bridge and
//! actors, as on another machine — joins it over Zenoh with the run's key. Its chunks reach the
//! learner, accounted exactly like a local actor's; a host with a wrong key is refused on both
//! sides and the run goes on; both buses are gone afterwards; with every actor on the joined
//! host the paper's schedule is learned within the bar of a run on one bus.

use std::os::unix::fs::PermissionsExt;

use crate::common;

/// `train` of the default site in small batches, `actors` actors of its own, listening at
/// `endpoint` for hosts to join, with the budget flags `budget`.
fn listening_run(dir: &std::path::Path, endpoint: &str, actors: usize, budget: &[&str]) -> std::process::Child {
    let actors = actors.to_string();
    let mut args = vec!["--scenario", "default", "--actors", &actors, "--envs-per-actor", "8"];
    args.extend(["--steps-per-chunk", "16", "--samples-per-update", "768", "--listen", endpoint]);
    args.extend(["--run-dir", dir.to_str().unwrap()]);
    args.extend_from_slice(budget);
    common::spawn_train(&args)
}

/// `sitecrew join` of the run at `endpoint` with its key `key`, logging to `host_dir`, with
/// `args` (`--actors N` and more); its output piped.
fn join_host(endpoint: &str, key: &std::path::Path, host_dir: &std::path::Path, args: &[&str]) -> std::process::Child {
    std::process::Command::new(env!("CARGO_BIN_EXE_sitecrew"))
        .args(["join", "--connect", endpoint, "--key-file", key.to_str().unwrap()])
        .args(["--run-dir", host_dir.to_str().unwrap()])
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// A listening run `name` with one local actor and the budget flags `budget`, and a host joined
/// to it with `join_args`: the run's directory, its `train` and the `join`.
fn run_with_a_joined_host(
    name: &str,
    budget: &[&str],
    join_args: &[&str],
) -> (std::path::PathBuf, std::process::Child, std::process::Child) {
    let dir = common::run_dir(name);
    let host_dir = common::run_dir(&format!("{name}-host"));
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let child = listening_run(&dir, &endpoint, 1, budget);
    common::wait_status(&dir, 60.0, "the local actor acting", |s| common::running_actors(s) == 1);
    let join = join_host(&endpoint, &dir.join("run.key"), &host_dir, join_args);
    (dir, child, join)
}

/// Waits for both to end and checks that at most `lost` chunks are missing and none was doubled
/// or refused, that the joined host ended with the run and that neither bus left a file;
/// returns the summary lines of `train` and `join`.
fn both_end_clean(
    dir: &std::path::Path,
    child: std::process::Child,
    join: std::process::Child,
    lost: u64,
) -> (serde_json::Value, serde_json::Value) {
    let s = common::wait_summary(child);
    let out = join.wait_with_output().unwrap();
    let joined: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap())
        .unwrap_or_else(|_| panic!("{}", String::from_utf8_lossy(&out.stderr)));
    assert_eq!(joined["why"], "the run ended", "{joined}");
    let c = &common::final_chunks(dir);
    assert!(c["missing"].as_u64().unwrap() <= lost, "{c}");
    assert_eq!(c["duplicates"], 0, "{c}");
    assert_eq!(c["rejected"], 0, "{c}");
    assert!(common::leftovers(s["run"].as_str().unwrap()).is_empty());
    assert!(common::leftovers(joined["bus"].as_str().unwrap()).is_empty(), "the spool is gone too");
    (s, joined)
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

#[test]
fn a_flow_window_out_of_range_is_refused_before_joining() {
    for n in ["0", "17"] {
        let args = ["join", "--connect", "tcp/127.0.0.1:9", "--key-file", "no-such.key", "--chunks-in-flight", n];
        let (ok, _, err) = common::sitecrew(&args);
        assert!(!ok && err.contains(&format!("--chunks-in-flight must be 1 to 16, not {n}")), "{err}");
    }
}

#[test]
fn a_joined_hosts_actors_feed_the_learner_and_a_wrong_key_is_refused() {
    let _cores = common::beside();
    let dir = common::run_dir("join");
    let host_dir = common::run_dir("join-host");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let child = listening_run(&dir, &endpoint, 0, &["--updates", "60", "--minutes", "2"]);
    let key = dir.join("run.key");
    let start = std::time::Instant::now();
    while !key.exists() && start.elapsed().as_secs() < 30 {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    assert_eq!(std::fs::metadata(&key).expect("the run wrote its key").permissions().mode() & 0o777, 0o600);

    // A host with another key: refused with a message saying so; the run is not disturbed.
    let bad = host_dir.with_extension("bad.key");
    std::fs::write(&bad, format!("sitecrew:{}\n", "0".repeat(64))).unwrap();
    std::fs::set_permissions(&bad, std::fs::Permissions::from_mode(0o600)).unwrap();
    let (ok, _, err) =
        common::sitecrew(&["join", "--connect", &endpoint, "--key-file", bad.to_str().unwrap(), "--actors", "1"]);
    assert!(!ok && err.contains("not this run's"), "{err}");

    let join = join_host(&endpoint, &key, &host_dir, &["--actors", "2"]);
    // The run's status shows the joined host's actors, with their host.
    common::wait_status(&dir, 60.0, "two running actors of host 1", |s| {
        s["remote_actors"]
            .as_array()
            .is_some_and(|a| a.iter().filter(|a| a["host"] == 1 && a["state"] == "running").count() == 2)
    });
    let out = join.wait_with_output().unwrap();
    let (stdout, err) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "join failed:\n{err}");
    let joined: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(joined["why"], "the run ended", "{joined}");
    assert_eq!(joined["leftover_files"], 0, "{joined}");
    assert_eq!(joined["host"], 1, "{joined}");

    let s = common::wait_summary(child);
    assert!(s["updates"].as_u64().unwrap() >= 60, "{s}");
    let c = &common::final_chunks(&dir);
    let get = |k: &str| c[k].as_u64().unwrap();
    assert!(get("received") >= 120, "{c}");
    assert_eq!(get("duplicates"), 0, "{c}");
    assert_eq!(get("missing"), 0, "{c}");
    assert_eq!(get("rejected"), 0, "{c}");
    // Every episode came from the joined host's actors (ids 1000 and 1001).
    let episodes = common::json_lines(&dir.join("episodes.jsonl"));
    assert!(!episodes.is_empty());
    assert!(episodes.iter().all(|e| (1000..1002).contains(&e["actor"].as_u64().unwrap())));
    // The learner's side logged the refused key too.
    let log = std::fs::read_to_string(dir.join("bridge.log")).unwrap();
    assert!(log.contains("Invalid password"), "{log}");

    let run = s["run"].as_str().unwrap();
    assert!(common::leftovers(run).is_empty());
    assert!(common::leftovers(joined["bus"].as_str().unwrap()).is_empty());
    let _ = std::fs::remove_file(&bad);
}

#[test]
fn a_joined_host_killed_outright_leaves_the_run_and_the_learner_goes_on() {
    let _cores = common::beside();
    let (dir, child, mut join) =
        run_with_a_joined_host("join-kill", &["--updates", "150", "--minutes", "3"], &["--actors", "1"]);
    // It has sent chunks that the learner took (its window is one chunk) before it goes.
    let s = common::wait_status(&dir, 60.0, "the joined host's actor sending", |s| {
        s["remote_actors"].as_array().is_some_and(|a| a.iter().any(|a| a["chunks"].as_u64().unwrap_or(0) >= 5))
    });
    let updates_then = s["last_metrics"]["update"].as_u64().unwrap_or(0);
    // The whole host at once: `join`, and with it (they die with it) its bridge and actor.
    join.kill().unwrap();
    join.wait().unwrap();
    let s = common::wait_summary(child);
    assert!(s["updates"].as_u64().unwrap() >= 150 && updates_then < 150, "{s} (at the kill: {updates_then})");
    let c = &common::final_chunks(&dir);
    assert_eq!(c["missing"], 0, "{c}");
    assert_eq!(c["duplicates"], 0, "{c}");
    assert_eq!(c["rejected"], 0, "{c}");
    let run = s["run"].as_str().unwrap();
    assert!(common::leftovers(run).is_empty());
    // The killed host's bus is left for its next start to remove, as a SIGKILLed train's is.
    let _ = sitecrew_ipc_schema::cleanup(&format!("{run}-h1"));
}

#[test]
fn a_link_frozen_for_ten_seconds_on_either_side_loses_nothing() {
    let _cores = common::beside();
    let (dir, child, join) = run_with_a_joined_host("join-freeze", &["--minutes", "0.9"], &["--actors", "1"]);
    let s = common::wait_status(&dir, 60.0, "the joined host's actor running", |s| {
        s["remote_actors"].as_array().is_some_and(|a| a.iter().any(|a| a["state"] == "running"))
    });
    let run = s["run"].as_str().unwrap().to_string();
    let listen = s["bridge"]["pid"].as_i64().expect("the bridge's pid") as i32;
    let remote = common::pids_with(&["bridge", "remote", &format!("{run}-h1")]);
    assert_eq!(remote.len(), 1, "{remote:?}");
    for pid in [remote[0], listen] {
        // SAFETY: signalling processes of this test's run.
        unsafe { libc::kill(pid, libc::SIGSTOP) };
        std::thread::sleep(std::time::Duration::from_secs(10));
        unsafe { libc::kill(pid, libc::SIGCONT) };
        std::thread::sleep(std::time::Duration::from_secs(3));
    }
    let episodes_before_end = common::json_lines(&dir.join("episodes.jsonl")).len();
    let (_, joined) = both_end_clean(&dir, child, join, 0);
    assert_eq!(joined["restarts"], 0, "the joined host's bridge never had to start again: {joined}");
    assert!(episodes_before_end > 0);
}

#[test]
fn a_joined_host_scales_and_a_bridge_killed_on_either_side_starts_again_and_loses_nothing() {
    let _cores = common::beside();
    let (dir, child, join) =
        run_with_a_joined_host("join-bridge-kill", &["--minutes", "1.3"], &["--actors", "1", "--host-name", "site-b"]);
    let sending = |at_least: u64| {
        move |s: &serde_json::Value| {
            s["remote_actors"]
                .as_array()
                .is_some_and(|a| a.iter().any(|a| a["chunks"].as_u64().unwrap_or(0) >= at_least))
        }
    };
    common::wait_status(&dir, 60.0, "the joined host's actor sending", sending(5));
    // `scale --host` reaches the joined host's supervisor through the bridge, by number or name.
    let running = |n: usize| {
        move |s: &serde_json::Value| {
            s["remote_actors"].as_array().is_some_and(|a| a.iter().filter(|a| a["state"] == "running").count() == n)
        }
    };
    let run_dir = dir.to_str().unwrap();
    let (ok, out, err) = common::sitecrew(&["scale", "--run", run_dir, "--host", "1", "--actors", "2"]);
    assert!(ok && out.contains("now 2"), "{out}{err}");
    common::wait_status(&dir, 60.0, "two actors on the joined host", running(2));
    let (ok, out, err) = common::sitecrew(&["scale", "--run", run_dir, "--host", "site-b", "--actors", "1"]);
    assert!(ok && out.contains("now 1"), "{out}{err}");
    let (ok, _, err) = common::sitecrew(&["scale", "--run", run_dir, "--host", "nowhere", "--actors", "1"]);
    assert!(!ok && err.contains("no host nowhere") && err.contains("1 site-b"), "{err}");
    common::wait_status(&dir, 60.0, "one actor on the joined host again", running(1));
    // The one scaled away said it was stopping, and is shown stopped once it went quiet.
    let s = common::wait_status(&dir, 60.0, "the actor scaled away stopped", |s| {
        running(1)(s) && s["remote_actors"].as_array().is_some_and(|a| a.iter().any(|a| a["state"] == "stopped"))
    });
    let run = s["run"].as_str().unwrap().to_string();
    let chunks = |s: &serde_json::Value| {
        s["remote_actors"].as_array().and_then(|a| a.iter().filter_map(|a| a["chunks"].as_u64()).max()).unwrap_or(0)
    };
    // The joined host's side first, then the learner's: each is started again by its supervisor
    // (`join`, `train`), and the joined host's actor goes on sending through the new one.
    let remote = common::pids_with(&["bridge", "remote", &format!("{run}-h1")]);
    assert_eq!(remote.len(), 1, "{remote:?}");
    // SAFETY: signalling a process of this test's run.
    unsafe { libc::kill(remote[0], libc::SIGKILL) };
    let s = common::wait_status(&dir, 60.0, "chunks through the joined host's new bridge", sending(chunks(&s) + 5));
    let listen = s["bridge"]["pid"].as_i64().expect("the bridge's pid") as i32;
    // SAFETY: as above.
    unsafe { libc::kill(listen, libc::SIGKILL) };
    common::wait_status(&dir, 60.0, "chunks through the learner's new bridge", |t| {
        t["bridge"]["pid"].as_i64().is_some_and(|p| p as i32 != listen) && sending(chunks(&s) + 5)(t)
    });
    // A chunk the actor had handed the joined host's bridge in the moments before the SIGKILL,
    // not yet in its spool, goes again from the actor's copy once the new bridge connects.
    let (_, joined) = both_end_clean(&dir, child, join, 0);
    assert!(joined["restarts"].as_u64().unwrap() >= 2, "its bridge started again after each kill: {joined}");
}

/// Learning with every actor on a joined host: the paper's schedule (`paper-simplified`, the
/// bar of `train_learns`: the team's r_logic return at its maximum in 90% of the last 100
/// episodes) within the same 5 minutes as on one bus, from chunks that all crossed the link.
#[test]
fn every_actor_on_a_joined_host_and_the_paper_schedule_is_learned_within_five_minutes() {
    let _cores = common::alone();
    let dir = common::run_dir("join-learns");
    let host_dir = common::run_dir("join-learns-host");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let start = std::time::Instant::now();
    let child = common::spawn_train(&[
        "--scenario",
        "paper-simplified",
        "--actors",
        "0",
        "--listen",
        &endpoint,
        "--minutes",
        "4.5",
        "--target-logic",
        "0.9",
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    let key = dir.join("run.key");
    while !key.exists() && start.elapsed().as_secs() < 30 {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let join = join_host(&endpoint, &key, &host_dir, &["--actors", "2"]);
    let (s, joined) = both_end_clean(&dir, child, join, 0);
    let wall = start.elapsed().as_secs_f64();
    assert_eq!(s["why"], "target logic reached", "not learned in time: {s}");
    assert!(wall < 300.0, "took {wall:.0} s");
    assert!(s["episodes"]["logic_max_rate"].as_f64().unwrap() >= 0.9, "{s}");
    assert_eq!(joined["host"], 1, "{joined}");
    let episodes = common::json_lines(&dir.join("episodes.jsonl"));
    assert!(episodes.iter().all(|e| (1000..1002).contains(&e["actor"].as_u64().unwrap())), "only remote actors");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&host_dir);
}
