//! The schedule network: a DAG of deliver → lay → inspect tasks over the bricks of a wall.
//!
//! The DAG's shape depends only on the scenario (how many bricks, how many per course), so it is
//! built once as a [`Topology`]. Each episode draws the wall's position and every goal point at
//! random ([`Schedule::draw`]), as the paper draws its goals in the execution area, and tracks each
//! task's status.
//!
//! Tasks are numbered in a topological order: for each brick in course order, its deliver, lay and
//! inspect task. A task is *ready* once all its predecessors are done.

use rand::RngExt;
use rapier2d::math::Vector;

use crate::config::{Rect, Role, Scenario};
use crate::grid::OccupancyGrid;

/// What a task does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskKind {
    /// Pick a brick up in the material area (leg 0), drop it at its staging point (leg 1).
    Deliver,
    /// Lay the brick from its work point.
    Lay,
    /// Inspect the laid brick from a viewpoint in the monitor area.
    Inspect,
}

impl TaskKind {
    /// The role that performs it.
    pub fn role(self) -> Role {
        match self {
            TaskKind::Deliver => Role::Deliveryman,
            TaskKind::Lay => Role::Bricklayer,
            TaskKind::Inspect => Role::Inspector,
        }
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Deliver => "deliver",
            TaskKind::Lay => "lay",
            TaskKind::Inspect => "inspect",
        }
    }
}

/// One node of the DAG.
#[derive(Debug, Clone)]
pub struct TaskSpec {
    /// What it does.
    pub kind: TaskKind,
    /// Which brick.
    pub brick: usize,
    /// Indices of the tasks that must be done first.
    pub preds: Vec<usize>,
}

/// The scenario's DAG, the same every episode.
#[derive(Debug, Clone)]
pub struct Topology {
    /// Tasks in topological order.
    pub tasks: Vec<TaskSpec>,
    /// Course (row) of each brick.
    pub course: Vec<usize>,
    /// Offset of each brick's centre along the wall from the wall's start, metres.
    pub offset: Vec<f32>,
    /// Length of the wall, metres.
    pub wall_length: f32,
}

impl Topology {
    /// Builds the DAG of a scenario's bricks.
    pub fn new(scenario: &Scenario) -> Self {
        let sc = &scenario.schedule;
        let n = sc.bricks as usize;
        let per_course = sc.bricks_per_course.unwrap_or(sc.bricks) as usize;
        let courses = n.div_ceil(per_course);
        let len = sc.brick_length;
        let mut course = Vec::with_capacity(n);
        let mut offset = Vec::with_capacity(n);
        for b in 0..n {
            let c = b / per_course;
            let k = b % per_course;
            // Running bond: odd courses shift by half a brick.
            let shift = if c % 2 == 1 { 0.5 * len } else { 0.0 };
            course.push(c);
            offset.push(shift + (k as f32 + 0.5) * len);
        }
        let mut tasks = Vec::with_capacity(3 * n);
        let mut lay_of = vec![0usize; n];
        for b in 0..n {
            let deliver = tasks.len();
            tasks.push(TaskSpec { kind: TaskKind::Deliver, brick: b, preds: vec![] });
            let mut preds = vec![deliver];
            if course[b] > 0 {
                for below in 0..b {
                    if course[below] + 1 == course[b] && (offset[below] - offset[b]).abs() < len - 1e-4 {
                        preds.push(lay_of[below]);
                    }
                }
            }
            lay_of[b] = tasks.len();
            tasks.push(TaskSpec { kind: TaskKind::Lay, brick: b, preds });
            tasks.push(TaskSpec { kind: TaskKind::Inspect, brick: b, preds: vec![lay_of[b]] });
        }
        let wall_length = per_course as f32 * len + if courses > 1 { 0.5 * len } else { 0.0 };
        Self { tasks, course, offset, wall_length }
    }

    /// Number of tasks.
    pub fn len(&self) -> usize {
        self.tasks.len()
    }

    /// Whether there are no tasks (never, for a valid scenario).
    pub fn is_empty(&self) -> bool {
        self.tasks.is_empty()
    }
}

/// Progress of one task in an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskStatus {
    /// Not done; ready once its predecessors are done.
    Open,
    /// Done.
    Done,
}

/// One task of the current episode: where its legs are, how long each takes, its status.
#[derive(Debug, Clone, Copy)]
pub struct Task {
    /// What it does.
    pub kind: TaskKind,
    /// Goal point of each leg (deliveries have two, other tasks one).
    pub legs: [Vector; 2],
    /// Service time at each leg's goal, seconds.
    pub service_s: [f32; 2],
    /// Number of legs.
    pub n_legs: u8,
    /// Open or done.
    pub status: TaskStatus,
    /// Number of robots that hold it now.
    pub holders: u8,
    /// Whether a robot is serving it at its goal now.
    pub in_service: bool,
}

/// The DAG of one episode: the topology plus each task's points and status.
#[derive(Debug, Clone)]
pub struct Schedule {
    /// Tasks, indexed like `Topology::tasks`.
    pub tasks: Vec<Task>,
    /// The wall line of this episode: its start point (the wall runs along +x).
    pub wall_origin: Vector,
    /// Tasks not yet done.
    pub remaining: usize,
}

impl Schedule {
    /// Draws a new episode's points; allocates only on the first call for a topology.
    pub fn draw(&mut self, topo: &Topology, scenario: &Scenario, grid: &OccupancyGrid, rng: &mut impl rand::Rng) {
        let sc = &scenario.schedule;
        let ex = scenario.site.execution_area;
        let margin = scenario.robot.radius;
        // The wall, its work points (south, −y) and staging points (north, +y) inside the area.
        let x_lo = ex[0] + margin;
        let x_hi = (ex[2] - margin - topo.wall_length).max(x_lo);
        let y_lo = ex[1] + sc.standoff + margin;
        let y_hi = (ex[3] - sc.standoff - margin).max(y_lo);
        let mut origin = Vector::new(0.5 * (x_lo + x_hi), 0.5 * (y_lo + y_hi));
        for _ in 0..64 {
            let o = Vector::new(uniform(rng, x_lo, x_hi), uniform(rng, y_lo, y_hi));
            let ok = topo.offset.iter().all(|&off| {
                let b = o + Vector::new(off, 0.0);
                grid.is_free(b + Vector::new(0.0, -sc.standoff)) && grid.is_free(b + Vector::new(0.0, sc.standoff))
            });
            if ok {
                origin = o;
                break;
            }
        }
        self.wall_origin = origin;
        self.tasks.clear();
        let sv = &sc.service;
        for spec in &topo.tasks {
            let brick = origin + Vector::new(topo.offset[spec.brick], 0.0);
            let (legs, service_s, n_legs) = match spec.kind {
                TaskKind::Deliver => {
                    let pick = free_point_in(rng, scenario.site.material_area, grid, margin);
                    ([pick, brick + Vector::new(0.0, sc.standoff)], [sv.pick, sv.drop], 2)
                }
                TaskKind::Lay => ([brick - Vector::new(0.0, sc.standoff), Vector::ZERO], [sv.lay, 0.0], 1),
                TaskKind::Inspect => {
                    let view = free_point_in(rng, scenario.site.monitor_area, grid, margin);
                    ([view, Vector::ZERO], [sv.inspect, 0.0], 1)
                }
            };
            self.tasks.push(Task {
                kind: spec.kind,
                legs,
                service_s,
                n_legs,
                status: TaskStatus::Open,
                holders: 0,
                in_service: false,
            });
        }
        self.remaining = self.tasks.len();
    }

    /// An empty schedule, to be filled by [`Schedule::draw`].
    pub fn empty(topo: &Topology) -> Self {
        Self { tasks: Vec::with_capacity(topo.len()), wall_origin: Vector::ZERO, remaining: 0 }
    }

    /// Whether every predecessor of `task` is done and `task` itself is not.
    pub fn is_ready(&self, topo: &Topology, task: usize) -> bool {
        self.tasks[task].status == TaskStatus::Open
            && topo.tasks[task].preds.iter().all(|&p| self.tasks[p].status == TaskStatus::Done)
    }
}

fn uniform(rng: &mut impl rand::Rng, lo: f32, hi: f32) -> f32 {
    if hi > lo { rng.random_range(lo..hi) } else { lo }
}

/// A point drawn uniformly in `area` (shrunk by `margin`) on a free grid cell; the area's centre
/// if 64 draws find none.
pub fn free_point_in(rng: &mut impl rand::Rng, area: Rect, grid: &OccupancyGrid, margin: f32) -> Vector {
    let (x0, y0) = (area[0] + margin, area[1] + margin);
    let (x1, y1) = ((area[2] - margin).max(x0), (area[3] - margin).max(y0));
    for _ in 0..64 {
        let p = Vector::new(uniform(rng, x0, x1), uniform(rng, y0, y1));
        if grid.is_free(p) {
            return p;
        }
    }
    Vector::new(0.5 * (x0 + x1), 0.5 * (y0 + y1))
}
