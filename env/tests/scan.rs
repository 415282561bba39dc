//! Laser scan distances against known geometry: through the environment's observation and with
//! `Scanner::cast` directly; and r^ob from the scan's clearance.

mod common;

use common::*;
use rapier2d::math::Pose;
use sitecrew_env::Vector;
use sitecrew_env::scan::{ScanShape, Scanner};
use std::f32::consts::{FRAC_PI_2, FRAC_PI_4};

const TOL: f32 = 1e-4;

/// 24 rays over 360°, 3.5 m range; ray j points at 15°·j from the heading.
/// A 1 × 1 m box at (3, 3) (faces x = 2.5 and 3.5, y = 2.5 and 3.5), a disc of radius 0.3 at
/// (1.5, 4.5). Robots: 0 at (1.5, 3) facing +x, 1 at (1.5, 1.5) facing +y, 2 at (6, 5) facing +x.
fn scan_site(extra_rewards: &[(&str, f32)], robot0: [f32; 2]) -> String {
    format!(
        r#"
name = "scan"
max_duration_s = 60.0
{SITE_8X6}
[[site.obstacles]]
center = [3.0, 3.0]
size = [1.0, 1.0]
[[site.obstacles]]
center = [1.5, 4.5]
radius = 0.3
[robot]
start_jitter = 0.0
[[robots]]
role = "bricklayer"
start = [{:?}, {:?}]
heading_deg = 0.0
[[robots]]
role = "deliveryman"
start = [1.5, 1.5]
heading_deg = 90.0
[[robots]]
role = "inspector"
start = [6.0, 5.0]
heading_deg = 0.0
[schedule]
bricks = 1
[scan]
enabled = true
rays = 24
fov_deg = 360.0
max_range = 3.5
{}
"#,
        robot0[0],
        robot0[1],
        rewards(extra_rewards)
    )
}

#[test]
fn observation_rays_match_known_geometry() {
    let sim = Sim::new(parse(&scan_site(&[], [1.5, 3.0])), 1);
    let rays = sim.env.site().obs.rays;
    assert_eq!(rays, 24);
    let r = 3.5;
    let cases: &[(usize, usize, f32, &str)] = &[
        // Robot 0 at (1.5, 3) facing +x.
        (0, 0, 1.0, "0°: box face x = 2.5, 2.5 − 1.5 = 1.0"),
        (0, 1, 1.0 / 15f32.to_radians().cos(), "15°: box face at 1.0 / cos 15° = 1.0353 (y = 3.27 < 3.5)"),
        (0, 3, r, "45°: passes above the box (y = 4.0 at x = 2.5), top wall 4.24 m > range"),
        (0, 6, 1.2, "90°: disc bottom at y = 4.5 − 0.3 = 4.2, 4.2 − 3 = 1.2"),
        (0, 12, 1.5, "180°: left wall x = 0"),
        (0, 18, 1.3, "270°: robot 1's disc top at y = 1.5 + 0.2 = 1.7, 3 − 1.7 = 1.3"),
        // Robot 1 at (1.5, 1.5) facing +y: ray 0 points up, ray 6 left, ray 12 down, ray 18 right.
        (1, 0, 1.3, "up: robot 0's disc bottom at y = 2.8"),
        (1, 6, 1.5, "left wall"),
        (1, 12, 1.5, "bottom wall"),
        (1, 18, r, "right wall 6.5 m away: capped at range"),
        // Robot 2 at (6, 5) facing +x.
        (2, 0, 2.0, "right wall at x = 8"),
        (2, 6, 1.0, "top wall at y = 6"),
    ];
    for &(a, j, want, why) in cases {
        close(sim.obs(a)[j], want / r, TOL, &format!("robot {a} ray {j} ({why})"));
    }
    // Every reading is normalized into [0, 1].
    for a in 0..3 {
        assert!(sim.obs(a)[..rays].iter().all(|&x| (0.0..=1.0).contains(&x)));
    }
}

#[test]
fn obstacle_reward_from_scan_clearance() {
    // Robot 0 0.3 m from the left wall (at (0.3, 3)): smallest reading 0.3 (ray 12), clearance
    // 0.3 − 0.2 = 0.1; r^ob = −0.1 · (1 − 0.1 / 0.2) = −0.05. Robot 2 is ≥ 1.0 m from everything:
    // clearance ≥ 0.8 > 0.2, r^ob = 0.
    let mut sim = Sim::new(parse(&scan_site(&[("obstacle", 0.1), ("obstacle_distance", 0.2)], [0.3, 3.0])), 1);
    close(sim.obs(0)[12], 0.3 / 3.5, TOL, "ray 12");
    let w = sim.wait();
    sim.step(&[(w, [0.0, 0.0]), (w, [0.0, 0.0]), (w, [0.0, 0.0])]);
    close(sim.env.robot(0, 0).clearance, 0.1, TOL, "clearance");
    close(sim.term(0, "obstacle"), -0.05, TOL, "r^ob at half the distance");
    assert_eq!(sim.term(2, "obstacle"), 0.0);
    // Robot 1 at (1.5, 1.5): the nearest thing is the box corner (2.5, 2.5), √2 m away: r^ob = 0.
    assert_eq!(sim.term(1, "obstacle"), 0.0);
}

/// A scanner over an 8 × 6 m walled site with no obstacles.
fn scanner(rays: u32, fov_deg: f32, max_range: f32) -> Scanner {
    let text = format!(
        r#"
name = "scanner"
max_duration_s = 60.0
{SITE_8X6}
[[robots]]
role = "bricklayer"
start = [2.0, 1.0]
[[robots]]
role = "deliveryman"
start = [4.0, 4.0]
[[robots]]
role = "inspector"
start = [6.0, 3.0]
[schedule]
bricks = 1
[scan]
rays = {rays}
fov_deg = {fov_deg:?}
max_range = {max_range:?}
"#
    );
    Scanner::new(&parse(&text))
}

/// `Scanner::cast` with its direction scratch allocated here.
fn cast(s: &Scanner, origin: Vector, heading: f32, dynamic: &[ScanShape], skip: usize, out: &mut [f32]) -> f32 {
    let mut dirs = vec![Vector::ZERO; s.rays()];
    s.cast(origin, heading, dynamic, skip, &mut dirs, out)
}

#[test]
fn cast_against_walls_with_range_cap() {
    // 4 rays at 0°, 90°, 180°, 270° from (2, 1): walls at 6, 5, 2, 1 m; range 3.5 caps the first two.
    let s = scanner(4, 360.0, 3.5);
    assert_eq!(s.rays(), 4);
    let mut out = [0.0; 4];
    let min = cast(&s, Vector::new(2.0, 1.0), 0.0, &[], 0, &mut out);
    for (got, want) in out.iter().zip([3.5, 3.5, 2.0, 1.0]) {
        close(*got, want, TOL, "wall distance");
    }
    close(min, 1.0, TOL, "smallest reading");
    // A long range sees every wall.
    let s = scanner(4, 360.0, 10.0);
    cast(&s, Vector::new(2.0, 1.0), 0.0, &[], 0, &mut out);
    for (got, want) in out.iter().zip([6.0, 5.0, 2.0, 1.0]) {
        close(*got, want, TOL, "wall distance, 10 m range");
    }
    // Heading 90°: ray 0 points up (5 m), ray 1 left (2 m), ray 2 down (1 m), ray 3 right (6 m).
    cast(&s, Vector::new(2.0, 1.0), FRAC_PI_2, &[], 0, &mut out);
    for (got, want) in out.iter().zip([5.0, 2.0, 1.0, 6.0]) {
        close(*got, want, TOL, "wall distance, heading 90°");
    }
}

#[test]
fn cast_against_dynamic_shapes_skips_self() {
    let s = scanner(4, 360.0, 3.5);
    let origin = Vector::new(2.0, 3.0);
    let me = ScanShape::ball(origin, 0.2);
    // A disc of radius 0.5 at (3, 3): ray 0 hits at x = 2.5, 0.5 m.
    // A box of half extents (0.5, 0.5) rotated 45° at (2, 1.0): its top corner at
    // y = 1.0 + 0.5·√2 = 1.7071, so ray 3 (down) hits at 3 − 1.7071 = 1.2929.
    let boxed = ScanShape::cuboid(Pose::new(Vector::new(2.0, 1.0), FRAC_PI_4), Vector::new(0.5, 0.5));
    let shapes = [me, ScanShape::ball(Vector::new(3.0, 3.0), 0.5), boxed];
    let mut out = [0.0; 4];
    let min = cast(&s, origin, 0.0, &shapes, 0, &mut out);
    // Up: top wall 3 m; left: left wall 2 m.
    for (got, want) in out.iter().zip([0.5, 3.0, 2.0, 3.0 - (1.0 + 0.5 * std::f32::consts::SQRT_2)]) {
        close(*got, want, TOL, "dynamic shapes");
    }
    close(min, 0.5, TOL, "smallest reading");
    // Without skipping its own disc the scanner sits inside a solid disc: every ray reads 0.
    cast(&s, origin, 0.0, &shapes, usize::MAX, &mut out);
    assert!(out.iter().all(|&d| d.abs() < TOL), "{out:?}");
    // A disc beyond the range is not seen: ray 0 reads the range.
    let far = [me, ScanShape::ball(Vector::new(6.0, 3.0), 0.3)];
    cast(&s, origin, 0.0, &far, 0, &mut out);
    close(out[0], 3.5, TOL, "disc 3.7 m away, range 3.5");
}

#[test]
fn partial_field_of_view_spans_edge_to_edge() {
    // fov 180°, 3 rays: −90°, 0°, +90° from the heading. From (2, 1) facing +x: down 1 m,
    // right 6 m, up 5 m.
    let s = scanner(3, 180.0, 10.0);
    let mut out = [0.0; 3];
    cast(&s, Vector::new(2.0, 1.0), 0.0, &[], 0, &mut out);
    for (got, want) in out.iter().zip([1.0, 6.0, 5.0]) {
        close(*got, want, TOL, "fov 180");
    }
    // fov 90°, 2 rays: −45° and +45°. Facing +x from (2, 1): down-right hits y = 0 at √2 m;
    // up-right hits y = 6 at 5·√2 = 7.07 m.
    let s = scanner(2, 90.0, 10.0);
    let mut out = [0.0; 2];
    cast(&s, Vector::new(2.0, 1.0), 0.0, &[], 0, &mut out);
    close(out[0], std::f32::consts::SQRT_2, TOL, "−45°");
    close(out[1], 5.0 * std::f32::consts::SQRT_2, TOL, "+45°");
}
