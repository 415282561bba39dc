//! The greedy baseline: every idle robot takes the nearest ready task of its role that no one
//! holds and follows the A* path to it, without coordinating with the others. Where the
//! protective stop (`[collision] protective_stop`) holds a robot, it has a driver's reflexes
//! and no more: it plans around the other robots and the moving obstacles for a while, and
//! where that does not free it, it backs off for a time of its own (robots that block each
//! other back off for different times) before it tries again.

use super::Policy;
use super::nav::Navigator;
use crate::vec_env::{Buffers, NO_TASK, VecEnv};

/// How long the protective stop holds a robot before it plans a way around, seconds.
const STUCK_S: f32 = 0.6;
/// How long it then plans around the other robots and the moving obstacles, seconds.
const DETOUR_S: f32 = 3.0;
/// Shortest back-off of a robot held again while it plans around, seconds; robot i backs off
/// `i mod 4` half-seconds longer.
const BACK_OFF_S: f32 = 0.6;

/// One robot's reflexes: steps in a row the stop has held it, steps of planning around the
/// others left, steps of backing off left.
#[derive(Debug, Clone, Copy, Default)]
struct Reflex {
    held: u32,
    detour: u32,
    back: u32,
}

/// Nearest ready task of its role, A* path, no coordination.
#[derive(Default)]
pub struct GreedyPolicy {
    nav: Vec<Navigator>,
    reflex: Vec<Vec<Reflex>>,
}

impl Policy for GreedyPolicy {
    fn name(&self) -> &'static str {
        "greedy"
    }

    fn reset(&mut self, env: &VecEnv, e: usize) {
        self.nav.resize_with(env.dims().num_envs, Navigator::default);
        self.nav[e].clear(env.dims().n_robots);
        self.reflex.resize_with(env.dims().num_envs, Vec::new);
        self.reflex[e].clear();
        self.reflex[e].resize(env.dims().n_robots, Reflex::default());
    }

    fn act(&mut self, env: &VecEnv, out: &Buffers, choice: &mut [u32], drive: &mut [f32]) {
        let d = env.dims();
        self.nav.resize_with(d.num_envs, Navigator::default);
        self.reflex.resize_with(d.num_envs, Vec::new);
        let steps = |s: f32| (s / env.site().scenario.dt).round().max(1.0) as u32;
        for e in 0..d.num_envs {
            self.reflex[e].resize(d.n_robots, Reflex::default());
            let sched = env.schedule(e);
            for i in 0..d.n_robots {
                let a = e * d.n_robots + i;
                let r = env.robot(e, i);
                let mask = &out.mask[a * d.choices..(a + 1) * d.choices];
                let wait = (d.choices - 1) as u32;
                choice[a] = wait;
                let mut target = env.goal(e, i);
                if r.task.is_none() {
                    let best = env
                        .candidates(e, i)
                        .iter()
                        .enumerate()
                        .filter(|&(k, &t)| {
                            t != NO_TASK
                                && mask[k] != 0
                                && sched.tasks[t as usize].kind.role() == r.role
                                && sched.tasks[t as usize].holders == 0
                                && sched.is_ready(&env.site().topology, t as usize)
                        })
                        .min_by(|&(_, &a), &(_, &b)| {
                            let da = (sched.tasks[a as usize].legs[0] - r.pos).length();
                            let db = (sched.tasks[b as usize].legs[0] - r.pos).length();
                            da.total_cmp(&db)
                        });
                    if let Some((k, &t)) = best {
                        choice[a] = k as u32;
                        target = Some(sched.tasks[t as usize].legs[0]);
                    }
                }
                let x = &mut self.reflex[e][i];
                x.held = if r.stopped { x.held + 1 } else { 0 };
                if x.held >= steps(STUCK_S) {
                    x.held = 0;
                    if x.detour > 0 {
                        x.back = steps(BACK_OFF_S + 0.5 * (i % 4) as f32);
                    }
                    x.detour = steps(DETOUR_S);
                }
                let cmd = if x.back > 0 {
                    x.back -= 1;
                    [-0.5, 0.0]
                } else {
                    self.nav[e].command(env, e, i, target, x.detour > 0)
                };
                x.detour = x.detour.saturating_sub(1);
                for (dst, c) in drive[a * d.drive..(a + 1) * d.drive].iter_mut().zip(cmd) {
                    *dst = c;
                }
            }
        }
    }
}
