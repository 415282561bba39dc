//! The protective stop: a safety layer under every policy, learned or not.
//!
//! Robots on real sites carry a safety-rated scanner whose protective field stops the drive when
//! something is too close (ISO 3691-4 for driverless industrial trucks); in safe RL this is a
//! shield between the policy and the plant. Here: once a robot is within `field` metres of a
//! wall, a static obstacle, a moving obstacle or another robot, a drive command that would bring
//! it closer still is replaced by a stop. Turning in place is always allowed (the robots are
//! discs), and so is driving along or away from what is near. The layer cannot keep a moving
//! obstacle from walking into a robot that stands still: getting out of its way stays the
//! policy's job.
//!
//! Receives the scan shapes the simulator already keeps (statics, robots and moving obstacles
//! where they are at the start of the step; no dynamic shapes for a stop that sees only the
//! site's map, `collision.protective_stop_for = "site"`) and one robot's pose and command;
//! produces whether the command is stopped.
//!
//! The lane gate (`collision.lane_gate`) is the other half: where sites keep forklift aisles,
//! people and vehicles cross them at a gap in the traffic, not into it. A robot outside a moving
//! obstacle's lane ([`Site::in_lane`]) steps into it only if the obstacle, keeping to its loop,
//! will not come within the lane's half width of the robot's crossing point (the point of the
//! loop nearest to where the step ends) within `lane_gate` times the time a robot at full speed
//! needs to cross the lane; otherwise the step is replaced by a stop. A robot inside a lane is
//! never held, so the gate cannot stop one in an obstacle's way; when to cross stays the gate's
//! and what to do meanwhile the policy's. Receives the site, the movers' arc lengths and one
//! robot's step; produces whether the step is held.

use parry2d::query::PointQuery;
use rapier2d::math::Vector;

use crate::scan::{ScanGeom, ScanShape};
use crate::vec_env::Site;

/// Clearance of a disc of `radius` at `p`: its distance to the nearest shape of `statics` and of
/// `dynamic` except `dynamic[skip]` (the robot itself), 0 when it overlaps one. Shapes farther
/// than `horizon` beyond the disc are skipped (the result is then at least `horizon`).
pub fn clearance(
    statics: &[ScanShape],
    dynamic: &[ScanShape],
    skip: usize,
    p: Vector,
    radius: f32,
    horizon: f32,
) -> f32 {
    let others = dynamic.iter().enumerate().filter(|(k, _)| *k != skip).map(|(_, s)| s);
    let mut best = horizon;
    for shape in statics.iter().chain(others) {
        let d = match &shape.geom {
            ScanGeom::Wall(h) => h.distance_to_point(&shape.pose, p, true),
            ScanGeom::Ball(b) => {
                if (shape.pose.translation - p).length() - shape.bound - radius > best {
                    continue;
                }
                b.distance_to_point(&shape.pose, p, true)
            }
            ScanGeom::Cuboid(c) => {
                if (shape.pose.translation - p).length() - shape.bound - radius > best {
                    continue;
                }
                c.distance_to_point(&shape.pose, p, true)
            }
        };
        best = best.min((d - radius).max(0.0));
    }
    best
}

/// Whether the protective stop replaces a drive of `travel` metres along unit vector `dir` from
/// `pos` by a stop: the robot would end this step within `field` metres of something, and closer
/// to it than it is now.
#[allow(clippy::too_many_arguments)]
pub fn stops(
    statics: &[ScanShape],
    dynamic: &[ScanShape],
    skip: usize,
    pos: Vector,
    dir: Vector,
    travel: f32,
    radius: f32,
    field: f32,
) -> bool {
    if field <= 0.0 || travel <= 0.0 {
        return false;
    }
    let horizon = field + travel;
    let next = clearance(statics, dynamic, skip, pos + dir * travel, radius, horizon);
    if next >= field {
        return false;
    }
    next < clearance(statics, dynamic, skip, pos, radius, horizon)
}

/// Whether the lane gate holds a robot whose step would take it from `from` to `to`, the moving
/// obstacles at arc lengths `movers` of their loops: `to` lies in an obstacle's lane and `from`
/// in none, and that obstacle comes within the lane's half width of the crossing point within
/// `collision.lane_gate` times `2 × half width / robot.max_speed`. Off at a gate of 0.
pub fn gate_holds(site: &Site, movers: &[f32], from: Vector, to: Vector) -> bool {
    let sc = &site.scenario;
    let factor = sc.collision.lane_gate;
    // A robot in any lane is never held: standing there is the danger the gate keeps it from.
    if factor <= 0.0 || sc.robot.max_speed <= 0.0 || site.in_lane(from) {
        return false;
    }
    movers.iter().enumerate().any(|(m, &s)| {
        let (reach, cross) = (site.lane_reach(m), site.lane_point(m, to));
        if (cross - to).length() >= reach {
            return false;
        }
        let horizon = factor * 2.0 * reach / sc.robot.max_speed;
        site.mover_approach_within(m, s, cross, Vector::ZERO, reach, horizon).1 < 0.0
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wall_at_x(x: f32) -> ScanShape {
        ScanShape::wall(Vector::new(x, 0.0), Vector::new(-1.0, 0.0))
    }

    #[test]
    fn stops_only_when_closing_in_within_the_field() {
        let statics = [wall_at_x(2.0)];
        let r = 0.2;
        // 1.7 m from the wall's line: 0.1 m of clearance left.
        let pos = Vector::new(1.7, 1.0);
        let toward = Vector::new(1.0, 0.0);
        assert!(stops(&statics, &[], 0, pos, toward, 0.05, r, 0.15), "closing in inside the field");
        assert!(!stops(&statics, &[], 0, pos, -toward, 0.05, r, 0.15), "driving away is free");
        assert!(!stops(&statics, &[], 0, pos, Vector::new(0.0, 1.0), 0.05, r, 0.15), "along the wall is free");
        assert!(!stops(&statics, &[], 0, Vector::new(1.0, 1.0), toward, 0.05, r, 0.15), "far from it");
        assert!(!stops(&statics, &[], 0, pos, toward, 0.05, r, 0.0), "a field of 0 is off");
    }

    #[test]
    fn other_robots_count_and_the_robot_itself_does_not() {
        let r = 0.2;
        let me = Vector::new(1.0, 1.0);
        let dynamic = [ScanShape::ball(me, r), ScanShape::ball(Vector::new(1.5, 1.0), r)];
        let toward = Vector::new(1.0, 0.0);
        // 0.1 m between the two discs.
        assert!(stops(&[], &dynamic, 0, me, toward, 0.05, r, 0.15));
        assert!(!stops(&[], &dynamic[..1], 0, me, toward, 0.05, r, 0.15), "itself is skipped");
        let c = clearance(&[], &dynamic, 0, me, r, 10.0);
        assert!((c - 0.1).abs() < 1e-5, "clearance {c}");
    }
}
