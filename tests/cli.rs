//! End-to-end tests of the `sitecrew` binary: scenarios, evaluation of the baselines (the
//! acceptance bar of the simulator issue), rendering, benchmarking and clear errors on bad input.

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
    let out = ok(&["scenarios"]);
    for name in ["default", "paper-simplified", "site-large", "vmas-equal"] {
        assert!(out.lines().any(|l| l.starts_with(name)), "`{name}` missing from:\n{out}");
    }
}

/// The simulator issue's bar: on the default site, seeds 0–99, the oracle succeeds in ≥ 99% of
/// episodes without collisions, greedy in ≥ 90%, and the oracle's mean makespan is below greedy's.
#[test]
fn oracle_and_greedy_meet_the_bar_on_the_default_site() {
    let oracle = eval_json("oracle", "default", 100);
    let greedy = eval_json("greedy", "default", 100);
    for (v, policy) in [(&oracle, "oracle"), (&greedy, "greedy")] {
        assert_eq!(v["policy"], policy);
        assert_eq!(v["scenario"], "default");
        assert_eq!(v["episodes"], 100);
        for key in ["success_rate", "collision_rate", "mean_makespan_s", "mean_distance_m", "logic_violations"] {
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
    let random = eval_json("random", "default", 20);
    assert!(random["success_rate"].as_f64().unwrap() < 0.5, "random: {random}");
}

#[test]
fn eval_table_shows_every_policy() {
    let out = ok(&["eval", "--policy", "all", "--episodes", "3"]);
    for p in ["random", "greedy", "oracle"] {
        assert!(out.lines().any(|l| l.starts_with(p)), "`{p}` missing from:\n{out}");
    }
}

#[test]
fn paper_simplified_is_solved_by_the_oracle() {
    let v = eval_json("oracle", "paper-simplified", 20);
    assert_eq!(v["success_rate"].as_f64().unwrap(), 1.0, "{v}");
}

#[test]
fn render_writes_an_svg_picture() {
    let dir = temp_dir("render");
    let path = dir.join("episode.svg");
    ok(&["render", "--policy", "oracle", "--scenario", "default", "--seed", "3", "--out", path.to_str().unwrap()]);
    let svg = std::fs::read_to_string(&path).expect("the SVG was written");
    assert!(svg.contains("<svg") && svg.len() > 2000, "not a picture: {} bytes", svg.len());
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn bench_env_reports_agent_steps_per_second() {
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
    let out =
        ok(&["bench", "learner", "--batch", "512", "--epochs", "2", "--minibatches", "2", "--runs", "1", "--json"]);
    let v: Value = serde_json::from_str(out.trim()).expect("valid JSON");
    assert!(v["sample_passes_per_s"].as_f64().unwrap() > 0.0, "{v}");
}

#[test]
fn bench_train_reports_frames_per_second() {
    let out = ok(&["bench", "train", "--scenario", "paper-simplified", "--seconds", "4", "--json"]);
    let v: Value = serde_json::from_str(out.lines().last().unwrap()).expect("valid JSON");
    assert!(v["frames_per_s"].as_f64().unwrap() > 100.0, "{v}");
    assert_eq!(v["chunks"]["missing"], 0, "{v}");
}
