//! Scenario parsing and validation errors, the embedded scenarios, and the schedule topology.

mod common;

use common::*;
use sitecrew_env::config::EMBEDDED;
use sitecrew_env::schedule::{TaskKind, Topology};
use sitecrew_env::{Scenario, ScenarioError, VecEnv};

fn valid() -> String {
    far(60.0, "", &rewards(&[]), "")
}

/// The error of a scenario text that must be refused.
fn refused(text: &str) -> ScenarioError {
    match Scenario::from_toml(text, "test") {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e,
    }
}

/// Asserts an `Invalid` error naming `key`, and that its message names it too.
#[track_caller]
fn invalid_key(text: &str, key: &str) -> String {
    let e = refused(text);
    let msg = e.to_string();
    match &e {
        ScenarioError::Invalid { key: k, .. } => assert_eq!(k, key, "wrong key in: {msg}"),
        other => panic!("expected an invalid `{key}`, got {other:?}"),
    }
    assert!(msg.contains(key), "message does not name `{key}`: {msg}");
    msg
}

#[test]
fn the_base_text_is_valid() {
    let s = Scenario::from_toml(&valid(), "test").expect("valid");
    assert_eq!(s.robots.len(), 3);
    assert_eq!(s.robot.start_jitter, 0.0);
}

#[test]
fn unknown_keys_are_named() {
    // At the top level.
    let text = valid().replace("dt = 0.2", "dt = 0.2\nspeed_limit = 3.0");
    let msg = refused(&text).to_string();
    assert!(matches!(refused(&text), ScenarioError::Parse { .. }));
    assert!(msg.contains("speed_limit"), "{msg}");
    assert!(msg.starts_with("test: "), "origin first: {msg}");
    // In a table.
    let text = valid().replace("start_jitter = 0.0", "start_jitter = 0.0\nradious = 0.2");
    let msg = refused(&text).to_string();
    assert!(msg.contains("radious"), "{msg}");
    // In an array of tables.
    let text = valid().replace("heading_deg = 90.0", "heading_deg = 90.0\nrole_name = \"x\"");
    let msg = refused(&text).to_string();
    assert!(msg.contains("role_name"), "{msg}");
    // In the reward weights.
    let text = valid().replace("[rewards]", "[rewards]\nlogic_follow = 1.0");
    let msg = refused(&text).to_string();
    assert!(msg.contains("logic_follow"), "{msg}");
}

#[test]
fn negative_robot_radius_names_robot_radius() {
    let text = valid().replace("start_jitter = 0.0", "start_jitter = 0.0\nradius = -0.1");
    let msg = invalid_key(&text, "robot.radius");
    assert!(msg.contains("-0.1"), "{msg}");
}

#[test]
fn zero_candidates_names_schedule_candidates() {
    let text = valid().replace("candidates = 4", "candidates = 0");
    invalid_key(&text, "schedule.candidates");
}

#[test]
fn area_outside_the_site_names_the_area() {
    // The site is 8 m wide; x1 = 9 is outside.
    let text = valid().replace("material_area = [0.5, 0.5, 0.8, 0.8]", "material_area = [0.5, 0.5, 9.0, 0.8]");
    invalid_key(&text, "site.material_area");
    let text = valid().replace("monitor_area = [6.0, 4.5, 6.3, 4.8]", "monitor_area = [6.0, 4.5, 6.3, 6.5]");
    invalid_key(&text, "site.monitor_area");
    // Inverted corners.
    let text = valid().replace("execution_area = [4.0, 1.0, 4.5, 2.0]", "execution_area = [4.5, 1.0, 4.0, 2.0]");
    invalid_key(&text, "site.execution_area");
}

#[test]
fn other_bad_values_name_their_keys() {
    invalid_key(&valid().replace("dt = 0.2", "dt = 0.0"), "dt");
    invalid_key(&valid().replace("max_duration_s = 60.0", "max_duration_s = 0.1"), "max_duration_s");
    invalid_key(&valid().replace("bricks = 1", "bricks = 0"), "schedule.bricks");
    invalid_key(&valid().replace("start = [0.7, 1.7]", "start = [0.1, 1.7]"), "robots[1].start");
    invalid_key(&valid().replace("idle_threshold = 0.5", "idle_threshold = 1.5"), "rewards.idle_threshold");
    invalid_key(&valid().replace("collision = 5.0", "collision = -5.0"), "rewards.collision");
    invalid_key(&(valid() + "\n[collision]\nlane_gate = -1.0\n"), "collision.lane_gate");
    invalid_key(&(valid() + "\n[collision]\nprotective_stop = 2.0\n"), "collision.protective_stop");
    // An obstacle with both a size and a radius.
    let text = valid()
        .replace("[robot]", "[[site.obstacles]]\ncenter = [3.0, 3.0]\nsize = [1.0, 1.0]\nradius = 0.5\n\n[robot]");
    invalid_key(&text, "site.obstacles[0]");
    // A negative obstacle radius.
    let text = valid().replace("[robot]", "[[site.obstacles]]\ncenter = [3.0, 3.0]\nradius = -0.5\n\n[robot]");
    invalid_key(&text, "site.obstacles[0].radius");
    // r^ob needs the scan.
    let text = valid().replace("obstacle = 0.0", "obstacle = 0.1") + "\n[scan]\nenabled = false\n";
    invalid_key(&text, "rewards.obstacle");
    // So does r^ob of moving obstacles, where there are any, and it needs a margin.
    let worker =
        "[[site.moving_obstacles]]\nradius = 0.25\nspeed = 0.3\nwaypoints = [[2.0, 3.0], [6.0, 3.0]]\n\n[robot]";
    let with_worker = valid().replace("[robot]", worker);
    let text = with_worker.replace("mover = 0.0", "mover = 0.1") + "\n[scan]\nenabled = false\n";
    invalid_key(&text, "rewards.mover");
    let text = with_worker.replace("mover = 0.0", "mover = 0.1").replace("mover_margin = 0.3", "mover_margin = 0.0")
        + "\n[scan]\nenabled = true\n";
    invalid_key(&text, "rewards.mover_margin");
    // Without a moving obstacle it has nothing to charge, and needs no scan.
    let text = valid().replace("mover = 0.0", "mover = 0.1") + "\n[scan]\nenabled = false\n";
    Scenario::from_toml(&text, "test").expect("r^ob of moving obstacles without any");
}

#[test]
fn a_role_without_a_robot_is_refused() {
    let text = valid().replace("role = \"inspector\"", "role = \"deliveryman\"");
    let msg = invalid_key(&text, "robots");
    assert!(msg.contains("inspector"), "{msg}");
    let text = valid().replace("role = \"bricklayer\"", "role = \"inspector\"");
    let msg = invalid_key(&text, "robots");
    assert!(msg.contains("bricklayer"), "{msg}");
}

#[test]
fn unknown_names_list_the_embedded_scenarios() {
    let e = Scenario::load("no-such-scenario").expect_err("not a file nor embedded");
    let msg = e.to_string();
    assert!(matches!(e, ScenarioError::Unknown { .. }));
    for (name, _) in EMBEDDED {
        assert!(msg.contains(name), "{msg}");
    }
    let e = Scenario::load("/nonexistent/dir/x.toml").expect_err("unreadable");
    assert!(matches!(e, ScenarioError::Io { .. }), "{e:?}");
}

#[test]
fn a_scenario_file_loads() {
    let path = std::env::temp_dir().join(format!("sitecrew-test-{}.toml", std::process::id()));
    std::fs::write(&path, valid()).expect("write");
    let s = Scenario::load(path.to_str().expect("utf-8 path"));
    std::fs::remove_file(&path).ok();
    assert_eq!(s.expect("loads").name, "far");
}

#[test]
fn every_embedded_scenario_loads_validates_and_builds() {
    assert!(EMBEDDED.len() >= 4);
    for (name, text) in EMBEDDED {
        let s = Scenario::from_toml(text, name).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(s.name, *name, "the `name` key matches the embedded name");
        s.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
        let s2 = Scenario::embedded(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(s2.robots.len(), s.robots.len());
        assert_eq!(Scenario::load(name).expect("load by name").name, *name);
        // It compiles into an environment that resets and steps.
        let sim = &mut Sim::with_envs(s, 2, 0);
        let w = sim.wait();
        let d = sim.env.dims();
        sim.choice.fill(w);
        sim.drive.fill(0.0);
        let (c, dr) = (sim.choice.clone(), sim.drive.clone());
        sim.env
            .step(sitecrew_env::Actions { choice: &c, drive: &dr }, &mut sim.buf.out())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(sim.buf.obs.iter().all(|x| x.is_finite()), "{name}: non-finite observation");
        assert_eq!(sim.buf.obs.len(), d.agents() * d.obs);
    }
}

#[test]
fn buffer_size_errors_name_the_buffer() {
    let mut env = VecEnv::new(parse(&valid()), 1, 0).expect("builds");
    let d = env.dims();
    let mut buf = sitecrew_env::Buffers::new(&d);
    buf.reward.pop();
    let e = env.reset(&mut buf.out()).expect_err("short reward buffer");
    assert!(e.to_string().contains("reward"), "{e}");
}

/// The default site with `bricks` bricks, `per_course` per course.
fn wall(bricks: u32, per_course: u32) -> Scenario {
    let mut s = Scenario::embedded("default").expect("default");
    s.schedule.bricks = bricks;
    s.schedule.bricks_per_course = Some(per_course);
    s.validate().expect("a valid wall");
    s
}

#[test]
fn one_brick_is_deliver_lay_inspect() {
    let t = Topology::new(&Scenario::embedded("default").expect("default"));
    assert_eq!(t.len(), 3);
    let kinds: Vec<TaskKind> = t.tasks.iter().map(|x| x.kind).collect();
    assert_eq!(kinds, [TaskKind::Deliver, TaskKind::Lay, TaskKind::Inspect]);
    let preds: Vec<&[usize]> = t.tasks.iter().map(|x| x.preds.as_slice()).collect();
    assert_eq!(preds, [&[][..], &[0][..], &[1][..]]);
    close(t.wall_length, 0.5, 1e-6, "one brick of 0.5 m");
}

#[test]
fn two_course_running_bond_predecessors() {
    // 4 bricks, 2 per course, brick length 0.5. Course 0: bricks 0, 1 centred at 0.25, 0.75.
    // Course 1 (shifted half a brick): bricks 2, 3 at 0.5, 1.0. A brick rests on the bricks
    // below whose centres are less than a brick length away: brick 2 (0.5) on 0 (0.25 away) and
    // 1 (0.25 away); brick 3 (1.0) on 1 (0.25 away) but not 0 (0.75 away).
    // Tasks per brick b: deliver 3b, lay 3b + 1, inspect 3b + 2.
    let t = Topology::new(&wall(4, 2));
    assert_eq!(t.len(), 12);
    assert_eq!(t.course, [0, 0, 1, 1]);
    for (got, want) in t.offset.iter().zip([0.25, 0.75, 0.5, 1.0]) {
        close(*got, want, 1e-6, "brick offset");
    }
    // 2 bricks + half a brick of bond: 1.25 m.
    close(t.wall_length, 1.25, 1e-6, "wall length");
    let sorted = |i: usize| {
        let mut p = t.tasks[i].preds.clone();
        p.sort_unstable();
        p
    };
    for b in 0..4 {
        assert_eq!(t.tasks[3 * b].kind, TaskKind::Deliver);
        assert_eq!(t.tasks[3 * b + 1].kind, TaskKind::Lay);
        assert_eq!(t.tasks[3 * b + 2].kind, TaskKind::Inspect);
        assert!(t.tasks[3 * b..3 * b + 3].iter().all(|x| x.brick == b));
        assert!(t.tasks[3 * b].preds.is_empty(), "deliveries are always ready");
        assert_eq!(t.tasks[3 * b + 2].preds, [3 * b + 1], "inspect after its lay");
    }
    assert_eq!(sorted(1), [0]); // lay 0: its deliver
    assert_eq!(sorted(4), [3]); // lay 1: its deliver
    assert_eq!(sorted(7), [1, 4, 6]); // lay 2: deliver 2, lay 0, lay 1
    assert_eq!(sorted(10), [4, 9]); // lay 3: deliver 3, lay 1
    // Topological order: every predecessor comes first.
    for (i, task) in t.tasks.iter().enumerate() {
        assert!(task.preds.iter().all(|&p| p < i));
    }
}

#[test]
fn three_courses_rest_only_on_the_course_below() {
    // 6 bricks, 2 per course. Course 2 is not shifted: bricks 4, 5 at 0.25, 0.75.
    // Brick 4 (0.25) rests on course-1 brick 2 (0.5, 0.25 away), not 3 (1.0, 0.75 away), and
    // never directly on course 0. Brick 5 (0.75) rests on 2 and 3 (both 0.25 away).
    let t = Topology::new(&wall(6, 2));
    assert_eq!(t.course, [0, 0, 1, 1, 2, 2]);
    let sorted = |i: usize| {
        let mut p = t.tasks[i].preds.clone();
        p.sort_unstable();
        p
    };
    assert_eq!(sorted(13), [7, 12]); // lay 4: lay 2, deliver 4
    assert_eq!(sorted(16), [7, 10, 15]); // lay 5: lay 2, lay 3, deliver 5
}

#[test]
fn one_course_has_no_lay_to_lay_edges() {
    let t = Topology::new(&wall(3, 3));
    assert_eq!(t.course, [0, 0, 0]);
    for b in 0..3 {
        assert_eq!(t.tasks[3 * b + 1].preds, [3 * b]);
    }
    close(t.wall_length, 1.5, 1e-6, "3 bricks, no bond shift");
}
