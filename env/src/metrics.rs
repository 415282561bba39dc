//! What an episode achieved: success, makespan, distance, idle time, collisions, logic
//! violations and the return of every reward term per robot.

use crate::reward::{N_TERMS, RewardTerms};

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EndReason {
    /// Still running.
    #[default]
    Running,
    /// Every task is done (terminated, success).
    Done,
    /// A collision ended it (terminated, failure).
    Collision,
    /// The maximum duration ran out (truncated).
    Timeout,
}

/// Collision kinds counted separately.
pub const COLLISION_KINDS: [&str; 4] = ["robot", "wall", "obstacle", "moving"];

/// Metrics of one episode of one environment.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeMetrics {
    /// Why it ended.
    pub end: EndReason,
    /// Steps taken.
    pub steps: u32,
    /// Seconds simulated.
    pub duration_s: f32,
    /// Time the last task was done (the episode duration when not every task was done).
    pub makespan_s: f32,
    /// Tasks done / in the schedule.
    pub tasks_done: u32,
    /// Tasks in the schedule.
    pub tasks_total: u32,
    /// Metres driven by all robots together.
    pub distance_m: f32,
    /// Metres driven on legs that reached their goal.
    pub leg_distance_m: f32,
    /// Sum of the shortest-path lengths of those legs.
    pub leg_shortest_m: f32,
    /// Metres driven by robots without a task (waiting, positioning ahead, or done), part of
    /// `distance_m`.
    pub idle_distance_m: f32,
    /// Mean over robots of the fraction of time without a task.
    pub idle_fraction: f32,
    /// Contacts that started, by kind (see [`COLLISION_KINDS`]); a robot–robot contact counts once.
    pub collisions: [u32; 4],
    /// Robot-steps whose drive the protective stop replaced by a stop.
    pub protective_stops: u32,
    /// Robot-steps whose drive the lane gate replaced by a stop.
    pub lane_gate_stops: u32,
    /// Task choices penalized with −b (wrong order).
    pub wrong_order: u32,
    /// Task choices penalized with −c (no corresponding task).
    pub no_task: u32,
    /// Return of each robot, term by term.
    pub robot_terms: Vec<[f32; N_TERMS]>,
}

impl EpisodeMetrics {
    /// Cleared metrics for `n_robots` robots (allocates once per environment).
    pub fn new(n_robots: usize, tasks_total: usize) -> Self {
        Self { robot_terms: vec![[0.0; N_TERMS]; n_robots], tasks_total: tasks_total as u32, ..Self::default() }
    }

    /// Clears in place, keeping the allocation.
    pub fn clear(&mut self) {
        let terms = std::mem::take(&mut self.robot_terms);
        let total = self.tasks_total;
        *self = Self { robot_terms: terms, tasks_total: total, ..Self::default() };
        self.robot_terms.iter_mut().for_each(|t| *t = [0.0; N_TERMS]);
    }

    /// Adds one robot's terms of one step.
    pub fn add(&mut self, robot: usize, terms: &RewardTerms) {
        for (acc, v) in self.robot_terms[robot].iter_mut().zip(terms.as_array()) {
            *acc += v;
        }
    }

    /// Whether every task was done.
    pub fn success(&self) -> bool {
        self.end == EndReason::Done
    }

    /// Contacts of every kind.
    pub fn collision_count(&self) -> u32 {
        self.collisions.iter().sum()
    }

    /// Logic violations (−b and −c choices).
    pub fn logic_violations(&self) -> u32 {
        self.wrong_order + self.no_task
    }

    /// Team return per term.
    pub fn team_terms(&self) -> [f32; N_TERMS] {
        let mut out = [0.0; N_TERMS];
        for r in &self.robot_terms {
            for (o, v) in out.iter_mut().zip(r) {
                *o += v;
            }
        }
        out
    }

    /// Team return (all terms, all robots).
    pub fn team_return(&self) -> f32 {
        self.team_terms().iter().sum()
    }

    /// Travelled over shortest distance on the legs that reached their goal (1 is optimal).
    pub fn distance_ratio(&self) -> f32 {
        if self.leg_shortest_m > 0.0 { self.leg_distance_m / self.leg_shortest_m } else { 1.0 }
    }
}
