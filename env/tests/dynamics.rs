//! Episode ends (done, timeout, collision) and collisions detected through rapier.

mod common;

use common::*;
use sitecrew_env::metrics::COLLISION_KINDS;
use sitecrew_env::{EndReason, Scenario};

const TOL: f32 = 1e-5;
const STOP: [f32; 2] = [0.0, 0.0];
const FULL: [f32; 2] = [1.0, 0.0];

fn kind(name: &str) -> usize {
    COLLISION_KINDS.iter().position(|k| *k == name).expect("a collision kind")
}

#[test]
fn all_tasks_done_terminates_with_done() {
    // The "near" site with zero service times finishes deliver (steps 1–2), lay (3), inspect (4).
    let text = near(60.0, "service = { pick = 0.0, drop = 0.0, lay = 0.0, inspect = 0.0 }", &rewards(&[]), "");
    let mut sim = Sim::new(parse(&text), 11);
    for step in 1..=4 {
        let acts: Vec<(u32, [f32; 2])> = (0..3).map(|a| (first_allowed(&sim, a), STOP)).collect();
        sim.step(&acts);
        if step < 4 {
            assert_eq!((sim.buf.terminated[0], sim.buf.truncated[0]), (0, 0), "step {step}");
            assert!(sim.env.finished().is_empty());
        }
    }
    assert_eq!((sim.buf.terminated[0], sim.buf.truncated[0]), (1, 0));
    assert_eq!(sim.env.finished(), &[0]);
    let m = sim.env.last_episode(0);
    assert_eq!(m.end, EndReason::Done);
    assert!(m.success());
    assert_eq!(m.steps, 4);
    assert_eq!((m.tasks_done, m.tasks_total), (3, 3));
    // 4 steps of 0.2 s; the last task finished in the last step.
    close(m.duration_s, 0.8, TOL, "duration");
    close(m.makespan_s, 0.8, TOL, "makespan");
    assert_eq!(m.collision_count(), 0);
    // Idle time counts the steps a robot holds no task after that step's task choices: B in
    // steps 1, 2 and 4 (it takes and finishes the lay in step 3): 0.6 s; D in 3–4: 0.4 s; I in
    // 1–3: 0.6 s; of 0.8 s each: (0.75 + 0.5 + 0.75) / 3 = 0.666667.
    close(m.idle_fraction, (0.75 + 0.5 + 0.75) / 3.0, 1e-5, "idle fraction");
    // The environment was reset at once: a fresh episode.
    assert_eq!(sim.env.elapsed(0), 0.0);
    assert_eq!(sim.env.schedule(0).remaining, 3);
}

#[test]
fn timeout_truncates_after_max_duration_over_dt() {
    // max_duration 1.0 s / dt 0.2 s = 5 steps.
    let mut sim = Sim::new(parse(&far(1.0, "", &rewards(&[]), "")), 2);
    let w = sim.wait();
    for step in 1..=5 {
        sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
        let want = if step == 5 { (0, 1) } else { (0, 0) };
        assert_eq!((sim.buf.terminated[0], sim.buf.truncated[0]), want, "step {step}");
    }
    let m = sim.env.last_episode(0);
    assert_eq!(m.end, EndReason::Timeout);
    assert!(!m.success());
    assert_eq!(m.steps, 5);
    close(m.duration_s, 1.0, TOL, "duration");
    // Not every task done: makespan is the episode duration.
    close(m.makespan_s, 1.0, TOL, "makespan");
    assert_eq!(m.tasks_done, 0);
    close(m.idle_fraction, 1.0, TOL, "idle fraction");
}

/// The default scenario's episodes are truncated after 120 s / 0.2 s = 600 steps.
#[test]
fn default_scenario_truncates_after_600_steps() {
    let scenario = Scenario::embedded("default").expect("default loads");
    let expected = (scenario.max_duration_s / scenario.dt).round() as u32;
    assert_eq!(expected, 600);
    let mut sim = Sim::new(scenario, 4);
    let w = sim.wait();
    let acts = [(w, STOP); 3];
    let mut ended_at = None;
    for step in 1..=700u32 {
        sim.step(&acts);
        if sim.buf.truncated[0] == 1 || sim.buf.terminated[0] == 1 {
            ended_at = Some(step);
            break;
        }
    }
    let m = sim.env.last_episode(0);
    assert_eq!(m.end, EndReason::Timeout);
    assert_eq!(ended_at, Some(expected), "truncated at step {ended_at:?}, expected step {expected}");
    assert_eq!(m.steps, expected);
}

/// Two robots 1.0 m apart (centres) on the line y = 3, facing each other, plus an inspector far
/// away. The gap between the discs is 1.0 − 2 · 0.2 = 0.6 m; driving both at full speed closes
/// it by 2 · 0.052 = 0.104 m per step.
fn head_on(on_collision: &str, max_s: f32) -> Scenario {
    head_on_with(on_collision, max_s, "")
}

/// [`head_on`] with `collision` lines added to its `[collision]` table.
fn head_on_with(on_collision: &str, max_s: f32, collision: &str) -> Scenario {
    parse(&common::head_on(0.6, max_s, on_collision, collision, &rewards(&[])))
}

#[test]
fn the_protective_stop_stops_for_everything_or_for_the_site_only() {
    // Head on, 0.6 m apart, both at full speed for 4 s, with a 10 cm field: for everything, both
    // are stopped before they touch; for the site's walls and obstacles only, they drive into
    // each other.
    for (stop_for, touch) in [("everything", false), ("site", true)] {
        let stop = format!("protective_stop = 0.1\nprotective_stop_for = \"{stop_for}\"");
        let mut sim = Sim::new(head_on_with("penalize", 60.0, &stop), 1);
        let w = sim.wait();
        let mut contacts = 0.0;
        for _ in 0..20 {
            sim.step(&[(w, FULL), (w, FULL), (w, STOP)]);
            contacts += sim.term(0, "collision");
        }
        let gap = (sim.env.robot(0, 1).pos - sim.env.robot(0, 0).pos).length() - 0.4;
        assert_eq!(contacts < 0.0, touch, "{stop_for}: r_collision {contacts}, gap {gap}");
        if !touch {
            assert!(gap > 0.0 && gap < 0.1, "{stop_for}: stopped {gap} m apart");
        }
    }
    // The site's walls stop a robot in both.
    for stop_for in ["everything", "site"] {
        let text = format!(
            "{}\n[collision]\non_collision = \"penalize\"\nprotective_stop = 0.1\nprotective_stop_for = \"{stop_for}\"\n",
            far(60.0, "", &rewards(&[]), "")
        );
        let mut sim = Sim::new(parse(&text), 1);
        let w = sim.wait();
        // The far site's bricklayer starts 0.3 m of outline above the bottom wall; backing down
        // 0.052 m a step, it is stopped once a step would end within the field: at 0.144 m.
        for _ in 0..20 {
            sim.step(&[(w, [-1.0, 0.0]), (w, STOP), (w, STOP)]);
            assert_eq!(sim.term(0, "collision"), 0.0, "{stop_for}: into the wall");
        }
        let y = sim.env.robot(0, 0).pos.y;
        close(y, 0.2 + 0.3 - 3.0 * STEP_M, 1e-3, "stopped above the wall");
    }
}

#[test]
fn head_on_collision_terminates() {
    let mut sim = Sim::new(head_on("terminate", 60.0), 1);
    let w = sim.wait();
    let mut steps = 0;
    while sim.buf.terminated[0] == 0 && steps < 20 {
        sim.step(&[(w, FULL), (w, FULL), (w, STOP)]);
        steps += 1;
    }
    assert_eq!((sim.buf.terminated[0], sim.buf.truncated[0]), (1, 0));
    let m = sim.env.last_episode(0);
    assert_eq!(m.end, EndReason::Collision);
    assert!(!m.success());
    // One robot–robot contact, counted once.
    let mut want = [0u32; 4];
    want[kind("robot")] = 1;
    assert_eq!(m.collisions, want);
    // Both robots are penalized −h = −5; the inspector is not.
    close(sim.term(0, "collision"), -5.0, TOL, "bricklayer −h");
    close(sim.term(1, "collision"), -5.0, TOL, "deliveryman −h");
    assert_eq!(sim.term(2, "collision"), 0.0);
    // The gap closes during step ⌈0.6 / 0.104⌉ = ⌈5.77⌉ = 6; the contact is seen then or, at the
    // latest, the step after.
    assert!((6..=7).contains(&steps), "ended after {steps} steps");
}

#[test]
fn head_on_collision_is_reported_in_the_step_the_discs_touch() {
    // Penalize mode, so the bodies can be watched after the contact.
    let mut sim = Sim::new(head_on("penalize", 60.0), 1);
    let w = sim.wait();
    let mut first_contact = None;
    let mut min_gap = f32::INFINITY;
    for step in 1..=12 {
        sim.step(&[(w, FULL), (w, FULL), (w, STOP)]);
        let gap = (sim.env.robot(0, 0).pos - sim.env.robot(0, 1).pos).length() - 0.4;
        min_gap = min_gap.min(gap);
        if first_contact.is_none() && sim.term(0, "collision") != 0.0 {
            first_contact = Some(step);
        }
    }
    // The 0.6 m gap closes at 0.104 m per step: during step 6 (0.6 / 0.104 = 5.77). The solver is
    // meant to keep the discs apart ("rapier's contact response keeps the bodies apart"), so the
    // discs may touch but not overlap by more than a few millimetres.
    assert!(
        min_gap >= -0.005 && first_contact == Some(6),
        "the discs overlapped by up to {} m (at most 0.005 allowed); contact reported in step {first_contact:?} (expected 6)",
        -min_gap
    );
}

#[test]
fn penalize_keeps_running_and_reports_h() {
    // 12 steps (2.4 s) of pushing into each other.
    let mut sim = Sim::new(head_on("penalize", 2.4), 1);
    let w = sim.wait();
    let mut penalized = 0;
    for step in 1..=12 {
        sim.step(&[(w, FULL), (w, FULL), (w, STOP)]);
        if sim.term(0, "collision") != 0.0 {
            penalized += 1;
            close(sim.term(0, "collision"), -5.0, TOL, "−h bricklayer");
            close(sim.term(1, "collision"), -5.0, TOL, "−h deliveryman");
        }
        if step < 12 {
            assert_eq!((sim.buf.terminated[0], sim.buf.truncated[0]), (0, 0), "step {step}");
        }
    }
    // −h is paid when the contact starts, once: the robots stay in contact afterwards.
    assert_eq!(penalized, 1);
    assert_eq!(sim.buf.truncated[0], 1);
    let m = sim.env.last_episode(0);
    assert_eq!(m.end, EndReason::Timeout);
    let mut want = [0u32; 4];
    want[kind("robot")] = 1;
    assert_eq!(m.collisions, want);
    close(m.robot_terms[0][term("collision")], -5.0, TOL, "bricklayer collision return");
    // Rapier keeps them apart: they have not passed through each other.
    assert!(sim.env.robot(0, 0).pos.x < sim.env.robot(0, 1).pos.x);
}

/// One robot that starts `gap` metres from the left wall (centre at 0.2 + gap), facing it.
fn near_wall(gap: f32, on_collision: &str, max_s: f32) -> Scenario {
    let text = format!(
        r#"
name = "wall"
max_duration_s = {max_s:?}
{SITE_8X6}
[robot]
start_jitter = 0.0
[[robots]]
role = "bricklayer"
start = [{x:?}, 3.0]
heading_deg = 180.0
[[robots]]
role = "deliveryman"
start = [3.0, 1.0]
heading_deg = 0.0
[[robots]]
role = "inspector"
start = [6.0, 3.5]
heading_deg = 0.0
[schedule]
bricks = 1
[collision]
on_collision = "{on_collision}"
{}
"#,
        rewards(&[]),
        x = 0.2 + gap
    );
    parse(&text)
}

#[test]
fn driving_into_a_wall_counts_a_wall_collision() {
    // Gap 0.8 m at 0.052 m per step: contact during step ⌈15.4⌉ = 16 (or the step after).
    let mut sim = Sim::new(near_wall(0.8, "terminate", 60.0), 1);
    let w = sim.wait();
    let mut steps = 0;
    while sim.buf.terminated[0] == 0 && steps < 30 {
        sim.step(&[(w, FULL), (w, STOP), (w, STOP)]);
        steps += 1;
    }
    let m = sim.env.last_episode(0);
    assert_eq!(m.end, EndReason::Collision);
    let mut want = [0u32; 4];
    want[kind("wall")] = 1;
    assert_eq!(m.collisions, want);
    close(sim.term(0, "collision"), -5.0, TOL, "−h");
    assert_eq!(sim.term(1, "collision"), 0.0);
    assert!((16..=17).contains(&steps), "ended after {steps} steps");
}

#[test]
fn standing_near_a_wall_without_touching_is_no_collision() {
    // 1 cm from the wall, standing still for 5 steps: the disc never touches anything.
    let mut sim = Sim::new(near_wall(0.01, "terminate", 1.0), 1);
    let w = sim.wait();
    for step in 1..=5 {
        sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
        assert_eq!(sim.term(0, "collision"), 0.0, "−h without contact at step {step}");
        close(sim.env.robot(0, 0).pos.x, 0.21, 1e-4, "robot did not move");
    }
    let m = sim.env.last_episode(0);
    assert_eq!(m.end, EndReason::Timeout);
    assert_eq!(m.collisions, [0; 4]);
}

#[test]
fn driving_into_a_box_counts_an_obstacle_collision() {
    // A 1 × 1 m box at (3, 3) (faces at x = 2.5); the bricklayer at (1.5, 3) faces it:
    // gap 2.5 − 1.5 − 0.2 = 0.8 m.
    let text = format!(
        r#"
name = "box"
max_duration_s = 60.0
{SITE_8X6}
[[site.obstacles]]
center = [3.0, 3.0]
size = [1.0, 1.0]
[robot]
start_jitter = 0.0
[[robots]]
role = "bricklayer"
start = [1.5, 3.0]
heading_deg = 0.0
[[robots]]
role = "deliveryman"
start = [1.0, 1.0]
heading_deg = 0.0
[[robots]]
role = "inspector"
start = [6.0, 3.5]
heading_deg = 0.0
[schedule]
bricks = 1
{}
"#,
        rewards(&[])
    );
    let mut sim = Sim::new(parse(&text), 1);
    let w = sim.wait();
    let mut steps = 0;
    while sim.buf.terminated[0] == 0 && steps < 30 {
        sim.step(&[(w, FULL), (w, STOP), (w, STOP)]);
        steps += 1;
    }
    let m = sim.env.last_episode(0);
    assert_eq!(m.end, EndReason::Collision);
    let mut want = [0u32; 4];
    want[kind("obstacle")] = 1;
    assert_eq!(m.collisions, want);
}

/// A disc worker of `radius` looping (2, 3) ↔ (6, 3) at 0.5 m/s (a 16 s loop = 80 steps), the
/// bricklayer standing on its path at (4, 3) facing +x, the deliveryman and the inspector where
/// given; `extra` is appended (reward weights, a scan section).
fn worker_site(radius: f32, deliveryman: [f32; 2], inspector: [f32; 2], extra: &str) -> String {
    format!(
        r#"
name = "worker"
max_duration_s = 60.0
{SITE_8X6}
[[site.moving_obstacles]]
radius = {radius:?}
speed = 0.5
waypoints = [[2.0, 3.0], [6.0, 3.0]]
[robot]
start_jitter = 0.0
[[robots]]
role = "bricklayer"
start = [4.0, 3.0]
heading_deg = 0.0
[[robots]]
role = "deliveryman"
start = {deliveryman:?}
heading_deg = 0.0
[[robots]]
role = "inspector"
start = {inspector:?}
heading_deg = 0.0
[schedule]
bricks = 1
{extra}
"#
    )
}

#[test]
fn a_moving_obstacle_running_into_a_robot_counts_as_moving() {
    // A disc worker loops (2, 3) ↔ (6, 3) at 0.5 m/s (a 16 s loop = 80 steps) through the
    // bricklayer standing at (4, 3): it meets it within one loop, wherever it starts.
    let text = worker_site(0.2, [1.0, 1.0], [6.0, 5.0], &rewards(&[]));
    let mut sim = Sim::new(parse(&text), 9);
    let w = sim.wait();
    let mut steps = 0;
    while sim.buf.terminated[0] == 0 && steps < 100 {
        sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
        steps += 1;
    }
    let m = sim.env.last_episode(0);
    assert_eq!(m.end, EndReason::Collision, "after {steps} steps");
    let mut want = [0u32; 4];
    want[kind("moving")] = 1;
    assert_eq!(m.collisions, want);
    close(sim.term(0, "collision"), -5.0, TOL, "−h");
}

#[test]
fn robots_that_stay_apart_never_collide() {
    // Head-on robots standing still, then driving apart (away from each other, toward no wall
    // within reach) until the 2 s timeout: no contact of any kind.
    let mut sim = Sim::new(head_on("terminate", 2.0), 1);
    let w = sim.wait();
    for _ in 0..10 {
        sim.step(&[(w, [-1.0, 0.0]), (w, [-1.0, 0.0]), (w, STOP)]);
        for a in 0..3 {
            assert_eq!(sim.term(a, "collision"), 0.0);
        }
    }
    let m = sim.env.last_episode(0);
    assert_eq!(m.end, EndReason::Timeout);
    assert_eq!(m.collisions, [0; 4]);
    // Each drove 10 · 0.052 = 0.52 m backwards.
    close(m.distance_m, 2.0 * 10.0 * STEP_M, 1e-4, "distance");
}

#[test]
fn a_robot_with_no_task_left_parks() {
    // One brick, no pick or drop time, a long lay: the deliveryman delivers in steps 1–2 and then
    // has nothing left to do; the inspector still has the inspection ahead of it.
    let text = near(60.0, "service = { pick = 0.0, drop = 0.0, lay = 100.0, inspect = 0.0 }", &rewards(&[]), "");
    let mut sim = Sim::new(parse(&text), 3);
    for _ in 0..2 {
        let acts: Vec<(u32, [f32; 2])> = (0..3).map(|a| (first_allowed(&sim, a), STOP)).collect();
        sim.step(&acts);
    }
    assert!(sim.env.robot(0, 1).task.is_none(), "the delivery is done");
    let (parked, inspector) = (sim.env.robot(0, 1).pos, sim.env.robot(0, 2).pos);
    let w = sim.wait();
    for _ in 0..5 {
        sim.step(&[(w, STOP), (w, FULL), (w, FULL)]);
    }
    assert_eq!(sim.buf.terminated[0], 0);
    assert!((sim.env.robot(0, 1).pos - parked).length() < 1e-4, "the deliveryman stands still");
    assert_eq!(sim.env.robot(0, 1).v, 0.0);
    assert_eq!(&sim.buf.steered[1..], [0, 1], "the parked robot's drive is ignored, the inspector's is not");
    // A robot with work left drives as it is told: 5 steps at full speed.
    close((sim.env.robot(0, 2).pos - inspector).length(), 5.0 * STEP_M, 1e-3, "inspector");
}

#[test]
fn a_robot_with_no_task_left_parks_only_outside_a_moving_obstacles_lane() {
    // As above, with a slow worker on x = 4.91: the deliveryman ends its delivery at (4.45, 2.15),
    // 0.46 m from the worker's course, inside the band the worker can walk into it (0.25 + 0.2 +
    // 0.03 m). It still drives until it has backed out of the band, then parks.
    let worker = "[[site.moving_obstacles]]\nradius = 0.25\nspeed = 0.01\nwaypoints = [[4.91, 2.15], [4.91, 5.0]]";
    let text = near(60.0, "service = { pick = 0.0, drop = 0.0, lay = 100.0, inspect = 0.0 }", &rewards(&[]), worker);
    let mut sim = Sim::new(parse(&text), 3);
    for _ in 0..2 {
        let acts: Vec<(u32, [f32; 2])> = (0..3).map(|a| (first_allowed(&sim, a), STOP)).collect();
        sim.step(&acts);
    }
    assert!(sim.env.robot(0, 1).task.is_none(), "the delivery is done");
    let done_at = sim.env.robot(0, 1).pos;
    assert!(sim.env.site().in_lane(done_at), "it is done inside the worker's lane");
    let w = sim.wait();
    let back = [-1.0, 0.0];
    sim.step(&[(w, STOP), (w, back), (w, STOP)]);
    assert_eq!(sim.buf.steered[1], 1, "in the lane its drive counts");
    let out = sim.env.robot(0, 1).pos;
    close((out - done_at).length(), STEP_M, 1e-3, "one step backwards");
    assert!(!sim.env.site().in_lane(out), "0.51 m from the worker's course: out of its lane");
    for _ in 0..3 {
        sim.step(&[(w, STOP), (w, back), (w, STOP)]);
    }
    assert_eq!(sim.buf.steered[1], 0, "out of the lane it parks");
    assert!((sim.env.robot(0, 1).pos - out).length() < 1e-4, "and stands still");
    assert_eq!(sim.buf.terminated[0], 0);
}

#[test]
fn a_robot_with_no_task_left_parks_only_where_it_blocks_no_goal() {
    // As above, with the inspection viewpoint moved to V = (4.8, 2.1) (monitor area
    // [4.6, 1.9, 4.7, 2.0], V at its corner + 0.2): the deliveryman ends its delivery at
    // (4.45, 2.15), 0.35 m from V, nearer than an inspector at V allows (2 · 0.2 + 0.12 + 0.03 m).
    // It still drives until it has backed out of that reach, then parks.
    let text = near(60.0, "service = { pick = 0.0, drop = 0.0, lay = 100.0, inspect = 0.0 }", &rewards(&[]), "")
        .replace("monitor_area = [6.0, 4.5, 6.3, 4.8]", "monitor_area = [4.6, 1.9, 4.7, 2.0]");
    let mut sim = Sim::new(parse(&text), 3);
    let v = sim.env.schedule(0).tasks[2].legs[0]; // deliver, lay, inspect
    close(v.x, 4.8, 1e-5, "V.x");
    close(v.y, 2.1, 1e-5, "V.y");
    for _ in 0..2 {
        let acts: Vec<(u32, [f32; 2])> = (0..3).map(|a| (first_allowed(&sim, a), STOP)).collect();
        sim.step(&acts);
    }
    assert!(sim.env.robot(0, 1).task.is_none(), "the delivery is done");
    let w = sim.wait();
    let back = [-1.0, 0.0];
    let mut steps = 0;
    while (sim.env.robot(0, 1).pos - v).length() < 0.55 {
        sim.step(&[(w, STOP), (w, back), (w, STOP)]);
        assert_eq!(sim.buf.steered[1], 1, "within reach of V its drive counts");
        steps += 1;
        assert!(steps < 10, "it backs away from V");
    }
    assert_eq!(steps, 4, "0.35 m from V, 0.052 m a step: 4 steps to 0.55 m");
    let out = sim.env.robot(0, 1).pos;
    for _ in 0..3 {
        sim.step(&[(w, STOP), (w, back), (w, STOP)]);
    }
    assert_eq!(sim.buf.steered[1], 0, "out of V's reach it parks");
    assert!((sim.env.robot(0, 1).pos - out).length() < 1e-4, "and stands still");
    assert_eq!(sim.buf.terminated[0], 0);
}

#[test]
fn closest_approach_finds_a_collision_course() {
    use sitecrew_env::Vector;
    use sitecrew_env::vec_env::{CLOSEST_APPROACH_HORIZON_S, closest_approach};
    // Head-on, 2 m apart, closing at 1 m/s, radii 0.4: closest at 2 s, overlapping by 0.4 m.
    let (t, gap) = closest_approach(Vector::new(2.0, 0.0), Vector::new(-1.0, 0.0), 0.4);
    close(t, 2.0, 1e-6, "t");
    close(gap, -0.4, 1e-6, "gap");
    // Passing 1 m to the side: 0.6 m apart at 2 s.
    let (t, gap) = closest_approach(Vector::new(2.0, 1.0), Vector::new(-1.0, 0.0), 0.4);
    close(t, 2.0, 1e-6, "t");
    close(gap, 0.6, 1e-6, "gap");
    // Moving apart, or not moving: now is the closest.
    let (t, gap) = closest_approach(Vector::new(2.0, 0.0), Vector::new(1.0, 0.0), 0.4);
    assert_eq!(t, 0.0);
    close(gap, 1.6, 1e-6, "gap");
    let (t, gap) = closest_approach(Vector::new(0.0, 3.0), Vector::ZERO, 0.4);
    assert_eq!(t, 0.0);
    close(gap, 2.6, 1e-6, "gap");
    // Farther ahead than the horizon: where they are at the horizon.
    let (t, gap) = closest_approach(Vector::new(20.0, 0.0), Vector::new(-1.0, 0.0), 0.4);
    assert_eq!(t, CLOSEST_APPROACH_HORIZON_S);
    close(gap, 20.0 - CLOSEST_APPROACH_HORIZON_S - 0.4, 1e-5, "gap");
}

#[test]
fn a_moving_obstacles_closest_approach_follows_its_loop_around_the_turn() {
    use sitecrew_env::Vector;
    use sitecrew_env::vec_env::{Site, closest_approach};
    // The worker walks (2, 3) → (6, 3) → back at 0.5 m/s. At arc length 3.8 it is at (5.8, 3),
    // walking away from a robot standing at (4, 3): straight on it would never come nearer, but
    // it turns 0.2 m on and is back at (4, 3) 0.4 + 4 s from now.
    let site = Site::new(parse(&worker_site(0.25, [4.0, 4.0], [7.5, 5.5], ""))).unwrap();
    let (robot, radii) = (Vector::new(4.0, 3.0), 0.45);
    let (t, gap) = site.mover_closest_approach(0, 3.8, robot, Vector::ZERO, radii);
    close(t, 4.4, 1e-4, "t");
    close(gap, -radii, 1e-4, "gap");
    let (t_line, gap_line) = closest_approach(Vector::new(1.8, 0.0), Vector::new(0.5, 0.0), radii);
    assert_eq!(t_line, 0.0, "a straight course moves away");
    close(gap_line, 1.8 - radii, 1e-5, "gap now");
    // A robot driving +y at 0.25 m/s from (5, 1) toward the line while the worker walks to its
    // end and back: nearest at 3.52 s, 0.80 m of gap (sampled every millisecond), where a
    // straight course would give 0.32 s and 1.70 m.
    let (t, gap) = site.mover_closest_approach(0, 3.8, Vector::new(5.0, 1.0), Vector::new(0.0, 0.25), radii);
    close(t, 3.52, 2e-3, "t after the turn");
    close(gap, 0.8022, 1e-3, "gap after the turn");
    // Within one straight piece it is the straight-line approach.
    let (t, gap) = site.mover_closest_approach(0, 0.5, Vector::new(4.0, 3.5), Vector::ZERO, radii);
    let (t_line, gap_line) = closest_approach(Vector::new(-1.5, -0.5), Vector::new(0.5, 0.0), radii);
    close(t, t_line, 1e-4, "t on a straight piece");
    close(gap, gap_line, 1e-4, "gap on a straight piece");
}

#[test]
fn a_collision_course_with_a_moving_obstacle_costs_r_ob_before_the_contact() {
    use sitecrew_env::ObsLayout;
    use sitecrew_env::layout::NEIGHBOUR_FEATURES;
    // The bricklayer stands in the worker's path at (4, 3); the deliveryman 1 m beside it at
    // (4, 4), 0.55 m of gap from the worker's course, beyond the 0.3 m margin; only r^ob of
    // moving obstacles is on (weight 0.2).
    let extra = format!("[scan]\nenabled = true\nmax_range = 3.5\n{}", rewards(&[("mover", 0.2)]));
    let scenario = parse(&worker_site(0.25, [4.0, 4.0], [7.5, 5.5], &extra));
    let lay = ObsLayout::new(&scenario);
    let mut sim = Sim::new(scenario, 5);
    let w = sim.wait();
    let mut worst = 0.0f32;
    for _ in 0..60 {
        sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
        if sim.buf.terminated[0] != 0 {
            break;
        }
        // The worker is slot 0 of the bricklayer's neighbours: the penalty follows from the time
        // and gap of the closest approach it sees, −0.2 · (1 − t/H) · (1 − gap⁺/0.3)⁺.
        let f = &sim.obs(0)[lay.neighbour..lay.neighbour + NEIGHBOUR_FEATURES];
        assert_eq!(&f[..2], &[1.0, 1.0]);
        let gap = f[8] * 3.5;
        let want = -0.2 * (1.0 - f[7]) * (1.0 - gap.max(0.0) / 0.3).max(0.0);
        close(sim.term(0, "obstacle"), want, 1e-5, "the bricklayer's r^ob");
        assert_eq!(sim.term(1, "obstacle"), 0.0, "the deliveryman is off the worker's course by more than the margin");
        worst = worst.min(sim.term(0, "obstacle"));
    }
    assert!(worst < -0.1, "the worker walks into the bricklayer within the horizon: {worst}");
    assert_eq!(sim.env.last_episode(0).end, EndReason::Collision, "and then hits it");
}

#[test]
fn the_neighbours_block_lists_the_worker_first_with_its_closest_approach() {
    use sitecrew_env::ObsLayout;
    use sitecrew_env::layout::NEIGHBOUR_FEATURES;
    use sitecrew_env::vec_env::CLOSEST_APPROACH_HORIZON_S;
    // The worker loops (2, 3) ↔ (6, 3), always within 2 m of the bricklayer at (4, 3); the
    // deliveryman stands 1 m to the bricklayer's left, the inspector beyond the scan's 3.5 m.
    let scan = "[scan]\nenabled = true\nmax_range = 3.5";
    let text = worker_site(0.25, [4.0, 4.0], [7.5, 5.5], scan);
    let scenario = parse(&text);
    let lay = ObsLayout::new(&scenario);
    assert_eq!(lay.neighbours, 3, "two other robots and the worker");
    let sim = Sim::new(scenario, 5);
    let obs = sim.obs(0);
    let slot = |k: usize| &obs[lay.neighbour + k * NEIGHBOUR_FEATURES..lay.neighbour + (k + 1) * NEIGHBOUR_FEATURES];
    // Slot 0, the worker: its closest approach to the (standing, +x facing) bricklayer along the
    // worker's loop, sampled here every millisecond (0.5 mm of the worker's course).
    let me = sim.env.robot(0, 0).pos;
    let (t, gap) = (0..=5000)
        .map(|k| {
            let t = k as f32 * 1e-3;
            (t, (sim.env.mover_ahead(0, 0, 0.5 * t).0 - me).length() - (0.2 + 0.25))
        })
        .fold((0.0, f32::INFINITY), |best, x| if x.1 < best.1 { x } else { best });
    assert!(t <= CLOSEST_APPROACH_HORIZON_S);
    let w = slot(0);
    assert_eq!(&w[..2], &[1.0, 1.0], "seen, a moving obstacle");
    close(w[7], t / CLOSEST_APPROACH_HORIZON_S, 1e-3, "time of closest approach");
    close(w[8], gap / 3.5, 1e-3, "gap at closest approach");
    // Slot 1, the deliveryman: 1 m to the left, both standing: closest now, 0.6 m of gap.
    let d = slot(1);
    let want = [1.0, 0.0, 0.0, 1.0 / 3.5, 1.0 / 3.5, 0.0, 0.0, 0.0, 0.6 / 3.5];
    for (k, (got, want)) in d.iter().zip(want).enumerate() {
        close(*got, want, 1e-5, &format!("deliveryman feature {k}"));
    }
    // Slot 2: nobody else within range.
    assert!(slot(2).iter().all(|&x| x == 0.0));
}

#[test]
fn each_candidate_shows_how_far_the_nearest_free_robot_of_its_role_stands_from_it() {
    use sitecrew_env::ObsLayout;
    use sitecrew_env::layout::CANDIDATE_FEATURES;
    use sitecrew_env::vec_env::NO_TASK;
    // site-large: two robots of each role. For every candidate slot of every robot: feature 8 is
    // the distance from the task's first goal to the nearest *other* robot of the task's role
    // holding no task (over the diagonal, 1 if none), feature 9 whether this robot is nearer.
    let scenario = Scenario::embedded("site-large").expect("embedded");
    let lay = ObsLayout::new(&scenario);
    let mut sim = Sim::new(scenario, 300030);
    let diag = sim.env.site().diag;
    let n = sim.env.dims().n_robots;
    let check = |sim: &Sim, seen: &mut [usize; 2]| {
        for i in 0..n {
            let obs = sim.obs(i);
            for (slot, &t) in sim.env.candidates(0, i).iter().enumerate() {
                if t == NO_TASK {
                    continue;
                }
                let task = &sim.env.schedule(0).tasks[t as usize];
                let start = task.legs[0];
                let other = (0..n)
                    .map(|j| sim.env.robot(0, j))
                    .enumerate()
                    .filter(|(j, r)| *j != i && r.role == task.kind.role() && r.task.is_none())
                    .map(|(_, r)| (start - r.pos).length())
                    .fold(f32::INFINITY, f32::min);
                let mine = (start - sim.env.robot(0, i).pos).length();
                let f = &obs[lay.candidate + slot * CANDIDATE_FEATURES..][..CANDIDATE_FEATURES];
                close(f[3], mine / diag, 1e-5, &format!("robot {i} slot {slot}: own distance"));
                close(f[8], (other / diag).min(1.0), 1e-5, &format!("robot {i} slot {slot}: the teammate's distance"));
                let nearer = (mine < other) as usize;
                assert_eq!(f[9], nearer as f32, "robot {i} slot {slot}: nearer than the teammate");
                seen[nearer] += 1;
            }
        }
    };
    let mut seen = [0; 2];
    check(&sim, &mut seen);
    assert!(seen[0] > 0 && seen[1] > 0, "both answers occur at the start: {seen:?}");
    // A robot that takes a task is no longer anyone's free teammate: its partner is then the only
    // free robot of the role, 1 for every task of the role.
    let w = sim.wait();
    let taker = (0..n).find(|&i| sim.mask(i)[0] != 0).expect("someone can start a task");
    let acts: Vec<_> = (0..n).map(|i| (if i == taker { 0 } else { w }, STOP)).collect();
    sim.step(&acts);
    assert!(sim.env.robot(0, taker).task.is_some());
    let role = sim.env.robot(0, taker).role;
    let partner = (0..n).find(|&j| j != taker && sim.env.robot(0, j).role == role).expect("two of each role");
    check(&sim, &mut seen);
    let obs = sim.obs(partner);
    for (slot, &t) in sim.env.candidates(0, partner).iter().enumerate() {
        if t != NO_TASK && sim.env.schedule(0).tasks[t as usize].kind.role() == role {
            let f = &obs[lay.candidate + slot * CANDIDATE_FEATURES..][..CANDIDATE_FEATURES];
            assert_eq!((f[8], f[9]), (1.0, 1.0), "partner {partner} slot {slot}");
        }
    }
}

/// A disc worker of radius 0.25 looping (1, 3) ↔ (7, 3) at 0.5 m/s (24 s a loop), the
/// deliveryman at (4, 2) facing north across its lane (y in 2.52–3.48), the two others out of
/// the way; contacts are penalized, `lane_gate` as given.
fn crossing_site(lane_gate: f32) -> Scenario {
    parse(&format!(
        r#"
name = "crossing"
max_duration_s = 60.0
{SITE_8X6}
[[site.moving_obstacles]]
radius = 0.25
speed = 0.5
waypoints = [[1.0, 3.0], [7.0, 3.0]]
[robot]
start_jitter = 0.0
[[robots]]
role = "bricklayer"
start = [1.0, 1.5]
heading_deg = 0.0
[[robots]]
role = "deliveryman"
start = [4.0, 2.0]
heading_deg = 90.0
[[robots]]
role = "inspector"
start = [6.5, 5.0]
heading_deg = 0.0
[schedule]
bricks = 1
[collision]
on_collision = "penalize"
lane_gate = {lane_gate:?}
{}
"#,
        rewards(&[])
    ))
}

#[test]
fn the_lane_gate_holds_a_robot_at_a_lane_until_the_mover_has_gone_by() {
    // The deliveryman drives north at full speed until it is across the worker's lane, on 24
    // seeds (the worker starts anywhere on its loop). Without the gate some crossings end in
    // the worker; with it none do, every robot gets across, and some waited at the lane's edge.
    let cross = |gate: f32, seed: u64| {
        let mut sim = Sim::new(crossing_site(gate), seed);
        let w = sim.wait();
        let mut contacts = 0.0;
        for _ in 0..150 {
            if sim.env.robot(0, 1).pos.y > 3.6 {
                break;
            }
            sim.step(&[(w, STOP), (w, FULL), (w, STOP)]);
            contacts += sim.term(1, "collision");
        }
        let m = &sim.env;
        (contacts < 0.0, m.robot(0, 1).pos.y > 3.6, sim.steps)
    };
    let free: Vec<_> = (0..24).map(|seed| cross(0.0, seed)).collect();
    let gated: Vec<_> = (0..24).map(|seed| cross(1.2, seed)).collect();
    assert!(free.iter().any(|c| c.0), "without the gate some crossing meets the worker: {free:?}");
    assert!(gated.iter().all(|c| !c.0 && c.1), "with the gate every robot crosses untouched: {gated:?}");
    let straight = free.iter().map(|c| c.2).min().expect("24 seeds");
    assert!(gated.iter().any(|c| c.2 > straight + 5), "some waited at the edge: {gated:?}");
}

#[test]
fn the_lane_gate_holds_only_steps_into_a_lane() {
    use sitecrew_env::Vector;
    use sitecrew_env::safety::gate_holds;
    let site = sitecrew_env::Site::new(crossing_site(1.0)).expect("site");
    // The worker at (4, 3) on its way east (arc length 3 of its loop), right at the crossing point.
    let here = [3.0];
    let (outside, edge, inside, deeper) =
        (Vector::new(4.0, 2.5), Vector::new(4.0, 2.55), Vector::new(4.0, 2.7), Vector::new(4.0, 2.75));
    assert!(gate_holds(&site, &here, outside, edge), "a step into the lane with the worker at the crossing");
    assert!(!gate_holds(&site, &here, inside, deeper), "a robot inside a lane is never held");
    assert!(!gate_holds(&site, &here, edge, outside), "nor one stepping out");
    assert!(!gate_holds(&site, &here, Vector::new(4.0, 2.0), outside), "nor a step that stays outside");
    // The worker at (7, 3) turning back west (arc length 6): 3 m from the crossing point, it
    // comes within the lane's half width (0.48 m) in 5.04 s; the gate looks 1.0 × 0.96 / 0.26 =
    // 3.7 s ahead.
    assert!(!gate_holds(&site, &[6.0], outside, edge), "the worker 3 m away");
    let off = sitecrew_env::Site::new(crossing_site(0.0)).expect("site");
    assert!(!gate_holds(&off, &here, outside, edge), "a gate of 0 is off");
    // On site-large the worker's lane (x up to 4.88 along its loop's east side) and the
    // forklift's (from x = 4.69 along y = 5.4) overlap: a robot stepping east into the
    // forklift's lane from inside the worker's is not held, with the forklift at its west end
    // (arc length 0), lest it stand in the worker's way; from outside both it is.
    let mut large = Scenario::embedded("site-large").expect("embedded");
    large.collision.lane_gate = 1.5;
    let large = sitecrew_env::Site::new(large).expect("site");
    let movers = [0.0, 0.0];
    let (from, to) = (Vector::new(4.62, 5.4), Vector::new(4.72, 5.4));
    assert!(large.in_lane(from) && large.lane_distance(1, from) >= large.lane_reach(1), "in the worker's lane only");
    assert!(large.lane_distance(1, to) < large.lane_reach(1), "a step into the forklift's");
    assert!(!gate_holds(&large, &movers, from, to), "from inside the worker's lane");
    assert!(gate_holds(&large, &movers, Vector::new(6.0, 4.5), Vector::new(6.0, 4.6)), "from outside both");
}
