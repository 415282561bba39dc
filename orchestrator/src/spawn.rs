//! Starting the run's processes: one place that builds the command lines of `sitecrew learner`
//! and `sitecrew actor` and starts them so that they die with the command that started them
//! (`PR_SET_PDEATHSIG`), for `train` and `bench` alike.

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};

use anyhow::{Context, Result};
use sitecrew_ipc_schema::{ModelDims, RolloutDims};

/// What every process of a run is started with: its run id (the iceoryx2 prefix), the shapes of
/// its messages and the run's seed.
pub struct RunShape<'a> {
    pub run_id: &'a str,
    pub model: ModelDims,
    pub rdims: RolloutDims,
    pub seed: u64,
    /// Each actor's flow-control window (`actor --chunks-in-flight`).
    pub chunks_in_flight: u64,
}

/// The seed of actor `id`: distinct per actor, reproducible from the run's seed.
pub fn actor_seed(seed: u64, id: u32) -> u64 {
    seed.wrapping_mul(1000) + id as u64
}

/// `learner --run … --run-dir … --seed … --obs … --terms …`; the caller appends its own flags
/// (`--sink`, `--ppo-config`, `--resume`, …).
pub fn learner_args(shape: &RunShape, run_dir: &Path) -> Vec<String> {
    let (m, r) = (&shape.model, &shape.rdims);
    let mut a: Vec<String> = vec!["learner".into(), "--run".into(), shape.run_id.into()];
    a.extend(["--run-dir".into(), run_dir.display().to_string(), "--seed".into(), shape.seed.to_string()]);
    for (k, v) in [
        ("--obs", m.obs),
        ("--state", m.state),
        ("--hidden", m.hidden),
        ("--choices", m.choices),
        ("--drive", m.drive),
        ("--steps", r.steps),
        ("--envs", r.envs),
        ("--robots", r.robots),
        ("--terms", r.terms),
    ] {
        a.extend([k.to_string(), v.to_string()]);
    }
    a
}

/// `actor --run … --actor-id … --scenario … --envs … --steps … --hidden … --seed …`; the caller
/// appends its own flags (`--incarnation`, `--swap-log`, …).
pub fn actor_args(shape: &RunShape, id: u32, scenario: &str) -> Vec<String> {
    let mut a: Vec<String> = vec!["actor".into(), "--run".into(), shape.run_id.into()];
    a.extend(["--actor-id".into(), id.to_string(), "--scenario".into(), scenario.into()]);
    a.extend(["--envs".into(), shape.rdims.envs.to_string(), "--steps".into(), shape.rdims.steps.to_string()]);
    a.extend(["--hidden".into(), shape.model.hidden.to_string()]);
    a.extend(["--seed".into(), actor_seed(shape.seed, id).to_string()]);
    a.extend(["--chunks-in-flight".into(), shape.chunks_in_flight.to_string()]);
    a
}

/// Starts `sitecrew <args>` with stdout and stderr appended to `log` (a restarted process writes
/// below its predecessor), in a process group of its own (a Ctrl-C reaches the orchestrator
/// only, which stops its children in order), and killed by the kernel when the process that
/// started it dies, so that a SIGKILLed `sitecrew train` or `sitecrew bench` leaves no process
/// behind.
pub fn start(name: &str, args: &[String], log: &Path) -> Result<Child> {
    let exe = std::env::current_exe().context("cannot find the sitecrew executable")?;
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("cannot open {}", log.display()))?;
    let mut cmd = Command::new(exe);
    cmd.args(args).stdin(Stdio::null()).stdout(file.try_clone()?).stderr(file).process_group(0);
    // SAFETY: `prctl` is async-signal-safe; the closure allocates nothing.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn().with_context(|| format!("cannot start the {name}"))
}

/// Waits until `deadline` for `child` to exit; kills it then (saying so, by `name`).
pub fn wait_or_kill(child: &mut Child, deadline: std::time::Instant, name: &str) {
    loop {
        match child.try_wait() {
            Ok(Some(_)) => return,
            Ok(None) if std::time::Instant::now() < deadline => {
                std::thread::sleep(std::time::Duration::from_millis(20))
            }
            _ => {
                eprintln!("warning: the {name} did not stop in time; killing it");
                let _ = child.kill();
                let _ = child.wait();
                return;
            }
        }
    }
}

/// Asks `child` to end (SIGTERM), waits up to `grace` and kills it then.
pub fn terminate(child: &mut Child, grace: std::time::Duration, name: &str) {
    // SAFETY: signalling our own child by its pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    wait_or_kill(child, std::time::Instant::now() + grace, name);
}
