//! Path following for the baselines: A* paths on the occupancy grid, followed with a
//! pure-pursuit-style controller that turns `(v, ω)` into the env's normalized drive command.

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

/// Radius of a moving obstacle's bounding circle.
pub fn mover_bound(m: &crate::config::MovingObstacleConfig) -> f32 {
    match (m.size, m.radius) {
        (Some(sz), _) => 0.5 * sz[0].hypot(sz[1]),
        (_, r) => r.unwrap_or(0.0),
    }
}

/// Per-robot paths of one environment.
#[derive(Debug, Default, Clone)]
pub struct Navigator {
    paths: Vec<Vec<Vector>>,
    targets: Vec<Option<Vector>>,
    age: Vec<u32>,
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
            self.targets[i] = Some(target);
            let keep = 2.0 * sc.robot.radius + ROBOT_MARGIN;
            let grid = &site.grid;
            // Discs to keep out of: other robots, and moving obstacles where they are now and
            // along the next metres of their loop.
            let mut others: Vec<(Vector, f32)> = (0..n)
                .filter(|&j| j != i && avoid_robots)
                .map(|j| (env.robot(e, j).pos, keep))
                // A robot at the target is waited for, not planned around.
                .filter(|(p, _)| (*p - target).length() > keep)
                .collect();
            if avoid_robots {
                for (m, mo) in sc.site.moving_obstacles.iter().enumerate() {
                    let bound = mover_bound(mo) + sc.robot.radius + ROBOT_MARGIN;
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
            if grid.shortest_path_avoiding(r.pos, target, &blocked, path).is_none()
                && grid.shortest_path(r.pos, target, path).is_none()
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
        let v = if err.abs() > 0.5 {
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
