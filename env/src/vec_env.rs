//! [`VecEnv`]: many environments of one scenario stepped together, with auto-reset, writing into
//! flat caller-provided buffers.
//!
//! One step of the whole batch:
//! 1. every idle robot's task choice is judged against the schedule network (r_logic −b/−c) and
//!    its drive command becomes a body velocity;
//! 2. one rapier step moves every environment (they share one world, see [`crate::physics`]);
//! 3. per environment: travelled distance, collisions, progress (r^h, r^o), goal arrivals (+f/−g,
//!    r_dis), service at goals, finished tasks (r_logic +a), the scan and observation (r^ob), idle
//!    time (r_idle), termination and truncation; an environment that ended is reset at once and its
//!    new episode's first observation is written in place of the last one.
//!
//! The step path allocates nothing: every scratch buffer lives in the environment state, and
//! outputs go into the slices of [`StepOut`].

use std::sync::Arc;

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use rapier2d::math::Vector;

use crate::config::{ActionMode, DRIVE_LIMIT, OnCollision, Role, Scenario, StopFor};
use crate::error::EnvError;
use crate::grid::{DistanceField, FieldScratch, OccupancyGrid};
use crate::layout::{
    CANDIDATE_FEATURES, Dims, GOAL_NEAR_M, MAX_NEIGHBOURS, NEIGHBOUR_FEATURES, ObsLayout, STATE_MOVER_FEATURES,
    STATE_ROBOT_FEATURES, STATE_TASK_FEATURES,
};
use crate::metrics::{EndReason, EpisodeMetrics};
use crate::physics::{BodyKind, Physics};
use crate::reward::{self, Arrival, LogicEvent, N_TERMS, RewardTerms};
use crate::scan::{ScanShape, Scanner};
use crate::schedule::{Schedule, TaskStatus, Topology};

/// Marks an empty candidate slot.
pub const NO_TASK: u16 = u16::MAX;

/// Everything about a scenario that does not change between episodes, shared by all environments.
#[derive(Debug)]
pub struct Site {
    /// The scenario.
    pub scenario: Scenario,
    /// Its schedule network.
    pub topology: Topology,
    /// Its occupancy grid (static obstacles, inflated by the robot radius; the moving obstacles'
    /// lanes weighted by `rewards.lane_cost` in Φ's distance fields).
    pub grid: OccupancyGrid,
    /// Its scanner model and static scan shapes.
    pub scanner: Scanner,
    /// Observation offsets.
    pub obs: ObsLayout,
    /// Diagonal of the site, the scale of relative positions in observations.
    pub diag: f32,
    /// Closed waypoint loops of the moving obstacles, with the cumulative length at each point.
    pub loops: Vec<(Vec<Vector>, Vec<f32>)>,
}

impl Site {
    /// Compiles a validated scenario.
    pub fn new(scenario: Scenario) -> Result<Self, EnvError> {
        scenario.validate()?;
        let topology = Topology::new(&scenario);
        let grid = OccupancyGrid::new(&scenario);
        let scanner = Scanner::new(&scenario);
        let obs = ObsLayout::new(&scenario);
        let diag = scenario.site.width.hypot(scenario.site.height);
        let loops = scenario
            .site
            .moving_obstacles
            .iter()
            .map(|m| {
                let pts: Vec<Vector> = m.waypoints.iter().map(|w| Vector::new(w[0], w[1])).collect();
                let mut cum = Vec::with_capacity(pts.len() + 1);
                let mut acc = 0.0;
                cum.push(0.0);
                for k in 0..pts.len() {
                    acc += (pts[(k + 1) % pts.len()] - pts[k]).length();
                    cum.push(acc);
                }
                (pts, cum)
            })
            .collect();
        let mut site = Self { scenario, topology, grid, scanner, obs, diag, loops };
        let mut grid = site.grid.clone();
        grid.weigh_cells(|p| site.in_lane(p), site.scenario.rewards.lane_cost);
        site.grid = grid;
        Ok(site)
    }

    /// Pose of moving obstacle `m` at arc length `s` along its loop: position and heading.
    pub fn mover_pose(&self, m: usize, s: f32) -> (Vector, f32) {
        let (pts, cum) = &self.loops[m];
        let total = *cum.last().unwrap_or(&0.0);
        if total <= 0.0 {
            return (pts[0], 0.0);
        }
        let s = s.rem_euclid(total);
        let (k, a, dir) = self.loop_piece(m, s);
        (a + dir * (s - cum[k]), dir.y.atan2(dir.x))
    }

    /// The straight piece of moving obstacle `m`'s loop that arc length `s` (within one lap) lies
    /// on: its index, its first point and its unit direction (zero for a piece of no length).
    fn loop_piece(&self, m: usize, s: f32) -> (usize, Vector, Vector) {
        let (pts, cum) = &self.loops[m];
        let k = cum.partition_point(|&c| c <= s).saturating_sub(1).min(pts.len() - 1);
        let (a, b) = (pts[k], pts[(k + 1) % pts.len()]);
        let seg = cum[k + 1] - cum[k];
        (k, a, if seg > 0.0 { (b - a) / seg } else { Vector::ZERO })
    }

    /// [`closest_approach`] of a robot at `pos` holding velocity `vel` to moving obstacle `m`,
    /// which is at arc length `s` of its loop and follows it, turning at its corners, within the
    /// next [`CLOSEST_APPROACH_HORIZON_S`]: `(t, centre distance at t − radii)`. The loop is
    /// known to the site, so unlike a robot's the mover's course is not assumed straight.
    pub fn mover_closest_approach(&self, m: usize, s: f32, pos: Vector, vel: Vector, radii: f32) -> (f32, f32) {
        self.mover_approach_within(m, s, pos, vel, radii, CLOSEST_APPROACH_HORIZON_S)
    }

    /// [`Site::mover_closest_approach`] within the next `horizon` seconds.
    pub fn mover_approach_within(
        &self,
        m: usize,
        s: f32,
        pos: Vector,
        vel: Vector,
        radii: f32,
        horizon: f32,
    ) -> (f32, f32) {
        let (pts, cum) = &self.loops[m];
        let total = *cum.last().unwrap_or(&0.0);
        let speed = self.scenario.site.moving_obstacles[m].speed;
        let (p, h) = self.mover_pose(m, s);
        if total <= 0.0 || speed <= 0.0 {
            return approach_within(p - pos, Vector::new(h.cos(), h.sin()) * speed - vel, radii, horizon);
        }
        let mut s = s.rem_euclid(total);
        let (mut t0, mut best) = (0.0, (0.0, f32::INFINITY));
        // One straight piece of the mover's course per pass; a loop has as many pieces as
        // points, and the horizon covers it at most a few times over.
        for _ in 0..4 * pts.len() + 2 {
            let (k, a, dir) = self.loop_piece(m, s);
            let start = a + dir * (s - cum[k]);
            let dur = ((cum[k + 1] - s) / speed).min(horizon - t0);
            let rel = start - (pos + vel * t0);
            let (t, gap) = approach_within(rel, dir * speed - vel, radii, dur.max(0.0));
            if gap < best.1 {
                best = (t0 + t, gap);
            }
            t0 += dur.max(0.0);
            if t0 >= horizon {
                break;
            }
            s = if k + 1 == pts.len() { 0.0 } else { cum[k + 1] };
        }
        best
    }

    /// Distance from `p` to moving obstacle `m`'s loop (the course of its centre), metres.
    pub fn lane_distance(&self, m: usize, p: Vector) -> f32 {
        (self.lane_point(m, p) - p).length()
    }

    /// The point of moving obstacle `m`'s loop (the course of its centre) nearest to `p`.
    pub fn lane_point(&self, m: usize, p: Vector) -> Vector {
        let pts = &self.loops[m].0;
        let mut best = (f32::INFINITY, pts[0]);
        for k in 0..pts.len() {
            let (a, b) = (pts[k], pts[(k + 1) % pts.len()]);
            let ab = b - a;
            let len2 = ab.length_squared();
            let f = if len2 > 0.0 { ((p - a).dot(ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
            let q = a + ab * f;
            let d = (q - p).length_squared();
            if d < best.0 {
                best = (d, q);
            }
        }
        best.1
    }

    /// Half the width of moving obstacle `m`'s lane: how near its loop a robot's centre is in
    /// it ([`Site::in_lane`]), metres.
    pub fn lane_reach(&self, m: usize) -> f32 {
        self.scenario.site.moving_obstacles[m].bounding_radius() + self.scenario.robot.radius + LANE_MARGIN
    }

    /// Whether a robot at `p` stands in a moving obstacle's lane: nearer to its loop than the
    /// obstacle's bounding radius, the robot's radius and [`LANE_MARGIN`], where the obstacle
    /// can walk into it.
    pub fn in_lane(&self, p: Vector) -> bool {
        (0..self.loops.len()).any(|m| self.lane_distance(m, p) < self.lane_reach(m))
    }
}

/// Clearance beyond the outlines within which a robot counts as in a moving obstacle's lane
/// ([`Site::in_lane`]), metres.
pub const LANE_MARGIN: f32 = 0.03;

/// What a robot is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phase {
    /// No task: its next task choice is read.
    Idle,
    /// Driving to the goal of its task's current leg.
    Driving,
    /// At the goal, serving for the remaining seconds.
    Serving(f32),
}

/// One robot's state in an episode (read-only for callers).
#[derive(Debug, Clone)]
pub struct Robot {
    /// Role this episode.
    pub role: Role,
    /// Position in site coordinates.
    pub pos: Vector,
    /// Heading, radians.
    pub heading: f32,
    /// Heading as a unit vector `(cos, sin)`.
    pub facing: Vector,
    /// Commanded forward speed, m/s.
    pub v: f32,
    /// Commanded turn rate, rad/s.
    pub w: f32,
    /// Whether the last drive command moved it (not while serving, parked, or without a goal in
    /// the paper mode).
    pub steered: bool,
    /// Whether the protective stop replaced its last drive command by a stop.
    pub stopped: bool,
    /// Whether the lane gate replaced its last drive command by a stop.
    pub gated: bool,
    /// Held task, if any.
    pub task: Option<usize>,
    /// Current leg of the held task.
    pub leg: usize,
    /// What it is doing.
    pub phase: Phase,
    /// Euclidean distance to the current goal after the last step.
    pub goal_dist: f32,
    /// Φ of r^h after the last step: −w·(the path left to drive for its work), 0 when none is left.
    pub phi: f32,
    /// Metres driven on the current leg.
    pub leg_travel: f32,
    /// Shortest path length of the current leg, from where it was assigned (dis_shortest).
    pub leg_shortest: f32,
    /// Seconds spent without a task.
    pub idle_s: f32,
    /// Metres driven this episode.
    pub travel: f32,
    /// Contacts that started this step.
    contacts: u32,
    /// Smallest scan distance minus the radius after the last step, metres.
    pub clearance: f32,
    /// r^ob of the moving obstacle and of the robot it is most on a collision course with, after
    /// the last step.
    pub course_penalty: f32,
}

/// State of one environment.
struct EnvState {
    rng: Pcg64Mcg,
    t: f32,
    robots: Vec<Robot>,
    schedule: Schedule,
    /// Arc length of each moving obstacle along its loop.
    movers: Vec<f32>,
    /// Candidate task of each robot's K slots, as shown in the last observation.
    candidates: Vec<u16>,
    /// This step's reward terms per robot.
    terms: Vec<RewardTerms>,
    metrics: EpisodeMetrics,
    last: EpisodeMetrics,
    /// Scan shapes of robots (first) and moving obstacles (after), this step.
    dyn_shapes: Vec<ScanShape>,
    /// Scratch for shortest paths.
    path: Vec<Vector>,
    /// Path distances to each robot's current goal (the potential of r^h).
    fields: Vec<DistanceField>,
    /// Per task, the path length from its first leg's goal to its second's (0 with one leg).
    leg_gap: Vec<f32>,
    /// Scratch field for `leg_gap`.
    gap_field: DistanceField,
    /// Φ of r^h per robot after this step (scratch).
    phi_next: Vec<f32>,
    /// Scratch for the scan's ray directions.
    rays: Vec<Vector>,
}

/// The action of every robot of every environment, robot-major within each environment.
#[derive(Debug, Clone, Copy)]
pub struct Actions<'a> {
    /// Task choice per robot: `0..K` picks a candidate slot, `K` waits.
    pub choice: &'a [u32],
    /// Drive command per robot: `[v, ω]` in [-1, 1] (the paper mode reads only `v`).
    pub drive: &'a [f32],
}

/// Where a step writes; lengths follow [`Dims`].
#[derive(Debug)]
pub struct StepOut<'a> {
    /// Observation per robot: `agents × obs`.
    pub obs: &'a mut [f32],
    /// Global state per environment: `num_envs × state`.
    pub state: &'a mut [f32],
    /// Allowed task choices per robot (1 allowed): `agents × choices`.
    pub mask: &'a mut [u8],
    /// Total reward per robot: `agents`.
    pub reward: &'a mut [f32],
    /// Reward terms per robot: `agents × N_TERMS`, in the order of `reward::TERM_NAMES`.
    pub terms: &'a mut [f32],
    /// 1 where the episode terminated this step (all done, or a collision): `num_envs`.
    pub terminated: &'a mut [u8],
    /// 1 where the episode was truncated this step (time ran out): `num_envs`.
    pub truncated: &'a mut [u8],
    /// 1 where the robot's drive command moved it this step, 0 where the simulator ignored the
    /// command (serving, parked, or without a goal in the paper mode): `agents`.
    pub steered: &'a mut [u8],
}

/// Owned output buffers sized for a [`VecEnv`].
#[derive(Debug, Clone)]
pub struct Buffers {
    /// See [`StepOut::obs`].
    pub obs: Vec<f32>,
    /// See [`StepOut::state`].
    pub state: Vec<f32>,
    /// See [`StepOut::mask`].
    pub mask: Vec<u8>,
    /// See [`StepOut::reward`].
    pub reward: Vec<f32>,
    /// See [`StepOut::terms`].
    pub terms: Vec<f32>,
    /// See [`StepOut::terminated`].
    pub terminated: Vec<u8>,
    /// See [`StepOut::truncated`].
    pub truncated: Vec<u8>,
    /// See [`StepOut::steered`].
    pub steered: Vec<u8>,
}

impl Buffers {
    /// Zeroed buffers for `dims`.
    pub fn new(dims: &Dims) -> Self {
        let a = dims.agents();
        Self {
            obs: vec![0.0; a * dims.obs],
            state: vec![0.0; dims.num_envs * dims.state],
            mask: vec![0; a * dims.choices],
            reward: vec![0.0; a],
            terms: vec![0.0; a * N_TERMS],
            terminated: vec![0; dims.num_envs],
            truncated: vec![0; dims.num_envs],
            steered: vec![0; a],
        }
    }

    /// Borrows every buffer as a [`StepOut`].
    pub fn out(&mut self) -> StepOut<'_> {
        StepOut {
            obs: &mut self.obs,
            state: &mut self.state,
            mask: &mut self.mask,
            reward: &mut self.reward,
            terms: &mut self.terms,
            terminated: &mut self.terminated,
            truncated: &mut self.truncated,
            steered: &mut self.steered,
        }
    }
}

/// A recorded episode of environment 0, for pictures.
#[derive(Debug, Clone, Default)]
pub struct Trace {
    /// Robot poses `(x, y, heading)` after reset and after every step.
    pub poses: Vec<Vec<(f32, f32, f32)>>,
    /// Moving obstacle poses, likewise.
    pub movers: Vec<Vec<(f32, f32, f32)>>,
    /// Task events in time order.
    pub events: Vec<TraceEvent>,
    /// Roles of the robots in this episode.
    pub roles: Vec<Role>,
    /// The schedule as drawn at reset.
    pub schedule: Option<Schedule>,
    /// Whether the episode has ended (recording stops).
    pub complete: bool,
}

/// Something that happened to a robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceEvent {
    /// Simulated time, seconds.
    pub t: f32,
    /// Which robot.
    pub robot: usize,
    /// Where it was.
    pub pos: (f32, f32),
    /// What happened.
    pub kind: TraceKind,
}

/// Kinds of [`TraceEvent`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TraceKind {
    /// Took a task.
    Assigned(usize),
    /// Reached the goal of a leg of a task.
    Arrived(usize, usize),
    /// Finished a task.
    Done(usize),
    /// Hit something.
    Collision(BodyKind),
    /// A task choice that broke the schedule's logic.
    Violation,
}

/// Many environments of one scenario.
pub struct VecEnv {
    site: Arc<Site>,
    dims: Dims,
    physics: Physics,
    envs: Vec<EnvState>,
    contacts: Vec<(u32, u32, BodyKind, u32)>,
    finished: Vec<usize>,
    trace: Option<Trace>,
    /// Scratch for filling distance fields, shared by the environments (stepped one by one).
    field_scratch: FieldScratch,
}

impl VecEnv {
    /// `num_envs` environments of `scenario`; environment `e` draws its episodes from a random
    /// stream seeded by `(seed, e)`, so the same seed gives the same trajectories.
    pub fn new(scenario: Scenario, num_envs: usize, seed: u64) -> Result<Self, EnvError> {
        let site = Arc::new(Site::new(scenario)?);
        Ok(Self::from_site(site, num_envs, seed))
    }

    /// Like [`VecEnv::new`], sharing an already compiled site.
    pub fn from_site(site: Arc<Site>, num_envs: usize, seed: u64) -> Self {
        let sc = &site.scenario;
        let dims = Dims::new(sc, site.topology.len(), num_envs);
        let physics = Physics::new(sc, num_envs);
        let n = sc.robots.len();
        let envs = (0..num_envs)
            .map(|e| EnvState {
                rng: Pcg64Mcg::seed_from_u64(
                    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (e as u64).wrapping_add(0x5851_F42D_4C95_7F2D),
                ),
                t: 0.0,
                robots: sc
                    .robots
                    .iter()
                    .map(|r| Robot {
                        role: r.role,
                        pos: Vector::new(r.start[0], r.start[1]),
                        heading: 0.0,
                        facing: Vector::new(1.0, 0.0),
                        v: 0.0,
                        w: 0.0,
                        steered: false,
                        stopped: false,
                        gated: false,
                        task: None,
                        leg: 0,
                        phase: Phase::Idle,
                        goal_dist: 0.0,
                        phi: 0.0,
                        leg_travel: 0.0,
                        leg_shortest: 0.0,
                        idle_s: 0.0,
                        travel: 0.0,
                        contacts: 0,
                        clearance: f32::INFINITY,
                        course_penalty: 0.0,
                    })
                    .collect(),
                schedule: Schedule::empty(&site.topology),
                movers: vec![0.0; sc.site.moving_obstacles.len()],
                candidates: vec![NO_TASK; n * sc.candidates()],
                terms: vec![RewardTerms::default(); n],
                metrics: EpisodeMetrics::new(n, site.topology.len()),
                last: EpisodeMetrics::new(n, site.topology.len()),
                dyn_shapes: Vec::with_capacity(n + sc.site.moving_obstacles.len()),
                path: Vec::with_capacity(256),
                fields: vec![site.grid.new_field(); n],
                leg_gap: vec![0.0; site.topology.len()],
                gap_field: site.grid.new_field(),
                phi_next: vec![0.0; n],
                rays: vec![Vector::ZERO; site.scanner.rays()],
            })
            .collect();
        let field_scratch = site.grid.new_field_scratch();
        Self {
            site,
            dims,
            physics,
            envs,
            contacts: Vec::with_capacity(64),
            finished: Vec::with_capacity(num_envs),
            trace: None,
            field_scratch,
        }
    }

    /// Buffer sizes.
    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// The compiled scenario.
    pub fn site(&self) -> &Site {
        &self.site
    }

    /// A shared handle to the compiled scenario.
    pub fn site_arc(&self) -> Arc<Site> {
        self.site.clone()
    }

    /// Records environment 0 from the next reset until its episode ends.
    pub fn enable_trace(&mut self) {
        self.trace = Some(Trace::default());
    }

    /// The recorded episode, if tracing was enabled.
    pub fn trace(&self) -> Option<&Trace> {
        self.trace.as_ref()
    }

    /// Robot `i` of environment `e`.
    pub fn robot(&self, e: usize, i: usize) -> &Robot {
        &self.envs[e].robots[i]
    }

    /// The schedule of environment `e`'s current episode.
    pub fn schedule(&self, e: usize) -> &Schedule {
        &self.envs[e].schedule
    }

    /// Candidate tasks in robot `i`'s K slots, as shown in its last observation ([`NO_TASK`] for
    /// an empty slot).
    pub fn candidates(&self, e: usize, i: usize) -> &[u16] {
        let k = self.site.obs.candidates;
        &self.envs[e].candidates[i * k..(i + 1) * k]
    }

    /// Seconds since environment `e`'s episode began.
    pub fn elapsed(&self, e: usize) -> f32 {
        self.envs[e].t
    }

    /// Goal of robot `i`'s current leg, if it holds a task.
    pub fn goal(&self, e: usize, i: usize) -> Option<Vector> {
        let r = &self.envs[e].robots[i];
        r.task.map(|t| self.envs[e].schedule.tasks[t].legs[r.leg])
    }

    /// Pose of moving obstacle `m` of environment `e`.
    pub fn mover(&self, e: usize, m: usize) -> (Vector, f32) {
        self.site.mover_pose(m, self.envs[e].movers[m])
    }

    /// Pose moving obstacle `m` of environment `e` will have after driving `ahead` metres more.
    pub fn mover_ahead(&self, e: usize, m: usize, ahead: f32) -> (Vector, f32) {
        self.site.mover_pose(m, self.envs[e].movers[m] + ahead)
    }

    /// Environments whose episode ended in the last step (they have been reset already).
    pub fn finished(&self) -> &[usize] {
        &self.finished
    }

    /// Metrics of environment `e`'s last finished episode.
    pub fn last_episode(&self, e: usize) -> &EpisodeMetrics {
        &self.envs[e].last
    }

    fn check_out(&self, out: &StepOut<'_>) -> Result<(), EnvError> {
        let d = self.dims;
        let a = d.agents();
        for (name, got, expected) in [
            ("obs", out.obs.len(), a * d.obs),
            ("state", out.state.len(), d.num_envs * d.state),
            ("mask", out.mask.len(), a * d.choices),
            ("reward", out.reward.len(), a),
            ("terms", out.terms.len(), a * N_TERMS),
            ("terminated", out.terminated.len(), d.num_envs),
            ("truncated", out.truncated.len(), d.num_envs),
            ("steered", out.steered.len(), a),
        ] {
            if got != expected {
                return Err(EnvError::BufferSize { name, got, expected });
            }
        }
        Ok(())
    }

    /// Starts a new episode in every environment and writes the first observations.
    pub fn reset(&mut self, out: &mut StepOut<'_>) -> Result<(), EnvError> {
        self.check_out(out)?;
        let site = self.site.clone();
        for e in 0..self.envs.len() {
            let trace = self.trace.as_mut().filter(|_| e == 0);
            reset_env(&site, &mut self.envs[e], &mut self.physics, &mut self.field_scratch, e, trace);
            write_obs(&site, &mut self.envs[e], e, out);
            write_state(&site, &self.envs[e], e, out);
        }
        out.reward.fill(0.0);
        out.terms.fill(0.0);
        out.terminated.fill(0);
        out.truncated.fill(0);
        out.steered.fill(0);
        Ok(())
    }

    /// Advances every environment by one control step (see the module docs for the order).
    pub fn step(&mut self, act: Actions<'_>, out: &mut StepOut<'_>) -> Result<(), EnvError> {
        self.check_out(out)?;
        let d = self.dims;
        if act.choice.len() != d.agents() {
            return Err(EnvError::BufferSize { name: "choice", got: act.choice.len(), expected: d.agents() });
        }
        if act.drive.len() != d.agents() * d.drive {
            return Err(EnvError::BufferSize { name: "drive", got: act.drive.len(), expected: d.agents() * d.drive });
        }
        let site = self.site.clone();
        self.finished.clear();
        for (e, (env, steered)) in self.envs.iter_mut().zip(out.steered.chunks_exact_mut(d.n_robots)).enumerate() {
            let trace = self.trace.as_mut().filter(|t| e == 0 && !t.complete);
            pre_step(&site, env, &mut self.physics, &mut self.field_scratch, e, act, trace);
            for (s, r) in steered.iter_mut().zip(&env.robots) {
                *s = r.steered as u8;
            }
        }
        self.contacts.clear();
        self.physics.step(&mut self.contacts);
        for &(e, i, kind, other) in &self.contacts {
            let env = &mut self.envs[e as usize];
            env.robots[i as usize].contacts += 1;
            // A robot–robot contact is reported for both robots; count it once.
            if kind != BodyKind::Robot || i < other {
                env.metrics.collisions[kind as usize] += 1;
            }
            if let Some(tr) = self.trace.as_mut().filter(|t| e == 0 && !t.complete) {
                let p = env.robots[i as usize].pos;
                tr.events.push(TraceEvent {
                    t: env.t + site.scenario.dt,
                    robot: i as usize,
                    pos: (p.x, p.y),
                    kind: TraceKind::Collision(kind),
                });
            }
        }
        for e in 0..self.envs.len() {
            let trace = self.trace.as_mut().filter(|t| e == 0 && !t.complete);
            let ended = post_step(&site, &mut self.envs[e], &mut self.physics, &mut self.field_scratch, e, out, trace);
            if ended {
                self.finished.push(e);
                let trace = self.trace.as_mut().filter(|t| e == 0 && !t.complete);
                if let Some(tr) = trace {
                    tr.complete = true;
                }
                reset_env(&site, &mut self.envs[e], &mut self.physics, &mut self.field_scratch, e, None);
                write_obs(&site, &mut self.envs[e], e, out);
            }
            write_state(&site, &self.envs[e], e, out);
        }
        Ok(())
    }
}

fn reset_env(
    site: &Site,
    env: &mut EnvState,
    physics: &mut Physics,
    scratch: &mut FieldScratch,
    e: usize,
    trace: Option<&mut Trace>,
) {
    let sc = &site.scenario;
    let n = env.robots.len();
    env.t = 0.0;
    // Roles: the configured ones, permuted when role switching is on.
    for (r, cfg) in env.robots.iter_mut().zip(&sc.robots) {
        r.role = cfg.role;
    }
    if sc.roles.switching {
        for i in (1..n).rev() {
            let j = env.rng.random_range(0..=i);
            let (a, b) = (env.robots[i].role, env.robots[j].role);
            env.robots[i].role = b;
            env.robots[j].role = a;
        }
    }
    env.schedule.draw(&site.topology, sc, &site.grid, &mut env.rng);
    for (gap, task) in env.leg_gap.iter_mut().zip(&env.schedule.tasks) {
        *gap = if task.n_legs > 1 {
            site.grid.fill_field(task.legs[1], &mut env.gap_field, scratch);
            site.grid.field_distance(&env.gap_field, task.legs[0])
        } else {
            0.0
        };
    }
    let jitter = sc.robot.start_jitter;
    for (i, cfg) in sc.robots.iter().enumerate() {
        let (jx, jy) = if jitter > 0.0 {
            (env.rng.random_range(-jitter..=jitter), env.rng.random_range(-jitter..=jitter))
        } else {
            (0.0, 0.0)
        };
        let heading = match cfg.heading_deg {
            Some(h) => h.to_radians(),
            None => env.rng.random_range(-std::f32::consts::PI..std::f32::consts::PI),
        };
        let pos = Vector::new(cfg.start[0] + jx, cfg.start[1] + jy);
        let r = &mut env.robots[i];
        *r = Robot {
            role: r.role,
            pos,
            heading,
            facing: Vector::new(heading.cos(), heading.sin()),
            v: 0.0,
            w: 0.0,
            steered: false,
            stopped: false,
            gated: false,
            task: None,
            leg: 0,
            phase: Phase::Idle,
            goal_dist: 0.0,
            phi: 0.0,
            leg_travel: 0.0,
            leg_shortest: 0.0,
            idle_s: 0.0,
            travel: 0.0,
            contacts: 0,
            clearance: f32::INFINITY,
            course_penalty: 0.0,
        };
        physics.place_robot(e, i, pos, heading);
    }
    for m in 0..env.movers.len() {
        let total = *site.loops[m].1.last().unwrap_or(&0.0);
        env.movers[m] = if total > 0.0 { env.rng.random_range(0.0..total) } else { 0.0 };
        let (p, h) = site.mover_pose(m, env.movers[m]);
        physics.move_mover(e, m, p, h, true);
    }
    env.metrics.clear();
    refresh_candidates(site, env);
    let mut phi = std::mem::take(&mut env.phi_next);
    potentials(site, env, &mut phi);
    for (r, &p) in env.robots.iter_mut().zip(&phi) {
        r.phi = p;
    }
    env.phi_next = phi;
    if let Some(tr) = trace {
        *tr = Trace {
            poses: vec![env.robots.iter().map(|r| (r.pos.x, r.pos.y, r.heading)).collect()],
            movers: vec![(0..env.movers.len()).map(|m| mover_tuple(site, env, m)).collect()],
            events: Vec::new(),
            roles: env.robots.iter().map(|r| r.role).collect(),
            schedule: Some(env.schedule.clone()),
            complete: false,
        };
    }
}

fn mover_tuple(site: &Site, env: &EnvState, m: usize) -> (f32, f32, f32) {
    let (p, h) = site.mover_pose(m, env.movers[m]);
    (p.x, p.y, h)
}

/// Judges task choices and turns drive commands into body velocities.
fn pre_step(
    site: &Site,
    env: &mut EnvState,
    physics: &mut Physics,
    scratch: &mut FieldScratch,
    e: usize,
    act: Actions<'_>,
    mut trace: Option<&mut Trace>,
) {
    let sc = &site.scenario;
    let n = env.robots.len();
    let k = site.obs.candidates;
    let w = &sc.rewards;
    let dr = crate::layout::drive_len(sc.action.mode);
    for i in 0..n {
        env.terms[i] = RewardTerms::default();
        let a = e * n + i;
        if env.robots[i].phase == Phase::Idle {
            let choice = act.choice[a] as usize;
            if choice < k {
                let slot = env.candidates[i * k + choice];
                let role = env.robots[i].role;
                let event = if slot == NO_TASK || env.schedule.tasks[slot as usize].kind.role() != role {
                    Some(LogicEvent::NoTask)
                } else if !env.schedule.is_ready(&site.topology, slot as usize) {
                    Some(LogicEvent::WrongOrder)
                } else {
                    assign(site, env, scratch, i, slot as usize);
                    if let Some(tr) = trace.as_deref_mut() {
                        let p = env.robots[i].pos;
                        tr.events.push(TraceEvent {
                            t: env.t,
                            robot: i,
                            pos: (p.x, p.y),
                            kind: TraceKind::Assigned(slot as usize),
                        });
                    }
                    None
                };
                if let Some(ev) = event {
                    env.terms[i].logic += reward::logic(ev, w);
                    match ev {
                        LogicEvent::WrongOrder => env.metrics.wrong_order += 1,
                        _ => env.metrics.no_task += 1,
                    }
                    if let Some(tr) = trace.as_deref_mut() {
                        let p = env.robots[i].pos;
                        tr.events.push(TraceEvent { t: env.t, robot: i, pos: (p.x, p.y), kind: TraceKind::Violation });
                    }
                }
            }
        }
        let parked = finished(site, env, i);
        let r = &mut env.robots[i];
        let clip = |x: f32| if x.is_finite() { x.clamp(-DRIVE_LIMIT, DRIVE_LIMIT) } else { 0.0 };
        let a0 = clip(act.drive[dr * a]);
        let a1 = if dr > 1 { clip(act.drive[dr * a + 1]) } else { 0.0 };
        // A robot that is serving, or whose role has no task left to do, stands still.
        let serving = matches!(r.phase, Phase::Serving(_)) || parked;
        match sc.action.mode {
            ActionMode::Drive => {
                let (mut v, om) =
                    if serving { (0.0, 0.0) } else { (a0 * sc.robot.max_speed, a1 * sc.robot.max_turn_rate) };
                let dir = if v < 0.0 { -r.facing } else { r.facing };
                let field = sc.collision.protective_stop;
                r.stopped = v != 0.0
                    && crate::safety::stops(
                        &site.scanner.statics,
                        match sc.collision.protective_stop_for {
                            StopFor::Everything => &env.dyn_shapes,
                            StopFor::Site => &[],
                        },
                        i,
                        r.pos,
                        dir,
                        v.abs() * sc.dt,
                        sc.robot.radius,
                        field,
                    );
                r.gated = v != 0.0
                    && !r.stopped
                    && crate::safety::gate_holds(site, &env.movers, r.pos, r.pos + dir * (v.abs() * sc.dt));
                if r.stopped {
                    env.metrics.protective_stops += 1;
                }
                if r.gated {
                    env.metrics.lane_gate_stops += 1;
                }
                if r.stopped || r.gated {
                    v = 0.0;
                }
                r.steered = !serving;
                r.v = v;
                r.w = om;
                physics.drive(e, i, r.heading, v, om, false);
            }
            ActionMode::Paper => {
                let goal = r.task.map(|t| env.schedule.tasks[t].legs[r.leg]);
                match goal {
                    Some(g) if !serving => {
                        let d = g - r.pos;
                        let heading = if d.length() > 1e-6 { d.y.atan2(d.x) } else { r.heading };
                        // Never overshoot the goal in one step.
                        let v = (0.5 * (a0 + 1.0) * sc.robot.max_speed).min(d.length() / sc.dt);
                        r.steered = true;
                        r.v = v;
                        r.w = 0.0;
                        r.heading = heading;
                        physics.drive(e, i, heading, v, 0.0, true);
                    }
                    _ => {
                        r.steered = false;
                        r.v = 0.0;
                        r.w = 0.0;
                        physics.drive(e, i, r.heading, 0.0, 0.0, false);
                    }
                }
            }
        }
    }
    for (m, s) in env.movers.iter_mut().enumerate() {
        *s += sc.site.moving_obstacles[m].speed * sc.dt;
        let (p, h) = site.mover_pose(m, *s);
        physics.move_mover(e, m, p, h, false);
    }
}

/// Gives robot `i` task `t`: starts its first leg.
fn assign(site: &Site, env: &mut EnvState, scratch: &mut FieldScratch, i: usize, t: usize) {
    env.schedule.tasks[t].holders += 1;
    let r = &mut env.robots[i];
    r.task = Some(t);
    r.phase = Phase::Driving;
    start_leg(site, &env.schedule, r, &mut env.path, (&mut env.fields[i], scratch), 0);
}

fn start_leg(
    site: &Site,
    schedule: &Schedule,
    r: &mut Robot,
    path: &mut Vec<Vector>,
    (field, scratch): (&mut DistanceField, &mut FieldScratch),
    leg: usize,
) {
    let goal = schedule.tasks[r.task.expect("a robot starting a leg holds a task")].legs[leg];
    site.grid.fill_field(goal, field, scratch);
    r.leg = leg;
    r.goal_dist = (goal - r.pos).length();
    r.leg_travel = 0.0;
    // dis_shortest: the A* path length, less the goal tolerance a robot need not drive.
    let shortest = site.grid.shortest_path(r.pos, goal, path).unwrap_or(r.goal_dist);
    r.leg_shortest = (shortest - site.scenario.schedule.goal_tolerance).max(0.0);
}

/// Everything after the physics step; returns whether the episode ended.
fn post_step(
    site: &Site,
    env: &mut EnvState,
    physics: &mut Physics,
    scratch: &mut FieldScratch,
    e: usize,
    out: &mut StepOut<'_>,
    mut trace: Option<&mut Trace>,
) -> bool {
    let sc = &site.scenario;
    let w = &sc.rewards;
    let n = env.robots.len();
    let dt = sc.dt;
    // Time from the step count: adding dt in f32 drifts (600 × 0.2 falls short of 120).
    env.metrics.steps += 1;
    env.t = env.metrics.steps as f32 * dt;
    let mut collided = false;
    for i in 0..n {
        let (pos, heading, facing) = physics.robot_pose_facing(e, i);
        let r = &mut env.robots[i];
        r.facing = facing;
        let moved = (pos - r.pos).length();
        r.travel += moved;
        env.metrics.distance_m += moved;
        let idle = r.phase == Phase::Idle;
        env.terms[i].travel += reward::travel(moved, idle, w);
        if r.phase == Phase::Driving {
            r.leg_travel += moved;
        }
        r.pos = pos;
        r.heading = heading;
        if idle {
            r.idle_s += dt;
            env.metrics.idle_distance_m += moved;
        }
        if r.contacts > 0 {
            env.terms[i].collision += reward::collision(r.contacts, w);
            collided = true;
            r.contacts = 0;
        }
    }
    // Progress, shared goals and arrivals of driving robots; service of serving ones.
    let near = 2.0 * sc.robot.radius;
    for i in 0..n {
        let (task, leg, phase) = (env.robots[i].task, env.robots[i].leg, env.robots[i].phase);
        let Some(t) = task else { continue };
        match phase {
            Phase::Driving => {
                let goal = env.schedule.tasks[t].legs[leg];
                let d = (goal - env.robots[i].pos).length();
                let before = env.robots[i].goal_dist;
                let shared = (0..n).any(|j| j != i && goal_of(env, j).is_some_and(|g| (g - goal).length() < near));
                env.terms[i].same_goal += reward::same_goal(shared, d < before - 1e-5, w);
                env.robots[i].goal_dist = d;
                if d <= sc.schedule.goal_tolerance {
                    let occupied = (0..n).any(|j| {
                        j != i
                            && matches!(env.robots[j].phase, Phase::Serving(_))
                            && goal_of(env, j).is_some_and(|g| (g - goal).length() < near)
                    });
                    if let Some(tr) = trace.as_deref_mut() {
                        let p = env.robots[i].pos;
                        tr.events.push(TraceEvent {
                            t: env.t,
                            robot: i,
                            pos: (p.x, p.y),
                            kind: TraceKind::Arrived(t, leg),
                        });
                    }
                    if occupied {
                        env.terms[i].goal += reward::goal(Arrival::Occupied, w);
                        env.schedule.tasks[t].holders -= 1;
                        let r = &mut env.robots[i];
                        r.task = None;
                        r.phase = Phase::Idle;
                    } else {
                        env.terms[i].goal += reward::goal(Arrival::Unique, w);
                        let r = &mut env.robots[i];
                        env.terms[i].distance += reward::distance(r.leg_travel, r.leg_shortest, w);
                        env.metrics.leg_distance_m += r.leg_travel;
                        env.metrics.leg_shortest_m += r.leg_shortest;
                        let service = env.schedule.tasks[t].service_s[leg];
                        r.phase = Phase::Serving(service);
                        env.schedule.tasks[t].in_service = true;
                        if service <= 0.0 {
                            finish_leg(site, env, scratch, i, &mut trace);
                        }
                    }
                }
            }
            Phase::Serving(left) => {
                let left = left - dt;
                env.robots[i].phase = Phase::Serving(left);
                if left <= 1e-4 {
                    finish_leg(site, env, scratch, i, &mut trace);
                }
            }
            Phase::Idle => {}
        }
    }
    refresh_candidates(site, env);
    write_obs(site, env, e, out);
    let end = if collided && sc.collision.on_collision == OnCollision::Terminate {
        EndReason::Collision
    } else if env.schedule.remaining == 0 {
        EndReason::Done
    } else if env.t >= sc.max_duration_s - 1e-4 {
        EndReason::Timeout
    } else {
        EndReason::Running
    };
    // A failed episode is charged the time it had left: its makespan is the whole duration.
    let time_left = if end == EndReason::Collision { (sc.max_duration_s - env.t).max(0.0) } else { 0.0 };
    let k_terms = N_TERMS;
    // Φ drops to 0 only with the work done. An episode that fails keeps the Φ of where it
    // failed: were Φ 0 in every terminal state, a crash would pay every robot its whole
    // remaining potential at once, sooner than driving there would.
    let mut phis = std::mem::take(&mut env.phi_next);
    potentials(site, env, &mut phis);
    for (i, &phi) in phis.iter().enumerate() {
        let r = &mut env.robots[i];
        // Reported (terms, episode returns): Φ(s′) − Φ(s), which telescopes over an episode.
        // Trained on (`reward`): γΦ(s′) − Φ(s), which keeps the best policy of the discounted
        // return the learner maximizes.
        env.terms[i].heading += reward::heading(r.phi, phi, 1.0);
        // γΦ(s′) − Φ(s) less the reported Φ(s′) − Φ(s).
        let discount_shaping = (w.shaping_gamma - 1.0) * phi;
        r.phi = phi;
        env.terms[i].obstacle += reward::obstacle(r.clearance, w) + r.course_penalty;
        env.terms[i].idle += reward::idle(r.idle_s, env.t, w);
        env.terms[i].time += reward::time(dt + time_left, w);
        let a = e * n + i;
        let terms = env.terms[i];
        out.reward[a] = terms.total() + discount_shaping;
        out.terms[a * k_terms..(a + 1) * k_terms].copy_from_slice(&terms.as_array());
        env.metrics.add(i, &terms);
    }
    env.phi_next = phis;
    out.terminated[e] = matches!(end, EndReason::Done | EndReason::Collision) as u8;
    out.truncated[e] = (end == EndReason::Timeout) as u8;
    if let Some(tr) = trace {
        tr.poses.push(env.robots.iter().map(|r| (r.pos.x, r.pos.y, r.heading)).collect());
        tr.movers.push((0..env.movers.len()).map(|m| mover_tuple(site, env, m)).collect());
    }
    if end == EndReason::Running {
        return false;
    }
    let m = &mut env.metrics;
    m.end = end;
    m.duration_s = env.t;
    if end != EndReason::Done {
        m.makespan_s = env.t;
    }
    m.idle_fraction = env.robots.iter().map(|r| r.idle_s / env.t).sum::<f32>() / n as f32;
    std::mem::swap(&mut env.metrics, &mut env.last);
    true
}

/// Robot `i` finished serving the current leg: start the next leg or finish the task.
fn finish_leg(site: &Site, env: &mut EnvState, scratch: &mut FieldScratch, i: usize, trace: &mut Option<&mut Trace>) {
    let t = env.robots[i].task.expect("a serving robot holds a task");
    let leg = env.robots[i].leg;
    env.schedule.tasks[t].in_service = false;
    if leg + 1 < env.schedule.tasks[t].n_legs as usize {
        env.robots[i].phase = Phase::Driving;
        start_leg(site, &env.schedule, &mut env.robots[i], &mut env.path, (&mut env.fields[i], scratch), leg + 1);
        return;
    }
    let task = &mut env.schedule.tasks[t];
    task.status = TaskStatus::Done;
    task.holders = 0;
    env.schedule.remaining -= 1;
    env.metrics.tasks_done += 1;
    env.metrics.makespan_s = env.t;
    env.terms[i].logic += reward::logic(LogicEvent::Followed, &site.scenario.rewards);
    // Whoever else held the same task lets go of it.
    for r in env.robots.iter_mut() {
        if r.task == Some(t) {
            r.task = None;
            r.phase = Phase::Idle;
        }
    }
    if let Some(tr) = trace.as_deref_mut() {
        let p = env.robots[i].pos;
        tr.events.push(TraceEvent { t: env.t, robot: i, pos: (p.x, p.y), kind: TraceKind::Done(t) });
    }
}

/// The path the robots of `role` have left to drive for their role's work, the distance in Φ of
/// r^h: for each task a robot holds, to its current goal and on through the legs after it; then
/// the open tasks of the role that nobody holds, driven one after the other in the schedule's
/// order — the first straight from the nearest place a robot of the role is free to start from
/// (where it stands, or the last goal of the task it holds), each next one straight from where
/// the one before it ended — and on through their legs. The held legs' paths come from the
/// distance fields, so a metre of them inside a moving obstacle's lane counts
/// `1 + rewards.lane_cost`; the open tasks' straight lines are not weighted. Finishing a task
/// leaves it unchanged, taking the next one in order changes it only by how much the path
/// bends around obstacles and runs through lanes (and lowers it where another robot of the
/// role is then nearer to the task after); it falls as the role's robots drive toward their
/// work, and it is 0 when the role's work is done.
fn work_left(site: &Site, env: &EnvState, role: Role) -> f32 {
    let tasks = &env.schedule.tasks;
    let mut held = 0.0;
    for (r, field) in env.robots.iter().zip(&env.fields).filter(|(r, _)| r.role == role) {
        if let Some(t) = r.task {
            let after = if r.leg == 0 { env.leg_gap[t] } else { 0.0 };
            held += site.grid.field_distance(field, r.pos) + after;
        }
    }
    // The open tasks nobody holds, driven in the schedule's order: the first from the nearest
    // place a robot of the role is free to start from (where it stands, or the last goal of the
    // task it holds), each next one from where the one before it ended.
    let mut from: Option<Vector> = None;
    let mut open = 0.0;
    for (task, gap) in tasks.iter().zip(&env.leg_gap) {
        if task.status != TaskStatus::Open || task.holders > 0 || task.kind.role() != role {
            continue;
        }
        let start = task.legs[0];
        open += match from {
            Some(p) => (start - p).length(),
            None => env
                .robots
                .iter()
                .filter(|r| r.role == role)
                .map(|r| match r.task {
                    Some(t) => tasks[t].legs[tasks[t].n_legs as usize - 1],
                    None => r.pos,
                })
                .map(|p| (start - p).length())
                .fold(f32::INFINITY, f32::min),
        } + gap;
        from = Some(task.legs[task.n_legs as usize - 1]);
    }
    held + open
}

/// Φ of r^h for every robot: each robot's share of its role's [`work_left`].
fn potentials(site: &Site, env: &EnvState, phi: &mut [f32]) {
    let w = &site.scenario.rewards;
    for role in Role::ALL {
        let members = env.robots.iter().filter(|r| r.role == role).count();
        if members == 0 {
            continue;
        }
        let share = reward::potential(work_left(site, env, role) / members as f32, w);
        for (p, _) in phi.iter_mut().zip(&env.robots).filter(|(_, r)| r.role == role) {
            *p = share;
        }
    }
}

/// Whether robot `i` is done for the episode: it holds no task, every task of its role is done,
/// and it stands outside every moving obstacle's lane. It then parks where it stands (its drive
/// commands are ignored) until the episode ends; in a lane it still drives, to get out of it.
fn finished(site: &Site, env: &EnvState, i: usize) -> bool {
    let r = &env.robots[i];
    r.task.is_none()
        && env.schedule.tasks.iter().filter(|t| t.kind.role() == r.role).all(|t| t.status == TaskStatus::Done)
        && !site.in_lane(r.pos)
        && !blocks_a_goal(site, env, r.pos)
}

/// Whether a robot standing at `p` keeps another from reaching the goal of a task not yet done:
/// nearer to it than two radii, the goal tolerance and [`LANE_MARGIN`]. A robot whose work is
/// done parks only where it blocks no goal, as it parks only outside a lane.
fn blocks_a_goal(site: &Site, env: &EnvState, p: Vector) -> bool {
    let sc = &site.scenario;
    let reach = 2.0 * sc.robot.radius + sc.schedule.goal_tolerance + LANE_MARGIN;
    env.schedule
        .tasks
        .iter()
        .filter(|t| t.status != TaskStatus::Done)
        .any(|t| t.legs[..t.n_legs as usize].iter().any(|&g| (g - p).length() < reach))
}

fn goal_of(env: &EnvState, j: usize) -> Option<Vector> {
    let r = &env.robots[j];
    r.task.map(|t| env.schedule.tasks[t].legs[r.leg])
}

/// Fills each robot's K candidate slots: open tasks of its role in schedule order, then open tasks
/// of other roles, then empty slots.
fn refresh_candidates(site: &Site, env: &mut EnvState) {
    let k = site.obs.candidates;
    for i in 0..env.robots.len() {
        let role = env.robots[i].role;
        let slots = &mut env.candidates[i * k..(i + 1) * k];
        let mut n = 0;
        for own in [true, false] {
            for (t, task) in env.schedule.tasks.iter().enumerate() {
                if n == k {
                    break;
                }
                if task.status == TaskStatus::Open && (task.kind.role() == role) == own {
                    slots[n] = t as u16;
                    n += 1;
                }
            }
        }
        slots[n..].fill(NO_TASK);
    }
}

/// Writes every robot's observation and action mask; updates each robot's scan clearance.
fn write_obs(site: &Site, env: &mut EnvState, e: usize, out: &mut StepOut<'_>) {
    let sc = &site.scenario;
    let lay = &site.obs;
    let n = env.robots.len();
    let k = lay.candidates;
    let choices = k + 1;
    let diag = site.diag;
    let radius = sc.robot.radius;
    env.dyn_shapes.clear();
    for r in &env.robots {
        env.dyn_shapes.push(ScanShape::ball(r.pos, radius));
    }
    for (m, mo) in sc.site.moving_obstacles.iter().enumerate() {
        let (p, h) = site.mover_pose(m, env.movers[m]);
        let pose = rapier2d::math::Pose::new(p, h);
        env.dyn_shapes.push(match (mo.size, mo.radius) {
            (Some(sz), _) => ScanShape::cuboid(pose, Vector::new(0.5 * sz[0], 0.5 * sz[1])),
            (_, r) => ScanShape::ball(p, r.unwrap_or(radius)),
        });
    }
    let tf = env.t / sc.max_duration_s;
    for i in 0..n {
        let a = e * n + i;
        let o = &mut out.obs[a * lay.len..(a + 1) * lay.len];
        let r = &env.robots[i];
        let clearance = if lay.rays > 0 {
            let min = site.scanner.cast_facing(r.pos, r.facing, &env.dyn_shapes, i, &mut env.rays, &mut o[..lay.rays]);
            let inv = 1.0 / site.scanner.max_range;
            o[..lay.rays].iter_mut().for_each(|x| *x *= inv);
            min - radius
        } else {
            f32::INFINITY
        };
        let (c, s) = (r.facing.x, r.facing.y);
        let to_local = |d: Vector| Vector::new(c * d.x + s * d.y, -s * d.x + c * d.y);
        o[lay.velocity] = r.v / sc.robot.max_speed;
        o[lay.velocity + 1] = r.w / sc.robot.max_turn_rate;
        o[lay.pose] = r.pos.x / sc.site.width;
        o[lay.pose + 1] = r.pos.y / sc.site.height;
        o[lay.pose + 2] = c;
        o[lay.pose + 3] = s;
        let g = &mut o[lay.goal..lay.goal + 6];
        match r.task.map(|t| env.schedule.tasks[t].legs[r.leg]) {
            Some(goal) => {
                let rel = to_local(goal - r.pos);
                let dist = rel.length();
                g[0] = 1.0;
                g[1] = rel.x / diag;
                g[2] = rel.y / diag;
                g[3] = dist.min(GOAL_NEAR_M) / GOAL_NEAR_M;
                if dist > 1e-6 {
                    g[4] = rel.x / dist;
                    g[5] = rel.y / dist;
                } else {
                    g[4] = 1.0;
                    g[5] = 0.0;
                }
            }
            None => g.fill(0.0),
        }
        let serving = matches!(r.phase, Phase::Serving(_));
        o[lay.phase] = serving as u8 as f32;
        o[lay.phase + 1] = (r.task.is_some_and(|t| env.schedule.tasks[t].kind == crate::schedule::TaskKind::Deliver)
            && r.leg == 1) as u8 as f32;
        o[lay.role..lay.role + 3].fill(0.0);
        o[lay.role + r.role.index()] = 1.0;
        o[lay.agent_id..lay.agent_id + n].fill(0.0);
        o[lay.agent_id + i] = 1.0;
        let mask = &mut out.mask[a * choices..(a + 1) * choices];
        let idle = r.phase == Phase::Idle;
        for slot in 0..k {
            let f = &mut o[lay.candidate + slot * CANDIDATE_FEATURES..lay.candidate + (slot + 1) * CANDIDATE_FEATURES];
            let t = env.candidates[i * k + slot];
            if t == NO_TASK {
                f.fill(0.0);
                mask[slot] = !sc.schedule.masking as u8;
                continue;
            }
            let task = &env.schedule.tasks[t as usize];
            let rel = to_local(task.legs[0] - r.pos);
            let ready = env.schedule.is_ready(&site.topology, t as usize);
            let role = task.kind.role();
            let role_match = role == r.role;
            let taken = task.holders > 0;
            f[0] = 1.0;
            f[1] = rel.x / diag;
            f[2] = rel.y / diag;
            let dist = rel.length();
            f[3] = dist / diag;
            f[4] = role_match as u8 as f32;
            f[5] = ready as u8 as f32;
            f[6] = (!ready) as u8 as f32;
            f[7] = taken as u8 as f32;
            // The nearest other robot of the task's role that is free to take it: without it a
            // robot far from its role's work cannot tell whether a teammate nearer to it will take
            // it, and learns to wait where that is so more often than not, also where it is not.
            let other = env
                .robots
                .iter()
                .enumerate()
                .filter(|&(j, mate)| j != i && mate.role == role && mate.task.is_none())
                .map(|(_, mate)| (task.legs[0] - mate.pos).length())
                .fold(f32::INFINITY, f32::min);
            f[8] = (other / diag).min(1.0);
            f[9] = (dist < other) as u8 as f32;
            mask[slot] = if sc.schedule.masking { (idle && role_match && ready && !taken) as u8 } else { 1 };
        }
        mask[k] = 1;
        o[lay.time] = if env.t > 0.0 { r.idle_s / env.t } else { 0.0 };
        o[lay.time + 1] = tf;
        let mover_penalty = if lay.neighbours > 0 {
            write_neighbours(site, env, i, &mut o[lay.neighbour..lay.neighbour + lay.neighbours * NEIGHBOUR_FEATURES])
        } else {
            0.0
        };
        let course_penalty = mover_penalty + robot_penalty(site, env, i);
        env.robots[i].clearance = clearance;
        env.robots[i].course_penalty = course_penalty;
    }
}

/// Writes robot `i`'s neighbours block: the moving obstacles within the scan's range, then the
/// other robots within it, each nearest first, with their velocity relative to robot `i`'s, in
/// its frame (see [`crate::layout`]). Returns r^ob of the moving obstacle among them it is most
/// on a collision course with.
fn write_neighbours(site: &Site, env: &EnvState, i: usize, out: &mut [f32]) -> f32 {
    let sc = &site.scenario;
    let range = sc.scan.max_range;
    let me = &env.robots[i];
    let my_vel = me.facing * me.v;
    // The first M, kept sorted by rank: the distance, plus a constant above any distance for a
    // robot, so that movers come first. Each is (rank, distance, position, velocity, bounding
    // radius, the mover's index if it is one).
    let robot_rank = 2.0 * range + 1.0;
    let mut near: [(f32, f32, Vector, Vector, f32, Option<usize>); MAX_NEIGHBOURS] =
        [(f32::INFINITY, f32::INFINITY, Vector::ZERO, Vector::ZERO, 0.0, None); MAX_NEIGHBOURS];
    let slots = out.len() / NEIGHBOUR_FEATURES;
    let mut consider = |p: Vector, v: Vector, radius: f32, mover: Option<usize>| {
        let d = (p - me.pos).length();
        let rank = if mover.is_some() { d } else { d + robot_rank };
        if d > range || slots == 0 || rank >= near[slots - 1].0 {
            return;
        }
        let mut k = slots - 1;
        while k > 0 && near[k - 1].0 > rank {
            near[k] = near[k - 1];
            k -= 1;
        }
        near[k] = (rank, d, p, v, radius, mover);
    };
    for (j, r) in env.robots.iter().enumerate() {
        if j != i {
            consider(r.pos, r.facing * r.v, sc.robot.radius, None);
        }
    }
    for (m, mo) in sc.site.moving_obstacles.iter().enumerate() {
        let (p, h) = site.mover_pose(m, env.movers[m]);
        consider(p, Vector::new(h.cos(), h.sin()) * mo.speed, mo.bounding_radius(), Some(m));
    }
    let (c, s) = (me.facing.x, me.facing.y);
    let to_local = |d: Vector| Vector::new(c * d.x + s * d.y, -s * d.x + c * d.y);
    let mut penalty = 0.0f32;
    for (f, &(_, d, p, v, radius, mover)) in out.chunks_exact_mut(NEIGHBOUR_FEATURES).zip(&near) {
        if !d.is_finite() {
            f.fill(0.0);
            continue;
        }
        let rel = to_local(p - me.pos);
        let vel = to_local(v - my_vel);
        let radii = sc.robot.radius + radius;
        let (t_closest, gap) = match mover {
            Some(m) => site.mover_closest_approach(m, env.movers[m], me.pos, my_vel, radii),
            None => closest_approach(p - me.pos, v - my_vel, radii),
        };
        if mover.is_some() {
            penalty = penalty.min(reward::mover(t_closest / CLOSEST_APPROACH_HORIZON_S, gap, &sc.rewards));
        }
        f.copy_from_slice(&[
            1.0,
            mover.is_some() as u8 as f32,
            rel.x / range,
            rel.y / range,
            d / range,
            vel.x / sc.robot.max_speed,
            vel.y / sc.robot.max_speed,
            t_closest / CLOSEST_APPROACH_HORIZON_S,
            (gap / range).clamp(-1.0, 1.0),
        ]);
    }
    penalty
}

/// r^ob of the other robot robot `i` is most on a collision course with (every robot, seen in
/// its neighbours block or not, that it does not touch already).
fn robot_penalty(site: &Site, env: &EnvState, i: usize) -> f32 {
    let w = &site.scenario.rewards;
    if w.robot == 0.0 {
        return 0.0;
    }
    let me = &env.robots[i];
    let my_vel = me.facing * me.v;
    let radii = 2.0 * site.scenario.robot.radius;
    let mut penalty = 0.0f32;
    for (j, r) in env.robots.iter().enumerate() {
        // Two robots already touching have paid h for it; pressing on is not a course.
        if j != i && (r.pos - me.pos).length() > radii {
            let (t, gap) = closest_approach(r.pos - me.pos, r.facing * r.v - my_vel, radii);
            penalty = penalty.min(reward::robot(t / CLOSEST_APPROACH_HORIZON_S, gap, w));
        }
    }
    penalty
}

/// How far ahead [`closest_approach`] looks, seconds.
pub const CLOSEST_APPROACH_HORIZON_S: f32 = 5.0;

/// When two bodies at relative position `rel` and relative velocity `vel` (both holding their
/// velocities) come closest within the next [`CLOSEST_APPROACH_HORIZON_S`], and the gap between
/// their outlines then: `(t, centre distance at t − radii)`. A negative gap is a collision course.
pub fn closest_approach(rel: Vector, vel: Vector, radii: f32) -> (f32, f32) {
    approach_within(rel, vel, radii, CLOSEST_APPROACH_HORIZON_S)
}

/// [`closest_approach`] within the next `horizon` seconds.
fn approach_within(rel: Vector, vel: Vector, radii: f32, horizon: f32) -> (f32, f32) {
    let speed2 = vel.length_squared();
    let t = if speed2 > 1e-9 { (-rel.dot(vel) / speed2).clamp(0.0, horizon) } else { 0.0 };
    (t, (rel + vel * t).length() - radii)
}

/// Writes environment `e`'s global state.
fn write_state(site: &Site, env: &EnvState, e: usize, out: &mut StepOut<'_>) {
    let sc = &site.scenario;
    let n = env.robots.len();
    let n_tasks = env.schedule.tasks.len();
    let len = crate::layout::state_len(sc, n_tasks);
    let s = &mut out.state[e * len..(e + 1) * len];
    for (i, r) in env.robots.iter().enumerate() {
        let f = &mut s[i * STATE_ROBOT_FEATURES..(i + 1) * STATE_ROBOT_FEATURES];
        f[0] = r.pos.x / sc.site.width;
        f[1] = r.pos.y / sc.site.height;
        f[2] = r.heading.cos();
        f[3] = r.heading.sin();
        f[4] = r.v / sc.robot.max_speed;
        f[5] = r.w / sc.robot.max_turn_rate;
        f[6..9].fill(0.0);
        f[6 + r.role.index()] = 1.0;
        match goal_of(env, i) {
            Some(g) => {
                f[9] = 1.0;
                f[10] = g.x / sc.site.width;
                f[11] = g.y / sc.site.height;
            }
            None => f[9..12].fill(0.0),
        }
        f[12] = matches!(r.phase, Phase::Serving(_)) as u8 as f32;
        f[13] = if env.t > 0.0 { r.idle_s / env.t } else { 0.0 };
    }
    let mut base = n * STATE_ROBOT_FEATURES;
    for (m, mo) in sc.site.moving_obstacles.iter().enumerate() {
        let (p, h) = site.mover_pose(m, env.movers[m]);
        let f = &mut s[base + m * STATE_MOVER_FEATURES..base + (m + 1) * STATE_MOVER_FEATURES];
        f.copy_from_slice(&[
            p.x / sc.site.width,
            p.y / sc.site.height,
            h.cos(),
            h.sin(),
            mo.speed / sc.robot.max_speed,
        ]);
    }
    base += sc.site.moving_obstacles.len() * STATE_MOVER_FEATURES;
    for (t, task) in env.schedule.tasks.iter().enumerate() {
        let f = &mut s[base + t * STATE_TASK_FEATURES..base + (t + 1) * STATE_TASK_FEATURES];
        f[0] = (task.status == TaskStatus::Done) as u8 as f32;
        f[1] = (task.holders > 0) as u8 as f32;
        f[2] = env.schedule.is_ready(&site.topology, t) as u8 as f32;
    }
    s[len - 1] = env.t / sc.max_duration_s;
}
