//! The oracle baseline: a planner with the whole site in view.
//!
//! - **Assignment**: every step, for each role, the idle robots and the ready tasks nobody holds
//!   (the current wave of the precedence DAG) are matched by the Hungarian algorithm
//!   (`pathfinding::kuhn_munkres_min`) on A* path lengths.
//! - **Look-ahead**: an idle robot left without a ready task drives to the first goal of the next
//!   blocked task of its role and waits there, so it starts the moment the task becomes ready.
//! - **Paths**: A* on the occupancy grid, planned around the other robots and replanned often;
//!   where moving obstacles are, timed against them, setting off now or after a wait
//!   ([`super::nav`]).
//! - **Yield**: a robot stops when another robot with priority (serving, or a lower index while
//!   both move) is close ahead, or when driving on would bring it nearly into contact with
//!   anyone else, and waits for a robot serving at its own goal. Of two robots stopped face to
//!   face, the one of higher index backs off, if nothing is behind it. It crosses a moving
//!   obstacle's lane only when its path gets it across before the obstacle comes by, and
//!   otherwise waits at the lane's edge; it backs off when the obstacle comes toward it, never
//!   against a wall.

use pathfinding::kuhn_munkres::kuhn_munkres_min;
use pathfinding::matrix::Matrix;

use super::Policy;
use super::nav::{Navigator, mover_gap};
use crate::Vector;
use crate::config::Role;
use crate::schedule::TaskStatus;
use crate::vec_env::{Buffers, NO_TASK, Phase, Robot, Site, VecEnv};

/// Cost of a pair that cannot be matched (the task is not in the robot's candidate slots).
const UNREACHABLE: i64 = 1 << 40;
/// Work spots closer than two radii plus this are taken as one, metres.
const SPOT_MARGIN: f32 = 0.08;
/// How far ahead a robot checks whether driving on meets a moving obstacle: this many half
/// seconds.
const MOVER_HORIZON_STEPS: usize = 6;
/// How far ahead a robot about to cross a moving obstacle's lane checks that it gets across:
/// this many half seconds.
const CROSSING_HORIZON_STEPS: usize = 24;
/// Clearance a robot keeps from a moving obstacle's outline, beyond its radius, metres.
const MOVER_MARGIN: f32 = 0.03;
/// A robot that backs off (or drives on) out of a moving obstacle's way keeps [`MOVER_MARGIN`]
/// from the walls and static obstacles where it is this much later, seconds.
const BACK_OFF_CHECK_S: f32 = 0.5;
/// A robot without priority is stopped for when driving on at full speed for this long would
/// bring the two within [`YIELD_MARGIN`] of contact, seconds.
const YIELD_LOOKAHEAD_S: f32 = 0.5;
/// See [`YIELD_LOOKAHEAD_S`], metres.
const YIELD_MARGIN: f32 = 0.06;
/// A point is in front of a robot when the cosine of its bearing from the heading exceeds this
/// (about ±66°).
const FRONT_COS: f32 = 0.4;

/// Hungarian assignment over task waves, look-ahead positioning, A* paths and yielding.
#[derive(Default)]
pub struct OraclePolicy {
    nav: Vec<Navigator>,
    path: Vec<Vector>,
}

impl Policy for OraclePolicy {
    fn name(&self) -> &'static str {
        "oracle"
    }

    fn reset(&mut self, env: &VecEnv, e: usize) {
        self.nav.resize_with(env.dims().num_envs, Navigator::default);
        self.nav[e].clear(env.dims().n_robots);
    }

    fn act(&mut self, env: &VecEnv, _out: &Buffers, choice: &mut [u32], drive: &mut [f32]) {
        let d = env.dims();
        self.nav.resize_with(d.num_envs, Navigator::default);
        let n = d.n_robots;
        let mut targets: Vec<Option<Vector>> = vec![None; n];
        for e in 0..d.num_envs {
            let site = env.site();
            let sched = env.schedule(e);
            let wait = (d.choices - 1) as u32;
            for i in 0..n {
                choice[e * n + i] = wait;
                targets[i] = env.goal(e, i);
            }
            let mut claimed: Vec<usize> = (0..n).filter_map(|i| env.robot(e, i).task).collect();
            // Two robots cannot work at points closer than a robot's diameter (lay points of
            // neighbouring courses are half a brick apart): busy robots keep the spots where
            // they are and where they are going.
            let keep = 2.0 * site.scenario.robot.radius + SPOT_MARGIN;
            let busy: Vec<(usize, Vector)> = (0..n)
                .filter(|&j| env.robot(e, j).phase != Phase::Idle)
                .flat_map(|j| [Some(env.robot(e, j).pos), env.goal(e, j)].into_iter().flatten().map(move |p| (j, p)))
                .collect();
            let held_by_other = |i: usize, p: Vector| busy.iter().any(|&(j, q)| j != i && (q - p).length() < keep);
            let ready_spots: Vec<Vector> = (0..sched.tasks.len())
                .filter(|&t| sched.tasks[t].holders == 0 && sched.is_ready(&site.topology, t))
                .map(|t| sched.tasks[t].legs[0])
                .collect();
            for role in Role::ALL {
                let robots: Vec<usize> =
                    (0..n).filter(|&i| env.robot(e, i).role == role && env.robot(e, i).phase == Phase::Idle).collect();
                if robots.is_empty() {
                    continue;
                }
                let tasks: Vec<usize> = (0..sched.tasks.len())
                    .filter(|&t| {
                        sched.tasks[t].kind.role() == role
                            && sched.tasks[t].holders == 0
                            && sched.is_ready(&site.topology, t)
                    })
                    .collect();
                let mut matched = vec![false; robots.len()];
                if !tasks.is_empty() {
                    let slot_of =
                        |i: usize, t: usize| env.candidates(e, i).iter().position(|&c| c != NO_TASK && c as usize == t);
                    let mut cost = |i: usize, t: usize| -> i64 {
                        let to = sched.tasks[t].legs[0];
                        if slot_of(i, t).is_none() || held_by_other(i, to) {
                            return UNREACHABLE;
                        }
                        let from = env.robot(e, i).pos;
                        let len =
                            site.grid.shortest_path(from, to, &mut self.path).unwrap_or(1e3 * (to - from).length());
                        (len * 1000.0) as i64
                    };
                    let pairs: Vec<(usize, usize)> = if robots.len() <= tasks.len() {
                        let m = Matrix::from_fn(robots.len(), tasks.len(), |(a, b)| cost(robots[a], tasks[b]));
                        let (_, cols) = kuhn_munkres_min(&m);
                        cols.into_iter().enumerate().filter(|&(a, b)| m[(a, b)] < UNREACHABLE).collect()
                    } else {
                        let m = Matrix::from_fn(tasks.len(), robots.len(), |(b, a)| cost(robots[a], tasks[b]));
                        let (_, cols) = kuhn_munkres_min(&m);
                        cols.into_iter()
                            .enumerate()
                            .filter(|&(b, a)| m[(b, a)] < UNREACHABLE)
                            .map(|(b, a)| (a, b))
                            .collect()
                    };
                    for (a, b) in pairs {
                        let (i, t) = (robots[a], tasks[b]);
                        if let Some(slot) = slot_of(i, t) {
                            choice[e * n + i] = slot as u32;
                            targets[i] = Some(sched.tasks[t].legs[0]);
                            claimed.push(t);
                            matched[a] = true;
                        }
                    }
                }
                // Look-ahead: unmatched idle robots wait at the next blocked task of their role,
                // at a spot that is free and in nobody's way; otherwise they go home.
                for (a, &i) in robots.iter().enumerate() {
                    if matched[a] {
                        continue;
                    }
                    let next = (0..sched.tasks.len()).find(|&t| {
                        let task = &sched.tasks[t];
                        let spot = task.legs[0];
                        task.kind.role() == role
                            && task.status == TaskStatus::Open
                            && task.holders == 0
                            && !claimed.contains(&t)
                            && !held_by_other(i, spot)
                            && !ready_spots.iter().any(|&q| (q - spot).length() < keep && (q - spot).length() > 1e-4)
                            && !targets
                                .iter()
                                .enumerate()
                                .any(|(j, q)| j != i && q.is_some_and(|q| (q - spot).length() < keep))
                    });
                    targets[i] = match next {
                        Some(t) => {
                            claimed.push(t);
                            Some(sched.tasks[t].legs[0])
                        }
                        None => {
                            let s = site.scenario.robots[i].start;
                            Some(Vector::new(s[0], s[1]))
                        }
                    };
                }
            }
            for (i, &target) in targets.iter().enumerate() {
                let a = e * n + i;
                let mut cmd = self.nav[e].command(env, e, i, target, true);
                if cmd[0] > 0.0 && must_yield(env, e, i, target) {
                    cmd[0] = if makes_way(env, e, i) { -1.0 } else { 0.0 };
                }
                if let Some(v) = clear_of_movers(env, e, i, cmd[0], self.nav[e].path(i)) {
                    cmd[0] = v;
                }
                for (dst, c) in drive[a * d.drive..(a + 1) * d.drive].iter_mut().zip(cmd) {
                    *dst = c;
                }
            }
        }
    }
}

/// A speed command for robot `i` that keeps it out of every moving obstacle's way, when the
/// commanded `v` (normalized, along its heading) would not: `None` keeps `v`.
///
/// A moving obstacle's *lane* is the band its outline sweeps along its loop. Driving on is safe
/// when, along the robot's path at the commanded speed, it keeps clear of every mover for the
/// next seconds and, where the path enters a lane, until it is out of that lane again: a robot
/// crosses a lane only when it can get across before the mover comes by, and otherwise waits at
/// its edge. When standing still is not safe either (the mover is coming this way), it backs off
/// or drives on, whichever keeps clear.
fn clear_of_movers(env: &VecEnv, e: usize, i: usize, v: f32, path: &[Vector]) -> Option<f32> {
    let site = env.site();
    let sc = &site.scenario;
    if sc.site.moving_obstacles.is_empty() || sc.action.mode != crate::config::ActionMode::Drive {
        return None;
    }
    let me = env.robot(e, i);
    if matches!(me.phase, Phase::Serving(_)) {
        return None;
    }
    let keep = sc.robot.radius + MOVER_MARGIN;
    let clash = |m: usize, t: f32, p: Vector| {
        let (c, h) = env.mover_ahead(e, m, sc.site.moving_obstacles[m].speed * t);
        mover_gap(&sc.site.moving_obstacles[m], c, h, p) < keep
    };
    let in_lane = |m: usize, p: Vector| {
        let band = sc.site.moving_obstacles[m].bounding_radius() + keep;
        site.lane_distance(m, p) < band
    };
    let ahead = me.facing;
    // Straight along the heading for the short horizon (standing still, backing off).
    let meets_straight = |v: f32| {
        (0..sc.site.moving_obstacles.len()).any(|m| {
            (0..=MOVER_HORIZON_STEPS).any(|k| {
                let t = 0.5 * k as f32;
                clash(m, t, me.pos + ahead * (v * sc.robot.max_speed * t))
            })
        })
    };
    // Along the path, through every lane it enters within the short horizon.
    let meets_on_path = |v: f32| {
        let speed = v * sc.robot.max_speed;
        (0..sc.site.moving_obstacles.len()).any(|m| {
            let mut entered = false;
            for k in 0..=CROSSING_HORIZON_STEPS {
                let t = 0.5 * k as f32;
                let p = along(me.pos, path, speed * t);
                let lane = in_lane(m, p);
                if lane {
                    entered = true;
                } else if entered || k > MOVER_HORIZON_STEPS {
                    // Across the lane, or not in it within the short horizon.
                    break;
                }
                if (lane || k <= MOVER_HORIZON_STEPS) && clash(m, t, p) {
                    return true;
                }
            }
            false
        })
    };
    if v > 0.0 {
        if !meets_on_path(v) {
            return None;
        }
    } else if !meets_straight(v) {
        return None;
    }
    // Backing off or driving on must not put the robot against a wall or a static obstacle.
    let into_static = |alt: f32| alt != 0.0 && drives_into_static(site, me, alt);
    [0.0, -1.0, 1.0].into_iter().find(|&alt| alt != v && !meets_straight(alt) && !into_static(alt))
}

/// Whether `to` lies in front of a robot at `from` facing the unit vector `dir` (see
/// [`FRONT_COS`]).
fn in_front(from: Vector, dir: Vector, to: Vector) -> bool {
    let rel = to - from;
    let dist = rel.length();
    dist > 1e-6 && rel.dot(dir) / dist > FRONT_COS
}

/// Whether robot `me`, driving at `v` (a fraction of full speed, negative backwards) for
/// [`BACK_OFF_CHECK_S`], ends within [`MOVER_MARGIN`] of a wall or a static obstacle and closer
/// to it than it stands now.
fn drives_into_static(site: &Site, me: &Robot, v: f32) -> bool {
    let sc = &site.scenario;
    let statics = &site.scanner.statics;
    let clear_at = |p: Vector| crate::safety::clearance(statics, &[], 0, p, sc.robot.radius, 1.0);
    let next = clear_at(me.pos + me.facing * (v * sc.robot.max_speed * BACK_OFF_CHECK_S));
    next < MOVER_MARGIN && next < clear_at(me.pos)
}

/// The point `s` metres along `path` from `from` (the path's last point when it is shorter).
fn along(from: Vector, path: &[Vector], mut s: f32) -> Vector {
    let mut at = from;
    for &p in path {
        let d = (p - at).length();
        if d >= s && d > 0.0 {
            return at + (p - at) * (s / d);
        }
        s -= d;
        at = p;
    }
    at
}

/// Whether robot `i`, stopped face to face with a robot of lower index (a narrow way, where
/// neither path leads past the other), backs off to let it through: when nothing is behind it.
fn makes_way(env: &VecEnv, e: usize, i: usize) -> bool {
    let site = env.site();
    let sc = &site.scenario;
    let radius = sc.robot.radius;
    let me = env.robot(e, i);
    let near = |p: Vector| (p - me.pos).length() < 2.0 * radius + 0.2;
    let blocked_by = (0..i).any(|j| {
        let other = env.robot(e, j);
        !matches!(other.phase, Phase::Serving(_))
            && near(other.pos)
            && in_front(me.pos, me.facing, other.pos)
            && in_front(other.pos, other.facing, me.pos)
    });
    if !blocked_by {
        return false;
    }
    let behind = -me.facing;
    let robot_behind = (0..sc.robots.len())
        .filter(|&k| k != i)
        .any(|k| near(env.robot(e, k).pos) && in_front(me.pos, behind, env.robot(e, k).pos));
    !drives_into_static(site, me, -1.0) && !robot_behind
}

/// Whether robot `i` should hold still this step to let another robot pass or finish.
fn must_yield(env: &VecEnv, e: usize, i: usize, target: Option<Vector>) -> bool {
    let site = env.site();
    let radius = site.scenario.robot.radius;
    let me = env.robot(e, i);
    let ahead = me.facing;
    (0..site.scenario.robots.len()).filter(|&j| j != i).any(|j| {
        let other = env.robot(e, j);
        let dist = (other.pos - me.pos).length();
        let in_front = in_front(me.pos, ahead, other.pos);
        let serving = matches!(other.phase, Phase::Serving(_));
        // Someone serving at (or next to) my goal: wait for them to finish.
        if serving
            && target.is_some_and(|t| (other.pos - t).length() < 2.0 * radius + 0.05)
            && dist < 2.0 * radius + 0.5
        {
            return true;
        }
        let moving = other.v.abs() > 1e-3;
        if serving || (moving && j < i) {
            // It has priority: keep well clear of it.
            return in_front && dist < 2.0 * radius + 0.2;
        }
        // Otherwise stop only where driving on would bring the two nearly into contact. Two
        // robots that each stop for whoever stands in front of them wait for each other forever
        // (one parked beside the other's goal, the other facing it); turned onto a path that
        // leads past, a robot drives on.
        let next = me.pos + ahead * (YIELD_LOOKAHEAD_S * site.scenario.robot.max_speed);
        let other_next = other.pos + other.facing * (other.v * YIELD_LOOKAHEAD_S);
        let gap_next = (other_next - next).length();
        in_front && gap_next < 2.0 * radius + YIELD_MARGIN && gap_next < dist
    })
}
