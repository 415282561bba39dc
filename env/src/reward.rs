//! Every reward term of the paper as its own function, weighted from [`RewardWeights`].
//!
//! The paper's total for robot i at step t is
//! `R = r_logic + r_idle + r_path + r_dis`, with the path reward
//! `r_path = r^h + r^o + r^ob` plus `+f` on reaching a unique goal, `−g` on reaching a goal
//! another robot holds and `−h` on a collision. Each step reports every term per robot in a
//! [`RewardTerms`], in the order of [`TERM_NAMES`].
//!
//! Names used here for the paper's symbols: r_logic → `logic` (a, b, c), r_idle → `idle` (d, e),
//! r^h → `heading`, r^o → `same_goal`, r^ob → `obstacle`, f/g → `goal`, h → `collision`,
//! r_dis → `distance` (i, j).

use crate::config::RewardWeights;

/// Names of the terms, in the order of [`RewardTerms::as_array`].
pub const TERM_NAMES: [&str; 8] =
    ["logic", "idle", "heading", "same_goal", "obstacle", "goal", "collision", "distance"];

/// Number of reward terms.
pub const N_TERMS: usize = TERM_NAMES.len();

/// One robot's reward at one step, term by term.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[repr(C)]
pub struct RewardTerms {
    /// r_logic: +a, −b or −c.
    pub logic: f32,
    /// r_idle = −d·max(t_idle/t_total − e, 0).
    pub idle: f32,
    /// r^h: progress toward the current goal.
    pub heading: f32,
    /// r^o: heading for a goal another robot heads for.
    pub same_goal: f32,
    /// r^ob: close to an obstacle in the scan.
    pub obstacle: f32,
    /// +f on reaching a unique goal, −g on reaching a goal another robot holds.
    pub goal: f32,
    /// −h on a collision.
    pub collision: f32,
    /// r_dis = −i·max(dis/dis_shortest − j, 0), when a goal is reached.
    pub distance: f32,
}

impl RewardTerms {
    /// The terms in the order of [`TERM_NAMES`].
    pub fn as_array(&self) -> [f32; N_TERMS] {
        [self.logic, self.idle, self.heading, self.same_goal, self.obstacle, self.goal, self.collision, self.distance]
    }

    /// The paper's R: the sum of all terms.
    pub fn total(&self) -> f32 {
        self.as_array().iter().sum()
    }
}

/// What a robot's task choice meant for the schedule network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogicEvent {
    /// A task finished in the order of the schedule network (+a).
    Followed,
    /// A task chosen before its predecessors are done (−b).
    WrongOrder,
    /// A choice with no corresponding task: an empty slot or another role's task (−c).
    NoTask,
}

/// r_logic.
pub fn logic(event: LogicEvent, w: &RewardWeights) -> f32 {
    match event {
        LogicEvent::Followed => w.logic_followed,
        LogicEvent::WrongOrder => -w.logic_wrong_order,
        LogicEvent::NoTask => -w.logic_no_task,
    }
}

/// r_idle = −d·max(t_idle/t_total − e, 0); zero before any time has passed.
pub fn idle(t_idle: f32, t_total: f32, w: &RewardWeights) -> f32 {
    if t_total <= 0.0 {
        return 0.0;
    }
    -w.idle_weight * (t_idle / t_total - w.idle_threshold).max(0.0)
}

/// r^h: reward for the distance gained toward the current goal this step (negative when moving away).
pub fn heading(dist_before: f32, dist_after: f32, w: &RewardWeights) -> f32 {
    w.progress * (dist_before - dist_after)
}

/// r^o: penalty for moving toward a goal that another robot also holds.
pub fn same_goal(goal_shared: bool, moved_closer: bool, w: &RewardWeights) -> f32 {
    if goal_shared && moved_closer { -w.same_goal } else { 0.0 }
}

/// r^ob: −weight at zero clearance, rising linearly to 0 at `obstacle_distance`.
/// `clearance` is the smallest scan distance minus the robot radius.
pub fn obstacle(clearance: f32, w: &RewardWeights) -> f32 {
    if w.obstacle == 0.0 {
        return 0.0;
    }
    -w.obstacle * (1.0 - clearance.max(0.0) / w.obstacle_distance).max(0.0)
}

/// How a robot reached its goal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arrival {
    /// No other robot holds this goal: +f.
    Unique,
    /// Another robot is already serving at this goal: −g.
    Occupied,
}

/// +f or −g.
pub fn goal(arrival: Arrival, w: &RewardWeights) -> f32 {
    match arrival {
        Arrival::Unique => w.unique_goal,
        Arrival::Occupied => -w.occupied_goal,
    }
}

/// −h per new contact.
pub fn collision(contacts: u32, w: &RewardWeights) -> f32 {
    -w.collision * contacts as f32
}

/// r_dis = −i·max(dis/dis_shortest − j, 0), with `shortest` the A* path length at assignment.
pub fn distance(travelled: f32, shortest: f32, w: &RewardWeights) -> f32 {
    if w.distance_weight == 0.0 || shortest <= 1e-3 {
        return 0.0;
    }
    -w.distance_weight * (travelled / shortest - w.distance_threshold).max(0.0)
}
