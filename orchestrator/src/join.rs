//! More than one machine: `sitecrew join` runs actors on this host for a run whose learner is on
//! another (`sitecrew train --listen …`), and the hidden `sitecrew bridge` is the process on
//! either host that carries the run's messages between them (`sitecrew-bridge`).
//!
//! `join` asks the run to let it in (the run's key, then the handshake), writes what the run
//! told it into a run directory of its own, and supervises a bridge and its actors on a bus of
//! its own (the run's id with `-h<host>`), restarting what crashes, until the run ends, the
//! learner's host goes away, or Ctrl-C; it leaves no shared memory behind.

use std::path::{Path, PathBuf};
use std::process::Child;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use serde_json::json;
use sitecrew_bridge::handshake::{JoinRequest, MAX_ACTORS_PER_HOST, RunInfo};
use sitecrew_bridge::key::RunKey;
use sitecrew_bridge::{listen, remote};
use sitecrew_env::Scenario;
use sitecrew_ipc_schema::control::ALL_ACTORS;
use sitecrew_ipc_schema::{
    Channel, Command as Ctl, ControlPublisher, IpcContext, Reply, RequestKind, RequestServer, cleanup, leftover_files,
    validate_run_id,
};

use crate::spawn::{self, RunShape};

/// Arguments of `sitecrew join`.
#[derive(Args, Debug, Clone)]
pub struct JoinArgs {
    /// The learner's host, as `train --listen` printed it (e.g. `tcp/hostA:7447`).
    #[arg(long)]
    pub connect: String,
    /// The run's key file (`run.key` in the run directory; copy it here with mode 0600).
    #[arg(long)]
    pub key_file: PathBuf,
    /// Actor processes on this host.
    #[arg(long, default_value_t = 2)]
    pub actors: u32,
    /// Environments per actor: must be the run's (its chunks have that shape); the run's when
    /// left out.
    #[arg(long)]
    pub envs_per_actor: Option<u32>,
    /// This host's run directory (default: runs/<run>-h<host>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// The name this host gives itself in the run's logs (default: its hostname).
    #[arg(long)]
    pub host_name: Option<String>,
    /// Chunks each actor of this host may have on their way that the learner has not taken yet
    /// (1–16; the run's `chunks_in_flight` when left out). Over a link whose round trip is a
    /// sizeable part of filling a chunk, 2 lets an actor fill the next chunk while the last one
    /// crosses, at the price of one chunk more of policy lag.
    #[arg(long)]
    pub chunks_in_flight: Option<u64>,
    /// For `sitecrew bench swap --remote`: each actor logs its first step on every weights
    /// version to `swap-<actor id>.json` in this directory.
    #[arg(long, hide = true)]
    pub swap_logs: Option<PathBuf>,
}

/// The hidden `sitecrew bridge` process.
#[derive(Subcommand, Debug, Clone)]
pub enum BridgeCmd {
    /// The learner's side (started by `train --listen`).
    Listen(BridgeArgs),
    /// A joined host's side (started by `join`).
    Remote(BridgeArgs),
}

/// Arguments of both sides of `sitecrew bridge`.
#[derive(Args, Debug, Clone)]
pub struct BridgeArgs {
    /// The run id of this host's bus.
    #[arg(long)]
    pub run: String,
    /// Zenoh endpoint: where to listen (learner's side) or connect (joined host).
    #[arg(long)]
    pub endpoint: String,
    /// The run's key file.
    #[arg(long)]
    pub key_file: PathBuf,
    /// The run's description for joiners (JSON, written by `train` / `join`).
    #[arg(long)]
    pub info: PathBuf,
    /// A joined host's window: chunks on their way that the learner has not taken yet.
    #[arg(long, default_value_t = 1)]
    pub window: u64,
}

/// Exit code of a joined host's bridge when the learner's side went away.
const EXIT_LEARNER_GONE: i32 = 3;

fn read_info(path: &Path) -> Result<RunInfo> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not a run description", path.display()))
}

/// Runs one side of the bridge until it is told to stop (SIGTERM, Ctrl-C) or its run ends.
pub fn bridge(cmd: BridgeCmd) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        let _ = ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst));
    }
    match cmd {
        BridgeCmd::Listen(a) => {
            let args = listen::ListenArgs {
                run: a.run,
                endpoint: a.endpoint,
                key_file: a.key_file,
                info: read_info(&a.info)?,
            };
            let counts = listen::run(&args, &stop)?;
            println!("{}", counts_json("listen", None, &counts));
            Ok(())
        }
        BridgeCmd::Remote(a) => {
            let args = remote::RemoteArgs {
                local_run: a.run,
                endpoint: a.endpoint,
                key_file: a.key_file,
                info: read_info(&a.info)?,
                window: a.window,
            };
            let (end, counts) = remote::run(&args, &stop)?;
            println!("{}", counts_json("remote", Some(end), &counts));
            if end == remote::End::LearnerGone {
                std::process::exit(EXIT_LEARNER_GONE);
            }
            Ok(())
        }
    }
}

/// The report line of a bridge process.
fn counts_json(side: &str, end: Option<remote::End>, c: &sitecrew_bridge::BridgeCounts) -> serde_json::Value {
    json!({ "bridge": side, "end": end.map(|e| format!("{e:?}")), "chunks": c.chunks, "episodes": c.episodes,
            "weights": c.weights, "controls": c.controls, "rejected": c.rejected })
}

/// This host's run id: the run's with `-h<host>`, or a shorter stand-in when that is too long.
fn local_run_id(info: &RunInfo) -> String {
    let id = format!("{}-h{}", info.run_id, info.host);
    if validate_run_id(&id).is_ok() {
        return id;
    }
    let hash = info.run_id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
    format!("j{hash:016x}-h{}", info.host)
}

fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname").map(|s| s.trim().to_string()).unwrap_or_else(|_| "host".into())
}

/// A supervised process of `join`.
struct Proc {
    name: String,
    child: Option<Child>,
    incarnation: u32,
    restart_at: Option<Instant>,
    in_a_row: u32,
    started: Instant,
}

impl Proc {
    fn new(name: String, child: Child) -> Self {
        Proc { name, child: Some(child), incarnation: 0, restart_at: None, in_a_row: 0, started: Instant::now() }
    }

    /// Notes an exit: schedules a restart with a backoff that doubles for failures in a row.
    fn failed(&mut self) {
        if self.started.elapsed() > Duration::from_secs(10) {
            self.in_a_row = 0;
        }
        self.in_a_row += 1;
        let backoff = Duration::from_millis((200u64 << self.in_a_row.min(6)).min(10_000));
        self.restart_at = Some(Instant::now() + backoff);
    }
}

/// Runs `sitecrew join`.
pub fn join(args: JoinArgs) -> Result<()> {
    if let Some(n) = args.chunks_in_flight
        && !(1..=sitecrew_ipc_schema::MAX_CHUNKS_IN_FLIGHT).contains(&n)
    {
        bail!("--chunks-in-flight must be 1 to {}, not {n}", sitecrew_ipc_schema::MAX_CHUNKS_IN_FLIGHT);
    }
    let key = RunKey::read(&args.key_file)?;
    let request = JoinRequest {
        host: args.host_name.clone().unwrap_or_else(host_name),
        actors: args.actors,
        envs_per_actor: args.envs_per_actor,
    };
    let mut info = remote::ask_to_join(&args.connect, &key, &request)?;
    // This host's flow-control window: its actors and its bridge read it from `info`.
    info.chunks_in_flight = args.chunks_in_flight.unwrap_or(info.chunks_in_flight);
    let scenario = Scenario::from_toml(&info.scenario_toml, &info.scenario_origin)
        .with_context(|| format!("the run's scenario `{}` does not load here", info.scenario_origin))?;
    let (model, rdims) =
        sitecrew_actor::process::dims_for(&scenario, info.envs as usize, info.steps as usize, info.hidden)?;
    if model != info.model_dims() || rdims != info.rollout_dims() {
        bail!(
            "the run's scenario gives other shapes here (model {model:?} vs the run's {:?}, chunks {rdims:?} vs {:?}): run the same sitecrew on every host",
            info.model_dims(),
            info.rollout_dims()
        );
    }
    let local = local_run_id(&info);
    let run_dir = args.run_dir.clone().unwrap_or_else(|| PathBuf::from("runs").join(&local));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
    let scenario_path = run_dir.join("scenario.toml");
    std::fs::write(&scenario_path, &info.scenario_toml)
        .with_context(|| format!("cannot write {}", scenario_path.display()))?;
    let info_path = run_dir.join("bridge.json");
    std::fs::write(&info_path, serde_json::to_string_pretty(&info)?)
        .with_context(|| format!("cannot write {}", info_path.display()))?;
    let _ = cleanup(&local);
    eprintln!(
        "sitecrew join: host {} of run {} (actors {}..{}), bus {local}, logs in {}",
        info.host,
        info.run_id,
        info.actor_id_base,
        info.actor_id_base + args.actors - 1,
        run_dir.display()
    );

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        let _ = ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst));
    }
    let ctx = IpcContext::new(&local)?;
    let mut control = ControlPublisher::new(&ctx)?;
    let s = |v: &dyn ToString| v.to_string();
    let bridge_args: Vec<String> = vec![
        "bridge".into(),
        "remote".into(),
        "--run".into(),
        local.clone(),
        "--endpoint".into(),
        args.connect.clone(),
        "--key-file".into(),
        std::fs::canonicalize(&args.key_file)?.display().to_string(),
        "--info".into(),
        info_path.display().to_string(),
        "--window".into(),
        (args.actors as u64 * info.chunks_in_flight).to_string(),
    ];
    let bridge_log = run_dir.join("bridge.log");
    let mut bridge = Proc::new("bridge".into(), spawn::start("bridge", &bridge_args, &bridge_log)?);
    let shape = RunShape { run_id: &local, model, rdims, seed: info.seed, chunks_in_flight: info.chunks_in_flight };
    let scenario_arg = scenario_path.display().to_string();
    let actor_cmd = |id: u32, incarnation: u32| -> Result<Child> {
        let mut a = spawn::actor_args(&shape, id, &scenario_arg);
        // A chunk the bridge held when it was killed goes again to the next one.
        a.extend(["--incarnation".into(), s(&incarnation), "--keep-in-flight".into()]);
        if let Some(dir) = &args.swap_logs {
            a.extend(["--swap-log".into(), dir.join(format!("swap-{id}.json")).display().to_string()]);
        }
        spawn::start(&format!("actor {id}"), &a, &run_dir.join(format!("actor-{id}.log")))
    };
    let mut actors = Vec::new();
    for k in 0..args.actors {
        let id = info.actor_id_base + k;
        actors.push((id, Proc::new(format!("actor {id}"), actor_cmd(id, 0)?)));
    }
    // `sitecrew scale --host` arrives through the bridge as a request on this host's bus.
    let requests = RequestServer::new(&ctx, Channel::Requests)?;
    // Actors scaled away, until they have stopped (killed after 10 s).
    let mut leaving: Vec<(Proc, Instant)> = Vec::new();
    // The last incarnation of every actor id this host ran: one started again gets a higher one.
    let mut last_incarnation = std::collections::HashMap::new();
    let mut restarts = 0u32;
    let mut learner_gone_since: Option<Instant> = None;
    let why = loop {
        if stop.load(Ordering::SeqCst) {
            break "interrupted";
        }
        let mut want = None;
        requests.serve(|kind, req| match kind {
            RequestKind::Scale if (1..=u64::from(MAX_ACTORS_PER_HOST)).contains(&req.value) => {
                want = Some(req.value as u32);
                Reply::done(req.value, &format!("host {} scaling to {} actors", info.host, req.value))
            }
            RequestKind::Scale => {
                Reply::refused(&format!("a joined host runs 1..={MAX_ACTORS_PER_HOST} actors, not {}", req.value))
            }
            other => Reply::refused(&format!("a joined host does not serve {other:?} requests")),
        })?;
        if let Some(n) = want {
            eprintln!("sitecrew join: scaling to {n} actors");
            while actors.len() < n as usize {
                let id = info.actor_id_base + actors.len() as u32;
                let incarnation = last_incarnation.get(&id).map_or(0, |i: &u32| i + 1);
                let mut p = Proc::new(format!("actor {id}"), actor_cmd(id, incarnation)?);
                p.incarnation = incarnation;
                actors.push((id, p));
            }
            while actors.len() > n as usize {
                let (id, p) = actors.pop().expect("more actors than wanted");
                last_incarnation.insert(id, p.incarnation);
                control.send(Ctl::Stop, id)?;
                leaving.push((p, Instant::now() + Duration::from_secs(10)));
            }
        }
        leaving.retain_mut(|(p, deadline)| {
            let Some(child) = p.child.as_mut() else { return false };
            match child.try_wait() {
                Ok(None) if Instant::now() < *deadline => true,
                Ok(None) => {
                    spawn::terminate(child, Duration::from_secs(1), &p.name);
                    false
                }
                _ => false,
            }
        });
        if let Some(child) = bridge.child.as_mut()
            && let Ok(Some(exit)) = child.try_wait()
        {
            bridge.child = None;
            match exit.code() {
                Some(0) => break "the run ended",
                Some(EXIT_LEARNER_GONE) => {
                    learner_gone_since.get_or_insert_with(Instant::now);
                    eprintln!("sitecrew join: the learner's host went away; trying to reach it again");
                }
                _ => eprintln!("sitecrew join: the bridge exited ({exit}); restarting it"),
            }
            bridge.failed();
        }
        if learner_gone_since.is_some_and(|t| t.elapsed() > Duration::from_secs(30)) {
            break "the learner's host has been gone for 30 s";
        }
        if bridge.restart_at.is_some_and(|t| Instant::now() >= t) {
            bridge.restart_at = None;
            bridge.child = Some(spawn::start("bridge", &bridge_args, &bridge_log)?);
            bridge.started = Instant::now();
            restarts += 1;
        }
        for (id, p) in actors.iter_mut() {
            if let Some(child) = p.child.as_mut()
                && let Ok(Some(exit)) = child.try_wait()
            {
                p.child = None;
                let _ = cleanup(&local);
                if exit.success() {
                    // It was told to stop (the run is ending): it stays stopped.
                    continue;
                }
                tracing::warn!(process = %p.name, %exit, "exited; restarting");
                p.failed();
            }
            if p.restart_at.is_some_and(|t| Instant::now() >= t) {
                p.restart_at = None;
                p.incarnation += 1;
                p.child = Some(actor_cmd(*id, p.incarnation)?);
                p.started = Instant::now();
                restarts += 1;
            }
        }
        if bridge.child.is_some() {
            learner_gone_since = None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    // Stop the actors (each finishes and sends its chunk), then the bridge.
    let _ = control.send(Ctl::Stop, ALL_ACTORS);
    let deadline = Instant::now() + Duration::from_secs(10);
    for (_, p) in actors.iter_mut() {
        if let Some(child) = p.child.as_mut() {
            spawn::wait_or_kill(child, deadline, &p.name);
        }
    }
    for (p, _) in leaving.iter_mut() {
        if let Some(child) = p.child.as_mut() {
            spawn::wait_or_kill(child, deadline, &p.name);
        }
    }
    if let Some(child) = bridge.child.as_mut() {
        spawn::terminate(child, Duration::from_secs(5), "bridge");
    }
    drop(requests);
    drop(control);
    drop(ctx);
    let _ = cleanup(&local);
    let left = leftover_files(&local).map(|l| l.len()).unwrap_or(0);
    if left > 0 {
        eprintln!("warning: this host's bus {local} left {left} shared-memory files");
    }
    println!(
        "{}",
        json!({ "why": why, "run": info.run_id, "host": info.host, "bus": local,
                "actors": actors.len(), "restarts": restarts, "leftover_files": left })
    );
    Ok(())
}

/// The TOML text of a scenario given as `train --scenario` takes it: an embedded name or a file.
fn scenario_toml(origin: &str) -> Result<String> {
    match sitecrew_env::config::EMBEDDED.iter().find(|(n, _)| *n == origin) {
        Some((_, text)) => Ok(text.to_string()),
        None => std::fs::read_to_string(origin).with_context(|| format!("cannot read the scenario {origin}")),
    }
}

/// The run's description for joiners: the shape its processes run with and its scenario (an
/// embedded name or a file, sent as its text).
pub fn run_info(shape: &RunShape, scenario: &str) -> Result<RunInfo> {
    let (model, rdims) = (shape.model, shape.rdims);
    let (m, r) = RunInfo::shapes(model, rdims);
    Ok(RunInfo {
        run_id: shape.run_id.to_string(),
        host: 0,
        actor_id_base: 0,
        scenario_origin: scenario.to_string(),
        scenario_toml: scenario_toml(scenario)?,
        steps: rdims.steps,
        envs: rdims.envs,
        hidden: model.hidden,
        seed: shape.seed,
        chunks_in_flight: shape.chunks_in_flight,
        model: m,
        rollout: r,
    })
}
