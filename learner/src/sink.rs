//! The benchmark sink (`sitecrew learner --sink`): the learner's end of the bus without PPO, for
//! `sitecrew bench collect` and `bench swap`.

use std::time::{Duration, Instant};

use serde_json::json;

use sitecrew_ipc_schema::control::LEARNER as LEARNER_TARGET;
use sitecrew_ipc_schema::{
    Command, ControlSubscriber, EpisodeSubscriber, IpcContext, RolloutSubscriber, WeightsPublisher,
};

use crate::args::LearnerArgs;
use crate::gather::{Accounting, Seqs, all_finite};
use crate::ppo::{Ppo, PpoConfig};
use crate::{LearnerError, ipc};

/// The benchmark sink (`--sink`): the learner's end of the bus without PPO. It publishes the
/// initial weights of a fresh [`Ppo`] once (and, with `--publish-every-ms`, the same weights again
/// as version 1, 2, … on that period), then receives every chunk, validates its header (as
/// [`RolloutSubscriber::receive`] does), accounts it by `(actor, incarnation, seq)` and checks that
/// every value is finite, as the learner does, and releases it at once. Episodes are drained.
/// When told to stop it writes `sink.json` to the run directory: the accounting, the arrival time
/// (Unix ns) of every chunk by actor and seq, and the publish time of every weights version.
pub fn sink(args: &LearnerArgs) -> Result<(), LearnerError> {
    let (model, rdims) = args.dims()?;
    let period = match args.publish_every_ms {
        Some(ms) if !(ms.is_finite() && ms > 0.0) => {
            return Err(LearnerError::Config { key: "publish-every-ms", reason: format!("{ms} is not positive") });
        }
        Some(ms) => Some(Duration::from_secs_f64(ms / 1000.0)),
        None => None,
    };
    std::fs::create_dir_all(&args.run_dir)
        .map_err(|e| LearnerError::Io { path: args.run_dir.clone(), message: e.to_string() })?;
    let ctx = IpcContext::new(&args.run).map_err(ipc)?;
    let initial = Ppo::new(model, PpoConfig::default(), args.seed)?.weights();
    let mut weights = WeightsPublisher::new(&ctx, model).map_err(ipc)?;
    let mut version = 0u64;
    weights.publish(version, &initial).map_err(ipc)?;
    let mut published = Vec::new();
    let rollouts = RolloutSubscriber::new(&ctx, rdims, args.buffer).map_err(ipc)?;
    let episodes = EpisodeSubscriber::new(&ctx).map_err(ipc)?;
    let control = ControlSubscriber::new(&ctx).map_err(ipc)?;
    let mut acct = Accounting::default();
    let mut seqs = Seqs::restore(&[]);
    let mut arrivals: Vec<(u32, u64, u64)> = Vec::with_capacity(1 << 16);
    let mut stat_buf = Vec::new();
    let mut n_episodes = 0u64;
    let mut next_publish = period.map(|p| Instant::now() + p);
    tracing::info!(run = %args.run, "sink ready");
    let mut receive = |acct: &mut Accounting, arrivals: &mut Vec<(u32, u64, u64)>| -> Result<bool, LearnerError> {
        let chunk = match rollouts.receive() {
            Ok(Some(c)) => c,
            Ok(None) => return Ok(false),
            Err(e) => {
                acct.rejected += 1;
                tracing::warn!(error = %e, "rejected a rollout chunk");
                return Ok(true);
            }
        };
        let now = sitecrew_ipc_schema::unix_ns();
        let h = *chunk.header();
        if acct.observe(&mut seqs, &h) {
            if all_finite(chunk.payload()) {
                arrivals.push((h.actor_id, h.seq, now));
            } else {
                acct.rejected += 1;
                tracing::warn!(actor = h.actor_id, seq = h.seq, "rejected a chunk with a non-finite value");
            }
        }
        Ok(true)
    };
    loop {
        if control.latest_for(LEARNER_TARGET).map_err(ipc)? == Some(Command::Stop) {
            break;
        }
        if let (Some(p), Some(at)) = (period, next_publish.as_mut())
            && Instant::now() >= *at
        {
            version += 1;
            weights.publish(version, &initial).map_err(ipc)?;
            published.push((version, sitecrew_ipc_schema::unix_ns()));
            *at += p;
            // Behind by more than a period (the machine was busy): skip the missed slots.
            if *at < Instant::now() {
                *at = Instant::now() + p;
            }
        }
        weights.update_connections().map_err(ipc)?;
        stat_buf.clear();
        n_episodes += episodes.drain_into(&mut stat_buf).map_err(ipc)?.0 as u64;
        if !receive(&mut acct, &mut arrivals)? {
            let wait = next_publish
                .map_or(Duration::from_millis(10), |at| at.saturating_duration_since(Instant::now()))
                .min(Duration::from_millis(10));
            rollouts.wait_timeout(wait).map_err(ipc)?;
        }
    }
    // The actors have stopped: take in what they sent last, so that sent = received holds.
    let mut quiet = Instant::now();
    while quiet.elapsed() < Duration::from_millis(200) {
        if receive(&mut acct, &mut arrivals)? {
            quiet = Instant::now();
        } else {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    acct.used = arrivals.len() as u64;
    let out = json!({
        "sink": true,
        "chunks": crate::metrics::ChunkCounts::from(&acct),
        "episodes": n_episodes,
        "robot_steps_per_chunk": rdims.steps * rdims.envs * rdims.robots,
        "arrivals": arrivals.iter().map(|&(a, s, t)| [a as u64, s, t]).collect::<Vec<_>>(),
        "published": published.iter().map(|&(v, t)| [v, t]).collect::<Vec<_>>(),
    });
    let path = args.run_dir.join("sink.json");
    std::fs::write(&path, format!("{out}\n")).map_err(|e| LearnerError::Io { path, message: e.to_string() })?;
    tracing::info!(chunks = arrivals.len(), versions = version, "sink stopped");
    Ok(())
}
