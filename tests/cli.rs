//! End-to-end tests of the `sitecrew` binary: scenarios, evaluation of the baselines (the
//! acceptance bar of the simulator issue), rendering, benchmarking and clear errors on bad input.

use crate::common;

use std::path::PathBuf;
use std::process::{Command, Output};

use serde_json::Value;

fn sitecrew(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sitecrew")).args(args).output().expect("the sitecrew binary runs")
}

fn ok(args: &[&str]) -> String {
    let out = sitecrew(args);
    assert!(out.status.success(), "sitecrew {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("stdout is UTF-8")
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sitecrew-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn eval_json(policy: &str, scenario: &str, episodes: u32) -> Value {
    let out = ok(&[
        "eval",
        "--policy",
        policy,
        "--scenario",
        scenario,
        "--episodes",
        &episodes.to_string(),
        "--seed",
        "0",
        "--json",
    ]);
    let line = out.lines().next().expect("one JSON line");
    serde_json::from_str(line).expect("valid JSON")
}

#[test]
fn scenarios_lists_every_embedded_scenario() {
    let _cores = common::beside();
    let out = ok(&["scenarios"]);
    for name in ["default", "paper-simplified", "site-large", "vmas-equal"] {
        assert!(out.lines().any(|l| l.starts_with(name)), "`{name}` missing from:\n{out}");
    }
}

/// The simulator issue's bar: on the default site, seeds 0–99, the oracle succeeds in ≥ 99% of
/// episodes without collisions, greedy in ≥ 90%, and the oracle's mean makespan is below greedy's.
#[test]
fn oracle_and_greedy_meet_the_bar_on_the_default_site() {
    let _cores = common::beside();
    let oracle = eval_json("oracle", "default", 100);
    let greedy = eval_json("greedy", "default", 100);
    for (v, policy) in [(&oracle, "oracle"), (&greedy, "greedy")] {
        assert_eq!(v["policy"], policy);
        assert_eq!(v["scenario"], "default");
        assert_eq!(v["episodes"], 100);
        for key in [
            "success_rate",
            "collision_rate",
            "mean_makespan_s",
            "mean_distance_m",
            "logic_violations",
            "protective_stops",
            "lane_gate_stops",
        ] {
            assert!(v[key].is_number(), "{policy}: key `{key}` missing in {v}");
        }
    }
    assert!(oracle["success_rate"].as_f64().unwrap() >= 0.99, "oracle: {oracle}");
    assert_eq!(oracle["collision_rate"].as_f64().unwrap(), 0.0, "oracle: {oracle}");
    assert!(greedy["success_rate"].as_f64().unwrap() >= 0.90, "greedy: {greedy}");
    assert!(
        oracle["mean_makespan_s"].as_f64().unwrap() < greedy["mean_makespan_s"].as_f64().unwrap(),
        "oracle {oracle} vs greedy {greedy}"
    );
}

#[test]
fn random_policy_fails_where_the_oracle_succeeds() {
    let _cores = common::beside();
    let random = eval_json("random", "default", 20);
    assert!(random["success_rate"].as_f64().unwrap() < 0.5, "random: {random}");
}

#[test]
fn eval_table_shows_every_policy() {
    let _cores = common::beside();
    let out = ok(&["eval", "--policy", "all", "--episodes", "3"]);
    for p in ["random", "greedy", "oracle"] {
        assert!(out.lines().any(|l| l.starts_with(p)), "`{p}` missing from:\n{out}");
    }
}

#[test]
fn paper_simplified_is_solved_by_the_oracle() {
    let _cores = common::beside();
    let v = eval_json("oracle", "paper-simplified", 20);
    assert_eq!(v["success_rate"].as_f64().unwrap(), 1.0, "{v}");
}

#[test]
fn render_writes_an_svg_picture() {
    let _cores = common::beside();
    let dir = temp_dir("render");
    let path = dir.join("episode.svg");
    ok(&["render", "--policy", "oracle", "--scenario", "default", "--seed", "3", "--out", path.to_str().unwrap()]);
    let svg = std::fs::read_to_string(&path).expect("the SVG was written");
    assert!(svg.contains("<svg") && svg.len() > 2000, "not a picture: {} bytes", svg.len());
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn bench_env_reports_agent_steps_per_second() {
    let _cores = common::beside();
    let out = ok(&[
        "bench",
        "env",
        "--scenario",
        "vmas-equal",
        "--envs",
        "16",
        "--repeats",
        "1",
        "--window-s",
        "0.2",
        "--json",
    ]);
    let v: Value = serde_json::from_str(out.trim()).expect("valid JSON");
    assert!(v["agent_steps_per_s"].as_f64().unwrap() > 1000.0, "{v}");
}

#[test]
fn bad_scenarios_are_refused_with_the_key_named() {
    let _cores = common::beside();
    let dir = temp_dir("bad");
    let base = sitecrew_default_toml();
    let cases = [
        ("unknown-key", base.replace("[schedule]", "[schedule]\nbrickz = 3"), "brickz"),
        ("bad-value", base.replace("candidates = 4", "candidates = 0"), "schedule.candidates"),
        ("no-inspector", base.replace("role = \"inspector\"", "role = \"bricklayer\""), "inspector"),
        ("malformed", base.replace("[site]", "[site"), "malformed.toml"),
    ];
    for (name, text, needle) in cases {
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(&path, text).unwrap();
        let out = sitecrew(&["eval", "--scenario", path.to_str().unwrap(), "--episodes", "1"]);
        assert!(!out.status.success(), "{name} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{name}: error does not name `{needle}`: {err}");
        assert!(!err.contains("panicked"), "{name}: panicked: {err}");
    }
    let out = sitecrew(&["eval", "--scenario", "no-such-scenario"]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("paper-simplified"),
        "the error lists the embedded scenarios"
    );
    std::fs::remove_dir_all(dir).ok();
}

fn sitecrew_default_toml() -> String {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../env/scenarios/default.toml");
    let text = std::fs::read_to_string(path).expect("default scenario file");
    // The path variant must parse as TOML before we break it on purpose.
    let _: toml::Value = toml::from_str(&text).expect("default scenario is TOML");
    text
}

#[test]
fn bench_learner_reports_sample_passes_per_second() {
    let _cores = common::beside();
    let out =
        ok(&["bench", "learner", "--batch", "512", "--epochs", "2", "--minibatches", "2", "--runs", "1", "--json"]);
    let v: Value = serde_json::from_str(out.trim()).expect("valid JSON");
    assert!(v["sample_passes_per_s"].as_f64().unwrap() > 0.0, "{v}");
}

#[test]
fn bench_train_reports_frames_per_second() {
    let _cores = common::beside();
    let out = ok(&["bench", "train", "--scenario", "paper-simplified", "--seconds", "4", "--json"]);
    let v: Value = serde_json::from_str(out.lines().last().unwrap()).expect("valid JSON");
    assert!(v["frames_per_s"].as_f64().unwrap() > 100.0, "{v}");
    assert_eq!(v["chunks"]["missing"], 0, "{v}");
    assert!(common::leftovers(v["run"].as_str().unwrap()).is_empty(), "{v}");
}

#[test]
fn the_gpu_learner_says_what_it_needs() {
    // This test binary's sitecrew is the default build, without the `wgpu` feature.
    let dir = temp_dir("device");
    let run_dir = dir.join("run");
    for args in [
        vec!["train", "--device", "wgpu", "--updates", "1", "--run-dir", run_dir.to_str().unwrap()],
        vec!["bench", "learner", "--device", "wgpu", "--batch", "64", "--runs", "1"],
    ] {
        let out = sitecrew(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("--features wgpu"), "sitecrew {args:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
    let config = dir.join("train.toml");
    std::fs::write(&config, "[learner]\ndevice = \"cuda\"\n").unwrap();
    let out = sitecrew(&["train", "--config", config.to_str().unwrap(), "--print-config"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("device") && err.contains("cuda"), "{err}");
    let printed = ok(&["train", "--print-config", "--device", "wgpu"]);
    assert!(printed.contains("[learner]") && printed.contains("device = \"wgpu\""), "{printed}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A checkpoint the learner API writes for `scenario`'s networks (fresh weights, no update).
fn fresh_checkpoint(scenario: &str, path: &std::path::Path) {
    let s = sitecrew_env::Scenario::load(scenario).unwrap();
    let (dims, _) = sitecrew_actor::process::dims_for(&s, 1, 1, 64).unwrap();
    let ppo = sitecrew_learner::ppo::Ppo::new(dims, Default::default(), 7).unwrap();
    let ckpt = ppo.to_checkpoint(Default::default()).unwrap();
    sitecrew_learner::checkpoint::write(path, &ckpt).unwrap();
}

/// The safetensors header of `bytes` as JSON, and where the data starts.
fn st_header(bytes: &[u8]) -> (Value, usize) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    (serde_json::from_slice(&bytes[8..8 + n]).unwrap(), 8 + n)
}

/// `bytes` with its header replaced by `header` (padded to 8 bytes, as the format wants).
fn with_header(bytes: &[u8], header: &Value) -> Vec<u8> {
    let (_, data) = st_header(bytes);
    let mut h = serde_json::to_vec(header).unwrap();
    h.resize(h.len().next_multiple_of(8), b' ');
    let mut out = (h.len() as u64).to_le_bytes().to_vec();
    out.extend(h);
    out.extend_from_slice(&bytes[data..]);
    out
}

/// `sitecrew eval --checkpoint` on broken checkpoints: each refused with an error naming the
/// file and what is wrong, never a panic; a good one evaluates as the learned policy.
#[test]
fn eval_refuses_bad_checkpoints_clearly() {
    let _cores = common::beside();
    let dir = temp_dir("ckpt");
    let good = dir.join("good.safetensors");
    fresh_checkpoint("default", &good);
    let out = ok(&["eval", "--checkpoint", good.to_str().unwrap(), "--episodes", "1", "--json"]);
    let v: Value = serde_json::from_str(out.lines().next().unwrap()).unwrap();
    assert_eq!((v["policy"].as_str(), v["policy_version"].as_u64()), (Some("learned"), Some(0)), "{v}");

    let bytes = std::fs::read(&good).unwrap();
    let (header, data) = st_header(&bytes);
    let offsets = |name: &str| {
        let o = &header[name]["data_offsets"];
        (o[0].as_u64().unwrap() as usize, o[1].as_u64().unwrap() as usize)
    };
    let mut cases: Vec<(&str, Vec<u8>, Vec<&str>)> = Vec::new();
    cases.push(("truncated", bytes[..bytes.len() * 2 / 3].to_vec(), vec!["truncated"]));
    let mut corrupt = bytes.clone();
    corrupt[8..16].copy_from_slice(b"garbage!");
    cases.push(("corrupt-header", corrupt, vec!["header"]));
    let mut shape = header.clone();
    shape["actor.l1.weight"]["shape"] = serde_json::json!([64, header["actor.l1.weight"]["shape"][0]]);
    cases.push(("wrong-shape", with_header(&bytes, &shape), vec!["`actor.l1.weight`", "shape"]));
    let mut nan = bytes.clone();
    let (start, _) = offsets("adam.moment_1.critic.l2.weight");
    nan[data + start + 8..data + start + 12].copy_from_slice(&f32::NAN.to_le_bytes());
    cases.push(("nan", nan, vec!["`adam.moment_1.critic.l2.weight`", "element 2 is NaN"]));
    let mut version = header.clone();
    version["__metadata__"]["format_version"] = Value::from("9");
    cases.push(("future-format", with_header(&bytes, &version), vec!["format version 9"]));
    for (name, contents, needles) in cases {
        let path = dir.join(format!("{name}.safetensors"));
        std::fs::write(&path, contents).unwrap();
        let out = sitecrew(&["eval", "--checkpoint", path.to_str().unwrap(), "--episodes", "1"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name} was accepted");
        assert!(!err.contains("panicked"), "{name}: panicked: {err}");
        assert!(err.contains(&format!("{name}.safetensors")), "{name}: the file is not named: {err}");
        for needle in needles {
            assert!(err.contains(needle), "{name}: `{needle}` not in: {err}");
        }
    }
    // Networks for another scenario: refused with both shapes named.
    let out = sitecrew(&[
        "eval",
        "--checkpoint",
        good.to_str().unwrap(),
        "--scenario",
        "paper-simplified",
        "--episodes",
        "1",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("do not fit") && err.contains("paper-simplified"), "{err}");
    std::fs::remove_dir_all(dir).ok();
}
