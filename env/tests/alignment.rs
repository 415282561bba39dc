//! The reward is a specification of what the user wants — the schedule with the shortest
//! timespan and the shortest distances navigated — so on every embedded scenario the mean team
//! return over 200 seeds must rank the behaviours the way that goal does: the oracle above the
//! greedy rule above random; the oracle with a detour (a robot driving loops while it waits, or
//! the whole team starting late) below the plain oracle; and doing nothing below every policy
//! that gets the work done. r^h must sum to the same over every episode from the same start that
//! gets the work done (it is potential-based shaping, so it cannot change which schedule is
//! best), and to less over one that fails.

use sitecrew_env::policy::{self, Policy, oracle::OraclePolicy};
use sitecrew_env::vec_env::{Actions, Buffers, VecEnv};
use sitecrew_env::{ActionMode, EpisodeMetrics, OnCollision, Role, Scenario, TERM_NAMES};

const SEEDS: std::ops::Range<u64> = 0..200;

/// Every robot waits and stands still, always.
struct AlwaysWait;

impl Policy for AlwaysWait {
    fn name(&self) -> &'static str {
        "always-wait"
    }

    fn act(&mut self, env: &VecEnv, _out: &Buffers, choice: &mut [u32], drive: &mut [f32]) {
        choice.fill((env.dims().choices - 1) as u32);
        drive.fill(0.0);
    }
}

/// How [`Detour`] spoils the oracle.
#[derive(Clone, Copy)]
enum Spoil {
    /// Every inspector drives tight loops while it has no task, for the first tenth of the
    /// scenario's time limit (12 s on `default`).
    Loops,
    /// Nobody takes a task before a twentieth of the time limit has passed (6 s on `default`):
    /// scaled, so that on a long site the delay is not lost among the contacts that play out
    /// differently once anything changes.
    LateStart,
}

/// The oracle with one inefficiency added.
struct Detour {
    oracle: OraclePolicy,
    spoil: Spoil,
}

impl Policy for Detour {
    fn name(&self) -> &'static str {
        "oracle+detour"
    }

    fn reset(&mut self, env: &VecEnv, e: usize) {
        self.oracle.reset(env, e);
    }

    fn act(&mut self, env: &VecEnv, out: &Buffers, choice: &mut [u32], drive: &mut [f32]) {
        self.oracle.act(env, out, choice, drive);
        let d = env.dims();
        for e in 0..d.num_envs {
            for i in 0..d.n_robots {
                let a = e * d.n_robots + i;
                let r = env.robot(e, i);
                let limit = env.site().scenario.max_duration_s;
                match self.spoil {
                    Spoil::Loops if r.role == Role::Inspector && r.task.is_none() && env.elapsed(e) < 0.1 * limit => {
                        drive[a * d.drive..(a + 1) * d.drive].copy_from_slice(&[0.6, 1.0][..d.drive]);
                    }
                    Spoil::LateStart if r.task.is_none() && env.elapsed(e) < 0.05 * limit => {
                        choice[a] = (d.choices - 1) as u32;
                    }
                    _ => {}
                }
            }
        }
    }
}

struct Outcome {
    name: &'static str,
    /// Σ r^h of each seed's episode.
    shaping: Vec<f32>,
    /// Whether each seed's episode got the work done.
    solved: Vec<bool>,
    /// Each seed's makespan.
    makespans: Vec<f32>,
    mean_return: f64,
    success: f64,
    makespan: f64,
    distance: f64,
    violations: f64,
}

fn evaluate(scenario: &Scenario, name: &'static str, make: &(dyn Fn(u64) -> Box<dyn Policy + Send> + Sync)) -> Outcome {
    let runs: Vec<EpisodeMetrics> = policy::run_episodes(scenario, SEEDS, make).expect("episodes run");
    let n = runs.len() as f64;
    let heading = TERM_NAMES.iter().position(|t| *t == "heading").expect("a heading term");
    Outcome {
        name,
        shaping: runs.iter().map(|m| m.robot_terms.iter().map(|t| t[heading]).sum()).collect(),
        solved: runs.iter().map(|m| m.success()).collect(),
        makespans: runs.iter().map(|m| m.makespan_s).collect(),
        mean_return: runs.iter().map(|m| m.team_return() as f64).sum::<f64>() / n,
        success: runs.iter().filter(|m| m.success()).count() as f64 / n,
        makespan: runs.iter().map(|m| m.makespan_s as f64).sum::<f64>() / n,
        distance: runs.iter().map(|m| m.distance_m as f64).sum::<f64>() / n,
        violations: runs.iter().map(|m| m.logic_violations() as f64).sum::<f64>() / n,
    }
}

fn check(scenario_name: &str) {
    let scenario = Scenario::embedded(scenario_name).expect("embedded scenario");
    let drive_mode = scenario.action.mode == ActionMode::Drive;
    let oracle = evaluate(&scenario, "oracle", &|_| Box::new(OraclePolicy::default()));
    let greedy = evaluate(&scenario, "greedy", &|s| policy::baseline("greedy", s).expect("greedy"));
    let random = evaluate(&scenario, "random", &|s| policy::baseline("random", s).expect("random"));
    let wait = evaluate(&scenario, "always-wait", &|_| Box::new(AlwaysWait));
    let late = evaluate(&scenario, "oracle, late start", &|_| {
        Box::new(Detour { oracle: OraclePolicy::default(), spoil: Spoil::LateStart })
    });
    let loops = drive_mode.then(|| {
        evaluate(&scenario, "oracle, loops while idle", &|_| {
            Box::new(Detour { oracle: OraclePolicy::default(), spoil: Spoil::Loops })
        })
    });
    let all: Vec<&Outcome> = [&oracle, &greedy, &random, &wait, &late].into_iter().chain(loops.as_ref()).collect();
    let table: String = all
        .iter()
        .map(|o| {
            format!(
                "\n  {:<26} return {:>10.3}  success {:>5.1}%  makespan {:>6.1} s  distance {:>6.1} m  violations {:>6.1}",
                o.name,
                o.mean_return,
                100.0 * o.success,
                o.makespan,
                o.distance,
                o.violations
            )
        })
        .collect();
    let ctx = format!("{scenario_name}, {} seeds:{table}", SEEDS.end - SEEDS.start);
    eprintln!("{ctx}");
    // Σ r^h = Φ(end) − Φ(start): the same for every episode that gets the work done from the
    // same start (Φ(end) = 0), less for one that fails with work left.
    for o in &all {
        let runs = o.shaping.iter().zip(&o.solved).zip(oracle.shaping.iter().zip(&oracle.solved));
        for (seed, ((a, ok), (b, oracle_ok))) in runs.enumerate() {
            if !oracle_ok {
                continue;
            }
            if *ok {
                assert!(
                    (a - b).abs() < 2e-3,
                    "{scenario_name} seed {seed}: Σ r^h {a} under {}, {b} under the oracle",
                    o.name
                );
            } else {
                assert!(
                    *a <= b + 2e-3,
                    "{scenario_name} seed {seed}: a failure earned Σ r^h {a} under {}, above {b}",
                    o.name
                );
            }
        }
    }

    if drive_mode {
        assert!(oracle.mean_return > greedy.mean_return, "oracle above greedy — {ctx}");
    } else {
        // In the paper's mode a robot moves only toward a task it holds and a task can be held
        // only once it is ready, so the oracle has nothing to plan ahead: it is the greedy rule.
        assert!((oracle.mean_return - greedy.mean_return).abs() < 1e-3, "oracle equals greedy — {ctx}");
        assert!((oracle.makespan - greedy.makespan).abs() < 1e-3, "same makespan — {ctx}");
    }
    assert!(greedy.mean_return > random.mean_return, "greedy above random — {ctx}");
    assert!(late.mean_return < oracle.mean_return, "a late start below the oracle — {ctx}");
    // Per seed, on the seeds both solve: the median keeps the rare seed whose contacts play out
    // differently from deciding it.
    let mut later: Vec<f32> = (0..oracle.solved.len())
        .filter(|&s| oracle.solved[s] && late.solved[s])
        .map(|s| late.makespans[s] - oracle.makespans[s])
        .collect();
    later.sort_by(f32::total_cmp);
    assert!(!later.is_empty() && later[later.len() / 2] > 0.0, "a late start takes longer — {ctx}");
    if let Some(loops) = &loops {
        assert!(loops.mean_return < oracle.mean_return, "loops while idle below the oracle — {ctx}");
        assert!(loops.distance > oracle.distance, "loops drive farther — {ctx}");
    }
    // Doing nothing is below every policy that gets the work done in the order of the schedule,
    // and below every policy at all where a collision ends the episode and masking keeps choices
    // in order. (On paper-simplified random choices earn the paper's −b/−c some 800 times an
    // episode, worse than standing still; on site-large random drives into everything, the greedy
    // rule gets free of its jams by its reflexes under the protective stop.)
    let failures_end = scenario.collision.on_collision == OnCollision::Terminate && scenario.schedule.masking;
    for o in all.iter().filter(|o| o.name != wait.name) {
        if (o.success >= 0.5 && o.violations == 0.0) || failures_end {
            assert!(wait.mean_return < o.mean_return, "always-wait below {} — {ctx}", o.name);
        }
    }
}

#[test]
fn returns_rank_the_schedules_on_default() {
    check("default");
}

#[test]
fn returns_rank_the_schedules_on_paper_simplified() {
    check("paper-simplified");
}

#[test]
fn returns_rank_the_schedules_on_site_large() {
    check("site-large");
}

#[test]
fn returns_rank_the_schedules_on_vmas_equal() {
    check("vmas-equal");
}

/// r^h of each robot at the steps where it finished a task (and no robot of its role took one)
/// and where it took one, under the oracle on `seeds` of `scenario_name`.
fn shaping_at_events(scenario_name: &str, seeds: std::ops::Range<u64>) -> (Vec<f32>, Vec<f32>) {
    let scenario = Scenario::embedded(scenario_name).expect("embedded scenario");
    let heading = TERM_NAMES.iter().position(|t| *t == "heading").expect("a heading term");
    let (mut finished, mut taken) = (Vec::new(), Vec::new());
    for seed in seeds {
        let mut env = VecEnv::new(scenario.clone(), 1, seed).expect("env");
        let d = env.dims();
        let mut buf = Buffers::new(&d);
        let (mut choice, mut drive) = (vec![0u32; d.agents()], vec![0f32; d.agents() * d.drive]);
        env.reset(&mut buf.out()).expect("reset");
        let mut oracle = OraclePolicy::default();
        oracle.reset(&env, 0);
        while !env.finished().contains(&0) {
            let before: Vec<Option<usize>> = (0..d.n_robots).map(|i| env.robot(0, i).task).collect();
            oracle.act(&env, &buf, &mut choice, &mut drive);
            env.step(Actions { choice: &choice, drive: &drive }, &mut buf.out()).expect("step");
            if env.finished().contains(&0) {
                break;
            }
            // The robots of a role share its Φ: a finish is counted alone only where no robot of
            // its role took a task in the same step (that one's cost is a take's).
            let took = |role| {
                (0..d.n_robots)
                    .any(|j| env.robot(0, j).role == role && before[j].is_none() && env.robot(0, j).task.is_some())
            };
            for (i, held) in before.iter().enumerate() {
                let r_h = buf.terms[i * TERM_NAMES.len() + heading];
                match (held, env.robot(0, i).task) {
                    (Some(t), now) if now != Some(*t) && !took(env.robot(0, i).role) => finished.push(r_h),
                    (None, Some(_)) => taken.push(r_h),
                    _ => {}
                }
            }
        }
    }
    (finished, taken)
}

/// A learner that discounts sees a drop of Φ at once and what it pays back only as far as its
/// horizon reaches: were finishing a task to cost r^h the next task's path (as it would with Φ
/// counting one task ahead), arriving would be a loss on a site whose legs are longer than the
/// horizon. Under the oracle on `site-large` (36 tasks, two robots of each role) neither
/// finishing a task nor taking the next one may cost the shaping more than a path's bend.
#[test]
fn finishing_or_taking_a_task_costs_no_shaping_on_site_large() {
    let (finished, taken) = shaping_at_events("site-large", 0..3);
    assert!(finished.len() > 90 && taken.len() > 90, "{} finishes, {} takes", finished.len(), taken.len());
    let worst = finished.iter().copied().fold(f32::INFINITY, f32::min);
    assert!(worst > -0.05, "a finish cost r^h {worst}");
    let mean = taken.iter().sum::<f32>() / taken.len() as f32;
    assert!(mean > -0.1, "taking a task cost r^h {mean} on average");
}

#[test]
fn every_embedded_scenario_is_checked() {
    let names: Vec<&str> = sitecrew_env::config::EMBEDDED.iter().map(|(n, _)| *n).collect();
    assert_eq!(names, ["default", "paper-simplified", "site-large", "vmas-equal"], "add a ranking test for a new one");
}
