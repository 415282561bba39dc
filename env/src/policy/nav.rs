//! Path following for the baselines: A* paths on the occupancy grid, followed with a
//! pure-pursuit-style controller that turns `(v, ω)` into the env's normalized drive command.
//! Where moving obstacles are, a path is timed against their loops; where none gets through
//! setting off now, the robot waits where it stands (if it stands clear meanwhile) for the
//! earliest start, in half seconds, from which one does: a forklift that sweeps a corridor wall
//! to wall leaves a gap behind it only for a few seconds.

use crate::Vector;
use crate::config::ActionMode;
use crate::grid::Cell;
use crate::vec_env::{Phase, VecEnv};

/// Clearance kept from other robots when planning around them, beyond two radii, metres.
const ROBOT_MARGIN: f32 = 0.12;
/// Replan a path that avoids other robots this often, steps.
const REPLAN_EVERY: u32 = 5;
/// Moving obstacles are avoided where they are and at this many points 0.5 m apart ahead.
const MOVER_LOOKAHEAD_STEPS: usize = 3;
/// Clearance a planned path keeps from a moving obstacle's outline, beyond the robot radius,
/// metres.
const MOVER_PLAN_MARGIN: f32 = 0.06;
/// A path timed against moving obstacles also holds when the robot gets to each point this much
/// later than at full speed, seconds.
const MOVER_LATE_S: f32 = 0.75;
/// Spacing along a timed path at which the movers' poses are predicted, metres.
const TIMED_BIN_M: f32 = 0.05;
/// Where no timed path gets through when the robot sets off now, it tries setting off this much
/// later, then twice as late, and so on up to [`TIMED_MAX_DELAY_S`], seconds.
const TIMED_DELAY_STEP_S: f32 = 0.5;
/// See [`TIMED_DELAY_STEP_S`], seconds.
const TIMED_MAX_DELAY_S: f32 = 10.0;

/// Distance from `p` to the outline of moving obstacle `mo` at centre `c` and heading `h` (0
/// inside it): a box's long side lies along its heading.
pub fn mover_gap(mo: &crate::config::MovingObstacleConfig, c: Vector, h: f32, p: Vector) -> f32 {
    let d = p - c;
    match (mo.size, mo.radius) {
        (Some([l, w]), _) => {
            let (s, co) = h.sin_cos();
            let x = co * d.x + s * d.y;
            let y = co * d.y - s * d.x;
            Vector::new((x.abs() - 0.5 * l).max(0.0), (y.abs() - 0.5 * w).max(0.0)).length()
        }
        (_, r) => (d.length() - r.unwrap_or(0.0)).max(0.0),
    }
}

/// Per-robot paths of one environment.
#[derive(Debug, Default, Clone)]
pub struct Navigator {
    paths: Vec<Vec<Vector>>,
    targets: Vec<Option<Vector>>,
    age: Vec<u32>,
    /// Steps since its last plan that each robot stands still before it sets off.
    hold: Vec<u32>,
    /// Scratch of a timed plan: each mover's predicted poses.
    mover_poses: Vec<(Vector, f32)>,
}

impl Navigator {
    /// Forgets every plan (call at reset).
    pub fn clear(&mut self, n_robots: usize) {
        self.paths.resize_with(n_robots, Vec::new);
        self.paths.iter_mut().for_each(Vec::clear);
        self.targets.clear();
        self.targets.resize(n_robots, None);
        self.age.clear();
        self.age.resize(n_robots, 0);
        self.hold.clear();
        self.hold.resize(n_robots, 0);
    }

    /// Robot `i`'s current path: the waypoints still ahead of it (empty without a plan).
    pub fn path(&self, i: usize) -> &[Vector] {
        self.paths.get(i).map_or(&[], Vec::as_slice)
    }

    /// Drive command `[v, ω]` in [-1, 1] that takes robot `i` of env `e` toward `target`.
    /// With `avoid_robots`, paths go around the other robots and are replanned often.
    pub fn command(
        &mut self,
        env: &VecEnv,
        e: usize,
        i: usize,
        target: Option<Vector>,
        avoid_robots: bool,
    ) -> [f32; 2] {
        let site = env.site();
        let sc = &site.scenario;
        let n = sc.robots.len();
        if self.paths.len() != n {
            self.clear(n);
        }
        let r = env.robot(e, i);
        let Some(target) = target else {
            self.targets[i] = None;
            return [0.0, 0.0];
        };
        if matches!(r.phase, Phase::Serving(_)) {
            return [0.0, 0.0];
        }
        if sc.action.mode == ActionMode::Paper {
            // The heading is set automatically; only the speed is ours.
            return [1.0, 0.0];
        }
        let tol = 0.6 * sc.schedule.goal_tolerance;
        if (target - r.pos).length() <= tol {
            return [0.0, 0.0];
        }
        self.age[i] += 1;
        let stale = self.targets[i].is_none_or(|t| (t - target).length() > 1e-4)
            || self.paths[i].is_empty()
            || (avoid_robots && self.age[i] >= REPLAN_EVERY);
        if stale {
            self.age[i] = 0;
            self.hold[i] = 0;
            self.targets[i] = Some(target);
            let keep = 2.0 * sc.robot.radius + ROBOT_MARGIN;
            let grid = &site.grid;
            // Discs to keep out of: other robots, and moving obstacles where they are now and
            // along the next metres of their loop.
            let robots: Vec<(Vector, f32)> = (0..n)
                .filter(|&j| j != i && avoid_robots)
                .map(|j| (env.robot(e, j).pos, keep))
                // A robot at the target is waited for, not planned around.
                .filter(|(p, _)| (*p - target).length() > keep)
                .collect();
            let robots_at = |p: Vector| robots.iter().any(|(o, keep)| (*o - p).length() < *keep);
            // First a path on which every moving obstacle is out of the way when the robot gets
            // there at full speed (or a little later), setting off now or after a wait; then one
            // around where they are now and over the next metres of their loops; then one around
            // the other robots only.
            let mover_keep = sc.robot.radius + MOVER_PLAN_MARGIN;
            // The movers' poses every TIMED_BIN_M metres of the robot's path, up to as far as
            // twice around the site (no further prediction is worth its cost).
            let bins = ((2.0 * (sc.site.width + sc.site.height) / TIMED_BIN_M) as usize).max(1);
            let late = (MOVER_LATE_S * sc.robot.max_speed / TIMED_BIN_M).round() as usize;
            let delay_bin = (TIMED_DELAY_STEP_S * sc.robot.max_speed / TIMED_BIN_M).round().max(1.0) as usize;
            let delays = (TIMED_MAX_DELAY_S / TIMED_DELAY_STEP_S) as usize;
            let bins = bins + delays * delay_bin;
            let timed = avoid_robots && !sc.site.moving_obstacles.is_empty();
            let poses = &mut self.mover_poses;
            poses.clear();
            for (m, mo) in sc.site.moving_obstacles.iter().enumerate().filter(|_| timed) {
                poses.extend(
                    (0..bins + late)
                        .map(|k| env.mover_ahead(e, m, mo.speed * (k as f32 * TIMED_BIN_M / sc.robot.max_speed))),
                );
            }
            let poses = &self.mover_poses;
            let mover_at = |p: Vector, k: usize| {
                k < bins
                    && sc.site.moving_obstacles.iter().enumerate().any(|(m, mo)| {
                        [k, k + late].into_iter().any(|k| {
                            let (q, h) = poses[m * (bins + late) + k];
                            mover_gap(mo, q, h, p) < mover_keep
                        })
                    })
            };
            let in_time = |c: Cell, s: f32, wait: usize| {
                let p = grid.center(c);
                robots_at(p) || mover_at(p, (s / TIMED_BIN_M).round() as usize + wait * delay_bin)
            };
            let mut others = robots.clone();
            if avoid_robots {
                for (m, mo) in sc.site.moving_obstacles.iter().enumerate() {
                    let bound = mo.bounding_radius() + sc.robot.radius + ROBOT_MARGIN;
                    for k in 0..=MOVER_LOOKAHEAD_STEPS {
                        others.push((env.mover_ahead(e, m, 0.5 * k as f32).0, bound));
                    }
                }
            }
            let blocked = |c: Cell| {
                let p = grid.center(c);
                others.iter().any(|(o, keep)| (*o - p).length() < *keep)
            };
            let path = &mut self.paths[i];
            // Waiting is only planned where the robot stands clear of every mover while it waits.
            let mut stands_clear = true;
            let timed = timed
                && (0..=delays).any(|wait| {
                    stands_clear &= wait == 0 || !mover_at(r.pos, wait * delay_bin);
                    if !stands_clear {
                        return false;
                    }
                    let found = grid.shortest_path_timed(r.pos, target, &|c, s| in_time(c, s, wait), path).is_some();
                    if found {
                        self.hold[i] = (wait as f32 * TIMED_DELAY_STEP_S / sc.dt).round() as u32;
                    }
                    found
                });
            // Where the movers' discs close every way for now (a forklift across a corridor),
            // the way around the robots alone: the robot drives up to the lane and waits there
            // (the oracle's crossing rule) instead of heading straight for its target, through
            // whoever stands between.
            if !timed
                && grid.shortest_path_avoiding(r.pos, target, &blocked, path).is_none()
                && grid.shortest_path_avoiding(r.pos, target, &|c| robots_at(grid.center(c)), path).is_none()
            {
                path.clear();
                path.push(target);
            }
        }
        let path = &mut self.paths[i];
        // Drop waypoints already reached (never the last one).
        while path.len() > 1 && (path[0] - r.pos).length() < 0.15 {
            path.remove(0);
        }
        let aim = path.first().copied().unwrap_or(target);
        let to = aim - r.pos;
        let err = wrap(to.y.atan2(to.x) - r.heading);
        let w = (3.0 * err / sc.robot.max_turn_rate).clamp(-1.0, 1.0);
        let remaining = (target - r.pos).length();
        let v = if err.abs() > 0.5 || self.age[i] < self.hold[i] {
            0.0
        } else {
            let slow = (remaining / 0.25).clamp(0.35, 1.0);
            (err.cos() * slow).clamp(0.0, 1.0)
        };
        [v, w]
    }
}

/// An angle wrapped to (−π, π].
pub fn wrap(a: f32) -> f32 {
    let mut a = a % std::f32::consts::TAU;
    if a > std::f32::consts::PI {
        a -= std::f32::consts::TAU;
    } else if a <= -std::f32::consts::PI {
        a += std::f32::consts::TAU;
    }
    a
}
