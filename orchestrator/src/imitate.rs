//! `train`'s warm start (`[imitate]`, `--imitate-episodes N`): a baseline's episodes recorded as
//! [`Demonstrations`] — per robot-step what the actor and the critic would have read, the
//! baseline's action, and the discounted return to the end of the episode — cloned into fresh
//! networks ([`sitecrew_learner::imitate`]) and saved as the run's first checkpoint (version 0),
//! from which the learner process starts as from any checkpoint.
//!
//! A clone of the demonstrator's own episodes drifts off them: a small error puts a robot where
//! the demonstrator never drove, and nothing showed it what to do there (on a generated site
//! with a walking worker, the first clone finished 1% of its episodes). So the warm start goes on
//! as DAgger does (Ross, Gordon & Bagnell, 2011): for `dagger_rounds` rounds, the clone drives
//! new episodes while the demonstrator says at every step what it would have done; those labels
//! join the demonstrations and the clone is fitted again. The critic learns the returns of the
//! episodes as they were driven.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde::Serialize;
use sitecrew_env::policy::{Policy, baseline, per_seed};
use sitecrew_env::{Actions, Buffers, EndReason, Scenario, Site, VecEnv};
use sitecrew_ipc_schema::{ModelDims, critic_inputs};
use sitecrew_learner::checkpoint::{self, Counters};
use sitecrew_learner::device::DeviceChoice;
use sitecrew_learner::imitate::{Demonstrations, ImitationReport};
use sitecrew_learner::ppo::Ppo;

use crate::config::TrainConfig;
use crate::learned::{Checkpoint, LearnedPolicy};

/// The first seed of the demonstrated episodes of a run with `seed`: far from the seeds that
/// evaluations use (`eval --seed`, the learning curve), so a warm-started policy is never
/// evaluated on an episode it was shown.
pub fn first_seed(seed: u64) -> u64 {
    1_000_000_000 + seed.wrapping_mul(1000)
}

/// What the recording did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Recorded {
    /// The demonstrator.
    pub demonstrator: String,
    /// Who drove: `demonstrator`, or `clone` (the demonstrator labelling the clone's episodes).
    pub driver: String,
    /// Episodes played.
    pub episodes: usize,
    /// Episodes finished (every task done).
    pub finished: usize,
    /// Episodes kept: those the demonstrator finished when it drove, every one the clone drove.
    pub kept: usize,
    /// Robot-steps kept.
    pub rows: usize,
    /// Seeds `first_seed..first_seed + episodes`.
    pub first_seed: u64,
    /// Mean team return of the kept episodes.
    pub mean_team_return: f64,
    /// Wall time of the recording.
    pub seconds: f64,
}

/// Plays `episodes` episodes of `scenario` on seeds from `first_seed` (on every core), driven by
/// the baseline `demonstrator` or, given `clone`, by the clone with the demonstrator's actions
/// recorded beside it; returns discounted by `gamma`. Of the demonstrator's own episodes only
/// those it finished are kept.
pub fn record(
    scenario: &Scenario,
    demonstrator: &str,
    clone: Option<Arc<Checkpoint>>,
    episodes: usize,
    first_seed: u64,
    gamma: f32,
) -> Result<(Demonstrations, Recorded)> {
    let t0 = Instant::now();
    if baseline(demonstrator, 0).is_none() {
        bail!("`{demonstrator}` is not a baseline (random, greedy, oracle)");
    }
    let site = Arc::new(Site::new(scenario.clone())?);
    let seeds: Vec<u64> = (first_seed..first_seed + episodes as u64).collect();
    let played = per_seed(&seeds, |seed| episode(site.clone(), demonstrator, clone.clone(), seed, gamma))
        .map_err(|_| anyhow::anyhow!("a recording thread panicked"))?;
    let mut demos = Demonstrations::default();
    let driver = if clone.is_some() { "clone" } else { "demonstrator" };
    let mut rec = Recorded {
        demonstrator: demonstrator.into(),
        driver: driver.into(),
        episodes,
        first_seed,
        ..Recorded::default()
    };
    for ep in played {
        let ep = ep?;
        rec.finished += ep.finished as usize;
        if ep.finished || clone.is_some() {
            rec.kept += 1;
            rec.mean_team_return += ep.team_return;
            demos.extend(ep.rows);
        }
    }
    rec.mean_team_return /= rec.kept.max(1) as f64;
    rec.rows = demos.len();
    rec.seconds = t0.elapsed().as_secs_f64();
    Ok((demos, rec))
}

/// One recorded episode.
struct Played {
    rows: Demonstrations,
    team_return: f64,
    finished: bool,
}

/// One episode on `seed`, driven by `demonstrator` or by `clone`, with the demonstrator's
/// actions as the labels.
fn episode(
    site: Arc<Site>,
    demonstrator: &str,
    clone: Option<Arc<Checkpoint>>,
    seed: u64,
    gamma: f32,
) -> Result<Played> {
    let mut env = VecEnv::from_site(site, 1, seed);
    let mut policy = baseline(demonstrator, seed).context("a baseline")?;
    let mut driver = clone.map(LearnedPolicy::new);
    let dims = env.dims();
    let (n, c) = (dims.agents(), dims.choices);
    let state_w = dims.state + dims.n_robots;
    let mut buf = Buffers::new(&dims);
    let (mut choice, mut drive) = (vec![0u32; n], vec![0f32; n * dims.drive]);
    let (mut own_choice, mut own_drive) = (choice.clone(), drive.clone());
    let mut crit = vec![0f32; n * state_w];
    let mut d = Demonstrations::default();
    let mut reward = Vec::new();
    env.reset(&mut buf.out())?;
    policy.reset(&env, 0);
    let metrics = loop {
        d.obs.extend_from_slice(&buf.obs);
        critic_inputs(&buf.state, 1, dims.n_robots, &mut crit);
        d.state.extend_from_slice(&crit);
        d.mask.extend_from_slice(&buf.mask);
        policy.act(&env, &buf, &mut choice, &mut drive);
        for (i, &k) in choice.iter().enumerate() {
            if k as usize >= c || buf.mask[i * c + k as usize] == 0 {
                bail!(
                    "the demonstrator `{demonstrator}` chose task slot {k}, which the action mask forbids (seed {seed}, robot {i})"
                );
            }
        }
        d.task.extend_from_slice(&choice);
        d.drive.extend_from_slice(&drive);
        let act = match driver.as_mut() {
            Some(clone) => {
                clone.act(&env, &buf, &mut own_choice, &mut own_drive);
                Actions { choice: &own_choice, drive: &own_drive }
            }
            None => Actions { choice: &choice, drive: &drive },
        };
        env.step(act, &mut buf.out())?;
        d.steered.extend(buf.steered.iter().map(|&s| s != 0));
        reward.extend_from_slice(&buf.reward);
        if env.finished().contains(&0) {
            break env.last_episode(0).clone();
        }
    };
    // G_t = r_t + γ G_{t+1} per robot, 0 after the last step.
    d.ret = vec![0.0; reward.len()];
    let steps = reward.len() / n.max(1);
    let mut g = vec![0.0f32; n];
    for t in (0..steps).rev() {
        for i in 0..n {
            g[i] = reward[t * n + i] + gamma * g[i];
            d.ret[t * n + i] = g[i];
        }
    }
    Ok(Played {
        rows: d,
        team_return: reward.iter().map(|&r| r as f64).sum(),
        finished: metrics.end == EndReason::Done,
    })
}

/// One round of the warm start: what was recorded and how the fit went.
#[derive(Debug, Clone, Serialize)]
pub struct Round {
    /// The recording (round 0: the demonstrator driving; then the clone).
    pub recorded: Recorded,
    /// Demonstration rows the fit saw (every round's so far).
    pub rows: usize,
    /// The fit's reports.
    pub fit: Vec<ImitationReport>,
    /// Wall time of the fit.
    pub fit_seconds: f64,
}

/// What the warm start did, written to `imitation.json` in the run directory.
#[derive(Debug, Clone, Serialize)]
pub struct WarmStart {
    /// The rounds, in order.
    pub rounds: Vec<Round>,
    /// Share of the last round's episodes the clone (before its last fit) finished.
    pub clone_success: Option<f64>,
    /// The checkpoint the learner starts from.
    pub checkpoint: PathBuf,
}

/// Records `cfg.imitate.episodes` demonstrations, clones them into fresh networks of `model`
/// (seeded like the learner's), runs the DAgger rounds, and saves the clone as `run_dir`'s
/// checkpoint of version 0.
pub fn warm_start(cfg: &TrainConfig, scenario: &Scenario, model: ModelDims, run_dir: &Path) -> Result<WarmStart> {
    let im = &cfg.imitate;
    let mut seed = first_seed(cfg.seed);
    let (mut demos, recorded) = record(scenario, &im.demonstrator, None, im.episodes, seed, cfg.ppo.gamma)?;
    demos.drop_front(demos.len().saturating_sub(im.max_rows), &model);
    if recorded.kept == 0 {
        bail!(
            "the warm start has nothing to learn from: `{}` finished none of its {} episodes of `{}`",
            im.demonstrator,
            im.episodes,
            scenario.name
        );
    }
    let mut ppo = Ppo::new_on(model, cfg.ppo.clone(), cfg.seed, DeviceChoice::Cpu)?;
    let mut rounds = Vec::with_capacity(im.dagger_rounds + 1);
    let mut recorded = Some(recorded);
    for round in 0..=im.dagger_rounds {
        let recorded = match recorded.take() {
            Some(r) => r,
            None => {
                seed += im.episodes as u64;
                let clone = Arc::new(Checkpoint { dims: model, weights: ppo.weights(), version: 0 });
                let (more, r) = record(scenario, &im.demonstrator, Some(clone), im.episodes, seed, cfg.ppo.gamma)?;
                demos.extend(more);
                let over = demos.len().saturating_sub(im.max_rows);
                demos.drop_front(over, &model);
                r
            }
        };
        let t0 = Instant::now();
        let fit = ppo.imitate(&demos, &im.fit())?;
        let fit_seconds = t0.elapsed().as_secs_f64();
        tracing::info!(
            round,
            rows = demos.len(),
            kept = recorded.kept,
            finished = recorded.finished,
            fit_seconds,
            "warm-start round"
        );
        rounds.push(Round { recorded, rows: demos.len(), fit, fit_seconds });
    }
    let checkpoint = checkpoint::save_in(run_dir, &ppo.to_checkpoint(Counters::default())?)?;
    let clone_success = rounds
        .last()
        .filter(|r| r.recorded.driver == "clone")
        .map(|r| r.recorded.finished as f64 / r.recorded.episodes.max(1) as f64);
    let ws = WarmStart { rounds, clone_success, checkpoint };
    checkpoint::write_atomic(&run_dir.join("imitation.json"), serde_json::to_string_pretty(&ws)?.as_bytes())?;
    Ok(ws)
}
