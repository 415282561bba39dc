//! The bus benchmarks run end to end for a few seconds: `sitecrew bench collect` (iceoryx2 with
//! real actor processes into the learner's sink ÷ the same loop without IPC), `sitecrew bench
//! swap` (weights published → every actor acting on them) and `sitecrew bench bridge` (a joined
//! host's actors through the Zenoh bridge ÷ the same actors on the sink's bus). They check that the figures exist and
//! are sane and that nothing was lost — not the targets, which a shared CI machine cannot hold.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common;

fn bench(args: &[&str]) -> Value {
    let out = Command::new(env!("CARGO_BIN_EXE_sitecrew")).arg("bench").args(args).output().expect("sitecrew runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "sitecrew bench {args:?} failed:\n{stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().rev().find(|l| l.starts_with('{')).unwrap_or_else(|| panic!("no JSON:\n{stdout}"));
    serde_json::from_str(line).expect("the report is JSON")
}

fn num(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("`{key}` is missing or not a number in {v}"))
}

/// Nothing lost, and the run's shared memory gone.
fn no_chunk_lost(v: &Value) {
    no_chunk_lost_on(v, "run", "chunks");
}

/// Nothing lost of the chunks reported under `chunks`, and the shared memory of the run named
/// under `run` gone.
fn no_chunk_lost_on(v: &Value, run: &str, chunks: &str) {
    let run = v[run].as_str().unwrap_or_else(|| panic!("no run id in {v}"));
    assert!(common::leftovers(run).is_empty(), "run {run} left files: {:?}", common::leftovers(run));
    let c = &v[chunks];
    for key in ["rejected", "duplicates", "missing"] {
        assert_eq!(c[key], 0, "{key}: {v}");
    }
    assert!(c["received"].as_u64().unwrap_or(0) > 0, "{v}");
    assert_eq!(c["received"], c["used"], "{v}");
}

#[test]
fn bench_collect_reports_a_ratio_of_two_throughputs() {
    let _cores = common::beside();
    let v = bench(&["collect", "--envs-per-actor", "8", "--steps", "8", "--seconds", "2", "--windows", "2", "--json"]);
    let ratio = num(&v, "ratio");
    assert!(ratio.is_finite() && ratio > 0.0, "{v}");
    for key in ["ipc_robot_steps_per_s", "local_robot_steps_per_s", "ipc_env_frames_per_s", "local_env_frames_per_s"] {
        let x = num(&v, key);
        assert!(x.is_finite() && x > 1000.0, "{key}: {v}");
    }
    let robots = num(&v, "robots");
    assert!((num(&v, "ipc_robot_steps_per_s") / num(&v, "ipc_env_frames_per_s") - robots).abs() < 1e-6, "{v}");
    assert_eq!(v["windows_ipc_robot_steps_per_s"].as_array().map(Vec::len), Some(2), "{v}");
    assert!(num(&v, "cpu_ratio") > 0.0, "{v}");
    no_chunk_lost(&v);
}

#[test]
fn bench_swap_reports_latency_percentiles() {
    let _cores = common::beside();
    let v = bench(&["swap", "--envs-per-actor", "8", "--steps", "8", "--seconds", "2.5", "--json"]);
    let (p50, p99, step) = (num(&v, "p50_ms"), num(&v, "p99_ms"), num(&v, "env_step_ms"));
    assert!(p50.is_finite() && p50 >= 0.0 && p99 >= p50 && num(&v, "max_ms") >= p99, "{v}");
    assert!(step.is_finite() && step > 0.0, "{v}");
    // 1.4 s of publishing every 20 ms after the warm-up: dozens of versions, each acted on.
    assert!(num(&v, "versions") >= 10.0, "{v}");
    no_chunk_lost(&v);
}

#[test]
fn bench_swap_to_a_joined_host_reports_latency_percentiles() {
    let _cores = common::beside();
    let v = bench(&["swap", "--remote", "--envs-per-actor", "8", "--steps", "8", "--seconds", "3", "--json"]);
    assert_eq!(v["remote"], true, "{v}");
    let (p50, p99) = (num(&v, "p50_ms"), num(&v, "p99_ms"));
    assert!(p50.is_finite() && p50 >= 0.0 && p99 >= p50 && num(&v, "max_ms") >= p99, "{v}");
    // 1.9 s of publishing every 20 ms after the warm-up, each version acted on by both remote
    // actors (their ids are the joined host's).
    assert!(num(&v, "versions") >= 10.0, "{v}");
    no_chunk_lost(&v);
}

#[test]
fn bench_bridge_reports_a_ratio_of_two_throughputs() {
    let _cores = common::beside();
    let v = bench(&["bridge", "--envs-per-actor", "8", "--steps", "8", "--seconds", "3", "--windows", "2", "--json"]);
    let ratio = num(&v, "ratio");
    assert!(ratio.is_finite() && ratio > 0.0, "{v}");
    for key in ["frames_per_s_bridge", "frames_per_s_local"] {
        assert!(num(&v, key).is_finite() && num(&v, key) > 100.0, "{key}: {v}");
    }
    assert!((ratio - num(&v, "frames_per_s_bridge") / num(&v, "frames_per_s_local")).abs() < 1e-9, "{v}");
    // The chunk's bytes over its env frames (8 steps × 8 envs).
    assert!((num(&v, "bytes_per_frame") - num(&v, "chunk_bytes") / 64.0).abs() < 1e-9, "{v}");
    assert_eq!(v["windows_frames_per_s_bridge"].as_array().map(Vec::len), Some(2), "{v}");
    // Both sides of the bridge were found and did work for the chunks that crossed (a small
    // chunk here: well under a second of CPU each).
    let cpu = num(&v, "bridge_cpu_ms_per_chunk");
    assert!(cpu > 0.0 && cpu < 1000.0, "bridge_cpu_ms_per_chunk {cpu}: {v}");
    no_chunk_lost_on(&v, "local_run", "chunks_local");
    no_chunk_lost_on(&v, "run", "chunks_bridge");
    // The joined host ended as on Ctrl-C and left nothing on its bus.
    let joined = &v["joined_host"];
    assert_eq!(joined["why"], "interrupted", "{v}");
    assert_eq!(joined["leftover_files"], 0, "{v}");
    let bus = joined["bus"].as_str().unwrap_or_else(|| panic!("no bus in {v}"));
    assert!(common::leftovers(bus).is_empty(), "{v}");
}

/// The pids of the processes whose parent is `pid`.
fn children_of(pid: u32) -> Vec<u32> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(child) = e.file_name().to_str().and_then(|n| n.parse::<u32>().ok()) else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{child}/stat")) else { continue };
        // pid (comm) state ppid …: the command may hold spaces, so read after the last ')'.
        let ppid = stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().nth(1)?.parse::<u32>().ok());
        if ppid == Some(pid) {
            found.push(child);
        }
    }
    found
}

#[test]
fn a_killed_bench_takes_its_processes_with_it() {
    // Alone: any other run starting meanwhile would remove the killed run's files first.
    let _cores = common::alone();
    let mut bench = Command::new(env!("CARGO_BIN_EXE_sitecrew"))
        .args(["bench", "collect", "--envs-per-actor", "8", "--steps", "8", "--seconds", "30", "--json"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("sitecrew runs");
    // The sink and both actors.
    let start = Instant::now();
    let mut kids = Vec::new();
    while kids.len() < 3 && start.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(50));
        kids = children_of(bench.id());
    }
    assert_eq!(kids.len(), 3, "expected the sink and two actors under the bench: {kids:?}");
    std::thread::sleep(Duration::from_millis(500));
    bench.kill().unwrap();
    bench.wait().unwrap();
    let start = Instant::now();
    while kids.iter().any(|&p| common::alive(p as u64)) && start.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(kids.iter().all(|&p| !common::alive(p as u64)), "processes outlived the killed bench: {kids:?}");
    // Its run id ends in its pid.
    let left = || common::shm_files_matching(&format!("-{}_", bench.id()));
    assert!(!left().is_empty(), "expected the killed bench's files to be left");

    // The next bench removes what the killed one left.
    let out = Command::new(env!("CARGO_BIN_EXE_sitecrew"))
        .args(["bench", "collect", "--envs-per-actor", "8", "--steps", "8", "--seconds", "1", "--windows", "1"])
        .arg("--json")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(left().is_empty(), "{:?}\n{err}", left());
}

#[test]
fn a_bench_stopped_by_a_signal_stops_its_processes_and_removes_its_runs() {
    // Alone: another run starting meanwhile would remove files a dead run left, hiding them.
    let _cores = common::alone();
    let mut child = Command::new(env!("CARGO_BIN_EXE_sitecrew"))
        .args(["bench", "bridge", "--envs-per-actor", "8", "--steps", "8", "--seconds", "120", "--windows", "2"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("sitecrew runs");
    let pid = child.id();
    // Its runs are named `<bus><time>-<pid>`, the joined host's `…-<pid>-h1`: wait until that
    // one's actors are on their bus, then a moment more.
    let (ours, joined) = (format!("-{pid}_"), format!("-{pid}-h1_"));
    let deadline = Instant::now() + Duration::from_secs(90);
    while common::shm_files_matching(&joined).is_empty()
        || common::pids_with(&[&format!("-{pid}-h1 --actor-id")]).is_empty()
    {
        assert!(child.try_wait().unwrap().is_none(), "the bench ended before the joined host ran");
        assert!(Instant::now() < deadline, "no joined host within 90 s");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(1));
    // SAFETY: signalling our own child by its pid.
    unsafe { libc::kill(pid as i32, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(40);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < deadline, "the bench did not end within 40 s of SIGTERM");
        std::thread::sleep(Duration::from_millis(100));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(!status.success(), "an interrupted bench reports no figures: {stderr}");
    assert!(stderr.contains("interrupted by a signal"), "{stderr}");
    let run_part = format!("-{pid}");
    // Its runs' ids and directories are in every command line it started (`--run …-<pid>`,
    // `--key-file /tmp/sitecrew-bench-…-<pid>/run.key`).
    let left: Vec<i32> =
        [" ", "/", "-h1"].iter().flat_map(|end| common::pids_with(&[&format!("{run_part}{end}")])).collect();
    assert!(left.is_empty(), "processes of its runs outlived it: {left:?}");
    assert!(common::shm_files_matching(&ours).is_empty(), "{:?}", common::shm_files_matching(&ours));
    assert!(common::shm_files_matching(&joined).is_empty(), "{:?}", common::shm_files_matching(&joined));
    let dirs: Vec<_> = std::fs::read_dir(std::env::temp_dir())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("sitecrew-bench-") && n.ends_with(&run_part))
        .collect();
    assert!(dirs.is_empty(), "{dirs:?}");
}
