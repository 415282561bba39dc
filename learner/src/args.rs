//! The learner process's command line (`sitecrew learner …`, spawned by `sitecrew train` and
//! `sitecrew bench`): the run's id and directory, the network and rollout-chunk dims, the update's
//! size and budget, and where to resume from.

use crate::LearnerError;
use crate::device::DeviceChoice;
use std::path::PathBuf;

use clap::Args;
use sitecrew_ipc_schema::{ModelDims, RolloutDims};

/// Command-line arguments of the learner process.
#[derive(Args, Debug, Clone)]
pub struct LearnerArgs {
    /// Run id: the iceoryx2 prefix and service names of the run.
    #[arg(long)]
    pub run: String,
    /// Directory for metrics and checkpoints.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// PPO configuration (TOML); defaults when absent.
    #[arg(long)]
    pub ppo_config: Option<PathBuf>,
    /// Robot-steps per update (T^th).
    #[arg(long, default_value_t = 8192)]
    pub samples_per_update: usize,
    /// Write a checkpoint every this many updates (0: only at the end).
    #[arg(long, default_value_t = 10)]
    pub checkpoint_every: u64,
    /// Seed of the initial weights and minibatch shuffling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Rollout chunk buffer of the subscription.
    /// Small, so actors feel backpressure before their chunks grow stale.
    #[arg(long, default_value_t = 2)]
    pub buffer: usize,
    /// Observation length per robot.
    #[arg(long)]
    pub obs: u32,
    /// Critic input length per robot: the environment's centralized state and a one-hot of the
    /// robot (the chunks carry the state alone, once per environment).
    #[arg(long)]
    pub state: u32,
    /// Hidden units.
    #[arg(long, default_value_t = 64)]
    pub hidden: u32,
    /// Task choices.
    #[arg(long)]
    pub choices: u32,
    /// Drive action dimensions.
    #[arg(long, default_value_t = 2)]
    pub drive: u32,
    /// Steps per rollout chunk.
    #[arg(long)]
    pub steps: u32,
    /// Environments per actor.
    #[arg(long)]
    pub envs: u32,
    /// Robots per environment.
    #[arg(long)]
    pub robots: u32,
    /// Reward terms.
    #[arg(long, default_value_t = 8)]
    pub terms: u32,
    /// Names of the reward terms, for `episodes.jsonl` (comma-separated; `term<k>` when absent).
    #[arg(long, value_delimiter = ',')]
    pub term_names: Vec<String>,
    /// Roles of the robots, for `episodes.jsonl` (comma-separated; left out when absent).
    #[arg(long, value_delimiter = ',')]
    pub roles: Vec<String>,
    /// Start from this checkpoint (a `.safetensors` file the learner wrote) instead of fresh
    /// weights: version, Adam state, value normalization, RNG and counters continue from it.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Publish at least this version (a restarted learner: the orchestrator passes one more than
    /// the highest version the previous learner published), so versions never go back.
    #[arg(long, default_value_t = 0)]
    pub min_version: u64,
    /// Benchmark mode (`sitecrew bench collect|swap`): no PPO; publish the initial weights, then
    /// only receive, validate, account and release chunks (see [`sink`]).
    #[arg(long, hide = true)]
    pub sink: bool,
    /// With `--sink`: publish the weights again as a new version every this many milliseconds.
    #[arg(long, hide = true)]
    pub publish_every_ms: Option<f64>,
    /// The end of the run's time budget (unix milliseconds). With `anneal_lr` the learning rate
    /// falls linearly from `lr` at this learner's start to 0 then.
    #[arg(long)]
    pub anneal_until_unix_ms: Option<u64>,
    /// The run's update budget (the `update` count of `metrics.jsonl`), annealed to like
    /// `--anneal-until-unix-ms`.
    #[arg(long)]
    pub anneal_until_update: Option<u64>,
    /// The run's sample budget (the `samples` count of `metrics.jsonl`), annealed to like
    /// `--anneal-until-unix-ms`.
    #[arg(long)]
    pub anneal_until_samples: Option<u64>,
    /// The learner's device: `cpu` (burn flex) or `wgpu` (a Vulkan GPU; needs the `wgpu` build).
    #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
    pub device: DeviceChoice,
}

impl LearnerArgs {
    /// The model and rollout-chunk dims the arguments describe.
    pub fn dims(&self) -> Result<(ModelDims, RolloutDims), LearnerError> {
        if self.state <= self.robots {
            return Err(LearnerError::Config {
                key: "state",
                reason: format!(
                    "{} is not more than --robots {}: a critic input is a state and a one-hot of the robot",
                    self.state, self.robots
                ),
            });
        }
        let model = ModelDims {
            obs: self.obs,
            state: self.state,
            hidden: self.hidden,
            choices: self.choices,
            drive: self.drive,
        };
        let rdims = RolloutDims {
            steps: self.steps,
            envs: self.envs,
            robots: self.robots,
            obs: self.obs,
            state: self.state - self.robots,
            choices: self.choices,
            drive: self.drive,
            terms: self.terms,
        };
        Ok((model, rdims))
    }
}
