//! # sitecrew-env
//!
//! The construction-site simulator that sitecrew's robots learn in: a walled site with a material,
//! an execution and a monitor area, static and moving obstacles, and a team of differential-drive
//! robots (bricklayers, deliverymen, inspectors) simulated as rapier2d bodies, each with a 2-D
//! laser scan cast with parry2d. Every episode draws a wall of bricks and its schedule network
//! (deliver → lay → inspect); robots pick tasks from it and drive to their goals.
//!
//! **Receives** a [`Scenario`] (TOML, validated) and, every step, one task choice and one drive
//! command per robot ([`Actions`]).
//! **Produces**, into caller-provided flat buffers ([`StepOut`]): each robot's observation and
//! action mask, each environment's global state, each robot's reward total and every reward term
//! of the paper ([`reward`]), termination and truncation flags; and per finished episode its
//! [`EpisodeMetrics`]. [`policy`] holds the non-learning baselines (random, greedy, oracle).
//!
//! It knows nothing about processes or IPC: the actor process hands it shared-memory slices.

pub mod config;
pub mod error;
pub mod generate;
pub mod grid;
pub mod layout;
pub mod metrics;
pub mod physics;
pub mod policy;
pub mod reward;
pub mod safety;
pub mod scan;
pub mod schedule;
pub mod vec_env;

pub use config::{ActionMode, DRIVE_LIMIT, MAX_ROBOTS, OnCollision, Role, Scenario, StopFor};
pub use error::{EnvError, ScenarioError};
pub use layout::{Dims, ObsLayout};
pub use metrics::{EndReason, EpisodeMetrics};
pub use reward::{N_TERMS, RewardTerms, TERM_NAMES};
pub use vec_env::{Actions, Buffers, Phase, Robot, Site, StepOut, Trace, TraceEvent, TraceKind, VecEnv};

/// Re-export of the 2-D vector type used throughout (rapier's / parry's `glam` vector).
pub use rapier2d::math::Vector;
