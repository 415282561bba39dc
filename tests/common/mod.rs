//! Helpers shared by the process tests: run `sitecrew train` and read what it left behind, and
//! share the machine's cores between tests.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{RwLock, RwLockReadGuard, RwLockWriteGuard};

static CORES: RwLock<()> = RwLock::new(());

/// For a test whose bar is a time or a rate: no other process test runs while it holds this.
pub fn alone() -> RwLockWriteGuard<'static, ()> {
    CORES.write().unwrap_or_else(|p| p.into_inner())
}

/// For every other test that starts processes: it runs beside others like it, never beside one
/// that runs [`alone`].
pub fn beside() -> RwLockReadGuard<'static, ()> {
    CORES.read().unwrap_or_else(|p| p.into_inner())
}

use serde_json::Value;

/// A fresh run directory under the system temp dir.
pub fn run_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sitecrew-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Runs `sitecrew train` with `args` and returns its summary line.
pub fn train(args: &[&str]) -> Value {
    let out = Command::new(env!("CARGO_BIN_EXE_sitecrew")).arg("train").args(args).output().expect("sitecrew runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "sitecrew train {args:?} failed:\n{stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line =
        stdout.lines().rev().find(|l| l.starts_with('{')).unwrap_or_else(|| panic!("no summary:\n{stdout}\n{stderr}"));
    serde_json::from_str(line).expect("the summary is JSON")
}

/// The JSON lines of a file that start with `{`.
pub fn json_lines(path: &Path) -> Vec<Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter(|l| l.starts_with('{'))
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Whether process `pid` exists.
pub fn alive(pid: u64) -> bool {
    // SAFETY: signal 0 only asks whether the process exists.
    unsafe { libc::kill(pid as i32, 0) == 0 }
}

/// Files of a run's iceoryx2 prefix still in /dev/shm or /tmp/iceoryx2.
pub fn leftovers(run: &str) -> Vec<PathBuf> {
    let prefix = format!("sc_{run}_");
    files_where(|name| name.starts_with(&prefix))
}

/// Files of any run (`sc_` prefix) in /dev/shm or /tmp/iceoryx2 whose name contains `part`.
pub fn shm_files_matching(part: &str) -> Vec<PathBuf> {
    files_where(|name| name.starts_with("sc_") && name.contains(part))
}

fn files_where(keep: impl Fn(&str) -> bool) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut stack = vec![PathBuf::from("/dev/shm"), PathBuf::from("/tmp/iceoryx2")];
    while let Some(dir) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if keep(&e.file_name().to_string_lossy()) {
                found.push(p);
            }
        }
    }
    found
}

/// The processes whose command line (arguments joined by spaces) holds every one of `parts`.
pub fn pids_with(parts: &[&str]) -> Vec<i32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else { continue };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if parts.iter().all(|p| cmd.contains(p)) {
            pids.push(pid);
        }
    }
    pids
}

/// Starts `sitecrew train` with `args` in the background (stdout piped, for its summary line).
pub fn spawn_train(args: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_sitecrew"))
        .arg("train")
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("sitecrew runs")
}

/// Runs `sitecrew` with `args`: (success, stdout, stderr).
pub fn sitecrew(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_sitecrew")).args(args).output().expect("sitecrew runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `sitecrew status --run DIR --json`, or `None` while the run has written no status yet.
pub fn status(dir: &Path) -> Option<Value> {
    let (ok, out, _) = sitecrew(&["status", "--run", dir.to_str().unwrap(), "--json"]);
    if !ok {
        return None;
    }
    serde_json::from_str(out.trim()).ok()
}

/// Polls the run's status until `pred` holds; panics with the last status after `timeout_s`.
pub fn wait_status(dir: &Path, timeout_s: f64, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
    let start = std::time::Instant::now();
    let mut last = None;
    while start.elapsed().as_secs_f64() < timeout_s {
        if let Some(s) = status(dir) {
            if pred(&s) {
                return s;
            }
            last = Some(s);
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    panic!("timed out after {timeout_s} s waiting for {what}; last status: {last:?}");
}

/// Sends SIGTERM to a `sitecrew train` child and returns its summary line.
pub fn terminate(mut child: std::process::Child) -> Value {
    use std::io::Read;
    // SAFETY: sending a signal to our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let status = child.wait().expect("train exits");
    let mut out = String::new();
    let mut err = String::new();
    child.stdout.take().unwrap().read_to_string(&mut out).unwrap();
    child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    assert!(status.success(), "train failed after SIGTERM:\n{err}");
    let line = out.lines().rev().find(|l| l.starts_with('{')).unwrap_or_else(|| panic!("no summary:\n{out}\n{err}"));
    serde_json::from_str(line).expect("the summary is JSON")
}

/// Live actors in a status object whose state is "running".
pub fn running_actors(s: &Value) -> usize {
    s["actors"].as_array().map_or(0, |a| a.iter().filter(|a| a["state"] == "running").count())
}

/// Starts `sitecrew train --scenario paper-simplified --actors N --run-dir DIR` plus `extra` in the
/// background and waits until its N actors act; returns the child and that status.
pub fn start_run(dir: &Path, actors: usize, extra: &[&str]) -> (std::process::Child, Value) {
    let n = actors.to_string();
    let mut args = vec!["--scenario", "paper-simplified", "--actors", &n, "--run-dir", dir.to_str().unwrap()];
    args.extend_from_slice(extra);
    let child = spawn_train(&args);
    let s = wait_status(dir, 60.0, "every actor acting", |s| running_actors(s) == actors);
    (child, s)
}

/// Waits for a `sitecrew train` child to end by itself and returns its summary line.
pub fn wait_summary(child: std::process::Child) -> Value {
    let out = child.wait_with_output().expect("train exits");
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "train failed:\n{stderr}");
    let line =
        stdout.lines().rev().find(|l| l.starts_with('{')).unwrap_or_else(|| panic!("no summary:\n{stdout}\n{stderr}"));
    serde_json::from_str(line).expect("the summary is JSON")
}

/// The chunk accounting of the learner's final line in a run's `metrics.jsonl`.
pub fn final_chunks(dir: &Path) -> Value {
    let last = json_lines(&dir.join("metrics.jsonl")).into_iter().rev().find(|m| m["final"] == true);
    last.expect("the learner's final line")["chunks"].clone()
}
