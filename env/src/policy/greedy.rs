//! The greedy baseline: every idle robot takes the nearest ready task of its role that no one
//! holds and follows the A* path to it, without coordinating with the others.

use super::Policy;
use super::nav::Navigator;
use crate::vec_env::{Buffers, NO_TASK, VecEnv};

/// Nearest ready task of its role, A* path, no coordination.
#[derive(Default)]
pub struct GreedyPolicy {
    nav: Vec<Navigator>,
}

impl Policy for GreedyPolicy {
    fn name(&self) -> &'static str {
        "greedy"
    }

    fn reset(&mut self, env: &VecEnv, e: usize) {
        self.nav.resize_with(env.dims().num_envs, Navigator::default);
        self.nav[e].clear(env.dims().n_robots);
    }

    fn act(&mut self, env: &VecEnv, out: &Buffers, choice: &mut [u32], drive: &mut [f32]) {
        let d = env.dims();
        self.nav.resize_with(d.num_envs, Navigator::default);
        for e in 0..d.num_envs {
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
                let cmd = self.nav[e].command(env, e, i, target, false);
                for (dst, c) in drive[a * d.drive..(a + 1) * d.drive].iter_mut().zip(cmd) {
                    *dst = c;
                }
            }
        }
    }
}
