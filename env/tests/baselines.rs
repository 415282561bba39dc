//! The non-learning baselines on the default scenario.

use sitecrew_env::Scenario;
use sitecrew_env::policy::{self, Policy, oracle::OraclePolicy};

#[test]
fn oracle_succeeds_without_collisions_on_seeds_0_to_20() {
    let scenario = Scenario::embedded("default").expect("default loads");
    let make = |_: u64| -> Box<dyn Policy + Send> { Box::new(OraclePolicy::default()) };
    let results = policy::run_episodes(&scenario, 0..20, &make).expect("runs");
    assert_eq!(results.len(), 20);
    for (seed, m) in results.iter().enumerate() {
        assert!(
            m.success(),
            "seed {seed}: ended {:?} after {} steps, {}/{} tasks",
            m.end,
            m.steps,
            m.tasks_done,
            m.tasks_total
        );
        assert_eq!(m.collisions, [0; 4], "seed {seed}: collisions");
        assert_eq!(m.logic_violations(), 0, "seed {seed}: the oracle only picks allowed tasks");
        assert_eq!(m.tasks_done, 3);
        // Done before the 120 s limit, and no faster than the DAG allows: the services alone are
        // sequential (pick 2 s → drop 2 s → lay 4 s → inspect 2 s = 10 s), and the pick point
        // (x ≤ 1.6) is at least 4.0 − 1.6 = 2.4 m from the staging point (x ≥ 4.0), another
        // 2.4 / 0.26 ≈ 9.2 s of driving.
        assert!(m.makespan_s < scenario.max_duration_s, "seed {seed}: makespan {}", m.makespan_s);
        assert!(m.makespan_s > 10.0 + 2.4 / 0.26, "seed {seed}: makespan {} is impossibly short", m.makespan_s);
    }
}

#[test]
fn every_baseline_runs_an_episode_to_its_end() {
    let scenario = Scenario::embedded("default").expect("default loads");
    for name in policy::BASELINES {
        let make = move |seed: u64| policy::baseline(name, seed).expect("a baseline");
        let results = policy::run_episodes(&scenario, 0..2, &make).expect("runs");
        for m in &results {
            assert_ne!(m.end, sitecrew_env::EndReason::Running, "{name}");
            assert!(m.steps >= 1 && m.steps <= 601, "{name}: {} steps", m.steps);
        }
    }
    assert!(policy::baseline("nope", 0).is_none());
}
