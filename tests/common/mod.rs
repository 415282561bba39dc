//! Helpers shared by the process tests: run `sitecrew train` and read what it left behind.

use std::path::{Path, PathBuf};
use std::process::Command;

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

/// Files of a run's iceoryx2 prefix still in /dev/shm or /tmp/iceoryx2.
pub fn leftovers(run: &str) -> Vec<PathBuf> {
    let prefix = format!("sc_{run}_");
    let mut found = Vec::new();
    let mut stack = vec![PathBuf::from("/dev/shm"), PathBuf::from("/tmp/iceoryx2")];
    while let Some(dir) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if e.file_name().to_string_lossy().starts_with(&prefix) {
                found.push(p);
            }
        }
    }
    found
}
