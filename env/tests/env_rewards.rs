//! Reward terms produced by stepping the environment, on sites whose goals are fixed (see
//! `common::far` and `common::near`), and the schedule's precedence as seen by the task choice.

mod common;

use common::*;
use sitecrew_env::schedule::TaskStatus;
use sitecrew_env::vec_env::NO_TASK;
use sitecrew_env::{ActionMode, Phase, Scenario, Site, Vector};

const TOL: f32 = 1e-5;
const STOP: [f32; 2] = [0.0, 0.0];
const FULL: [f32; 2] = [1.0, 0.0];
const BACK: [f32; 2] = [-1.0, 0.0];
/// Task indices of the one-brick schedule: deliver, lay, inspect.
const DELIVER: usize = 0;
const LAY: usize = 1;
const INSPECT: usize = 2;
/// Robot indices.
const B: usize = 0;
const D: usize = 1;
const I: usize = 2;

fn far_sim(max_s: f32, schedule: &str, overrides: &[(&str, f32)], extra: &str) -> Sim {
    Sim::new(parse(&far(max_s, schedule, &rewards(overrides), extra)), 7)
}

#[test]
fn far_site_goals_are_where_the_comments_say() {
    let sim = far_sim(60.0, "", &[], "");
    let s = sim.env.schedule(0);
    let legs = |t: usize, l: usize| s.tasks[t].legs[l];
    close(legs(DELIVER, 0).x, 0.7, TOL, "P.x");
    close(legs(DELIVER, 0).y, 0.7, TOL, "P.y");
    close(legs(DELIVER, 1).x, 4.45, TOL, "S.x");
    close(legs(DELIVER, 1).y, 2.1, TOL, "S.y");
    close(legs(LAY, 0).x, 4.45, TOL, "L.x");
    close(legs(LAY, 0).y, 1.2, TOL, "L.y");
    close(legs(INSPECT, 0).x, 6.2, TOL, "V.x");
    close(legs(INSPECT, 0).y, 4.7, TOL, "V.y");
    // Candidates: own-role open tasks first, then the other roles' in schedule order, then empty.
    assert_eq!(sim.env.candidates(0, B), &[LAY as u16, DELIVER as u16, INSPECT as u16, NO_TASK]);
    assert_eq!(sim.env.candidates(0, D), &[DELIVER as u16, LAY as u16, INSPECT as u16, NO_TASK]);
    assert_eq!(sim.env.candidates(0, I), &[INSPECT as u16, DELIVER as u16, LAY as u16, NO_TASK]);
}

#[test]
fn heading_reward_is_progress_v_dt() {
    // progress weight 2: Φ = −2·(path left: to the goal, then P → S), r^h = Φ(s′) − Φ(s).
    let mut sim = far_sim(60.0, "", &[("progress", 2.0)], "");
    let w = sim.wait();
    // The deliver task's second leg, P (0.7, 0.7) → S (4.45, 2.1), on a site without obstacles.
    let gap = (3.75f32 * 3.75 + 1.4 * 1.4).sqrt();
    // Before any step, the idle deliveryman's Φ already counts its nearest open task.
    close(sim.env.robot(0, D).phi, -2.0 * (1.0 + gap), TOL, "Φ at the start");
    // Step 1: the deliveryman takes the deliver task (Φ does not jump: it was that task's already)
    // and drives at full speed straight at P, 1.0 m ahead: Δd = v·dt = 0.26 · 0.2 = 0.052,
    // r^h = 2 · 0.052 = 0.104.
    sim.step(&[(w, STOP), (0, FULL), (w, STOP)]);
    assert_eq!(sim.env.robot(0, D).task, Some(DELIVER));
    close(sim.env.robot(0, D).goal_dist, 1.0 - STEP_M, TOL, "goal distance after one step");
    close(sim.term(D, "heading"), 2.0 * STEP_M, TOL, "r^h toward the goal");
    close(sim.env.robot(0, D).phi, -2.0 * (1.0 - STEP_M + gap), TOL, "Φ after one step");
    // Robots that stand still get no r^h.
    assert_eq!(sim.term(B, "heading"), 0.0);
    assert_eq!(sim.term(I, "heading"), 0.0);
    // Step 2: full reverse, away from P: r^h = −0.104.
    sim.step(&[(w, STOP), (w, BACK), (w, STOP)]);
    close(sim.term(D, "heading"), -2.0 * STEP_M, TOL, "r^h away from the goal");
    // Step 3: half speed: Δd = 0.13 · 0.2 = 0.026, r^h = 0.052.
    sim.step(&[(w, STOP), (w, [0.5, 0.0]), (w, STOP)]);
    close(sim.term(D, "heading"), STEP_M, TOL, "r^h at half speed");
    // Standing still: 0.
    sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
    close(sim.term(D, "heading"), 0.0, TOL, "r^h standing still");
    // The reported total is the sum of the terms.
    let total: f32 = sim.terms(D).iter().sum();
    close(sim.buf.reward[D], total, TOL, "reward = Σ terms");
}

#[test]
fn the_reward_trained_on_shapes_with_the_learners_discount() {
    // γ = 0.9: the reward is Σ terms (r^h reported as Φ(s′) − Φ(s)) plus (γ − 1)·Φ(s′).
    let mut sim = far_sim(60.0, "", &[("progress", 2.0), ("shaping_gamma", 0.9)], "");
    let w = sim.wait();
    sim.step(&[(w, STOP), (0, FULL), (w, STOP)]);
    let phi = sim.env.robot(0, D).phi;
    assert!(phi < 0.0, "a goal ahead: {phi}");
    let total: f32 = sim.terms(D).iter().sum();
    close(sim.buf.reward[D], total + (0.9 - 1.0) * phi, TOL, "reward = Σ terms + (γ − 1)Φ(s′)");
    close(sim.term(D, "heading"), 2.0 * STEP_M, TOL, "r^h reported undiscounted");
}

#[test]
fn wrong_order_and_no_task_penalties_with_masking_off() {
    // Two steps (max_duration 0.4 s / dt 0.2 s), then the episode's metrics are readable.
    let mut sim = far_sim(0.4, "masking = false", &[], "");
    let w = sim.wait();
    // Masking off: every choice is allowed.
    for a in 0..3 {
        assert!(sim.mask(a).iter().all(|&m| m == 1), "mask of robot {a}: {:?}", sim.mask(a));
    }
    // Step 1: bricklayer picks slot 0 = lay, whose deliver is not done: −b = −0.5;
    // deliveryman picks slot 3 = empty: −c = −0.2; inspector picks slot 1 = the deliver task
    // (another role's): −c = −0.2.
    sim.step(&[(0, STOP), (3, STOP), (1, STOP)]);
    close(sim.term(B, "logic"), -0.5, TOL, "−b for lay before deliver");
    close(sim.term(D, "logic"), -0.2, TOL, "−c for an empty slot");
    close(sim.term(I, "logic"), -0.2, TOL, "−c for another role's task");
    for a in 0..3 {
        assert_eq!(sim.env.robot(0, a).task, None, "robot {a} must not have been given a task");
    }
    // Step 2: inspector picks slot 0 = inspect, whose lay is not done: −b; the others wait: 0.
    sim.step(&[(w, STOP), (w, STOP), (0, STOP)]);
    close(sim.term(I, "logic"), -0.5, TOL, "−b for inspect before lay");
    assert_eq!(sim.term(B, "logic"), 0.0);
    assert_eq!(sim.term(D, "logic"), 0.0);
    assert_eq!(sim.buf.truncated[0], 1);
    let m = sim.env.last_episode(0);
    assert_eq!((m.wrong_order, m.no_task), (2, 2));
    assert_eq!(m.logic_violations(), 4);
    // Episode logic return: B −0.5, D −0.2, I −0.2 − 0.5 = −0.7.
    close(m.robot_terms[B][term("logic")], -0.5, TOL, "B logic return");
    close(m.robot_terms[D][term("logic")], -0.2, TOL, "D logic return");
    close(m.robot_terms[I][term("logic")], -0.7, TOL, "I logic return");
}

#[test]
fn idle_penalty_starts_above_threshold() {
    // d = 1, e = 0.5: r_idle = −max(t_idle / t − 0.5, 0).
    let mut sim = far_sim(60.0, "", &[("idle_weight", 1.0)], "");
    let w = sim.wait();
    // Steps 1–4: everyone idle, fraction 1: −(1 − 0.5) = −0.5 each.
    for step in 1..=4 {
        sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
        for a in 0..3 {
            close(sim.term(a, "idle"), -0.5, TOL, &format!("step {step} robot {a}"));
        }
    }
    // Step 5: the deliveryman takes a task (it stands still, but is no longer idle): its idle
    // time stays 4 · 0.2 = 0.8 s while t grows.
    sim.step(&[(w, STOP), (0, STOP), (w, STOP)]);
    assert_eq!(sim.env.robot(0, D).phase, Phase::Driving);
    close(sim.env.robot(0, D).idle_s, 0.8, TOL, "idle seconds");
    // t = 1.0: −(0.8 − 0.5) = −0.3.
    close(sim.term(D, "idle"), -0.3, TOL, "step 5");
    close(sim.term(B, "idle"), -0.5, TOL, "step 5, bricklayer still idle");
    // t = 1.2: −(0.8/1.2 − 0.5) = −0.166667; t = 1.4: −(0.8/1.4 − 0.5) = −0.071429.
    for want in [-(0.8 / 1.2 - 0.5), -(0.8 / 1.4 - 0.5)] {
        sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
        close(sim.term(D, "idle"), want, TOL, "above threshold");
    }
    // t = 1.6: 0.8/1.6 = 0.5 = e: 0; t = 1.8, 2.0: below e: 0.
    for _ in 0..3 {
        sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
        close(sim.term(D, "idle"), 0.0, TOL, "at/below threshold");
        close(sim.term(I, "idle"), -0.5, TOL, "inspector always idle");
    }
}

/// dis_shortest of a leg: the A* length less the goal tolerance a robot need not drive
/// (`vec_env::start_leg`); for the deliveryman's first leg 1.0 − 0.12 = 0.88 m.
const SHORTEST: f32 = 1.0 - 0.12;

#[test]
fn direct_leg_has_no_distance_penalty() {
    // i = 2, j = 1.25: r_dis = −2 · max(travelled / 0.88 − 1.25, 0).
    let mut sim = far_sim(60.0, "", &[("distance_weight", 2.0), ("distance_threshold", 1.25)], "");
    let w = sim.wait();
    // P is 1.0 m straight ahead; the goal is reached when d ≤ 0.12: 1.0 − 0.052·n ≤ 0.12 → n = 17
    // (d = 0.116; after 16 steps d = 0.168). Travelled 17 · 0.052 = 0.884; 0.884 / 0.88 = 1.0045
    // < j: r_dis = 0.
    let mut heading_sum = 0.0;
    for step in 1..=17 {
        sim.step(&[(w, STOP), (if step == 1 { 0 } else { w }, FULL), (w, STOP)]);
        heading_sum += sim.term(D, "heading");
        if step < 17 {
            assert_eq!(sim.term(D, "goal"), 0.0, "no arrival at step {step}");
        }
    }
    close(sim.term(D, "goal"), 0.75, TOL, "+f on arrival at step 17");
    close(sim.term(D, "distance"), 0.0, TOL, "r_dis within threshold");
    close(sim.env.robot(0, D).leg_shortest, SHORTEST, 1e-4, "dis_shortest of a straight leg");
    close(sim.env.robot(0, D).leg_travel, 17.0 * STEP_M, 1e-4, "travelled");
    // Σ r^h = Φ(arrival) − Φ(start) = 1.0 − 0.116 (the P → S leg is in both).
    close(heading_sum, 1.0 - (1.0 - 17.0 * STEP_M), 1e-4, "Σ r^h");
    // Pick service (default 2 s) starts.
    assert_eq!(sim.env.robot(0, D).phase, Phase::Serving(2.0));
}

#[test]
fn detour_leg_pays_distance_penalty() {
    let mut sim = far_sim(0.2 * 25.0, "", &[("distance_weight", 2.0), ("distance_threshold", 1.25)], "");
    let w = sim.wait();
    // 4 steps in reverse (away from P, to 1.0 + 4 · 0.052 = 1.208 m), then forward:
    // 1.208 − 0.052·m ≤ 0.12 → m = 21 (d = 0.116). Arrival at step 4 + 21 = 25.
    for step in 1..=25 {
        let drive = if step <= 4 { BACK } else { FULL };
        sim.step(&[(w, STOP), (if step == 1 { 0 } else { w }, drive), (w, STOP)]);
        if step < 25 {
            assert_eq!(sim.term(D, "goal"), 0.0, "no arrival at step {step}");
            assert_eq!(sim.term(D, "distance"), 0.0, "no r_dis before arrival (step {step})");
        }
    }
    close(sim.term(D, "goal"), 0.75, TOL, "+f on arrival at step 25");
    // Travelled 25 · 0.052 = 1.3 m over dis_shortest 0.88 m:
    // −2 · (1.3 / 0.88 − 1.25) = −2 · 0.227273 = −0.454545.
    close(sim.term(D, "distance"), -2.0 * (1.3 / SHORTEST - 1.25), 2e-4, "r_dis");
    // The episode (5 s = 25 steps) ends here; its metrics hold the leg.
    assert_eq!(sim.buf.truncated[0], 1);
    let m = sim.env.last_episode(0);
    close(m.leg_distance_m, 1.3, 1e-4, "leg distance");
    close(m.leg_shortest_m, SHORTEST, 1e-4, "leg shortest");
    close(m.distance_ratio(), 1.3 / SHORTEST, 1e-4, "distance ratio");
    close(m.distance_m, 1.3, 1e-4, "distance driven by all robots");
    close(m.idle_distance_m, 0.0, 1e-6, "every metre on the leg: none without a task");
}

#[test]
fn metres_driven_without_a_task_are_idle_distance() {
    // 10 steps (2 s); nobody takes a task, the inspector drives ahead at full speed throughout,
    // charged 0.1 + 0.4 per metre.
    let mut sim = far_sim(0.2 * 10.0, "", &[("travel_weight", 0.1), ("idle_travel_weight", 0.4)], "");
    let w = sim.wait();
    for _ in 0..10 {
        sim.step(&[(w, STOP), (w, STOP), (w, FULL)]);
        close(sim.term(I, "travel"), -0.5 * STEP_M, 1e-5, "r_travel without a task");
        close(sim.term(B, "travel"), 0.0, 1e-6, "standing still");
    }
    assert_eq!(sim.buf.truncated[0], 1);
    let m = sim.env.last_episode(0);
    close(m.distance_m, 10.0 * STEP_M, 1e-4, "distance");
    close(m.idle_distance_m, 10.0 * STEP_M, 1e-4, "all of it without a task");
    close(m.leg_distance_m, 0.0, 1e-6, "no leg");
}

/// `common::head_on` with `gap` metres between the two robots and r^ob of robots at `robot_weight`.
fn face_to_face(gap_m: f32, robot_weight: f32) -> Sim {
    let weights = rewards(&[("robot", robot_weight), ("robot_margin", 0.1)]);
    Sim::new(parse(&head_on(gap_m, 60.0, "terminate", "", &weights)), 7)
}

#[test]
fn robots_closing_in_pay_rob_and_standing_neighbours_do_not() {
    // 0.6 m of gap, both at full speed toward each other: after one step the centres are
    // 1.0 − 2·0.052 = 0.896 m apart, closing at 0.52 m/s head on: the closest approach (centres
    // together, gap −0.4) in t = 0.896 / 0.52 s, charged 0.2·(1 − t/5) each.
    let mut sim = face_to_face(0.6, 0.2);
    let w = sim.wait();
    sim.step(&[(w, FULL), (w, FULL), (w, STOP)]);
    let t = (1.0 - 2.0 * STEP_M) / (2.0 * 0.26);
    for a in [B, D] {
        close(sim.term(a, "obstacle"), -0.2 * (1.0 - t / 5.0), 1e-4, "closing in head on");
    }
    close(sim.term(I, "obstacle"), 0.0, 1e-6, "nobody near the inspector");
    // The deliveryman stops, the bricklayer drives on: both are still charged (it is a pair's).
    sim.step(&[(w, FULL), (w, STOP), (w, STOP)]);
    assert!(sim.term(B, "obstacle") < 0.0 && sim.term(D, "obstacle") < 0.0);
    // Both stopped, 0.39 m apart: not closing, nothing.
    sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
    close(sim.term(B, "obstacle"), 0.0, 1e-6, "standing");
    // Driving apart: nothing.
    sim.step(&[(w, BACK), (w, BACK), (w, STOP)]);
    close(sim.term(B, "obstacle"), 0.0, 1e-6, "drawing apart");
    // Neighbours 5 cm apart (within the margin) standing still: nothing.
    let mut sim = face_to_face(0.05, 0.2);
    sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
    for a in [B, D] {
        close(sim.term(a, "obstacle"), 0.0, 1e-6, "standing side by side");
    }
    // Off (the default): closing in head on costs nothing.
    let mut sim = face_to_face(0.6, 0.0);
    sim.step(&[(w, FULL), (w, FULL), (w, STOP)]);
    close(sim.term(B, "obstacle"), 0.0, 1e-6, "off");
}

#[test]
fn finishing_tasks_pays_f_and_a() {
    // Service times 0: a leg finishes the step its goal is reached. f = 0.75, a = 1.0.
    let text = near(60.0, "service = { pick = 0.0, drop = 0.0, lay = 0.0, inspect = 0.0 }", &rewards(&[]), "");
    let mut sim = Sim::new(parse(&text), 3);
    let w = sim.wait();
    let phi0: Vec<f32> = (0..3).map(|a| sim.env.robot(0, a).phi).collect();
    // Step 1: deliveryman takes the deliver task; P is 0.05 m away (≤ 0.12): +f; pick takes 0 s,
    // so leg 1 (to S, also 0.05 m away) starts. No task is done yet: logic 0.
    sim.step(&[(w, STOP), (0, STOP), (w, STOP)]);
    close(sim.term(D, "goal"), 0.75, TOL, "step 1 +f at P");
    assert_eq!(sim.term(D, "logic"), 0.0);
    // Shortest 0.05 m, travelled 0: r_dis 0 (ratio 0 below j).
    assert_eq!(sim.term(D, "distance"), 0.0);
    assert_eq!(sim.env.robot(0, D).leg, 1);
    assert_eq!(sim.env.robot(0, D).phase, Phase::Driving);
    // Step 2: S reached: +f; drop takes 0 s: the deliver task is done: +a.
    sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
    close(sim.term(D, "goal"), 0.75, TOL, "step 2 +f at S");
    close(sim.term(D, "logic"), 1.0, TOL, "step 2 +a");
    // r^h: Φ = −0.05 (S 0.05 m away) → 0 (no task): +0.05.
    close(sim.term(D, "heading"), 0.05, 1e-4, "step 2 r^h");
    close(sim.buf.reward[D], 1.8, 1e-4, "step 2 total");
    assert_eq!(sim.env.schedule(0).tasks[DELIVER].status, TaskStatus::Done);
    assert_eq!(sim.env.robot(0, D).task, None);
    // Step 3: the bricklayer lays: +f +a.
    sim.step(&[(0, STOP), (w, STOP), (w, STOP)]);
    close(sim.term(B, "goal"), 0.75, TOL, "step 3 +f");
    close(sim.term(B, "logic"), 1.0, TOL, "step 3 +a");
    // Step 4: the inspector inspects: +f +a, and the episode is done.
    sim.step(&[(w, STOP), (w, STOP), (0, STOP)]);
    close(sim.term(I, "goal"), 0.75, TOL, "step 4 +f");
    close(sim.term(I, "logic"), 1.0, TOL, "step 4 +a");
    assert_eq!(sim.buf.terminated[0], 1);
    let m = sim.env.last_episode(0);
    // r^h sums to Φ(end) − Φ(start) = −Φ(start): it depends on the start alone.
    for (terms, phi) in m.robot_terms.iter().zip(&phi0) {
        close(terms[term("heading")], -phi, 1e-5, "Σ r^h over the episode");
    }
    // Episode returns besides r^h: D 2f + a = 2.5, B and I f + a = 1.75.
    close(m.robot_terms[D].iter().sum::<f32>() + phi0[D], 2.5, TOL, "D return");
    close(m.robot_terms[B].iter().sum::<f32>() + phi0[B], 1.75, TOL, "B return");
    close(m.team_return() + phi0.iter().sum::<f32>(), 6.0, TOL, "team return");
}

#[test]
fn service_time_delays_a() {
    // Lay takes 0.4 s = 2 steps after arrival.
    let text = near(60.0, "service = { pick = 0.0, drop = 0.0, lay = 0.4, inspect = 0.0 }", &rewards(&[]), "");
    let mut sim = Sim::new(parse(&text), 3);
    let w = sim.wait();
    sim.step(&[(w, STOP), (0, STOP), (w, STOP)]);
    sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
    // Step 3: arrival at L: +f, serving 0.4 s, no +a yet.
    sim.step(&[(0, STOP), (w, STOP), (w, STOP)]);
    close(sim.term(B, "goal"), 0.75, TOL, "+f");
    assert_eq!(sim.term(B, "logic"), 0.0);
    assert_eq!(sim.env.robot(0, B).phase, Phase::Serving(0.4));
    assert_eq!(sim.buf.steered[B], 1, "it drove into the goal this step");
    // Step 4: 0.2 s left; step 5: 0 left: done, +a.
    sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
    assert_eq!(sim.term(B, "logic"), 0.0);
    assert_eq!(sim.buf.steered[B], 0, "a serving robot's drive command is ignored");
    assert!(matches!(sim.env.robot(0, B).phase, Phase::Serving(s) if (s - 0.2).abs() < TOL));
    sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
    close(sim.term(B, "logic"), 1.0, TOL, "+a when the service ends");
    assert_eq!(sim.env.schedule(0).tasks[LAY].status, TaskStatus::Done);
    assert_eq!(sim.env.robot(0, B).phase, Phase::Idle);
}

#[test]
fn precedence_is_masked_until_the_delivery_is_done() {
    let text =
        near(60.0, "masking = true\nservice = { pick = 0.0, drop = 0.0, lay = 0.0, inspect = 0.0 }", &rewards(&[]), "");
    let mut sim = Sim::new(parse(&text), 3);
    let w = sim.wait();
    let k = w as usize;
    // At reset: the lay (bricklayer slot 0) and inspect (inspector slot 0) are not ready: masked;
    // the deliver (deliveryman slot 0) is; other roles' tasks and empty slots are masked; wait
    // is always allowed.
    assert_eq!(sim.mask(B), &[0, 0, 0, 0, 1]);
    assert_eq!(sim.mask(D), &[1, 0, 0, 0, 1]);
    assert_eq!(sim.mask(I), &[0, 0, 0, 0, 1]);
    sim.step(&[(w, STOP), (0, STOP), (w, STOP)]);
    // Step 1: the deliveryman is busy now: nothing but wait is allowed to it; lay still masked.
    assert_eq!(sim.mask(D), &[0, 0, 0, 0, 1]);
    assert_eq!(sim.mask(B)[0], 0);
    sim.step(&[(w, STOP), (w, STOP), (w, STOP)]);
    // Step 2: deliver done → lay allowed; inspect still waits for the lay.
    assert_eq!(sim.env.candidates(0, B)[0], LAY as u16);
    assert_eq!(sim.mask(B)[0], 1);
    assert_eq!(sim.mask(I)[0], 0);
    assert_eq!(sim.mask(B)[k], 1);
    sim.step(&[(0, STOP), (w, STOP), (w, STOP)]);
    // Step 3: lay done → inspect allowed.
    assert_eq!(sim.env.candidates(0, I)[0], INSPECT as u16);
    assert_eq!(sim.mask(I)[0], 1);
}

#[test]
fn precedence_is_penalized_until_the_delivery_is_done() {
    let text = near(
        60.0,
        "masking = false\nservice = { pick = 0.0, drop = 0.0, lay = 0.0, inspect = 0.0 }",
        &rewards(&[]),
        "",
    );
    let mut sim = Sim::new(parse(&text), 3);
    let w = sim.wait();
    // Steps 1 and 2: the lay is chosen while the deliver is open (it finishes only in step 2's
    // post-physics update): −b both times, and the bricklayer stays without a task.
    sim.step(&[(0, STOP), (0, STOP), (w, STOP)]);
    close(sim.term(B, "logic"), -0.5, TOL, "step 1 −b");
    assert_eq!(sim.env.robot(0, B).task, None);
    sim.step(&[(0, STOP), (w, STOP), (w, STOP)]);
    close(sim.term(B, "logic"), -0.5, TOL, "step 2 −b");
    assert_eq!(sim.env.schedule(0).tasks[DELIVER].status, TaskStatus::Done);
    // Step 3: now allowed: assigned and (at the goal, 0 s service) done: +a, no −b.
    sim.step(&[(0, STOP), (w, STOP), (w, STOP)]);
    close(sim.term(B, "logic"), 1.0, TOL, "step 3 +a");
    assert_eq!(sim.env.schedule(0).tasks[LAY].status, TaskStatus::Done);
}

#[test]
fn shared_goal_and_occupied_arrival() {
    // Two deliverymen both take the one deliver task (masking off allows a held task).
    // goal_tolerance 0.5 so the second one can reach the goal while the first serves there.
    // D2 starts 0.45 m east of P = (0.7, 0.7): it arrives in step 1 (+f) and serves the pick for
    // 2 s (10 steps, done after step 11). D1 drives down from 1.0 m: 1.0 − 0.052·n ≤ 0.5 → n = 10
    // (d = 0.48), while D2 still serves: −g and D1 loses the task.
    let text = format!(
        r#"
name = "shared"
max_duration_s = 60.0
{SITE_8X6}
[robot]
start_jitter = 0.0
[[robots]]
role = "bricklayer"
start = [4.45, 0.5]
heading_deg = 90.0
[[robots]]
role = "deliveryman"
start = [0.7, 1.7]
heading_deg = -90.0
[[robots]]
role = "deliveryman"
start = [1.15, 0.7]
heading_deg = 180.0
[[robots]]
role = "inspector"
start = [6.2, 3.7]
heading_deg = 90.0
[schedule]
bricks = 1
masking = false
goal_tolerance = 0.5
{}
"#,
        rewards(&[])
    );
    let mut sim = Sim::new(parse(&text), 5);
    let w = sim.wait();
    let (d1, d2) = (1, 2);
    sim.step(&[(w, STOP), (0, FULL), (0, STOP), (w, STOP)]);
    assert_eq!(sim.env.schedule(0).tasks[DELIVER].holders, 2);
    close(sim.term(d2, "goal"), 0.75, TOL, "D2 +f (nobody serving there yet)");
    // D2 did not move closer: no r^o. D1 moved closer to a goal D2 holds: −0.05.
    assert_eq!(sim.term(d2, "same_goal"), 0.0);
    close(sim.term(d1, "same_goal"), -0.05, TOL, "r^o step 1");
    for step in 2..=10 {
        sim.step(&[(w, STOP), (w, FULL), (w, STOP), (w, STOP)]);
        close(sim.term(d1, "same_goal"), -0.05, TOL, &format!("r^o step {step}"));
        if step < 10 {
            assert_eq!(sim.term(d1, "goal"), 0.0, "no arrival at step {step}");
        }
    }
    assert!(matches!(sim.env.robot(0, d2).phase, Phase::Serving(_)));
    close(sim.term(d1, "goal"), -0.5, TOL, "D1 −g at an occupied goal (step 10)");
    assert_eq!(sim.env.robot(0, d1).task, None);
    assert_eq!(sim.env.robot(0, d1).phase, Phase::Idle);
    assert_eq!(sim.env.schedule(0).tasks[DELIVER].holders, 1);
}

#[test]
fn paper_mode_turns_to_the_goal_and_scales_speed() {
    // Paper mode: v = 0.26 · (a + 1) / 2; a = 0 → 0.13 m/s → 0.026 m per step, heading set to
    // the goal (P is straight below the deliveryman, −90°) whatever the start heading.
    let text =
        far(60.0, "", &rewards(&[]), "[action]\nmode = \"paper\"").replace("heading_deg = -90.0", "heading_deg = 45.0");
    let scenario = parse(&text);
    assert_eq!(scenario.action.mode, ActionMode::Paper);
    let mut sim = Sim::new(scenario, 1);
    let w = sim.wait();
    sim.step(&[(w, STOP), (0, [0.0, 0.0]), (w, STOP)]);
    // The deliveryman took the task this step and drove; the two without a goal cannot move.
    assert_eq!(&sim.buf.steered[..3], [0, 1, 0]);
    close(sim.term(D, "heading"), 0.026, TOL, "r^h at a = 0");
    close(sim.env.robot(0, D).heading, -std::f32::consts::FRAC_PI_2, 1e-4, "heading turned to the goal");
    close(sim.env.robot(0, D).pos.x, 0.7, 1e-4, "straight down");
    // a = −1: v = 0; a = 1: v = 0.26 → 0.052.
    sim.step(&[(w, STOP), (w, [-1.0, 0.0]), (w, STOP)]);
    close(sim.term(D, "heading"), 0.0, TOL, "r^h at a = −1");
    sim.step(&[(w, STOP), (w, [1.0, 0.0]), (w, STOP)]);
    close(sim.term(D, "heading"), STEP_M, TOL, "r^h at a = 1");
}

/// Metres inside a moving obstacle's lane along the steepest descent of Φ's distance field to
/// `goal` from `from` on `site-large` with `rewards.lane_cost` at `lane_cost`, and the descent's
/// length.
fn lane_metres_down_the_field(lane_cost: f32, from: Vector, goal: Vector) -> (f32, f32) {
    let mut scenario = Scenario::embedded("site-large").expect("embedded");
    scenario.rewards.lane_cost = lane_cost;
    let site = Site::new(scenario).expect("site");
    let grid = &site.grid;
    let mut field = grid.new_field();
    grid.fill_field(goal, &mut field, &mut grid.new_field_scratch());
    let (step, mut p, mut in_lane, mut length) = (0.02, from, 0.0, 0.0);
    for _ in 0..5_000 {
        if (goal - p).length() < 0.15 {
            return (in_lane, length);
        }
        let next = (0..32)
            .map(|k| {
                let a = k as f32 * std::f32::consts::TAU / 32.0;
                p + Vector::new(a.cos(), a.sin()) * step
            })
            .min_by(|a, b| grid.field_distance(&field, *a).total_cmp(&grid.field_distance(&field, *b)))
            .expect("32 directions");
        if site.in_lane(0.5 * (p + next)) {
            in_lane += step;
        }
        length += step;
        p = next;
    }
    panic!("the descent from {from:?} did not reach {goal:?} (lane cost {lane_cost}); it stands at {p:?}");
}

#[test]
fn a_lane_cost_bends_the_potentials_path_around_a_moving_obstacles_lane() {
    // A deliveryman in the north of site-large's material area on its way to the execution
    // area: the shortest way runs along the worker's loop past its south-west corner; the way
    // south of the loop is little longer.
    let (from, goal) = (Vector::new(1.2, 4.6), Vector::new(6.0, 2.0));
    let (plain_lane, plain_len) = lane_metres_down_the_field(0.0, from, goal);
    let (dear_lane, dear_len) = lane_metres_down_the_field(1.0, from, goal);
    assert!(plain_lane > 1.0, "without a lane cost the path runs {plain_lane} m in the lane");
    assert!(
        dear_lane < 0.5 * plain_lane,
        "with a lane cost of 1 the path runs {dear_lane} m in the lane, against {plain_lane} m without"
    );
    assert!(dear_len < plain_len + 1.0, "the way around is {dear_len} m against {plain_len} m");
}
