//! Scenario files: the TOML a user writes, its validation, and the embedded scenarios.
//!
//! Every length is in metres, every time in seconds, every angle in radians unless the key says
//! `_deg`. The site's origin is its lower-left corner, x to the right, y up.
//!
//! Parsing uses serde with `deny_unknown_fields`, so a misspelt key is an error that names it;
//! [`Scenario::validate`] then checks every value and names the offending key with the reason.

use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::error::ScenarioError;

/// The three roles of the paper's robot team.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Lays bricks at their goal positions in the execution area.
    Bricklayer,
    /// Brings bricks from the material area to a staging point by each brick.
    Deliveryman,
    /// Inspects laid bricks from a viewpoint in the monitor area.
    Inspector,
}

impl Role {
    /// All roles, in the order of their one-hot encoding.
    pub const ALL: [Role; 3] = [Role::Bricklayer, Role::Deliveryman, Role::Inspector];

    /// Position of this role in one-hot encodings.
    pub fn index(self) -> usize {
        self as usize
    }

    /// Lower-case name, as written in scenario files.
    pub fn name(self) -> &'static str {
        match self {
            Role::Bricklayer => "bricklayer",
            Role::Deliveryman => "deliveryman",
            Role::Inspector => "inspector",
        }
    }
}

/// An axis-aligned rectangle `[x0, y0, x1, y1]` in site coordinates.
pub type Rect = [f32; 4];

/// A whole scenario: the site, the robots, the schedule, the action and sensor models, rewards.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Short name, shown by `sitecrew scenarios`.
    pub name: String,
    /// One line for people.
    #[serde(default)]
    pub description: String,
    /// Control step: the time one `step` advances, in seconds.
    #[serde(default = "defaults::dt")]
    pub dt: f32,
    /// Episodes are truncated after this many seconds.
    pub max_duration_s: f32,
    /// Walls, areas and obstacles.
    pub site: SiteConfig,
    /// The robot model shared by every robot.
    #[serde(default)]
    pub robot: RobotModel,
    /// The robots, each with its role and start position.
    pub robots: Vec<RobotConfig>,
    /// Role assignment options.
    #[serde(default)]
    pub roles: RolesConfig,
    /// The bricks and the task schedule built from them.
    pub schedule: ScheduleConfig,
    /// The action model.
    #[serde(default)]
    pub action: ActionConfig,
    /// The 2-D laser scanner.
    #[serde(default)]
    pub scan: ScanConfig,
    /// What a collision does.
    #[serde(default)]
    pub collision: CollisionConfig,
    /// The reward weights (the paper's a … j).
    #[serde(default)]
    pub rewards: RewardWeights,
}

/// The site: a walled rectangle with three areas and obstacles.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteConfig {
    /// Inner width of the walled site (x), metres.
    pub width: f32,
    /// Inner height of the walled site (y), metres.
    pub height: f32,
    /// Brick pallets: every delivery picks up at a point drawn in this area.
    pub material_area: Rect,
    /// The wall being built: its position is drawn inside this area every episode.
    pub execution_area: Rect,
    /// Inspection viewpoints are drawn inside this area.
    pub monitor_area: Rect,
    /// Static obstacles: stacked material, columns, scaffolding.
    #[serde(default)]
    pub obstacles: Vec<ObstacleConfig>,
    /// Moving obstacles (a worker, a forklift) that loop over waypoints.
    #[serde(default)]
    pub moving_obstacles: Vec<MovingObstacleConfig>,
    /// Cell size of the occupancy grid used for shortest paths, metres.
    #[serde(default = "defaults::grid_resolution")]
    pub grid_resolution: f32,
}

/// A static obstacle: a box (`size`) or a disc (`radius`), never both.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObstacleConfig {
    /// What it is, for pictures.
    #[serde(default)]
    pub label: String,
    /// Centre in site coordinates.
    pub center: [f32; 2],
    /// Full width and height of a box.
    #[serde(default)]
    pub size: Option<[f32; 2]>,
    /// Radius of a disc.
    #[serde(default)]
    pub radius: Option<f32>,
}

/// A moving obstacle: a kinematic box or disc driving a closed loop through `waypoints`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MovingObstacleConfig {
    /// What it is, for pictures.
    #[serde(default)]
    pub label: String,
    /// Full width and height of a box (its long side follows the direction of travel).
    #[serde(default)]
    pub size: Option<[f32; 2]>,
    /// Radius of a disc.
    #[serde(default)]
    pub radius: Option<f32>,
    /// Speed along the loop, m/s.
    pub speed: f32,
    /// At least two points; the loop closes from the last back to the first.
    pub waypoints: Vec<[f32; 2]>,
}

impl MovingObstacleConfig {
    /// Radius of the smallest disc around its outline: the disc's radius, a box's half diagonal.
    pub fn bounding_radius(&self) -> f32 {
        match (self.radius, self.size) {
            (Some(r), _) => r,
            (None, Some([w, h])) => 0.5 * (w * w + h * h).sqrt(),
            (None, None) => 0.0,
        }
    }
}

/// The most robots a scenario may have (every robot's returns are reported per episode).
pub const MAX_ROBOTS: usize = 16;

/// Drive commands are normalized to `[−DRIVE_LIMIT, DRIVE_LIMIT]`; a step clips them there.
pub const DRIVE_LIMIT: f32 = 1.0;

/// The differential-drive robot model (TurtleBot3 Waffle Pi-like by default).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotModel {
    /// Disc radius, metres.
    #[serde(default = "defaults::radius")]
    pub radius: f32,
    /// Largest linear speed, m/s.
    #[serde(default = "defaults::max_speed")]
    pub max_speed: f32,
    /// Largest turn rate, rad/s.
    #[serde(default = "defaults::max_turn_rate")]
    pub max_turn_rate: f32,
    /// Start positions are jittered uniformly by up to this much in x and y, metres.
    #[serde(default = "defaults::start_jitter")]
    pub start_jitter: f32,
}

impl Default for RobotModel {
    fn default() -> Self {
        Self {
            radius: defaults::radius(),
            max_speed: defaults::max_speed(),
            max_turn_rate: defaults::max_turn_rate(),
            start_jitter: defaults::start_jitter(),
        }
    }
}

/// One robot of the team.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    /// Its role (re-drawn every episode when `roles.switching` is on).
    pub role: Role,
    /// Start position in site coordinates.
    pub start: [f32; 2],
    /// Start heading in degrees; drawn at random when absent.
    #[serde(default)]
    pub heading_deg: Option<f32>,
}

/// Role options.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolesConfig {
    /// Re-draw the roles every episode (a random permutation of the configured roles).
    #[serde(default)]
    pub switching: bool,
}

/// The bricks of the wall and the schedule network built from them.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Number of bricks. One brick gives the paper's setup: one goal per robot.
    pub bricks: u32,
    /// Bricks per course (row); a brick of course c rests on the bricks of course c−1 that it
    /// overlaps. Defaults to all bricks in one course.
    #[serde(default)]
    pub bricks_per_course: Option<u32>,
    /// Brick length along the wall, metres (scaled up to robot size).
    #[serde(default = "defaults::brick_length")]
    pub brick_length: f32,
    /// Distance from the wall line to the bricklayer's work point (one side) and to the delivery
    /// staging point (the other side), metres.
    #[serde(default = "defaults::standoff")]
    pub standoff: f32,
    /// A robot has reached a goal when its centre is this close, metres.
    #[serde(default = "defaults::goal_tolerance")]
    pub goal_tolerance: f32,
    /// Service times at the goals, seconds.
    #[serde(default)]
    pub service: ServiceTimes,
    /// K: how many candidate tasks each robot's observation shows (the task action has K+1
    /// choices: one per candidate, and wait).
    #[serde(default = "defaults::candidates")]
    pub candidates: u32,
    /// Mask task choices that are not allowed now (not ready, wrong role, empty slot, busy).
    /// With masking off, such choices earn the paper's logic penalties instead.
    #[serde(default = "defaults::yes")]
    pub masking: bool,
}

/// Service times at goals, seconds.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceTimes {
    /// Picking a brick up at the material area.
    #[serde(default = "defaults::pick")]
    pub pick: f32,
    /// Dropping it at the staging point.
    #[serde(default = "defaults::drop")]
    pub drop: f32,
    /// Laying it.
    #[serde(default = "defaults::lay")]
    pub lay: f32,
    /// Inspecting it.
    #[serde(default = "defaults::inspect")]
    pub inspect: f32,
}

impl Default for ServiceTimes {
    fn default() -> Self {
        Self { pick: defaults::pick(), drop: defaults::drop(), lay: defaults::lay(), inspect: defaults::inspect() }
    }
}

/// How a robot's drive action is read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionMode {
    /// Differential drive: `(v, ω)` in [-1, 1]², scaled to the robot's limits.
    #[default]
    Drive,
    /// The paper's experiment: a 1-D speed, `v = max_speed·(a+1)/2` for `a` in [-1, 1], with the
    /// heading turned to the current goal automatically.
    Paper,
}

/// The action model.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionConfig {
    /// `drive` or `paper`.
    #[serde(default)]
    pub mode: ActionMode,
}

/// The 2-D laser scanner.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanConfig {
    /// Off: no rays in the observation (the paper's experiment).
    #[serde(default = "defaults::yes")]
    pub enabled: bool,
    /// Number of rays.
    #[serde(default = "defaults::rays")]
    pub rays: u32,
    /// Field of view in degrees, centred on the heading; 360 covers all around.
    #[serde(default = "defaults::fov_deg")]
    pub fov_deg: f32,
    /// Largest range, metres; readings are divided by it.
    #[serde(default = "defaults::max_range")]
    pub max_range: f32,
}

impl Default for ScanConfig {
    fn default() -> Self {
        Self { enabled: true, rays: defaults::rays(), fov_deg: defaults::fov_deg(), max_range: defaults::max_range() }
    }
}

/// What a collision does to the episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OnCollision {
    /// End the episode (terminated, not success), as the paper does.
    #[default]
    Terminate,
    /// Penalize (−h) and go on; rapier's contact response keeps the bodies apart.
    Penalize,
}

/// Collision options.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollisionConfig {
    /// `terminate` or `penalize`.
    #[serde(default)]
    pub on_collision: OnCollision,
    /// The protective stop's field, metres (see `safety.rs`): within it, a drive that would bring
    /// a robot closer to anything is replaced by a stop. 0 switches it off.
    #[serde(default)]
    pub protective_stop: f32,
    /// What the protective stop stops for: `everything` (the default) or `site`, the walls and
    /// static obstacles of the site's map only.
    #[serde(default)]
    pub protective_stop_for: StopFor,
    /// The lane gate (see `safety.rs`): a robot outside a moving obstacle's lane steps into it
    /// only if the obstacle will not pass the robot's crossing point within `lane_gate` times
    /// the time a robot at full speed needs to cross that lane; otherwise the step is replaced
    /// by a stop. A robot inside a lane is never held. 0 (the default) switches it off.
    #[serde(default)]
    pub lane_gate: f32,
}

/// What the protective stop stops for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopFor {
    /// Walls, static obstacles, moving obstacles and other robots: a safety scanner's field.
    #[default]
    Everything,
    /// The walls and static obstacles of the site's map: a map-based filter under the drive,
    /// which leaves getting past robots and moving obstacles to the policy.
    Site,
}

/// Reward weights, named after the paper's letters (see `reward.rs` for each term).
/// A weight of zero switches its term off.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardWeights {
    /// a: a task done in the order of the schedule network (r_logic).
    #[serde(default = "defaults::logic_followed")]
    pub logic_followed: f32,
    /// b: a task chosen before its predecessors are done (r_logic).
    #[serde(default = "defaults::logic_wrong_order")]
    pub logic_wrong_order: f32,
    /// c: a choice with no corresponding task: an empty slot or another role's task (r_logic).
    #[serde(default = "defaults::logic_no_task")]
    pub logic_no_task: f32,
    /// d: idle penalty weight (r_idle).
    #[serde(default = "defaults::idle_weight")]
    pub idle_weight: f32,
    /// e: idle fraction tolerated before r_idle starts (r_idle).
    #[serde(default = "defaults::idle_threshold")]
    pub idle_threshold: f32,
    /// r^h: weight w of the potential Φ = −w·(a robot's share of the path its role has left to
    /// drive), per metre.
    #[serde(default = "defaults::progress")]
    pub progress: f32,
    /// r^h: each metre of Φ's path inside a moving obstacle's lane (where a robot can touch it)
    /// counts `1 + lane_cost` metres, so that Φ falls fastest along a way around a lane where
    /// one is not much longer, and straight across where one must cross. Φ stays a potential,
    /// so this guides learning without changing which schedule is best. 0 switches it off.
    #[serde(default = "defaults::lane_cost")]
    pub lane_cost: f32,
    /// r^o: penalty per step of moving toward a goal that another robot also heads for.
    #[serde(default = "defaults::same_goal")]
    pub same_goal: f32,
    /// r^ob: penalty per step at zero clearance, falling linearly to 0 at `obstacle_distance`.
    #[serde(default = "defaults::obstacle")]
    pub obstacle: f32,
    /// r^ob: clearance (scan distance minus robot radius) below which r^ob applies, metres.
    #[serde(default = "defaults::obstacle_distance")]
    pub obstacle_distance: f32,
    /// r^ob of a moving obstacle: penalty per step on a collision course with one, in full when
    /// the closest approach (the robot holding its velocity, the obstacle keeping to its loop)
    /// is a contact now, falling linearly to 0 at `mover_margin` of gap and at the end of the
    /// closest approach's horizon. 0 switches it off.
    #[serde(default = "defaults::mover")]
    pub mover: f32,
    /// Gap at the closest approach to a moving obstacle above which r^ob's moving part is 0, metres.
    #[serde(default = "defaults::mover_margin")]
    pub mover_margin: f32,
    /// r^ob of another robot: penalty per step while two robots close in on each other, in full
    /// when the closest approach (both holding their velocities) is a contact now, falling
    /// linearly to 0 at `robot_margin` of gap and at the end of the closest approach's horizon.
    /// Robots standing still or drawing apart are not charged, so neighbours at adjacent work
    /// points cost nothing. 0 (the default) switches it off.
    #[serde(default)]
    pub robot: f32,
    /// Gap at the closest approach of two robots above which r^ob's robot part is 0, metres.
    #[serde(default = "defaults::robot_margin")]
    pub robot_margin: f32,
    /// f: reaching a goal no other robot holds.
    #[serde(default = "defaults::unique_goal")]
    pub unique_goal: f32,
    /// g: reaching a goal another robot already holds.
    #[serde(default = "defaults::occupied_goal")]
    pub occupied_goal: f32,
    /// h: a collision.
    #[serde(default = "defaults::collision")]
    pub collision: f32,
    /// i: distance penalty weight (r_dis), applied when a goal is reached.
    #[serde(default = "defaults::distance_weight")]
    pub distance_weight: f32,
    /// j: ratio of travelled to shortest distance tolerated before r_dis starts.
    #[serde(default = "defaults::distance_threshold")]
    pub distance_threshold: f32,
    /// r_time: penalty per robot and second until the episode ends; an episode that fails is
    /// charged up to `max_duration_s` (the makespan of the paper's goal).
    #[serde(default = "defaults::time_weight")]
    pub time_weight: f32,
    /// r_travel: penalty per metre a robot drives, with or without a task (the distance of the
    /// paper's goal).
    #[serde(default = "defaults::travel_weight")]
    pub travel_weight: f32,
    /// r_travel: penalty per metre driven without a task, on top of `travel_weight`. A metre
    /// on a leg earns r^h's progress back; one driven while waiting buys nothing but a head
    /// start, which the makespan's r_time already pays for. 0 (the default) switches it off.
    #[serde(default)]
    pub idle_travel_weight: f32,
    /// γ of the r^h trained on, γΦ(s′) − Φ(s) (see `reward.rs`): 1 (the default) trains on
    /// Φ(s′) − Φ(s), which for a discounting learner also charges (1 − γ)·w per metre of work
    /// in front of a robot every step; the learner's own γ makes the shaping exact for it (Ng,
    /// Harada & Russell 1999). Any other value must be the learner's γ.
    #[serde(default = "defaults::shaping_gamma")]
    pub shaping_gamma: f32,
}

impl Default for RewardWeights {
    fn default() -> Self {
        toml::from_str("").expect("every reward weight has a default")
    }
}

mod defaults {
    pub fn dt() -> f32 {
        0.2
    }
    pub fn grid_resolution() -> f32 {
        0.1
    }
    pub fn radius() -> f32 {
        0.2
    }
    pub fn max_speed() -> f32 {
        0.26
    }
    pub fn max_turn_rate() -> f32 {
        1.82
    }
    pub fn start_jitter() -> f32 {
        0.1
    }
    pub fn brick_length() -> f32 {
        0.5
    }
    pub fn standoff() -> f32 {
        0.45
    }
    pub fn goal_tolerance() -> f32 {
        0.12
    }
    pub fn candidates() -> u32 {
        4
    }
    pub fn yes() -> bool {
        true
    }
    pub fn pick() -> f32 {
        2.0
    }
    pub fn drop() -> f32 {
        2.0
    }
    pub fn lay() -> f32 {
        4.0
    }
    pub fn inspect() -> f32 {
        2.0
    }
    pub fn rays() -> u32 {
        24
    }
    pub fn fov_deg() -> f32 {
        360.0
    }
    pub fn max_range() -> f32 {
        3.5
    }
    pub fn logic_followed() -> f32 {
        1.0
    }
    pub fn logic_wrong_order() -> f32 {
        0.5
    }
    pub fn logic_no_task() -> f32 {
        0.2
    }
    pub fn lane_cost() -> f32 {
        1.0
    }
    pub fn idle_weight() -> f32 {
        0.02
    }
    pub fn idle_threshold() -> f32 {
        0.5
    }
    pub fn progress() -> f32 {
        1.0
    }
    pub fn same_goal() -> f32 {
        0.05
    }
    pub fn obstacle() -> f32 {
        0.05
    }
    pub fn obstacle_distance() -> f32 {
        0.2
    }
    pub fn mover() -> f32 {
        0.1
    }
    pub fn mover_margin() -> f32 {
        0.3
    }
    pub fn robot_margin() -> f32 {
        0.1
    }
    pub fn unique_goal() -> f32 {
        1.0
    }
    pub fn occupied_goal() -> f32 {
        0.5
    }
    pub fn collision() -> f32 {
        5.0
    }
    pub fn distance_weight() -> f32 {
        0.5
    }
    pub fn distance_threshold() -> f32 {
        1.25
    }
    pub fn time_weight() -> f32 {
        0.05
    }
    pub fn travel_weight() -> f32 {
        0.1
    }
    pub fn shaping_gamma() -> f32 {
        1.0
    }
}

/// The scenarios compiled into the binary: `(name, TOML text)`.
pub const EMBEDDED: &[(&str, &str)] = &[
    ("default", include_str!("../scenarios/default.toml")),
    ("paper-simplified", include_str!("../scenarios/paper-simplified.toml")),
    ("site-large", include_str!("../scenarios/site-large.toml")),
    ("vmas-equal", include_str!("../scenarios/vmas-equal.toml")),
];

impl Scenario {
    /// Parses and validates scenario TOML; `origin` names the source in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let scenario: Scenario = toml::from_str(text)
            .map_err(|e| ScenarioError::Parse { origin: origin.to_string(), message: e.to_string() })?;
        scenario.validate()?;
        Ok(scenario)
    }

    /// An embedded scenario by name.
    pub fn embedded(name: &str) -> Result<Self, ScenarioError> {
        let (_, text) = EMBEDDED.iter().find(|(n, _)| *n == name).ok_or_else(|| ScenarioError::Unknown {
            name: name.to_string(),
            available: EMBEDDED.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "),
        })?;
        Self::from_toml(text, &format!("embedded scenario `{name}`"))
    }

    /// `NAME` of an embedded scenario, or a path to a TOML file.
    pub fn load(name_or_path: &str) -> Result<Self, ScenarioError> {
        if EMBEDDED.iter().any(|(n, _)| *n == name_or_path) {
            return Self::embedded(name_or_path);
        }
        let path = Path::new(name_or_path);
        if path.exists() || name_or_path.ends_with(".toml") {
            let text = std::fs::read_to_string(path)
                .map_err(|e| ScenarioError::Io { path: name_or_path.to_string(), message: e.to_string() })?;
            return Self::from_toml(&text, name_or_path);
        }
        Err(ScenarioError::Unknown {
            name: name_or_path.to_string(),
            available: EMBEDDED.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "),
        })
    }

    /// Number of candidate tasks shown per robot (the paper's task slots), K.
    pub fn candidates(&self) -> usize {
        self.schedule.candidates as usize
    }

    /// Rays per scan; zero when the scanner is off.
    pub fn rays(&self) -> usize {
        if self.scan.enabled { self.scan.rays as usize } else { 0 }
    }

    /// Checks every value; the error names the key and the reason.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        let bad = |key: &str, reason: String| Err(ScenarioError::Invalid { key: key.to_string(), reason });
        let positive = |key: &str, v: f32| -> Result<(), ScenarioError> {
            if v.is_finite() && v > 0.0 { Ok(()) } else { bad(key, format!("must be a finite number > 0, got {v}")) }
        };
        let non_negative = |key: &str, v: f32| -> Result<(), ScenarioError> {
            if v.is_finite() && v >= 0.0 { Ok(()) } else { bad(key, format!("must be a finite number ≥ 0, got {v}")) }
        };
        if self.name.trim().is_empty() {
            return bad("name", "must not be empty".into());
        }
        positive("dt", self.dt)?;
        if self.dt > 1.0 {
            return bad("dt", format!("must be at most 1 s, got {}", self.dt));
        }
        positive("max_duration_s", self.max_duration_s)?;
        if self.max_duration_s < self.dt {
            return bad("max_duration_s", format!("must be at least one step (dt = {})", self.dt));
        }
        let s = &self.site;
        positive("site.width", s.width)?;
        positive("site.height", s.height)?;
        positive("robot.radius", self.robot.radius)?;
        positive("site.grid_resolution", s.grid_resolution)?;
        let field = self.collision.protective_stop;
        if !(field.is_finite() && (0.0..=1.0).contains(&field)) {
            return bad("collision.protective_stop", format!("must be 0 (off) to 1 m, got {field}"));
        }
        let gate = self.collision.lane_gate;
        if !(gate.is_finite() && (0.0..=10.0).contains(&gate)) {
            return bad("collision.lane_gate", format!("must be 0 (off) to 10, got {gate}"));
        }
        if s.grid_resolution > self.robot.radius {
            return bad("site.grid_resolution", format!("must not exceed robot.radius ({})", self.robot.radius));
        }
        for (key, r) in [
            ("site.material_area", s.material_area),
            ("site.execution_area", s.execution_area),
            ("site.monitor_area", s.monitor_area),
        ] {
            if !r.iter().all(|v| v.is_finite()) || r[2] <= r[0] || r[3] <= r[1] {
                return bad(key, format!("must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0, got {r:?}"));
            }
            if r[0] < 0.0 || r[1] < 0.0 || r[2] > s.width || r[3] > s.height {
                return bad(key, format!("{r:?} must lie inside the site (0, 0)–({}, {})", s.width, s.height));
            }
        }
        for (i, o) in s.obstacles.iter().enumerate() {
            let key = format!("site.obstacles[{i}]");
            shape_ok(&key, o.size, o.radius)?;
            if !o.center.iter().all(|v| v.is_finite()) {
                return bad(&format!("{key}.center"), format!("must be finite, got {:?}", o.center));
            }
        }
        for (i, m) in s.moving_obstacles.iter().enumerate() {
            let key = format!("site.moving_obstacles[{i}]");
            shape_ok(&key, m.size, m.radius)?;
            positive(&format!("{key}.speed"), m.speed)?;
            if m.waypoints.len() < 2 {
                return bad(&format!("{key}.waypoints"), format!("needs at least 2 points, got {}", m.waypoints.len()));
            }
            for (j, w) in m.waypoints.iter().enumerate() {
                if !(w[0].is_finite()
                    && w[1].is_finite()
                    && (0.0..=s.width).contains(&w[0])
                    && (0.0..=s.height).contains(&w[1]))
                {
                    return bad(&format!("{key}.waypoints[{j}]"), format!("{w:?} must lie inside the site"));
                }
            }
        }
        let r = &self.robot;
        positive("robot.radius", r.radius)?;
        positive("robot.max_speed", r.max_speed)?;
        positive("robot.max_turn_rate", r.max_turn_rate)?;
        non_negative("robot.start_jitter", r.start_jitter)?;
        if r.max_speed * self.dt > r.radius {
            return bad(
                "robot.max_speed",
                format!(
                    "moves {} m per step, more than robot.radius ({}): lower it or dt",
                    r.max_speed * self.dt,
                    r.radius
                ),
            );
        }
        if self.robots.is_empty() {
            return bad("robots", "needs at least one robot".into());
        }
        if self.robots.len() > MAX_ROBOTS {
            return bad("robots", format!("at most {MAX_ROBOTS} robots, got {}", self.robots.len()));
        }
        for (i, rb) in self.robots.iter().enumerate() {
            let key = format!("robots[{i}].start");
            let [x, y] = rb.start;
            let m = r.radius + r.start_jitter;
            if !(x.is_finite() && y.is_finite() && x >= m && y >= m && x <= s.width - m && y <= s.height - m) {
                return bad(
                    &key,
                    format!("{:?} must keep the robot (radius + start_jitter = {m}) inside the site", rb.start),
                );
            }
            if let Some(h) = rb.heading_deg
                && !h.is_finite()
            {
                return bad(&format!("robots[{i}].heading_deg"), format!("must be finite, got {h}"));
            }
            for (j, other) in self.robots.iter().enumerate().take(i) {
                let d = ((x - other.start[0]).powi(2) + (y - other.start[1]).powi(2)).sqrt();
                let need = 2.0 * (r.radius + r.start_jitter * std::f32::consts::SQRT_2) + 0.02;
                if d < need {
                    return bad(&key, format!("robots {j} and {i} start {d:.3} m apart; they need {need:.3} m"));
                }
            }
        }
        let sc = &self.schedule;
        if sc.bricks == 0 {
            return bad("schedule.bricks", "needs at least one brick".into());
        }
        if sc.bricks > 1024 {
            return bad("schedule.bricks", format!("at most 1024 bricks, got {}", sc.bricks));
        }
        if let Some(p) = sc.bricks_per_course
            && (p == 0 || p > sc.bricks)
        {
            return bad(
                "schedule.bricks_per_course",
                format!("must be in 1..={} (schedule.bricks), got {p}", sc.bricks),
            );
        }
        positive("schedule.brick_length", sc.brick_length)?;
        positive("schedule.standoff", sc.standoff)?;
        positive("schedule.goal_tolerance", sc.goal_tolerance)?;
        non_negative("schedule.service.pick", sc.service.pick)?;
        non_negative("schedule.service.drop", sc.service.drop)?;
        non_negative("schedule.service.lay", sc.service.lay)?;
        non_negative("schedule.service.inspect", sc.service.inspect)?;
        if sc.candidates == 0 || sc.candidates > 64 {
            return bad("schedule.candidates", format!("must be in 1..=64, got {}", sc.candidates));
        }
        if sc.standoff < r.radius {
            return bad(
                "schedule.standoff",
                format!("must be at least robot.radius ({}) so robots clear the wall line", r.radius),
            );
        }
        let per_course = sc.bricks_per_course.unwrap_or(sc.bricks);
        let courses = sc.bricks.div_ceil(per_course);
        let wall_len = per_course as f32 * sc.brick_length + if courses > 1 { 0.5 * sc.brick_length } else { 0.0 };
        let ex = s.execution_area;
        if wall_len > ex[2] - ex[0] {
            return bad(
                "schedule.bricks_per_course",
                format!("a course is {wall_len} m long but site.execution_area is {} m wide", ex[2] - ex[0]),
            );
        }
        if 2.0 * sc.standoff > ex[3] - ex[1] {
            return bad(
                "schedule.standoff",
                format!(
                    "both work points (2 × {}) must fit in site.execution_area's height {}",
                    sc.standoff,
                    ex[3] - ex[1]
                ),
            );
        }
        // A role with no robot would leave its tasks undone forever.
        for role in Role::ALL {
            if !self.robots.iter().any(|rb| rb.role == role) {
                return bad(
                    "robots",
                    format!(
                        "no robot has role `{}`, but every brick needs a {} task",
                        role.name(),
                        match role {
                            Role::Bricklayer => "lay",
                            Role::Deliveryman => "deliver",
                            Role::Inspector => "inspect",
                        }
                    ),
                );
            }
        }
        if self.scan.enabled {
            if self.scan.rays == 0 || self.scan.rays > 1024 {
                return bad("scan.rays", format!("must be in 1..=1024, got {}", self.scan.rays));
            }
            positive("scan.max_range", self.scan.max_range)?;
            if !(self.scan.fov_deg > 0.0 && self.scan.fov_deg <= 360.0) {
                return bad("scan.fov_deg", format!("must be in (0, 360], got {}", self.scan.fov_deg));
            }
        }
        let w = &self.rewards;
        for (key, v) in [
            ("rewards.logic_followed", w.logic_followed),
            ("rewards.logic_wrong_order", w.logic_wrong_order),
            ("rewards.logic_no_task", w.logic_no_task),
            ("rewards.idle_weight", w.idle_weight),
            ("rewards.idle_threshold", w.idle_threshold),
            ("rewards.progress", w.progress),
            ("rewards.lane_cost", w.lane_cost),
            ("rewards.same_goal", w.same_goal),
            ("rewards.obstacle", w.obstacle),
            ("rewards.obstacle_distance", w.obstacle_distance),
            ("rewards.mover", w.mover),
            ("rewards.mover_margin", w.mover_margin),
            ("rewards.robot", w.robot),
            ("rewards.robot_margin", w.robot_margin),
            ("rewards.unique_goal", w.unique_goal),
            ("rewards.occupied_goal", w.occupied_goal),
            ("rewards.collision", w.collision),
            ("rewards.distance_weight", w.distance_weight),
            ("rewards.distance_threshold", w.distance_threshold),
            ("rewards.time_weight", w.time_weight),
            ("rewards.travel_weight", w.travel_weight),
            ("rewards.idle_travel_weight", w.idle_travel_weight),
        ] {
            non_negative(key, v)?;
        }
        if !(w.shaping_gamma > 0.0 && w.shaping_gamma <= 1.0) {
            return bad("rewards.shaping_gamma", format!("is a discount in (0, 1], got {}", w.shaping_gamma));
        }
        if w.idle_threshold > 1.0 {
            return bad(
                "rewards.idle_threshold",
                format!("is a fraction of time and must be ≤ 1, got {}", w.idle_threshold),
            );
        }
        if w.obstacle > 0.0 && !self.scan.enabled {
            return bad("rewards.obstacle", "r^ob reads the laser scan: set it to 0 or turn scan.enabled on".into());
        }
        if w.mover > 0.0 && !self.scan.enabled && !self.site.moving_obstacles.is_empty() {
            return bad(
                "rewards.mover",
                "r^ob of moving obstacles reads the neighbours the scan sees: set it to 0 or turn scan.enabled on"
                    .into(),
            );
        }
        if w.mover > 0.0 && w.mover_margin <= 0.0 {
            return bad("rewards.mover_margin", "must be > 0 while rewards.mover is on".into());
        }
        if w.robot > 0.0 && w.robot_margin <= 0.0 {
            return bad("rewards.robot_margin", "must be > 0 while rewards.robot is on".into());
        }
        if w.obstacle > 0.0 && w.obstacle_distance <= 0.0 {
            return bad("rewards.obstacle_distance", "must be > 0 while rewards.obstacle is on".into());
        }
        Ok(())
    }
}

fn shape_ok(key: &str, size: Option<[f32; 2]>, radius: Option<f32>) -> Result<(), ScenarioError> {
    let bad = |k: String, reason: String| Err(ScenarioError::Invalid { key: k, reason });
    match (size, radius) {
        (Some(s), None) => {
            if !(s[0].is_finite() && s[1].is_finite() && s[0] > 0.0 && s[1] > 0.0) {
                return bad(format!("{key}.size"), format!("must be two finite numbers > 0, got {s:?}"));
            }
            Ok(())
        }
        (None, Some(r)) => {
            if !(r.is_finite() && r > 0.0) {
                return bad(format!("{key}.radius"), format!("must be a finite number > 0, got {r}"));
            }
            Ok(())
        }
        _ => bad(key.to_string(), "needs exactly one of `size` (a box) or `radius` (a disc)".into()),
    }
}
