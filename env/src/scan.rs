//! The 2-D laser scanner: `rays` rays over a field of view, cast with parry2d against the walls,
//! static obstacles, moving obstacles and the other robots.
//!
//! Each environment's shapes are few, so every ray is tested against every shape directly (no
//! acceleration structure to build or update), after two cheap culls per shape: shapes whose
//! bounding circle lies beyond `max_range` are skipped, and rays outside the angle the bounding
//! circle subtends skip the exact parry cast. Walls are parry half-spaces, so a ray is cast only
//! toward walls it points at.

use parry2d::query::{Ray, RayCast};
use parry2d::shape::{Ball, Cuboid, HalfSpace};
use rapier2d::math::{Pose, Vector};

use crate::config::{ScanConfig, Scenario};

/// A shape the scanner sees.
#[derive(Debug, Clone, Copy)]
pub enum ScanGeom {
    /// A disc.
    Ball(Ball),
    /// A box.
    Cuboid(Cuboid),
    /// A wall: everything behind the line through `pose` whose inward normal is the shape's normal.
    Wall(HalfSpace),
}

/// A shape with its pose and bounding circle, in site coordinates.
#[derive(Debug, Clone, Copy)]
pub struct ScanShape {
    /// The geometry.
    pub geom: ScanGeom,
    /// Its pose.
    pub pose: Pose,
    /// Radius of its bounding circle around `pose.translation` (unused for walls).
    pub bound: f32,
}

impl ScanShape {
    /// A disc of radius `r` at `center`.
    pub fn ball(center: Vector, r: f32) -> Self {
        Self { geom: ScanGeom::Ball(Ball::new(r)), pose: Pose::from_translation(center), bound: r }
    }

    /// A box of half extents `half` at `pose`.
    pub fn cuboid(pose: Pose, half: Vector) -> Self {
        Self { geom: ScanGeom::Cuboid(Cuboid::new(half)), pose, bound: half.length() }
    }

    /// A wall through `point` whose normal `inward` points into the site.
    pub fn wall(point: Vector, inward: Vector) -> Self {
        Self { geom: ScanGeom::Wall(HalfSpace::new(inward)), pose: Pose::from_translation(point), bound: f32::INFINITY }
    }
}

/// The scanner model shared by every robot of a scenario, with the static shapes of its site.
#[derive(Debug, Clone)]
pub struct Scanner {
    /// Unit ray directions in the robot frame.
    dirs: Vec<Vector>,
    /// Largest range, metres.
    pub max_range: f32,
    /// Walls and static obstacles.
    pub statics: Vec<ScanShape>,
}

impl Scanner {
    /// The scanner of a scenario (no rays when the scanner is off).
    pub fn new(scenario: &Scenario) -> Self {
        let ScanConfig { enabled, rays, fov_deg, max_range } = scenario.scan;
        let n = if enabled { rays as usize } else { 0 };
        let fov = fov_deg.to_radians();
        let full = (fov_deg - 360.0).abs() < 1e-3;
        let dirs = (0..n)
            .map(|j| {
                let a = if full {
                    j as f32 * fov / n as f32
                } else if n == 1 {
                    0.0
                } else {
                    -0.5 * fov + j as f32 * fov / (n - 1) as f32
                };
                Vector::new(a.cos(), a.sin())
            })
            .collect();
        let s = &scenario.site;
        let mut statics = vec![
            ScanShape::wall(Vector::new(0.0, 0.0), Vector::new(1.0, 0.0)),
            ScanShape::wall(Vector::new(s.width, 0.0), Vector::new(-1.0, 0.0)),
            ScanShape::wall(Vector::new(0.0, 0.0), Vector::new(0.0, 1.0)),
            ScanShape::wall(Vector::new(0.0, s.height), Vector::new(0.0, -1.0)),
        ];
        for o in &s.obstacles {
            let c = Vector::new(o.center[0], o.center[1]);
            statics.push(match (o.size, o.radius) {
                (Some(sz), _) => ScanShape::cuboid(Pose::from_translation(c), Vector::new(0.5 * sz[0], 0.5 * sz[1])),
                (None, Some(r)) => ScanShape::ball(c, r),
                (None, None) => unreachable!("validated: every obstacle has a shape"),
            });
        }
        Self { dirs, max_range, statics }
    }

    /// Number of rays.
    pub fn rays(&self) -> usize {
        self.dirs.len()
    }

    /// Casts every ray from `origin` at `heading` against the static shapes and the `dynamic` ones
    /// except `dynamic[skip]` (the scanning robot itself); writes each ray's distance in metres
    /// (capped at `max_range`) into `out` and returns the smallest.
    /// `dirs` is scratch of `rays()` elements for the rays' directions in site coordinates.
    pub fn cast(
        &self,
        origin: Vector,
        heading: f32,
        dynamic: &[ScanShape],
        skip: usize,
        dirs: &mut [Vector],
        out: &mut [f32],
    ) -> f32 {
        let (s, c) = heading.sin_cos();
        self.cast_facing(origin, Vector::new(c, s), dynamic, skip, dirs, out)
    }

    /// [`Scanner::cast`] with the heading given as a unit vector.
    pub fn cast_facing(
        &self,
        origin: Vector,
        facing: Vector,
        dynamic: &[ScanShape],
        skip: usize,
        dirs: &mut [Vector],
        out: &mut [f32],
    ) -> f32 {
        let (c, s) = (facing.x, facing.y);
        let range = self.max_range;
        out.fill(range);
        for (d, local) in dirs.iter_mut().zip(&self.dirs) {
            *d = Vector::new(c * local.x - s * local.y, s * local.x + c * local.y);
        }
        let dirs = &dirs[..self.dirs.len()];
        let others = dynamic.iter().enumerate().filter(|(k, _)| *k != skip).map(|(_, d)| d);
        for shape in self.statics.iter().chain(others) {
            let rel = shape.pose.translation - origin;
            if let ScanGeom::Wall(h) = &shape.geom {
                // Distance from the robot to the wall line; rays pointing away never hit it.
                let inside = -rel.dot(h.normal);
                if inside > range {
                    continue;
                }
                for (j, &dir) in dirs.iter().enumerate() {
                    if dir.dot(h.normal) >= 0.0 {
                        continue;
                    }
                    if let Some(t) = h.cast_ray(&shape.pose, &Ray::new(origin, dir), out[j], true) {
                        out[j] = t;
                    }
                }
                continue;
            }
            let dist = rel.length();
            if dist - shape.bound > range {
                continue;
            }
            // Rays outside the cone the bounding circle subtends cannot hit the shape.
            let (unit, cos_cone) = if dist > shape.bound {
                (rel / dist, (1.0 - (shape.bound / dist).powi(2)).max(0.0).sqrt())
            } else {
                (Vector::ZERO, -2.0)
            };
            for (j, &dir) in dirs.iter().enumerate() {
                if dir.dot(unit) < cos_cone {
                    continue;
                }
                let ray = Ray::new(origin, dir);
                let hit = match &shape.geom {
                    ScanGeom::Ball(b) => b.cast_ray(&shape.pose, &ray, out[j], true),
                    ScanGeom::Cuboid(b) => b.cast_ray(&shape.pose, &ray, out[j], true),
                    ScanGeom::Wall(_) => None,
                };
                if let Some(t) = hit {
                    out[j] = t;
                }
            }
        }
        out.iter().copied().fold(range, f32::min)
    }
}
