//! Occupancy grid of the static site and shortest paths on it (A* from the `pathfinding` crate).
//!
//! A cell is blocked when its centre is closer than the robot radius plus a small margin to a
//! wall or a static obstacle (distances from parry's point queries), so a path through free cells is
//! one the robot's disc can drive. Paths are smoothed by line of sight, which brings the 8-connected
//! grid path close to the true any-angle shortest path; its length is the paper's dis_shortest.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use parry2d::query::PointQuery;
use parry2d::shape::{Ball, Cuboid};
use pathfinding::prelude::astar;
use rapier2d::math::{Pose, Vector};

use crate::config::Scenario;

/// Extra clearance beyond the robot radius kept by planned paths, metres.
pub const PLAN_MARGIN: f32 = 0.08;

/// A grid cell `(ix, iy)`.
pub type Cell = (i32, i32);

/// Path distances from every free cell to one goal, for the potential of r^h: filled by
/// [`OccupancyGrid::fill_field`], read by [`OccupancyGrid::field_distance`].
#[derive(Debug, Clone, Default)]
pub struct DistanceField {
    goal: Vector,
    /// Metres from each cell's centre to the goal along free cells, each metre counted at its
    /// cells' weight; `f32::INFINITY` where blocked or cut off.
    dist: Vec<f32>,
}

/// Scratch of [`OccupancyGrid::fill_field`]: a priority queue reserved for the worst case, so
/// filling a field allocates nothing.
#[derive(Debug, Clone, Default)]
pub struct FieldScratch {
    heap: BinaryHeap<Reverse<(u32, u32)>>,
    cost: Vec<u32>,
}

/// The static occupancy grid of a scenario.
#[derive(Debug, Clone)]
pub struct OccupancyGrid {
    /// Cells along x.
    pub nx: i32,
    /// Cells along y.
    pub ny: i32,
    /// Cell size, metres.
    pub res: f32,
    blocked: Vec<bool>,
    /// Whether the scenario has static obstacles.
    obstacles: bool,
    /// What a metre through each cell counts in a [`DistanceField`]: 1 everywhere unless
    /// [`OccupancyGrid::weigh_cells`] made some cells dearer.
    weight: Vec<f32>,
    /// Whether some cell weighs more than 1.
    weighted: bool,
}

impl OccupancyGrid {
    /// Rasterizes the walls and static obstacles of `scenario`, inflated by the robot radius.
    pub fn new(scenario: &Scenario) -> Self {
        let s = &scenario.site;
        let res = s.grid_resolution;
        let nx = (s.width / res).ceil() as i32;
        let ny = (s.height / res).ceil() as i32;
        let inflate = scenario.robot.radius + PLAN_MARGIN;
        let shapes: Vec<(Pose, Box<dyn PointQuery>)> = s
            .obstacles
            .iter()
            .map(|o| {
                let pose = Pose::translation(o.center[0], o.center[1]);
                let shape: Box<dyn PointQuery> = match (o.size, o.radius) {
                    (Some(sz), _) => Box::new(Cuboid::new(Vector::new(0.5 * sz[0], 0.5 * sz[1]))),
                    (None, Some(r)) => Box::new(Ball::new(r)),
                    (None, None) => unreachable!("validated: every obstacle has a shape"),
                };
                (pose, shape)
            })
            .collect();
        let mut blocked = vec![false; (nx * ny) as usize];
        for iy in 0..ny {
            for ix in 0..nx {
                let p = Vector::new((ix as f32 + 0.5) * res, (iy as f32 + 0.5) * res);
                let wall = p.x.min(p.y).min(s.width - p.x).min(s.height - p.y);
                let near =
                    wall < inflate || shapes.iter().any(|(pose, sh)| sh.distance_to_point(pose, p, true) < inflate);
                blocked[(iy * nx + ix) as usize] = near;
            }
        }
        let weight = vec![1.0; blocked.len()];
        Self { nx, ny, res, blocked, obstacles: !s.obstacles.is_empty(), weight, weighted: false }
    }

    /// Makes a metre through every cell whose centre satisfies `dear` count `1 + extra` metres
    /// in the distance fields ([`OccupancyGrid::fill_field`]), so that their paths go around
    /// those cells where the way around is shorter than the extra, and across them by the
    /// shortest way where it is not. Shortest paths ([`OccupancyGrid::shortest_path`]) are
    /// unchanged. `extra` ≤ 0 leaves every cell at 1.
    pub fn weigh_cells(&mut self, dear: impl Fn(Vector) -> bool, extra: f32) {
        if extra <= 0.0 {
            return;
        }
        for iy in 0..self.ny {
            for ix in 0..self.nx {
                if dear(self.center((ix, iy))) {
                    self.weight[(iy * self.nx + ix) as usize] = 1.0 + extra;
                    self.weighted = true;
                }
            }
        }
    }

    /// The cell holding `p`, if inside the grid.
    pub fn cell(&self, p: Vector) -> Option<Cell> {
        let ix = (p.x / self.res).floor() as i32;
        let iy = (p.y / self.res).floor() as i32;
        (ix >= 0 && iy >= 0 && ix < self.nx && iy < self.ny).then_some((ix, iy))
    }

    /// Centre of a cell.
    pub fn center(&self, c: Cell) -> Vector {
        Vector::new((c.0 as f32 + 0.5) * self.res, (c.1 as f32 + 0.5) * self.res)
    }

    /// Whether a cell is inside and free.
    pub fn cell_free(&self, c: Cell) -> bool {
        c.0 >= 0 && c.1 >= 0 && c.0 < self.nx && c.1 < self.ny && !self.blocked[(c.1 * self.nx + c.0) as usize]
    }

    /// Whether the point's cell is free.
    pub fn is_free(&self, p: Vector) -> bool {
        self.cell(p).is_some_and(|c| self.cell_free(c))
    }

    /// Whether the straight segment a→b crosses only free cells (sampled at a third of a cell).
    pub fn line_of_sight(&self, a: Vector, b: Vector, blocked_extra: &dyn Fn(Cell) -> bool) -> bool {
        let d = b - a;
        let n = ((d.length() / (self.res / 3.0)).ceil() as usize).max(1);
        (0..=n).all(|k| {
            let p = a + d * (k as f32 / n as f32);
            self.cell(p).is_some_and(|c| self.cell_free(c) && !blocked_extra(c))
        })
    }

    /// The nearest free cell to `p` (itself if free), searching rings up to 1 m out.
    pub fn nearest_free(&self, p: Vector, blocked_extra: &dyn Fn(Cell) -> bool) -> Option<Cell> {
        let ix = (p.x / self.res).floor() as i32;
        let iy = (p.y / self.res).floor() as i32;
        let max_ring = (1.0 / self.res).ceil() as i32;
        for ring in 0..=max_ring {
            let mut best: Option<(f32, Cell)> = None;
            for dy in -ring..=ring {
                for dx in -ring..=ring {
                    if dx.abs().max(dy.abs()) != ring {
                        continue;
                    }
                    let c = (ix + dx, iy + dy);
                    if self.cell_free(c) && !blocked_extra(c) {
                        let dist = (self.center(c) - p).length_squared();
                        if best.is_none_or(|(bd, _)| dist < bd) {
                            best = Some((dist, c));
                        }
                    }
                }
            }
            if let Some((_, c)) = best {
                return Some(c);
            }
        }
        None
    }

    /// Shortest path from `from` to `to` around static obstacles: A* on 8-connected cells, then
    /// smoothed by line of sight. Writes the waypoints (ending at `to`) into `path` and returns the
    /// length in metres; `None` when no path exists.
    pub fn shortest_path(&self, from: Vector, to: Vector, path: &mut Vec<Vector>) -> Option<f32> {
        self.shortest_path_avoiding(from, to, &|_| false, path)
    }

    /// Like [`OccupancyGrid::shortest_path`], also avoiding the cells where `blocked_extra` is true
    /// (for example cells near other robots).
    pub fn shortest_path_avoiding(
        &self,
        from: Vector,
        to: Vector,
        blocked_extra: &dyn Fn(Cell) -> bool,
        path: &mut Vec<Vector>,
    ) -> Option<f32> {
        path.clear();
        let start = self.nearest_free(from, blocked_extra)?;
        let goal = self.nearest_free(to, blocked_extra)?;
        let (cells, _) = astar(
            &start,
            |&c| self.steps(c).filter(|&(c, _)| !blocked_extra(c)),
            |&c| self.octile(c, goal),
            |c| *c == goal,
        )?;
        Some(self.pull_string(from, to, &cells, &|c, _| blocked_extra(c), path))
    }

    /// The 8-connected steps out of `c` into free cells with their costs in millimetres; a
    /// diagonal step needs both side cells free (no corner cutting).
    fn steps(&self, (x, y): Cell) -> impl Iterator<Item = (Cell, u32)> + '_ {
        let straight = (self.res * 1000.0).round() as u32;
        let diagonal = (self.res * 1000.0 * std::f32::consts::SQRT_2).round() as u32;
        [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)].into_iter().filter_map(
            move |(dx, dy)| {
                let c = (x + dx, y + dy);
                let diag = dx != 0 && dy != 0;
                let free = self.cell_free(c) && (!diag || (self.cell_free((x + dx, y)) && self.cell_free((x, y + dy))));
                free.then_some((c, if diag { diagonal } else { straight }))
            },
        )
    }

    /// The octile distance from `c` to `goal` in millimetres: A*'s heuristic on this grid.
    fn octile(&self, c: Cell, goal: Cell) -> u32 {
        let straight = (self.res * 1000.0).round() as u32;
        let diagonal = (self.res * 1000.0 * std::f32::consts::SQRT_2).round() as u32;
        let dx = (c.0 - goal.0).unsigned_abs();
        let dy = (c.1 - goal.1).unsigned_abs();
        let (lo, hi) = (dx.min(dy), dx.max(dy));
        lo * diagonal + (hi - lo) * straight
    }

    /// String pulling of an A* cell chain from `from` to `to`: from each kept point, jump to the
    /// farthest point still in sight, a cell of each shortcut checked with `blocked(cell, s)` at
    /// the distance `s` along the path the shortcut reaches it. Writes the waypoints into `path`
    /// and returns the length.
    fn pull_string(
        &self,
        from: Vector,
        to: Vector,
        cells: &[Cell],
        blocked: &dyn Fn(Cell, f32) -> bool,
        path: &mut Vec<Vector>,
    ) -> f32 {
        let mut pts: Vec<Vector> = Vec::with_capacity(cells.len() + 2);
        pts.push(from);
        pts.extend(cells.iter().skip(1).take(cells.len().saturating_sub(2)).map(|&c| self.center(c)));
        pts.push(to);
        let mut i = 0;
        let mut length = 0.0;
        while i + 1 < pts.len() {
            let mut j = pts.len() - 1;
            let (a, so_far) = (pts[i], length);
            let on_time = |c: Cell| blocked(c, so_far + (self.center(c) - a).length());
            while j > i + 1 && !self.line_of_sight(a, pts[j], &on_time) {
                j -= 1;
            }
            length += (pts[j] - pts[i]).length();
            path.push(pts[j]);
            i = j;
        }
        length
    }

    /// Like [`OccupancyGrid::shortest_path_avoiding`] for obstacles that move: `blocked(cell, s)`
    /// says whether `cell` is in the way when the path reaches it after `s` metres (a robot
    /// driving it at a known speed is there at a known time). The search does not wait, so it
    /// finds a path only where driving straight on gets through.
    pub fn shortest_path_timed(
        &self,
        from: Vector,
        to: Vector,
        blocked: &dyn Fn(Cell, f32) -> bool,
        path: &mut Vec<Vector>,
    ) -> Option<f32> {
        path.clear();
        let start = self.nearest_free(from, &|c| blocked(c, 0.0))?;
        let goal = self.nearest_free(to, &|_| false)?;
        let index = |c: Cell| (c.1 * self.nx + c.0) as usize;
        let octile = |c: Cell| self.octile(c, goal);
        let cells = (self.nx * self.ny) as usize;
        let mut cost = vec![u32::MAX; cells];
        let mut parent = vec![u32::MAX; cells];
        let mut heap = BinaryHeap::new();
        cost[index(start)] = 0;
        heap.push(Reverse((octile(start), 0u32, index(start) as u32)));
        let mut reached = false;
        while let Some(Reverse((_, g, k))) = heap.pop() {
            if g > cost[k as usize] {
                continue;
            }
            let here = ((k as i32) % self.nx, (k as i32) / self.nx);
            if here == goal {
                reached = true;
                break;
            }
            for (c, step) in self.steps(here) {
                let next = g + step;
                if next >= cost[index(c)] || blocked(c, next as f32 / 1000.0) {
                    continue;
                }
                cost[index(c)] = next;
                parent[index(c)] = k;
                heap.push(Reverse((next + octile(c), next, index(c) as u32)));
            }
        }
        if !reached {
            return None;
        }
        let mut chain = vec![goal];
        let mut k = index(goal);
        while parent[k] != u32::MAX {
            k = parent[k] as usize;
            chain.push(((k as i32) % self.nx, (k as i32) / self.nx));
        }
        chain.reverse();
        Some(self.pull_string(from, to, &chain, blocked, path))
    }

    /// A distance field sized for this grid.
    pub fn new_field(&self) -> DistanceField {
        DistanceField { goal: Vector::ZERO, dist: vec![f32::INFINITY; (self.nx * self.ny) as usize] }
    }

    /// Scratch for [`OccupancyGrid::fill_field`] on this grid.
    pub fn new_field_scratch(&self) -> FieldScratch {
        let cells = (self.nx * self.ny) as usize;
        // Every cell is settled once and relaxes at most 8 neighbours: pushes ≤ 8·cells + 1.
        FieldScratch { heap: BinaryHeap::with_capacity(8 * cells + 1), cost: vec![u32::MAX; cells] }
    }

    /// Whether distance fields differ from straight lines: there are static obstacles or
    /// weighted cells.
    fn fields_bend(&self) -> bool {
        self.obstacles || self.weighted
    }

    /// Fills `field` with path distances to `goal`: Dijkstra over 8-connected free cells (no
    /// corner cutting, as [`OccupancyGrid::shortest_path`]) from the free cell nearest the goal,
    /// a step between two cells counting its length times the mean of their weights
    /// ([`OccupancyGrid::weigh_cells`]). Allocates nothing with a field and scratch from
    /// [`OccupancyGrid::new_field`] and [`OccupancyGrid::new_field_scratch`].
    pub fn fill_field(&self, goal: Vector, field: &mut DistanceField, scratch: &mut FieldScratch) {
        field.goal = goal;
        if !self.fields_bend() {
            return;
        }
        let nx = self.nx;
        let FieldScratch { heap, cost } = scratch;
        cost.fill(u32::MAX);
        heap.clear();
        let straight = (self.res * 1000.0).round() as u32;
        let diagonal = (self.res * 1000.0 * std::f32::consts::SQRT_2).round() as u32;
        if let Some(g) = self.nearest_free(goal, &|_| false) {
            let i = (g.1 * nx + g.0) as usize;
            cost[i] = ((self.center(g) - goal).length() * 1000.0).round() as u32;
            heap.push(Reverse((cost[i], i as u32)));
        }
        while let Some(Reverse((c, i))) = heap.pop() {
            if c > cost[i as usize] {
                continue;
            }
            let (x, y) = (i as i32 % nx, i as i32 / nx);
            for (dx, dy) in [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)] {
                let n = (x + dx, y + dy);
                if !self.cell_free(n) {
                    continue;
                }
                let diag = dx != 0 && dy != 0;
                if diag && !(self.cell_free((x + dx, y)) && self.cell_free((x, y + dy))) {
                    continue;
                }
                let j = (n.1 * nx + n.0) as usize;
                let step = if diag { diagonal } else { straight };
                let step = if self.weighted {
                    (step as f32 * 0.5 * (self.weight[i as usize] + self.weight[j])).round() as u32
                } else {
                    step
                };
                let nc = c + step;
                if nc < cost[j] {
                    cost[j] = nc;
                    heap.push(Reverse((nc, j as u32)));
                }
            }
        }
        for (d, &c) in field.dist.iter_mut().zip(cost.iter()) {
            *d = if c == u32::MAX { f32::INFINITY } else { c as f32 / 1000.0 };
        }
    }

    /// Path distance from `p` to the goal of `field`: straight-line on a site without obstacles
    /// or weighted cells, and within two cells of the goal; elsewhere the field interpolated
    /// bilinearly between the four cell centres around `p`, or, beside blocked cells, the best
    /// free neighbour's distance plus the straight way to its centre.
    pub fn field_distance(&self, field: &DistanceField, p: Vector) -> f32 {
        let straight = (field.goal - p).length();
        if !self.fields_bend() || straight <= 2.0 * self.res {
            return straight;
        }
        let fx = p.x / self.res - 0.5;
        let fy = p.y / self.res - 0.5;
        let (x0, y0) = (fx.floor() as i32, fy.floor() as i32);
        let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
        let at = |c: Cell| {
            if self.cell_free(c) { field.dist[(c.1 * self.nx + c.0) as usize] } else { f32::INFINITY }
        };
        let corners = [(x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)];
        let d = corners.map(at);
        if d.iter().all(|v| v.is_finite()) {
            let lo = d[0] + (d[1] - d[0]) * tx;
            let hi = d[2] + (d[3] - d[2]) * tx;
            return lo + (hi - lo) * ty;
        }
        let best = corners
            .iter()
            .zip(d)
            .filter(|(_, v)| v.is_finite())
            .map(|(&c, v)| v + (self.center(c) - p).length())
            .fold(f32::INFINITY, f32::min);
        if best.is_finite() {
            return best;
        }
        match self.nearest_free(p, &|_| false).map(|c| (c, at(c))) {
            Some((c, v)) if v.is_finite() => v + (self.center(c) - p).length(),
            _ => straight,
        }
    }
}
