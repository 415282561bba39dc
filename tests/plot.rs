//! What a user does with a run directory, on a real short training run (one learner, one actor
//! over iceoryx2, a few seconds): `episodes.jsonl` holds one line per finished episode; `plot`
//! draws the training curves and the paper's Fig. 3; `render --checkpoint` draws (and animates) an
//! episode of the learned policy; `eval --checkpoint --json` sets it beside the baselines with
//! ratios to the oracle. A bad run directory is refused with the file and line named.

use crate::common;

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Output;

use serde_json::Value;

fn sitecrew(args: &[&str]) -> Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_sitecrew")).args(args).output().expect("the sitecrew binary runs")
}

fn ok(args: &[&str]) -> String {
    let out = sitecrew(args);
    assert!(out.status.success(), "sitecrew {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("stdout is UTF-8")
}

/// The error of a command that must fail, checked for a clean exit without a panic.
fn err(args: &[&str]) -> String {
    let out = sitecrew(args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "sitecrew {args:?} succeeded");
    assert!(!stderr.contains("panicked"), "sitecrew {args:?} panicked: {stderr}");
    stderr
}

fn svg(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(text.starts_with("<svg") && text.trim_end().ends_with("</svg>"), "{} is not an SVG", path.display());
    text
}

fn keys(v: &Value) -> BTreeSet<String> {
    v.as_object().expect("a JSON object").keys().cloned().collect()
}

#[test]
fn a_short_run_is_plotted_rendered_and_evaluated() {
    let _cores = common::beside();
    let dir = common::run_dir("plot");
    let d = dir.to_str().unwrap();
    // 4 environments stepping 128 steps per update: episodes (≤ 600 steps) finish within the run.
    let s = common::train(&[
        "--scenario",
        "paper-simplified",
        "--actors",
        "1",
        "--envs-per-actor",
        "4",
        "--steps-per-chunk",
        "128",
        "--samples-per-update",
        "1536",
        "--updates",
        "6",
        "--run-dir",
        d,
    ]);
    assert!(common::leftovers(s["run"].as_str().unwrap()).is_empty());

    // episodes.jsonl: every episode the learner counted, with each robot's return per term,
    // keyed by the env's term names, and its role.
    let episodes = common::json_lines(&dir.join("episodes.jsonl"));
    let metrics = common::json_lines(&dir.join("metrics.jsonl"));
    let counted = metrics.iter().filter_map(|m| m["episodes"]["episodes"].as_u64()).max().unwrap_or(0);
    assert!(counted >= 2, "too few episodes for the test: {s}");
    assert!(episodes.len() as u64 >= counted, "{} lines, {counted} episodes counted", episodes.len());
    assert_eq!(sitecrew_learner::process::COLLISION_KINDS, sitecrew_env::metrics::COLLISION_KINDS);
    let roles = ["bricklayer", "deliveryman", "inspector"];
    for e in &episodes {
        for key in ["actor", "incarnation", "episode", "policy_version", "makespan_s", "distance_m", "idle_fraction"] {
            assert!(e[key].is_number(), "`{key}` missing: {e}");
        }
        assert!(e["success"].is_boolean() && e["logic_violations"].is_u64() && e["protective_stops"].is_u64(), "{e}");
        assert!(["done", "collision", "timeout"].contains(&e["end_reason"].as_str().unwrap()), "{e}");
        assert_eq!(e["success"] == true, e["end_reason"] == "done", "{e}");
        let kinds: Vec<String> = sitecrew_env::metrics::COLLISION_KINDS.iter().map(|k| k.to_string()).collect();
        assert_eq!(keys(&e["collisions"]), kinds.into_iter().collect(), "{e}");
        let robots = e["robots"].as_array().expect("robots");
        assert_eq!(robots.len(), 3, "{e}");
        let mut team = 0.0;
        for (i, r) in robots.iter().enumerate() {
            assert_eq!(r["role"], roles[i], "{e}");
            let names: BTreeSet<String> = sitecrew_env::TERM_NAMES.iter().map(|t| t.to_string()).collect();
            assert_eq!(keys(&r["returns"]), names, "{e}");
            team += r["returns"].as_object().unwrap().values().map(|v| v.as_f64().unwrap()).sum::<f64>();
        }
        let want = e["team_return"].as_f64().unwrap();
        assert!((team - want).abs() <= 1e-3 * want.abs().max(1.0), "terms sum to {team}, team return {want}: {e}");
    }

    // plot: both pictures in RUN/plots, with their series.
    let out = ok(&["plot", "--run", d]);
    assert!(out.contains("training.svg") && out.contains("fig3-logic-idle.svg"), "{out}");
    let training = svg(&dir.join("plots/training.svg"));
    for series in
        ["mean return", "success rate", "policy loss", "value loss", "entropy", "approx KL", "samples/s", "update"]
    {
        assert!(training.contains(series), "no `{series}` in training.svg");
    }
    assert!(training.matches("<polyline").count() >= 8, "fewer curves than panels");
    let fig3 = svg(&dir.join("plots/fig3-logic-idle.svg"));
    for series in ["r_logic", "r_idle", "R0 bricklayer", "R1 deliveryman", "R2 inspector", "episode"] {
        assert!(fig3.contains(series), "no `{series}` in fig3-logic-idle.svg");
    }
    // --out puts them elsewhere.
    let other = dir.join("elsewhere");
    ok(&["plot", "--run", d, "--out", other.to_str().unwrap()]);
    svg(&other.join("training.svg"));

    // render --checkpoint: the learned policy on the run's scenario (from run.json), animated.
    let ckpt = dir.join("latest.safetensors");
    let ckpt = ckpt.to_str().unwrap();
    let picture = dir.join("learned.svg");
    let out = ok(&["render", "--checkpoint", ckpt, "--seed", "2", "--animate", "--out", picture.to_str().unwrap()]);
    assert!(out.contains("learned.svg"), "{out}");
    let p = svg(&picture);
    assert!(p.contains("paper-simplified · learned v") && p.contains("seed 2"), "no learned title");
    assert_eq!(p.matches("type=\"translate\"").count(), 3, "one animated marker per robot");
    let e = err(&["render", "--checkpoint", ckpt, "--policy", "oracle"]);
    assert!(e.contains("--policy") && e.contains("--checkpoint"), "{e}");

    // eval --checkpoint --json: learned, then the baselines, on the same seeds; the keys of
    // `eval --policy` plus the ratios to the oracle.
    let base = ok(&["eval", "--policy", "greedy", "--scenario", "paper-simplified", "--episodes", "2", "--json"]);
    let base: Value = serde_json::from_str(base.lines().next().unwrap()).unwrap();
    let out = ok(&["eval", "--checkpoint", ckpt, "--episodes", "6", "--seed", "100", "--json"]);
    let rows: Vec<Value> = out.lines().map(|l| serde_json::from_str(l).expect("JSON line")).collect();
    let names: Vec<&str> = rows.iter().map(|r| r["policy"].as_str().unwrap()).collect();
    assert_eq!(names, ["learned", "random", "greedy", "oracle"]);
    for r in &rows {
        assert_eq!(r["scenario"], "paper-simplified", "{r}");
        assert_eq!(r["episodes"], 6, "{r}");
        let missing: Vec<String> = keys(&base).into_iter().filter(|k| r.get(k.as_str()).is_none()).collect();
        assert!(missing.is_empty(), "{}: keys of `eval --policy` missing: {missing:?}", r["policy"]);
        for k in ["makespan_ratio_to_oracle", "distance_ratio_to_oracle"] {
            assert!(r[k].is_number() || (r[k].is_null() && r["ratio_to_oracle_episodes"] == 0), "{k}: {r}");
        }
    }
    assert!(rows[0]["policy_version"].as_u64().unwrap() >= 6, "{}", rows[0]);
    let oracle = &rows[3];
    assert!(oracle["success_rate"].as_f64().unwrap() > 0.0, "{oracle}");
    assert_eq!(oracle["makespan_ratio_to_oracle"], 1.0);
    assert_eq!(oracle["distance_ratio_to_oracle"], 1.0);
    let successes = (oracle["success_rate"].as_f64().unwrap() * 6.0).round() as u64;
    assert_eq!(oracle["ratio_to_oracle_episodes"], successes, "{oracle}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn bad_run_directories_are_refused_by_name() {
    let _cores = common::beside();
    let dir = common::run_dir("plot-bad");
    std::fs::create_dir_all(&dir).unwrap();
    let d = dir.to_str().unwrap();
    let e = err(&["plot", "--run", dir.join("nope").to_str().unwrap()]);
    assert!(e.contains("nope") && e.contains("not a directory"), "{e}");
    let e = err(&["plot", "--run", d]);
    assert!(e.contains("metrics.jsonl") && e.contains("not found"), "{e}");

    use sitecrew_learner::metrics::{EpisodeLine, MetricsLine, RobotLine, UpdateLine};
    let line = |v: &serde_json::Value| serde_json::to_string(v).unwrap();
    let update = serde_json::to_value(MetricsLine::Update(Box::new(UpdateLine {
        update: 1,
        samples_per_s: 100.0,
        ..UpdateLine::default()
    })))
    .unwrap();
    let write = |name: &str, text: &str| std::fs::write(dir.join(name), text).unwrap();
    write("metrics.jsonl", "{\"final\":true}\n");
    let e = err(&["plot", "--run", d]);
    assert!(e.contains("metrics.jsonl:1") && e.contains("no `chunks`"), "{e}");
    let fin = serde_json::json!({"final": true, "policy_version": 0, "chunks": update["chunks"]});
    write("metrics.jsonl", &format!("{}\n", line(&fin)));
    let e = err(&["plot", "--run", d]);
    assert!(e.contains("metrics.jsonl") && e.contains("no update line"), "{e}");
    write("metrics.jsonl", &format!("{}\n{{\"update\": 2, \"stats\": \n", line(&update)));
    let e = err(&["plot", "--run", d]);
    assert!(e.contains("metrics.jsonl:2"), "{e}");
    let mut high = update.clone();
    high["stats"]["entropy"] = serde_json::json!("high");
    write("metrics.jsonl", &format!("{}\n{}\n", line(&update), line(&high)));
    let e = err(&["plot", "--run", d]);
    assert!(e.contains("metrics.jsonl:2") && e.contains("stats.entropy"), "{e}");
    // A last line still being written is skipped, not refused; episodes.jsonl is needed too.
    write("metrics.jsonl", &format!("{}\n{{\"update\":2,\"sta", line(&update)));
    let e = err(&["plot", "--run", d]);
    assert!(e.contains("episodes.jsonl") && e.contains("not found"), "{e}");
    let robot = RobotLine { returns: [("logic".to_string(), 1.0)].into(), ..RobotLine::default() };
    let episode = EpisodeLine { robots: vec![robot], ..EpisodeLine::default() };
    write("episodes.jsonl", &format!("{}\n", serde_json::to_string(&episode).unwrap()));
    let e = err(&["plot", "--run", d]);
    assert!(e.contains("episodes.jsonl:1") && e.contains("robots.0.returns.idle"), "{e}");
    write("episodes.jsonl", "{\"robots\":[]}\n");
    let e = err(&["plot", "--run", d]);
    assert!(e.contains("episodes.jsonl:1") && e.contains("not an episode line"), "{e}");
    assert!(!dir.join("plots").exists(), "something was drawn from a bad run directory");
    // Fixed, it draws; without a finished episode only the training curves.
    write("episodes.jsonl", "");
    let out = ok(&["plot", "--run", d]);
    assert!(out.contains("training.svg") && !out.contains("fig3"), "{out}");
    svg(&dir.join("plots/training.svg"));

    let e = err(&["plot", "--run", d, "--format", "png"]);
    assert!(e.contains("png") && e.contains("--format svg"), "{e}");
    std::fs::remove_dir_all(dir).ok();
}
