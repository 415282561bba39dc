//! The training config of `sitecrew train`: a TOML file (`--config`), overridden by flags, printed
//! whole by `--print-config` and saved as `config.toml` in the run directory.
//!
//! Precedence: built-in defaults < `--config FILE` < command-line flags. Unknown keys are refused,
//! and every error names the key (`actors`, `budget.minutes`, `ppo.lr`, …) and the file.

use std::path::Path;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use sitecrew_learner::device::DeviceChoice;
use sitecrew_learner::imitate::ImitationConfig;
use sitecrew_learner::ppo::PpoConfig;

/// Most actor processes a run takes (the shared-memory services are sized for it, with room for
/// the dead slots of restarted actors until iceoryx2 reclaims them).
pub const MAX_ACTORS: usize = 32;

/// Most robot-steps one update may gather.
pub const MAX_SAMPLES_PER_UPDATE: usize = 1 << 24;

/// The whole effective training config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Embedded scenario name or path to a scenario TOML file.
    pub scenario: String,
    /// Actor processes at the start (`sitecrew scale` changes it while training runs).
    pub actors: usize,
    /// Environments per actor.
    pub envs_per_actor: usize,
    /// Steps per rollout chunk (T).
    pub steps_per_chunk: usize,
    /// Robot-steps per PPO update (the paper's T^th).
    pub samples_per_update: usize,
    /// Chunks an actor may have sent that the learner has not taken yet before it waits to fill
    /// the next: 1 keeps every step the learner reads at most one update old.
    pub chunks_in_flight: u64,
    /// Hidden units of the policy and critic.
    pub hidden: u32,
    /// Seed of everything.
    pub seed: u64,
    /// Checkpoint every this many updates.
    pub checkpoint_every: u64,
    /// Zenoh endpoint where other hosts join the run (`sitecrew join`), e.g. `tcp/0.0.0.0:7447`;
    /// none: this host only.
    pub listen: Option<String>,
    /// When to stop.
    pub budget: Budget,
    /// Restarts of crashed processes.
    pub supervision: Supervision,
    /// The learner process.
    pub learner: LearnerSection,
    /// PPO hyperparameters (the learner's `PpoConfig`).
    pub ppo: PpoConfig,
    /// The warm start: behaviour cloning of a baseline before PPO (off with `episodes = 0`).
    pub imitate: Imitate,
}

/// `[imitate]`: clone a demonstrator's episodes into the networks before PPO starts (see
/// `sitecrew_learner::imitate`). The demonstrations are recorded on seeds no evaluation uses
/// (from `seed · 1000 + 10⁹`), and only the episodes the demonstrator finished are kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Imitate {
    /// Demonstrated episodes (0: no warm start).
    pub episodes: usize,
    /// The demonstrator: a baseline's name (`oracle`, `greedy`).
    pub demonstrator: String,
    /// DAgger rounds after the first fit: the clone drives `episodes` new episodes, the
    /// demonstrator labels every step, and the clone is fitted again on everything so far.
    pub dagger_rounds: usize,
    /// Most demonstration rows kept (robot-steps; about 1.5 kB each on `site-large`): past it,
    /// a round's new rows replace the oldest.
    pub max_rows: usize,
    /// Minibatch steps of each fit.
    pub steps: usize,
    /// Rows per minibatch step.
    pub minibatch: usize,
    /// Adam's learning rate while cloning.
    pub lr: f64,
    /// Lower bound of the drive's `log_std` while cloning.
    pub min_log_std: f32,
}

impl Default for Imitate {
    fn default() -> Self {
        let fit = ImitationConfig::default();
        Self {
            episodes: 0,
            demonstrator: "oracle".into(),
            dagger_rounds: 2,
            max_rows: 500_000,
            steps: fit.steps,
            minibatch: fit.minibatch,
            lr: fit.lr,
            min_log_std: fit.min_log_std,
        }
    }
}

impl Imitate {
    /// The learner's fitting parameters.
    pub fn fit(&self) -> ImitationConfig {
        ImitationConfig { steps: self.steps, minibatch: self.minibatch, lr: self.lr, min_log_std: self.min_log_std }
    }
}

/// `[learner]`: where the learner runs.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerSection {
    /// `cpu` (burn flex, the default) or `wgpu` (a Vulkan GPU; a build with `--features wgpu`).
    pub device: DeviceChoice,
}

/// When to stop; the first budget reached ends the run. With none given, 15 minutes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Budget {
    /// PPO updates.
    pub updates: Option<u64>,
    /// Robot-steps consumed by the learner.
    pub samples: Option<u64>,
    /// Minutes of wall time.
    pub minutes: Option<f64>,
    /// Success rate over the last 100 training episodes.
    pub target_success: Option<f64>,
    /// Share of the last 100 episodes whose team r_logic return is at its maximum.
    pub target_logic: Option<f64>,
}

/// How crashed processes are restarted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Supervision {
    /// Restarts of one process within `window_s` after which the run gives up on it (an actor is
    /// left out, the learner ends the run).
    pub max_restarts: u32,
    /// The window of `max_restarts`, seconds.
    pub window_s: f64,
    /// Delay before the first restart, milliseconds; doubled for each failure in a row.
    pub backoff_initial_ms: u64,
    /// Longest delay between restarts, milliseconds.
    pub backoff_max_ms: u64,
    /// A process that has run this long is healthy again: its next failure restarts at once.
    pub stable_after_s: f64,
}

impl Default for Supervision {
    fn default() -> Self {
        Self { max_restarts: 30, window_s: 60.0, backoff_initial_ms: 0, backoff_max_ms: 5000, stable_after_s: 10.0 }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            scenario: "default".into(),
            actors: 2,
            envs_per_actor: 32,
            steps_per_chunk: 32,
            samples_per_update: 6144,
            chunks_in_flight: 1,
            hidden: 64,
            seed: 0,
            checkpoint_every: 10,
            listen: None,
            budget: Budget::default(),
            supervision: Supervision::default(),
            learner: LearnerSection::default(),
            ppo: PpoConfig::default(),
            imitate: Imitate::default(),
        }
    }
}

impl TrainConfig {
    /// Reads a config file; an unknown key, a wrong type or a bad value is an error naming the
    /// key and the file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let cfg: TrainConfig = toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        cfg.validate().with_context(|| format!("in {}", path.display()))?;
        Ok(cfg)
    }

    /// The config as a TOML file (what `--print-config` prints; a valid `--config`).
    pub fn to_toml(&self) -> Result<String> {
        let body = toml::to_string_pretty(self).context("cannot write the config as TOML")?;
        Ok(format!("# sitecrew training config (`sitecrew train --config FILE`); flags override these values.\n{body}"))
    }

    /// Robot-steps per update as the learner gathers them, for chunks of `chunk` robot-steps:
    /// `samples_per_update`, raised to one chunk from each actor the run starts with where it is
    /// less. With fewer, every update leaves one actor's chunk waiting behind another's; it is
    /// read a version later and, where a chunk spans versions, past the `[ppo] max_lag` limit
    /// and dropped (`site-large`, 6 robots to a chunk of 6,144 robot-steps, 2 actors: 30% of
    /// the chunks at 6,144).
    pub fn samples_per_update_for(&self, chunk: usize) -> usize {
        self.samples_per_update.max(self.actors.saturating_mul(chunk))
    }

    /// Refuses values that cannot work, naming the key.
    pub fn validate(&self) -> Result<()> {
        if self.actors == 0 && self.listen.is_none() {
            bail!("config `actors`: must be at least 1 (0 only with `listen`, where other hosts bring the actors)");
        }
        let positive = [
            ("envs_per_actor", self.envs_per_actor),
            ("steps_per_chunk", self.steps_per_chunk),
            ("samples_per_update", self.samples_per_update),
            ("chunks_in_flight", self.chunks_in_flight as usize),
            ("hidden", self.hidden as usize),
        ];
        for (key, v) in positive {
            if v == 0 {
                bail!("config `{key}`: must be at least 1");
            }
        }
        let at_most = [
            ("actors", self.actors, MAX_ACTORS),
            ("envs_per_actor", self.envs_per_actor, 4096),
            ("steps_per_chunk", self.steps_per_chunk, 4096),
            ("samples_per_update", self.samples_per_update, MAX_SAMPLES_PER_UPDATE),
            ("chunks_in_flight", self.chunks_in_flight as usize, sitecrew_ipc_schema::MAX_CHUNKS_IN_FLIGHT as usize),
            ("hidden", self.hidden as usize, 4096),
        ];
        for (key, v, max) in at_most {
            if v > max {
                bail!("config `{key}`: at most {max}, got {v}");
            }
        }

        let b = &self.budget;
        if let Some(m) = b.minutes
            && !(m.is_finite() && m > 0.0)
        {
            bail!("config `budget.minutes`: must be a positive number, got {m}");
        }
        for (key, v) in [("budget.target_success", b.target_success), ("budget.target_logic", b.target_logic)] {
            if let Some(v) = v
                && !(0.0..=1.0).contains(&v)
            {
                bail!("config `{key}`: must be within 0..=1, got {v}");
            }
        }
        let s = &self.supervision;
        if !(s.window_s.is_finite() && s.window_s > 0.0) {
            bail!("config `supervision.window_s`: must be a positive number, got {}", s.window_s);
        }
        if !(s.stable_after_s.is_finite() && s.stable_after_s >= 0.0) {
            bail!("config `supervision.stable_after_s`: must be a number ≥ 0, got {}", s.stable_after_s);
        }
        if self.imitate.episodes > 0 {
            if !sitecrew_env::policy::BASELINES.contains(&self.imitate.demonstrator.as_str())
                || self.imitate.demonstrator == "random"
            {
                bail!(
                    "config `imitate.demonstrator`: `{}` is not a baseline to learn from (oracle or greedy)",
                    self.imitate.demonstrator
                );
            }
            if self.imitate.max_rows == 0 {
                bail!("config `imitate.max_rows`: must be at least 1");
            }
            self.imitate
                .fit()
                .validate()
                .map_err(|e| anyhow::anyhow!("config `imitate.{}", e.to_string().trim_start_matches("config `")))?;
        }
        self.ppo
            .validate()
            .map_err(|e| anyhow::anyhow!("config `ppo.{}", e.to_string().trim_start_matches("config `")))?;
        Ok(())
    }

    /// Whether no budget is set (then the run gets 15 minutes).
    pub fn has_budget(&self) -> bool {
        let b = &self.budget;
        b.updates.is_some()
            || b.samples.is_some()
            || b.minutes.is_some()
            || b.target_success.is_some()
            || b.target_logic.is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_update_takes_a_chunk_from_each_starting_actor() {
        let cfg = TrainConfig::default();
        // default: 3 robots × 32 envs × 32 steps = 3,072 per chunk, two actors: 6,144 as set.
        assert_eq!(cfg.samples_per_update_for(3072), 6144);
        // site-large: 6 robots, 6,144 per chunk: two chunks.
        assert_eq!(cfg.samples_per_update_for(6144), 12_288);
        let four = TrainConfig { actors: 4, samples_per_update: 100_000, ..TrainConfig::default() };
        assert_eq!(four.samples_per_update_for(6144), 100_000, "more than that is kept");
        let remote_only =
            TrainConfig { actors: 0, listen: Some("tcp/127.0.0.1:7447".into()), ..TrainConfig::default() };
        assert_eq!(remote_only.samples_per_update_for(6144), 6144);
    }

    #[test]
    fn printed_config_reads_back() {
        let mut cfg = TrainConfig::default();
        cfg.budget.updates = Some(7);
        cfg.ppo.lr = 1e-3;
        let text = cfg.to_toml().unwrap();
        let back: TrainConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, cfg);
    }

    #[test]
    fn errors_name_the_key() {
        let e = toml::from_str::<TrainConfig>("actorz = 3").unwrap_err().to_string();
        assert!(e.contains("actorz"), "{e}");
        let e = toml::from_str::<TrainConfig>("[ppo]\nlrr = 3").unwrap_err().to_string();
        assert!(e.contains("lrr"), "{e}");
        let cfg: TrainConfig = toml::from_str("actors = 0").unwrap();
        assert!(cfg.validate().unwrap_err().to_string().contains("`actors`"));
        let cfg: TrainConfig = toml::from_str("[budget]\nminutes = -1").unwrap();
        assert!(cfg.validate().unwrap_err().to_string().contains("budget.minutes"));
        let cfg: TrainConfig = toml::from_str("[ppo]\nlr = -1").unwrap();
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("ppo.lr"), "{e}");
    }
}
