//! No loss over iceoryx2: the learner accounts every chunk by (actor id, incarnation, sequence
//! number). After a short run with two actors, every chunk the actors say they sent was received,
//! none twice, none missing, and each was used in an update or (sent last, during shutdown)
//! counted as unused at stop. The run leaves no shared-memory file behind.

use crate::common;

#[test]
fn every_chunk_sent_is_received_once_and_accounted() {
    let _cores = common::beside();
    let dir = common::run_dir("noloss");
    let s = common::train(&[
        "--scenario",
        "default",
        "--actors",
        "2",
        "--envs-per-actor",
        "8",
        "--steps-per-chunk",
        "16",
        "--samples-per-update",
        "768",
        "--updates",
        "25",
        "--run-dir",
        dir.to_str().unwrap(),
    ]);
    let sent: u64 = (0..2)
        .map(|i| {
            let lines = common::json_lines(&dir.join(format!("actor-{i}.log")));
            let report = lines.iter().find(|l| l.get("chunks_sent").is_some()).expect("actor report");
            report["chunks_sent"].as_u64().unwrap()
        })
        .collect::<Vec<_>>()
        .iter()
        .sum();
    let c = &common::final_chunks(&dir);
    let get = |k: &str| c[k].as_u64().unwrap();
    assert!(sent > 25, "only {sent} chunks sent");
    assert_eq!(get("received"), sent, "{c}");
    assert_eq!(get("duplicates"), 0, "{c}");
    assert_eq!(get("missing"), 0, "{c}");
    assert_eq!(get("rejected"), 0, "{c}");
    assert_eq!(get("used") + get("dropped_lag") + get("unused_at_stop"), get("received"), "{c}");
    assert!(get("used") >= 25, "{c}");
    assert!(common::leftovers(s["run"].as_str().unwrap()).is_empty());

    // The run's checkpoint evaluates as the learned policy, with the keys of `eval --policy`.
    let ckpt = dir.join("latest.safetensors");
    let meta = sitecrew_learner::checkpoint::read_meta(&ckpt).expect("the run's checkpoint reads back");
    assert_eq!(meta.counters.chunks.received, get("received"), "the final checkpoint holds the final accounting");
    assert!(meta.policy_version >= 25 && meta.counters.updates == meta.policy_version, "{:?}", meta.counters);
    let eval = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_sitecrew")).arg("eval").args(args).output().unwrap()
    };
    let out = eval(&["--checkpoint", ckpt.to_str().unwrap(), "--episodes", "4", "--seed", "9000", "--json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().next().unwrap()).unwrap();
    assert_eq!(v["policy"], "learned");
    for key in ["success_rate", "collision_rate", "mean_makespan_s", "mean_distance_m", "logic_violations"] {
        assert!(v[key].is_number(), "{key} missing: {v}");
    }
    // A checkpoint for another scenario's networks, and a truncated one, are refused by name.
    let out = eval(&["--checkpoint", ckpt.to_str().unwrap(), "--scenario", "paper-simplified", "--episodes", "1"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("do not fit"));
    let bytes = std::fs::read(&ckpt).unwrap();
    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out = eval(&["--checkpoint", cut.to_str().unwrap(), "--episodes", "1"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("cut.safetensors") && err.contains("truncated"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    std::fs::remove_dir_all(dir).ok();
}
