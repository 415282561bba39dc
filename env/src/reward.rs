//! Every reward term of the paper as its own function, weighted from [`RewardWeights`].
//!
//! The paper's total for robot i at step t is
//! `R = r_logic + r_idle + r_path + r_dis`, with the path reward
//! `r_path = r^h + r^o + r^ob` plus `+f` on reaching a unique goal, `−g` on reaching a goal
//! another robot holds and `−h` on a collision. sitecrew adds the two costs the paper's goal
//! names ("the shortest timespan and shortest distances navigated"): `r_time` per robot and
//! second until the episode ends and `r_travel` per metre driven. Each step reports every term
//! per robot in a [`RewardTerms`], in the order of [`TERM_NAMES`].
//!
//! r^h is potential-based shaping (Ng, Harada & Russell 1999): Φ = −w·(a robot's share of the
//! path its role has left to drive: through the tasks its robots hold, then through the open
//! tasks nobody holds in the schedule's order), Φ = 0 when the role's work is done, and every
//! jump included; the robots of a role share one Φ, so finishing a task or taking the next one
//! moves it no more than a path bends. The term reported (per step, in episode returns, in evaluation)
//! is r^h = Φ(s′) − Φ(s): over an episode that gets the work done it sums to −Φ(start), the same
//! for every policy from the same start, so it guides without changing which schedule earns the
//! most; an episode that fails keeps the Φ of the work it left undone, and earns that much less.
//! The reward a learner trains on has r^h = γΦ(s′) − Φ(s) with γ = `shaping_gamma`: 1 by
//! default (the same as reported), or the learner's discount, which makes the shaping exact for
//! the γ-discounted return it maximizes (with γ = 1 that return also charges (1 − γ)·w per metre
//! of work in front of a robot, every step). The two differ by (γ − 1)·Φ(s′) a step, only in r^h.
//!
//! Names used here for the paper's symbols: r_logic → `logic` (a, b, c), r_idle → `idle` (d, e),
//! r^h → `heading`, r^o → `same_goal`, r^ob → `obstacle` (the scan's clearance, [`obstacle`], a
//! collision course with a moving obstacle, [`mover`], and with another robot, [`robot`]),
//! f/g → `goal`, h → `collision`, r_dis → `distance` (i, j); sitecrew's own: `time`, `travel`.

use crate::config::RewardWeights;

/// Names of the terms, in the order of [`RewardTerms::as_array`].
pub const TERM_NAMES: [&str; 10] =
    ["logic", "idle", "heading", "same_goal", "obstacle", "goal", "collision", "distance", "time", "travel"];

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
    /// r^h = Φ(s′) − Φ(s), Φ = −w·(path left to drive for the robot's work).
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
    /// r_time: −w per second of the step, and at a failed end the seconds left of the episode.
    pub time: f32,
    /// r_travel: −w per metre driven this step.
    pub travel: f32,
}

impl RewardTerms {
    /// The terms in the order of [`TERM_NAMES`].
    pub fn as_array(&self) -> [f32; N_TERMS] {
        [
            self.logic,
            self.idle,
            self.heading,
            self.same_goal,
            self.obstacle,
            self.goal,
            self.collision,
            self.distance,
            self.time,
            self.travel,
        ]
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

/// Φ of r^h: −w·(path left to drive, metres).
pub fn potential(work_left: f32, w: &RewardWeights) -> f32 {
    -w.progress * work_left
}

/// r^h = γΦ(s′) − Φ(s) (potentials from [`potential`]): with γ = `shaping_gamma` the reward
/// trained on, with γ = 1 the term reported.
pub fn heading(phi_before: f32, phi_after: f32, gamma: f32) -> f32 {
    gamma * phi_after - phi_before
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

/// r^ob of a moving obstacle: −weight × (1 − `t_frac`) × (1 − gap⁺ / `mover_margin`)⁺, for the
/// closest approach `t_frac` of the way through its horizon with `gap` metres between outlines
/// (negative: a contact).
pub fn mover(t_frac: f32, gap: f32, w: &RewardWeights) -> f32 {
    course(w.mover, w.mover_margin, t_frac, gap)
}

/// r^ob of another robot: −weight × (1 − `t_frac`) × (1 − gap⁺ / `robot_margin`)⁺ while the two
/// close in (`t_frac` > 0: their closest approach still lies ahead), 0 once they stand or draw
/// apart; `gap` metres between outlines at the closest approach (negative: a contact).
pub fn robot(t_frac: f32, gap: f32, w: &RewardWeights) -> f32 {
    if t_frac <= 0.0 {
        return 0.0;
    }
    course(w.robot, w.robot_margin, t_frac, gap)
}

/// −`weight` × (1 − `t_frac`) × (1 − gap⁺ / `margin`)⁺: a collision course, charged in full for a
/// contact now and not at all at `margin` of gap or at the horizon's end; 0 with weight 0.
fn course(weight: f32, margin: f32, t_frac: f32, gap: f32) -> f32 {
    if weight == 0.0 || margin <= 0.0 {
        return 0.0;
    }
    -weight * (1.0 - t_frac).clamp(0.0, 1.0) * (1.0 - gap.max(0.0) / margin).max(0.0)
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

/// r_time for `seconds` of the team's elapsed time.
pub fn time(seconds: f32, w: &RewardWeights) -> f32 {
    -w.time_weight * seconds
}

/// r_travel for `metres` driven, by a robot with a task or (`idle`) without one.
pub fn travel(metres: f32, idle: bool, w: &RewardWeights) -> f32 {
    let per_metre = if idle { w.travel_weight + w.idle_travel_weight } else { w.travel_weight };
    -per_metre * metres
}
