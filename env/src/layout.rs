//! Sizes and offsets of the observation, global state and action mask, fixed by the scenario.
//!
//! Observation of robot i (for the decentralized actor), in this order:
//! `scan[rays]` (distance / max_range) · `velocity[2]` (v/v_max, ω/ω_max) · `pose[4]`
//! (x/width, y/height, cos θ, sin θ) · `goal[6]` (has goal, Δx, Δy in the robot frame over the site
//! diagonal, the distance within [`GOAL_NEAR_M`] over it (1 farther), cos and sin of the heading
//! error) · `phase[2]` (serving,
//! carrying a brick) · `role[3]` one-hot · `agent_id[n_robots]` one-hot · `candidates[K × 10]`
//! (exists, Δx, Δy in the robot frame, distance, role match, ready, blocked, taken, the distance of
//! the nearest other robot of the task's role that holds no task (1 if none), whether this robot
//! is nearer to it than that one (1 if none, 0 on a tie); distances over the site diagonal) ·
//! `time[2]` (idle fraction, elapsed / max duration) · `neighbours[M × 9]`, with the scan on:
//! the moving obstacles within the scan's range, nearest first, then the other robots within it,
//! nearest first, M of them at most (seen, is a moving obstacle, Δx, Δy in the robot frame over
//! the range, distance over the range, their velocity relative to the robot's, in the robot
//! frame, over the robot's top speed, and the closest approach if the robot keeps its velocity
//! and the other its course, a robot's straight on, a moving obstacle's along its loop: its time
//! over a 5 s horizon and the gap between the outlines then, over the range, negative on a
//! collision course). A single scan shows where things are, not where they are going, and its
//! rays can pass beside a small thing: this block is how the policy sees motion; the closest
//! approach is the velocity-obstacle test a network would otherwise have to learn to compute.
//! Moving obstacles come first because they do not give way: a worker is never crowded out of
//! the block by robots nearer than it.
//!
//! Global state of an environment (for the centralized critic): per robot `[14]` (x, y, cos θ,
//! sin θ, v, ω, role one-hot, has task, goal x, goal y, serving, idle fraction), per moving
//! obstacle `[5]` (x, y, cos and sin of its heading, speed over the robots' top speed), per task
//! `[3]` (done, held, ready), then the elapsed fraction `[1]`.

use crate::config::Scenario;

/// Range of the goal block's distance feature, metres: the far distance is in Δx and Δy over the
/// site's diagonal, where the last centimetres to a goal's tolerance are too small to see.
pub const GOAL_NEAR_M: f32 = 0.5;
/// Features per candidate task.
pub const CANDIDATE_FEATURES: usize = 10;
/// State features per robot.
pub const STATE_ROBOT_FEATURES: usize = 14;
/// State features per task.
pub const STATE_TASK_FEATURES: usize = 3;
/// State features per moving obstacle.
pub const STATE_MOVER_FEATURES: usize = 5;
/// Features per neighbour.
pub const NEIGHBOUR_FEATURES: usize = 9;
/// Neighbours shown at most, M.
pub const MAX_NEIGHBOURS: usize = 6;

/// Offsets into one robot's observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObsLayout {
    /// Rays of the scan (0 when the scanner is off).
    pub rays: usize,
    /// Robots per environment.
    pub n_robots: usize,
    /// Candidate tasks shown, K.
    pub candidates: usize,
    /// Offset of the velocity block.
    pub velocity: usize,
    /// Offset of the pose block.
    pub pose: usize,
    /// Offset of the goal block.
    pub goal: usize,
    /// Offset of the phase block.
    pub phase: usize,
    /// Offset of the role one-hot.
    pub role: usize,
    /// Offset of the agent-id one-hot.
    pub agent_id: usize,
    /// Offset of the first candidate's features.
    pub candidate: usize,
    /// Offset of the time block.
    pub time: usize,
    /// Neighbours shown, M (0 without the scan).
    pub neighbours: usize,
    /// Offset of the first neighbour's features.
    pub neighbour: usize,
    /// Total length.
    pub len: usize,
}

impl ObsLayout {
    /// The layout of a scenario.
    pub fn new(scenario: &Scenario) -> Self {
        let rays = scenario.rays();
        let n_robots = scenario.robots.len();
        let candidates = scenario.candidates();
        let velocity = rays;
        let pose = velocity + 2;
        let goal = pose + 4;
        let phase = goal + 6;
        let role = phase + 2;
        let agent_id = role + 3;
        let candidate = agent_id + n_robots;
        let time = candidate + candidates * CANDIDATE_FEATURES;
        let movers = n_robots - 1 + scenario.site.moving_obstacles.len();
        let neighbours = if rays > 0 { movers.min(MAX_NEIGHBOURS) } else { 0 };
        let neighbour = time + 2;
        let len = neighbour + neighbours * NEIGHBOUR_FEATURES;
        Self {
            rays,
            n_robots,
            candidates,
            velocity,
            pose,
            goal,
            phase,
            role,
            agent_id,
            candidate,
            time,
            neighbours,
            neighbour,
            len,
        }
    }
}

/// Sizes of everything a step reads and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    /// Environments.
    pub num_envs: usize,
    /// Robots per environment.
    pub n_robots: usize,
    /// Tasks per environment.
    pub n_tasks: usize,
    /// Observation length per robot.
    pub obs: usize,
    /// Global state length per environment.
    pub state: usize,
    /// Task choices per robot: K candidates plus wait (the last index).
    pub choices: usize,
    /// Drive action length per robot: 2 (v and ω) in the drive mode, 1 (v) in the paper mode.
    pub drive: usize,
}

impl Dims {
    /// The dimensions of `num_envs` environments of a scenario.
    pub fn new(scenario: &Scenario, n_tasks: usize, num_envs: usize) -> Self {
        let n_robots = scenario.robots.len();
        Self {
            num_envs,
            n_robots,
            n_tasks,
            obs: ObsLayout::new(scenario).len,
            state: state_len(scenario, n_tasks),
            choices: scenario.candidates() + 1,
            drive: drive_len(scenario.action.mode),
        }
    }

    /// Robots over all environments.
    pub fn agents(&self) -> usize {
        self.num_envs * self.n_robots
    }
}

/// Global state length of an environment of `scenario` with `n_tasks` tasks.
pub fn state_len(scenario: &Scenario, n_tasks: usize) -> usize {
    scenario.robots.len() * STATE_ROBOT_FEATURES
        + scenario.site.moving_obstacles.len() * STATE_MOVER_FEATURES
        + n_tasks * STATE_TASK_FEATURES
        + 1
}

/// Drive action length per robot in `mode`: `[v, ω]` to drive, `[v]` in the paper mode (whose
/// heading turns to the goal by itself).
pub fn drive_len(mode: crate::ActionMode) -> usize {
    match mode {
        crate::ActionMode::Drive => 2,
        crate::ActionMode::Paper => 1,
    }
}
