//! Every reward term function of `reward.rs`, with explicit weights and hand-computed values.

use sitecrew_env::config::RewardWeights;
use sitecrew_env::reward::{self, Arrival, LogicEvent, RewardTerms};
use sitecrew_env::{N_TERMS, TERM_NAMES};

const EPS: f32 = 1e-6;

/// Weights chosen so that every letter has a distinct value.
fn weights() -> RewardWeights {
    toml::from_str(
        r#"
        logic_followed = 1.5
        logic_wrong_order = 0.7
        logic_no_task = 0.3
        idle_weight = 0.1
        idle_threshold = 0.5
        progress = 2.0
        same_goal = 0.05
        obstacle = 0.1
        obstacle_distance = 0.2
        unique_goal = 1.25
        occupied_goal = 0.4
        collision = 5.0
        distance_weight = 0.5
        distance_threshold = 1.25
        "#,
    )
    .expect("weights parse")
}

#[track_caller]
fn eq(got: f32, want: f32) {
    assert!((got - want).abs() <= EPS, "got {got}, want {want}");
}

#[test]
fn logic_a_b_c() {
    let w = weights();
    eq(reward::logic(LogicEvent::Followed, &w), 1.5); // +a
    eq(reward::logic(LogicEvent::WrongOrder, &w), -0.7); // −b
    eq(reward::logic(LogicEvent::NoTask, &w), -0.3); // −c
}

#[test]
fn idle_below_at_and_above_threshold() {
    let w = weights();
    // 3 s idle of 4 s: −0.1 · (0.75 − 0.5) = −0.025.
    eq(reward::idle(3.0, 4.0, &w), -0.025);
    // Always idle: −0.1 · (1 − 0.5) = −0.05.
    eq(reward::idle(4.0, 4.0, &w), -0.05);
    // 1 s of 4 s = 0.25 < e: max(0.25 − 0.5, 0) = 0.
    eq(reward::idle(1.0, 4.0, &w), 0.0);
    // Exactly at the threshold (2/4 = 0.5): 0.
    eq(reward::idle(2.0, 4.0, &w), 0.0);
    // No time has passed: 0, not NaN.
    assert_eq!(reward::idle(0.0, 0.0, &w), 0.0);
    // A zero threshold penalizes any idle time: −0.1 · 0.25 = −0.025.
    let w0 = RewardWeights { idle_threshold: 0.0, ..weights() };
    eq(reward::idle(1.0, 4.0, &w0), -0.025);
}

#[test]
fn heading_is_a_potential_difference() {
    let w = weights();
    // Φ = −w·d: 0.9 m → −1.8, 0.848 m → −1.696; 0 without a goal.
    eq(reward::potential(0.9, &w), -1.8);
    eq(reward::potential(0.0, &w), 0.0);
    // Reported (γ = 1), 0.9 m → 0.848 m: 2 · 0.052 = 0.104; moving away: −0.104; standing: 0.
    let (far, near) = (reward::potential(0.9, &w), reward::potential(0.848, &w));
    eq(reward::heading(far, near, 1.0), 0.104);
    eq(reward::heading(near, far, 1.0), -0.104);
    eq(reward::heading(near, near, 1.0), 0.0);
    // Taking a goal 3 m away costs its potential at once; finishing it gives it back.
    let w1 = RewardWeights { progress: 1.0, ..RewardWeights::default() };
    eq(reward::heading(0.0, reward::potential(3.0, &w1), 1.0), -3.0);
    eq(reward::heading(reward::potential(0.1, &w1), 0.0, 1.0), 0.1);
    // Trained on with `shaping_gamma = 0.99` (the default is 1): γΦ(s′) − Φ(s); over any path
    // to the goal its γ-discounted sum is −Φ(start).
    assert_eq!(RewardWeights::default().shaping_gamma, 1.0);
    eq(reward::heading(far, far, 0.99), -0.01 * far);
    let phis = [far, near, reward::potential(0.4, &w), reward::potential(0.1, &w), 0.0];
    let discounted: f32 =
        phis.windows(2).enumerate().map(|(t, p)| 0.99f32.powi(t as i32) * reward::heading(p[0], p[1], 0.99)).sum();
    eq(discounted, -far);
}

#[test]
fn time_and_travel_cost_per_second_and_metre() {
    let w = RewardWeights { time_weight: 0.05, travel_weight: 0.1, ..RewardWeights::default() };
    eq(reward::time(0.2, &w), -0.01);
    eq(reward::travel(0.3, false, &w), -0.03);
    // Off by default: a metre without a task costs what one with a task does.
    eq(reward::travel(0.3, true, &w), -0.03);
    let idle = RewardWeights { idle_travel_weight: 0.4, ..w.clone() };
    eq(reward::travel(0.3, false, &idle), -0.03);
    eq(reward::travel(0.3, true, &idle), -0.15);
    let off = RewardWeights { time_weight: 0.0, travel_weight: 0.0, ..w };
    eq(reward::time(0.2, &off), 0.0);
    eq(reward::travel(0.3, false, &off), 0.0);
}

#[test]
fn same_goal_only_when_shared_and_closer() {
    let w = weights();
    eq(reward::same_goal(true, true, &w), -0.05);
    eq(reward::same_goal(true, false, &w), 0.0);
    eq(reward::same_goal(false, true, &w), 0.0);
    eq(reward::same_goal(false, false, &w), 0.0);
}

#[test]
fn obstacle_linear_in_clearance() {
    let w = weights();
    // Zero clearance: the full −0.1.
    eq(reward::obstacle(0.0, &w), -0.1);
    // Half the distance (0.1 of 0.2): −0.1 · (1 − 0.5) = −0.05.
    eq(reward::obstacle(0.1, &w), -0.05);
    // A quarter (0.05): −0.1 · 0.75 = −0.075.
    eq(reward::obstacle(0.05, &w), -0.075);
    // At and beyond the distance: 0.
    eq(reward::obstacle(0.2, &w), 0.0);
    eq(reward::obstacle(0.35, &w), 0.0);
    eq(reward::obstacle(f32::INFINITY, &w), 0.0);
    // Negative clearance (overlap) is clamped to 0: the full −0.1.
    eq(reward::obstacle(-0.05, &w), -0.1);
    // Weight 0 switches it off, even at zero clearance and with a zero distance (no 0/0).
    let off = RewardWeights { obstacle: 0.0, obstacle_distance: 0.0, ..weights() };
    assert_eq!(reward::obstacle(0.0, &off), 0.0);
    assert_eq!(reward::obstacle(0.1, &off), 0.0);
}

#[test]
fn mover_linear_in_time_and_gap_of_the_closest_approach() {
    let w = RewardWeights { mover: 0.2, mover_margin: 0.3, ..weights() };
    // A contact now: the full −0.2; half the horizon away: half of it.
    eq(reward::mover(0.0, -0.4, &w), -0.2);
    eq(reward::mover(0.5, 0.0, &w), -0.1);
    // A third of the margin of gap, a quarter of the horizon: −0.2 · 0.75 · (2/3) = −0.1.
    eq(reward::mover(0.25, 0.1, &w), -0.1);
    // At the margin, beyond it, or at the horizon's end: 0.
    eq(reward::mover(0.0, 0.3, &w), 0.0);
    eq(reward::mover(0.0, 2.0, &w), 0.0);
    eq(reward::mover(1.0, -0.4, &w), 0.0);
    // Weight 0 switches it off (also with a zero margin: no 0/0).
    let off = RewardWeights { mover: 0.0, mover_margin: 0.0, ..weights() };
    assert_eq!(reward::mover(0.0, -0.4, &off), 0.0);
}

#[test]
fn robot_charges_only_robots_closing_in() {
    let w = RewardWeights { robot: 0.2, robot_margin: 0.1, ..weights() };
    // Closing in on a contact half the horizon away: half of −0.2.
    eq(reward::robot(0.5, -0.1, &w), -0.1);
    // Half the margin of gap a quarter of the horizon away: −0.2 · 0.75 · 0.5.
    eq(reward::robot(0.25, 0.05, &w), -0.075);
    // Standing side by side or drawing apart (closest approach now), at the margin, at the
    // horizon's end: 0.
    assert_eq!(reward::robot(0.0, 0.05, &w), 0.0);
    assert_eq!(reward::robot(0.0, -0.1, &w), 0.0);
    eq(reward::robot(0.5, 0.1, &w), 0.0);
    eq(reward::robot(1.0, -0.1, &w), 0.0);
    // Off by default, and with weight 0 also at a zero margin.
    assert_eq!(RewardWeights::default().robot, 0.0);
    let off = RewardWeights { robot: 0.0, robot_margin: 0.0, ..weights() };
    assert_eq!(reward::robot(0.5, -0.1, &off), 0.0);
}

#[test]
fn goal_plus_f_minus_g() {
    let w = weights();
    eq(reward::goal(Arrival::Unique, &w), 1.25); // +f
    eq(reward::goal(Arrival::Occupied, &w), -0.4); // −g
}

#[test]
fn collision_per_contact() {
    let w = weights();
    eq(reward::collision(1, &w), -5.0); // −h
    eq(reward::collision(2, &w), -10.0); // −2h
    eq(reward::collision(0, &w), 0.0);
}

#[test]
fn distance_threshold_and_degenerate_shortest() {
    let w = weights();
    // 3 m driven for a 2 m shortest path: −0.5 · (1.5 − 1.25) = −0.125.
    eq(reward::distance(3.0, 2.0, &w), -0.125);
    // 5 m for 2 m: −0.5 · (2.5 − 1.25) = −0.625.
    eq(reward::distance(5.0, 2.0, &w), -0.625);
    // 2.4 m for 2 m: ratio 1.2 < j = 1.25: 0.
    eq(reward::distance(2.4, 2.0, &w), 0.0);
    // Exactly at j (2.5 / 2 = 1.25): 0.
    eq(reward::distance(2.5, 2.0, &w), 0.0);
    // Shortest ≈ 0 (already at the goal): 0, not ±inf or NaN.
    assert_eq!(reward::distance(0.3, 0.0, &w), 0.0);
    assert_eq!(reward::distance(0.3, 1e-4, &w), 0.0);
    // Weight 0: off.
    let off = RewardWeights { distance_weight: 0.0, ..weights() };
    assert_eq!(reward::distance(5.0, 2.0, &off), 0.0);
}

#[test]
fn defaults_are_the_documented_letters() {
    let w = RewardWeights::default();
    let got = [
        w.logic_followed,
        w.logic_wrong_order,
        w.logic_no_task,
        w.idle_weight,
        w.idle_threshold,
        w.progress,
        w.same_goal,
        w.obstacle,
        w.obstacle_distance,
        w.unique_goal,
        w.occupied_goal,
        w.collision,
        w.distance_weight,
        w.distance_threshold,
        w.time_weight,
        w.travel_weight,
    ];
    assert_eq!(got, [1.0, 0.5, 0.2, 0.02, 0.5, 1.0, 0.05, 0.05, 0.2, 1.0, 0.5, 5.0, 0.5, 1.25, 0.05, 0.1]);
}

#[test]
fn terms_array_order_and_total() {
    let t = RewardTerms {
        logic: 1.0,
        idle: -0.01,
        heading: 0.052,
        same_goal: -0.05,
        obstacle: -0.025,
        goal: 0.75,
        collision: -5.0,
        distance: -0.6,
        time: -0.01,
        travel: -0.02,
    };
    assert_eq!(N_TERMS, 10);
    assert_eq!(
        TERM_NAMES,
        ["logic", "idle", "heading", "same_goal", "obstacle", "goal", "collision", "distance", "time", "travel"]
    );
    assert_eq!(t.as_array(), [1.0, -0.01, 0.052, -0.05, -0.025, 0.75, -5.0, -0.6, -0.01, -0.02]);
    // 1 − 0.01 + 0.052 − 0.05 − 0.025 + 0.75 − 5 − 0.6 − 0.01 − 0.02 = −3.913.
    eq(t.total(), -3.913);
}
