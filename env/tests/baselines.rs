//! The non-learning baselines and their planning: the default scenario, paths timed against
//! moving obstacles, and the oracle where a forklift sweeps a corridor wall to wall.

use sitecrew_env::config::MovingObstacleConfig;
use sitecrew_env::policy::{self, Policy, nav::mover_gap, oracle::OraclePolicy};
use sitecrew_env::{Scenario, Vector};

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

#[test]
fn a_movers_gap_follows_its_outline() {
    let forklift: MovingObstacleConfig =
        toml::from_str("size = [1.0, 0.6]\nspeed = 0.4\nwaypoints = [[0.0, 0.0], [0.0, 1.0]]").expect("parses");
    let up = std::f32::consts::FRAC_PI_2;
    let c = Vector::new(7.0, 1.0);
    // Heading up, the box is 0.6 wide in x and 1.0 long in y.
    assert!((mover_gap(&forklift, c, up, Vector::new(7.5, 1.0)) - 0.2).abs() < 1e-5);
    assert!((mover_gap(&forklift, c, up, Vector::new(7.0, 2.0)) - 0.5).abs() < 1e-5);
    assert_eq!(mover_gap(&forklift, c, up, Vector::new(7.1, 1.3)), 0.0);
    let corner = mover_gap(&forklift, c, up, Vector::new(7.3 + 0.3, 1.5 + 0.4));
    assert!((corner - 0.5).abs() < 1e-5, "corner gap {corner}");
    let worker: MovingObstacleConfig =
        toml::from_str("radius = 0.25\nspeed = 0.3\nwaypoints = [[0.0, 0.0], [1.0, 0.0]]").expect("parses");
    assert!((mover_gap(&worker, c, 0.0, Vector::new(8.0, 1.0)) - 0.75).abs() < 1e-5);
}

/// In `docs/sites/corridor.toml` a forklift sweeps a 2.6 m corridor from wall to wall and every
/// delivery crosses its lane. An oracle that only looks a few seconds ahead steps into the lane,
/// meets the forklift there and backs off again, forever (it solved none of 50 seeds); one that
/// crosses only when it gets across before the forklift comes back, but sets off at once, waits
/// at the lane's edge where no gap is long enough (10 of these 16 seeds solved); and two robots
/// that each stopped for the other in the narrow execution area waited there for good.
#[test]
fn oracle_crosses_a_forklifts_lane_in_the_corridor() {
    let text = include_str!("../../docs/sites/corridor.toml");
    let scenario = Scenario::from_toml(text, "docs/sites/corridor.toml").expect("corridor loads");
    let make = |_: u64| -> Box<dyn Policy + Send> { Box::new(OraclePolicy::default()) };
    let results = policy::run_episodes(&scenario, 0..16, &make).expect("runs");
    let solved = results.iter().filter(|m| m.success()).count();
    let [robot, wall, _, moving] = [0, 1, 2, 3].map(|k| results.iter().map(|m| m.collisions[k]).sum::<u32>());
    let tasks: u32 = results.iter().map(|m| m.tasks_done).sum();
    let total: u32 = results.iter().map(|m| m.tasks_total).sum();
    // Measured: 15 of these 16 seeds solved, 98% of the tasks done; contacts: 0 robot, 3 wall,
    // 2 forklift (before waiting for a gap and backing off face to face: 10 solved, 69% done).
    assert!(solved >= 13, "solved {solved} of 16 seeds ({tasks} of {total} tasks)");
    assert!(tasks * 10 >= total * 9, "{tasks} of {total} tasks done");
    assert!(moving <= 10, "{moving} contacts with the forklift in 16 episodes");
    assert!(robot + wall <= 10, "{robot} robot and {wall} wall contacts in 16 episodes");
}

/// A timed path goes around a place only while something is there when the path gets to it.
#[test]
fn a_timed_path_avoids_only_what_is_in_the_way_when_it_gets_there() {
    let scenario = Scenario::embedded("vmas-equal").expect("loads");
    let site = sitecrew_env::Site::new(scenario).expect("site");
    let grid = &site.grid;
    let (from, to) = (Vector::new(0.6, 1.0), Vector::new(3.6, 1.0));
    let mut plain = Vec::new();
    let straight = grid.shortest_path(from, to, &mut plain).expect("a path");
    assert!((straight - 3.0).abs() < 0.05, "straight path {straight} m");
    let spot = Vector::new(2.1, 1.0);
    let near = |c| (grid.center(c) - spot).length() < 0.4;
    // In the way 1.2–1.8 m along: about when the straight path passes the spot (1.5 m along).
    let mut path = Vec::new();
    let len =
        grid.shortest_path_timed(from, to, &|c, s| near(c) && (1.2..1.8).contains(&s), &mut path).expect("a path");
    assert!(len > straight + 0.1, "timed path {len} m, straight {straight} m");
    assert!(path.iter().all(|p| (*p - spot).length() > 0.3), "{path:?}");
    // In the way only long after the path has passed it: the straight path.
    let len = grid.shortest_path_timed(from, to, &|c, s| near(c) && s > 10.0, &mut path).expect("a path");
    assert!((len - straight).abs() < 1e-4, "timed path {len} m, straight {straight} m");
}

#[test]
fn greedy_robots_held_by_the_protective_stop_get_free() {
    // `site-large` with its 3 cm stop for everything (the embedded default, pinned here). Without
    // its reflexes the greedy rule's robots that meet stand stopped nose to nose for the rest of
    // the episode (15% of the tasks done on 100 seeds from 300000); planning around and backing
    // off, they do most of the work.
    let mut scenario = Scenario::embedded("site-large").expect("site-large loads");
    scenario.collision.protective_stop = 0.03;
    let make = |seed: u64| policy::baseline("greedy", seed).expect("greedy");
    let results = policy::run_episodes(&scenario, 300_000..300_010, &make).expect("runs");
    let done: u32 = results.iter().map(|m| m.tasks_done).sum();
    let total: u32 = results.iter().map(|m| m.tasks_total).sum();
    let stops: u32 = results.iter().map(|m| m.protective_stops).sum();
    let fraction = done as f32 / total as f32;
    eprintln!("greedy under the stop: {done}/{total} tasks, {stops} stops");
    assert!(stops > 0, "the stop held nobody");
    assert!(fraction >= 0.6, "{done} of {total} tasks done");
}
