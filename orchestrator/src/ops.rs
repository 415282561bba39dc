//! Commands on a running `sitecrew train`: `status` (reads the run's `status.json`, which the
//! orchestrator rewrites four times a second from the processes' heartbeats), `scale` and `swap`
//! (requests to the orchestrator over the run's iceoryx2 `requests` service, answered once the
//! work is done or refused).

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use serde_json::{Value, json};
use sitecrew_ipc_schema::{Channel, IpcContext, Request, RequestClient, RequestKind, unix_ns};

/// Arguments of `sitecrew status`.
#[derive(Args, Debug, Clone)]
pub struct StatusArgs {
    /// The run directory.
    #[arg(long, value_name = "RUN_DIR")]
    pub run: PathBuf,
    /// One JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `sitecrew scale`.
#[derive(Args, Debug, Clone)]
pub struct ScaleArgs {
    /// The run directory.
    #[arg(long, value_name = "RUN_DIR")]
    pub run: PathBuf,
    /// Actor processes wanted.
    #[arg(long)]
    pub actors: usize,
    /// Scale a joined host instead of the learner's: its number, or the name it joined with
    /// (`joined-hosts` in the run directory lists them).
    #[arg(long)]
    pub host: Option<String>,
    /// The run's bridge endpoint to reach the host through (default: the run's `listen`, with an
    /// address of 0.0.0.0 read as 127.0.0.1).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Option<String>,
}

/// Arguments of `sitecrew swap`.
#[derive(Args, Debug, Clone)]
pub struct SwapArgs {
    /// The run directory.
    #[arg(long, value_name = "RUN_DIR")]
    pub run: PathBuf,
    /// The checkpoint whose policy the actors should act with.
    #[arg(long)]
    pub checkpoint: PathBuf,
}

/// A run's status older than this means its orchestrator is gone.
const STALE_MS: u64 = 5000;

/// The run's status with `live` (its orchestrator process exists and wrote the file recently).
pub fn read_status(run_dir: &Path) -> Result<Value> {
    let path = run_dir.join("status.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{} has no readable status.json (is it a run directory?)", run_dir.display()))?;
    let mut v: Value = serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))?;
    let age = (unix_ns() / 1_000_000).saturating_sub(v["updated_unix_ms"].as_u64().unwrap_or(0));
    let pid = v["supervisor_pid"].as_u64().unwrap_or(0) as i32;
    // SAFETY: kill with signal 0 only checks that the process exists.
    let exists = pid > 0 && unsafe { libc::kill(pid, 0) } == 0;
    let live = exists && age < STALE_MS && v["state"] == "running";
    v["live"] = json!(live);
    v["status_age_ms"] = json!(age);
    Ok(v)
}

/// `sitecrew status`.
pub fn status(args: StatusArgs) -> Result<()> {
    let v = read_status(&args.run)?;
    if args.json {
        println!("{}", serde_json::to_string(&v)?);
        return Ok(());
    }
    let state = if v["live"] == true {
        "running".to_string()
    } else {
        format!("not running ({})", v["state"].as_str().unwrap_or("?"))
    };
    println!(
        "run {}  {}  {}  elapsed {:.0} s  restarts {}",
        v["run"].as_str().unwrap_or("?"),
        v["scenario"].as_str().unwrap_or("?"),
        state,
        v["elapsed_s"].as_f64().unwrap_or(0.0),
        v["restarts"]
    );
    let l = &v["learner"];
    let m = &v["last_metrics"];
    println!(
        "learner  pid {}  incarnation {}  {}  policy v{}  updates {}  {:.0} samples/s  lag mean {} max {}  success {:.1}%",
        l["pid"],
        l["incarnation"],
        l["state"].as_str().unwrap_or("?"),
        l["policy_version"],
        l["updates"],
        m["samples_per_s"].as_f64().unwrap_or(0.0),
        l["lag_mean"],
        l["lag_max"],
        100.0 * m["episodes"]["success_rate"].as_f64().unwrap_or(0.0),
    );
    println!(
        "{:>5} {:>5} {:>8} {:>5} {:>10} {:>8} {:>12} {:>9}",
        "actor", "host", "pid", "inc", "state", "version", "samples/s", "episodes"
    );
    let cell =
        |v: &Value| if v.is_null() { "-".to_string() } else { v.as_str().map_or_else(|| v.to_string(), String::from) };
    // This host's actors (host 0), then the joined hosts'.
    let local = v["actors"].as_array().into_iter().flatten();
    for a in local.chain(v["remote_actors"].as_array().into_iter().flatten()) {
        println!(
            "{:>5} {:>5} {:>8} {:>5} {:>10} {:>8} {:>12.0} {:>9}",
            cell(&a["id"]),
            a["host"].as_u64().unwrap_or(0),
            cell(&a["pid"]),
            cell(&a["incarnation"]),
            cell(&a["state"]),
            cell(&a["policy_version"]),
            a["samples_per_s"].as_f64().unwrap_or(0.0),
            cell(&a["episodes"])
        );
    }
    Ok(())
}

/// Sends `request` to the orchestrator of the live run in `run_dir` and returns its reply text;
/// a refusal is an error with the orchestrator's reason.
fn ask(run_dir: &Path, request: Request, timeout: Duration) -> Result<(u64, String)> {
    let status = read_status(run_dir)?;
    let run = status["run"].as_str().context("status.json names no run")?.to_string();
    if status["live"] != true {
        bail!(
            "run {run} in {} is not running (state {}, status {} ms old)",
            run_dir.display(),
            status["state"].as_str().unwrap_or("?"),
            status["status_age_ms"]
        );
    }
    let ctx = IpcContext::new(&run)?;
    let mut client = RequestClient::new(&ctx, Channel::Requests)?;
    let reply = client.call(&request, timeout)?;
    if !reply.is_ok() {
        bail!("refused: {}", reply.text());
    }
    Ok((reply.value, reply.text()))
}

/// `sitecrew scale`.
pub fn scale(args: ScaleArgs) -> Result<()> {
    if let Some(host) = &args.host {
        return scale_host(&args, host);
    }
    let (n, text) = ask(&args.run, Request::new(RequestKind::Scale, args.actors as u64, ""), Duration::from_secs(10))?;
    println!("{text} (now {n})");
    Ok(())
}

/// `sitecrew scale --host`: through the run's bridge to the joined host's supervisor.
fn scale_host(args: &ScaleArgs, host: &str) -> Result<()> {
    let status = read_status(&args.run)?;
    let run = status["run"].as_str().context("status.json names no run")?.to_string();
    if status["live"] != true {
        bail!("run {run} in {} is not running", args.run.display());
    }
    let hosts = sitecrew_bridge::listen::read_hosts(&args.run.join(sitecrew_bridge::listen::HOSTS_FILE));
    let number = match host.parse::<u32>() {
        Ok(n) if hosts.iter().any(|h| h.0 == n) => n,
        _ => match hosts.iter().find(|h| h.1 == host) {
            Some(h) => h.0,
            None => bail!(
                "no host {host} joined run {run} (joined: {})",
                hosts.iter().map(|(n, name)| format!("{n} {name}")).collect::<Vec<_>>().join(", ")
            ),
        },
    };
    let endpoint = match &args.connect {
        Some(e) => e.clone(),
        None => {
            let path = args.run.join("config.toml");
            let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
            let cfg: toml::Value = toml::from_str(&text).with_context(|| format!("{} is not TOML", path.display()))?;
            let listen = cfg.get("listen").and_then(|v| v.as_str());
            listen
                .context("the run does not listen for other hosts (no `listen` in its config.toml)")?
                .replace("0.0.0.0", "127.0.0.1")
        }
    };
    let actors = u32::try_from(args.actors).context("--actors is out of range")?;
    let key = sitecrew_bridge::key::RunKey::read(&args.run.join("run.key"))?;
    let (n, text) = sitecrew_bridge::remote::ask_scale(&endpoint, &key, &run, number, actors)?;
    println!("{text} (host {number}, now {n})");
    Ok(())
}

/// `sitecrew swap`.
pub fn swap(args: SwapArgs) -> Result<()> {
    let path = std::fs::canonicalize(&args.checkpoint)
        .with_context(|| format!("cannot read the checkpoint {}", args.checkpoint.display()))?;
    let text = path.to_str().context("the checkpoint path is not UTF-8")?;
    if text.len() > sitecrew_ipc_schema::request::MAX_TEXT {
        bail!("the checkpoint path is longer than {} bytes", sitecrew_ipc_schema::request::MAX_TEXT);
    }
    let (version, text) = ask(&args.run, Request::new(RequestKind::Swap, 0, text), Duration::from_secs(20))?;
    println!("{text} (policy version {version})");
    Ok(())
}
