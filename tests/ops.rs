//! Operations on a running training, with real processes: `status` shows the learner and every
//! actor, `scale` adds and removes actors while the learner goes on, bad requests are refused
//! with a reason, and SIGTERM stops the whole run cleanly. Plus the training config file.

use crate::common;

#[test]
fn status_and_scale_while_training() {
    let _cores = common::beside();
    let dir = common::run_dir("ops");
    let d = dir.to_str().unwrap();
    let (child, _) = common::start_run(&dir, 2, &["--envs-per-actor", "8", "--minutes", "3"]);
    let s = common::wait_status(&dir, 60.0, "two running actors and an update", |s| {
        common::running_actors(s) == 2 && s["learner"]["policy_version"].as_u64().unwrap_or(0) >= 1
    });
    assert_eq!(s["live"], true);
    assert!(s["learner"]["pid"].as_u64().unwrap() > 0, "{s}");
    for a in s["actors"].as_array().unwrap() {
        for key in ["id", "pid", "incarnation", "policy_version", "samples_per_s"] {
            assert!(a[key].is_number(), "actor {key} missing: {a}");
        }
    }
    let (ok, out, err) = common::sitecrew(&["status", "--run", d]);
    assert!(ok && out.contains("learner") && out.contains("actor"), "{out}{err}");

    // The run's shared memory is its user's alone: every file owner-only, no folder above it
    // writable by others.
    use std::os::unix::fs::PermissionsExt;
    let files = common::leftovers(s["run"].as_str().unwrap());
    assert!(files.iter().any(|f| f.starts_with("/dev/shm")) && files.len() > 5, "{files:?}");
    for f in &files {
        let mode = std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{} has mode {mode:o}", f.display());
        let parent = f.parent().unwrap();
        if parent != std::path::Path::new("/dev/shm") {
            let mode = std::fs::metadata(parent).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode & 0o002, 0, "{} has mode {mode:o}", parent.display());
        }
    }

    // Scale up: a third actor joins and acts on the current policy.
    let (ok, _, err) = common::sitecrew(&["scale", "--run", d, "--actors", "3"]);
    assert!(ok, "{err}");
    let s = common::wait_status(&dir, 30.0, "three running actors", |s| common::running_actors(s) == 3);
    let v0 = s["learner"]["policy_version"].as_u64().unwrap();
    // Scale down to one: the learner never stops (its version keeps rising).
    let (ok, _, err) = common::sitecrew(&["scale", "--run", d, "--actors", "1"]);
    assert!(ok, "{err}");
    let s = common::wait_status(&dir, 30.0, "one actor left, learner going on", |s| {
        s["actors"].as_array().unwrap().len() == 1 && s["learner"]["policy_version"].as_u64().unwrap() > v0 + 2
    });
    assert_eq!(s["learner"]["incarnation"], 0, "the learner was restarted: {s}");
    assert_eq!(s["restarts"], 0, "{s}");
    // Refused, with the reason.
    let (ok, _, err) = common::sitecrew(&["scale", "--run", d, "--actors", "0"]);
    assert!(!ok && err.contains("1..="), "{err}");

    let summary = common::terminate(child);
    assert_eq!(summary["why"], "interrupted", "{summary}");
    let c = &summary["chunks"];
    assert_eq!((c["duplicates"].as_u64(), c["missing"].as_u64()), (Some(0), Some(0)), "{c}");
    assert!(common::leftovers(summary["run"].as_str().unwrap()).is_empty());
    let s = common::status(&dir).unwrap();
    assert_eq!(s["live"], false, "{s}");
    let (ok, _, err) = common::sitecrew(&["scale", "--run", d, "--actors", "2"]);
    assert!(!ok && err.contains("not running"), "{err}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn print_config_is_a_valid_config_and_bad_files_name_the_key() {
    let _cores = common::beside();
    let dir = common::run_dir("config");
    std::fs::create_dir_all(&dir).unwrap();
    let (ok, printed, err) = common::sitecrew(&["train", "--print-config", "--actors", "3", "--updates", "5"]);
    assert!(ok, "{err}");
    assert!(
        printed.contains("actors = 3") && printed.contains("[ppo]") && printed.contains("updates = 5"),
        "{printed}"
    );
    let file = dir.join("train.toml");
    std::fs::write(&file, &printed).unwrap();
    let (ok, again, err) = common::sitecrew(&["train", "--config", file.to_str().unwrap(), "--print-config"]);
    assert!(ok, "{err}");
    assert_eq!(again, printed);
    // A flag overrides the file.
    let (_, over, _) =
        common::sitecrew(&["train", "--config", file.to_str().unwrap(), "--actors", "4", "--print-config"]);
    assert!(over.contains("actors = 4"), "{over}");

    let cases = [
        ("actors = [", "train.toml"),
        ("actorz = 2", "actorz"),
        ("[ppo]\nlearning_rate = 0.1", "learning_rate"),
        ("[ppo]\nlr = -1.0", "ppo.lr"),
        ("[budget]\nminutes = 0", "budget.minutes"),
        ("actors = \"two\"", "actors"),
        ("[imitate]\nepisodes = 8\ndemonstrator = \"random\"", "imitate.demonstrator"),
        ("[imitate]\nepisodes = 8\nsteps = 0", "imitate.steps"),
        ("[imitate]\nepisodez = 8", "episodez"),
    ];
    for (text, needle) in cases {
        std::fs::write(&file, text).unwrap();
        let (ok, _, err) = common::sitecrew(&["train", "--config", file.to_str().unwrap(), "--print-config"]);
        assert!(!ok && err.contains(needle) && !err.contains("panicked"), "{text:?}: {err}");
    }
    let (ok, _, err) = common::sitecrew(&["train", "--config", "/nonexistent/x.toml"]);
    assert!(!ok && err.contains("/nonexistent/x.toml"), "{err}");
    // A scenario that shapes its rewards for another discount than the learner's.
    let default = sitecrew_env::config::EMBEDDED.iter().find(|(n, _)| *n == "default").unwrap().1;
    let site = dir.join("site.toml");
    // Into the scenario's own `[rewards]` table where it has one (a table may appear only once).
    let shaped = if default.contains("\n[rewards]\n") {
        default.replacen("\n[rewards]\n", "\n[rewards]\nshaping_gamma = 0.9\n", 1)
    } else {
        format!("{default}\n[rewards]\nshaping_gamma = 0.9\n")
    };
    std::fs::write(&site, shaped).unwrap();
    let run = dir.join("run");
    let (ok, _, err) =
        common::sitecrew(&["train", "--scenario", site.to_str().unwrap(), "--run-dir", run.to_str().unwrap()]);
    assert!(!ok && err.contains("shaping_gamma = 0.9") && err.contains("gamma is 0.99"), "{err}");
    // A chunk from each actor in every update would be more than an update may gather.
    let (ok, _, err) = common::sitecrew(&[
        "train",
        "--actors",
        "32",
        "--envs-per-actor",
        "512",
        "--steps-per-chunk",
        "512",
        "--run-dir",
        run.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("samples_per_update") && err.contains("32 actors") && !err.contains("panicked"),
        "{err}"
    );
    assert!(!run.exists(), "nothing of a refused run is left behind");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn swap_publishes_a_checkpoint_and_refuses_one_that_does_not_fit() {
    let _cores = common::beside();
    // Two finished runs to take checkpoints from: one of the same networks, one of another site.
    let same = common::run_dir("swap-src");
    common::train(&[
        "--scenario",
        "paper-simplified",
        "--actors",
        "1",
        "--envs-per-actor",
        "4",
        "--updates",
        "3",
        "--run-dir",
        same.to_str().unwrap(),
    ]);
    let other = common::run_dir("swap-other");
    common::train(&[
        "--scenario",
        "default",
        "--actors",
        "1",
        "--envs-per-actor",
        "4",
        "--updates",
        "1",
        "--run-dir",
        other.to_str().unwrap(),
    ]);

    let dir = common::run_dir("swap");
    let d = dir.to_str().unwrap();
    let (child, _) = common::start_run(&dir, 2, &["--envs-per-actor", "8", "--minutes", "3"]);
    let ckpt = same.join("latest.safetensors");
    let (ok, out, err) = common::sitecrew(&["swap", "--run", d, "--checkpoint", ckpt.to_str().unwrap()]);
    assert!(ok, "{err}");
    let version: u64 = out.trim().rsplit(' ').next().unwrap().trim_end_matches(')').parse().unwrap();
    // Every actor acts on the swapped-in version (or a later one trained from it).
    let s = common::wait_status(&dir, 10.0, "the actors on the swapped-in version", |s| {
        s["actors"].as_array().unwrap().iter().all(|a| a["policy_version"].as_u64().unwrap_or(0) >= version)
    });
    assert!(s["learner"]["policy_version"].as_u64().unwrap() >= version, "{s}");

    // Another site's networks: refused, naming what differs; the running policy stays.
    let bad = other.join("latest.safetensors");
    let before = common::status(&dir).unwrap()["learner"]["policy_version"].as_u64().unwrap();
    let (ok, _, err) = common::sitecrew(&["swap", "--run", d, "--checkpoint", bad.to_str().unwrap()]);
    assert!(!ok && err.contains("refused") && err.contains("obs"), "{err}");
    let (ok, _, err) = common::sitecrew(&["swap", "--run", d, "--checkpoint", "/nonexistent.safetensors"]);
    assert!(!ok && err.contains("/nonexistent.safetensors"), "{err}");
    let s = common::wait_status(&dir, 30.0, "training going on", |s| {
        s["learner"]["policy_version"].as_u64().unwrap() > before + 2
    });
    assert_eq!((s["restarts"].as_u64(), s["learner"]["incarnation"].as_u64()), (Some(0), Some(0)), "{s}");
    let summary = common::terminate(child);
    assert!(common::leftovers(summary["run"].as_str().unwrap()).is_empty());
    for d in [dir, same, other] {
        std::fs::remove_dir_all(d).ok();
    }
}
