//! The rapier2d world that simulates every environment of a [`crate::VecEnv`] at once.
//!
//! Rapier's fixed cost per world step (pipeline set-up, island bookkeeping, broad-phase update)
//! is paid once for the whole batch: each environment is laid out at its own offset in one world,
//! far enough from its neighbours that their bodies never meet. Robots are dynamic discs whose
//! velocity is set every step from the drive command (the solver keeps them out of walls and each
//! other); walls and static obstacles are parentless colliders; moving obstacles are
//! position-based kinematic bodies. Contacts are reported by rapier's collision events.

use std::sync::Mutex;

use rapier2d::prelude::*;

use crate::config::Scenario;

/// Thickness of the site walls, metres.
pub const WALL_THICKNESS: f32 = 0.2;
/// Gap between neighbouring environments in the shared world, metres.
const ENV_GAP: f32 = 2.0;

/// What a collider is, for collision accounting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum BodyKind {
    /// A robot.
    Robot = 0,
    /// A site wall.
    Wall = 1,
    /// A static obstacle.
    Obstacle = 2,
    /// A moving obstacle.
    Moving = 3,
}

impl BodyKind {
    fn from_u8(v: u8) -> Self {
        match v {
            0 => BodyKind::Robot,
            1 => BodyKind::Wall,
            2 => BodyKind::Obstacle,
            _ => BodyKind::Moving,
        }
    }
}

/// A collider's identity, packed into rapier's `user_data`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tag {
    /// What it is.
    pub kind: BodyKind,
    /// Which environment.
    pub env: u32,
    /// Index among its kind in that environment.
    pub index: u32,
}

impl Tag {
    fn pack(self) -> u128 {
        ((self.kind as u128) << 64) | ((self.env as u128) << 32) | self.index as u128
    }
    fn unpack(v: u128) -> Self {
        Tag { kind: BodyKind::from_u8((v >> 64) as u8), env: (v >> 32) as u32, index: v as u32 }
    }
}

/// Collects the pairs involving a robot whose contact (within rapier's prediction distance)
/// started or stopped during a step.
#[derive(Default)]
struct Collector {
    events: Mutex<Vec<(bool, ColliderHandle, ColliderHandle)>>,
}

impl EventHandler for Collector {
    fn handle_collision_event(
        &self,
        _: &RigidBodySet,
        _: &ColliderSet,
        event: CollisionEvent,
        _: Option<&ContactPair>,
    ) {
        let e = match event {
            CollisionEvent::Started(a, b, _) => (true, a, b),
            CollisionEvent::Stopped(a, b, _) => (false, a, b),
        };
        self.events.lock().unwrap_or_else(|p| p.into_inner()).push(e);
    }

    fn handle_contact_force_event(&self, _: Real, _: &RigidBodySet, _: &ColliderSet, _: &ContactPair, _: Real) {}

    fn handle_soft_body_tear_event(&self, _: &SoftBodySet, _: &SoftBodyTearEvent) {}
}

/// A pair rapier reports in contact: within its prediction distance, touching or not.
struct NearPair {
    a: ColliderHandle,
    b: ColliderHandle,
    tags: (Tag, Tag),
    touching: bool,
}

/// Two shapes this close (metres) touch: a collision. The solver's speculative contacts stop
/// bodies within about a millimetre of each other, so this allows for it.
const TOUCH: f32 = 5e-3;
/// A touching pair must separate by this much before a new touch counts again (hysteresis, so a
/// robot pressing on a wall is one collision, not one per step).
const RELEASE: f32 = 0.02;

/// The shared world.
pub struct Physics {
    world: PhysicsWorld,
    robots: Vec<RigidBodyHandle>,
    movers: Vec<RigidBodyHandle>,
    origins: Vec<Vector>,
    n_robots: usize,
    n_movers: usize,
    collector: Collector,
    near: Vec<NearPair>,
}

impl Physics {
    /// Builds `num_envs` copies of the scenario's site in one world.
    pub fn new(scenario: &Scenario, num_envs: usize) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = scenario.dt;
        world.integration_parameters.num_solver_iterations = 1;
        let s = &scenario.site;
        let cols = (num_envs as f32).sqrt().ceil().max(1.0) as usize;
        let n_robots = scenario.robots.len();
        let n_movers = s.moving_obstacles.len();
        let mut robots = Vec::with_capacity(num_envs * n_robots);
        let mut movers = Vec::with_capacity(num_envs * n_movers);
        let mut origins = Vec::with_capacity(num_envs);
        let t = WALL_THICKNESS;
        for e in 0..num_envs {
            let origin = Vector::new((e % cols) as f32 * (s.width + ENV_GAP), (e / cols) as f32 * (s.height + ENV_GAP));
            origins.push(origin);
            let tag = |kind, index| Tag { kind, env: e as u32, index }.pack();
            let walls = [
                (Vector::new(-0.5 * t, 0.5 * s.height), Vector::new(0.5 * t, 0.5 * s.height + t)),
                (Vector::new(s.width + 0.5 * t, 0.5 * s.height), Vector::new(0.5 * t, 0.5 * s.height + t)),
                (Vector::new(0.5 * s.width, -0.5 * t), Vector::new(0.5 * s.width + t, 0.5 * t)),
                (Vector::new(0.5 * s.width, s.height + 0.5 * t), Vector::new(0.5 * s.width + t, 0.5 * t)),
            ];
            for (i, (c, h)) in walls.into_iter().enumerate() {
                let col =
                    ColliderBuilder::cuboid(h.x, h.y).translation(origin + c).user_data(tag(BodyKind::Wall, i as u32));
                world.colliders.insert(col);
            }
            for (i, o) in s.obstacles.iter().enumerate() {
                let b = match (o.size, o.radius) {
                    (Some(sz), _) => ColliderBuilder::cuboid(0.5 * sz[0], 0.5 * sz[1]),
                    (None, Some(r)) => ColliderBuilder::ball(r),
                    (None, None) => unreachable!("validated: every obstacle has a shape"),
                };
                let col = b
                    .translation(origin + Vector::new(o.center[0], o.center[1]))
                    .user_data(tag(BodyKind::Obstacle, i as u32));
                world.colliders.insert(col);
            }
            for (i, m) in s.moving_obstacles.iter().enumerate() {
                let body = RigidBodyBuilder::kinematic_position_based()
                    .translation(origin + Vector::new(m.waypoints[0][0], m.waypoints[0][1]))
                    .soft_ccd_prediction(2.0 * m.speed * scenario.dt)
                    .build();
                let h = world.bodies.insert(body);
                let b = match (m.size, m.radius) {
                    (Some(sz), _) => ColliderBuilder::cuboid(0.5 * sz[0], 0.5 * sz[1]),
                    (None, Some(r)) => ColliderBuilder::ball(r),
                    (None, None) => unreachable!("validated: every moving obstacle has a shape"),
                };
                world.colliders.insert_with_parent(
                    b.user_data(tag(BodyKind::Moving, i as u32)).build(),
                    h,
                    &mut world.bodies,
                );
                movers.push(h);
            }
            for (i, rc) in scenario.robots.iter().enumerate() {
                // Soft CCD predicts contacts a full step ahead, so the solver stops robots at
                // the touch instead of letting them sink into each other for a step.
                let body = RigidBodyBuilder::dynamic()
                    .translation(origin + Vector::new(rc.start[0], rc.start[1]))
                    .can_sleep(false)
                    .soft_ccd_prediction(2.0 * scenario.robot.max_speed * scenario.dt)
                    .build();
                let h = world.bodies.insert(body);
                let col = ColliderBuilder::ball(scenario.robot.radius)
                    .density(1.0)
                    .friction(0.0)
                    .restitution(0.0)
                    .active_events(ActiveEvents::COLLISION_EVENTS)
                    .user_data(tag(BodyKind::Robot, i as u32))
                    .build();
                world.colliders.insert_with_parent(col, h, &mut world.bodies);
                robots.push(h);
            }
        }
        let near = Vec::with_capacity(8 * num_envs * (n_robots + n_movers));
        Self { world, robots, movers, origins, n_robots, n_movers, collector: Collector::default(), near }
    }

    /// Commands robot `i` of env `e`: forward speed `v` along `heading`, turn rate `w`.
    /// With `set_heading`, the body is first turned to `heading` (the paper's automatic heading).
    pub fn drive(&mut self, e: usize, i: usize, heading: f32, v: f32, w: f32, set_heading: bool) {
        let body = &mut self.world.bodies[self.robots[e * self.n_robots + i]];
        if set_heading {
            body.set_rotation(Rotation::new(heading), false);
        }
        body.set_linvel(Vector::new(heading.cos(), heading.sin()) * v, true);
        body.set_angvel(w, true);
    }

    /// Places robot `i` of env `e` at a site-local pose, at rest.
    pub fn place_robot(&mut self, e: usize, i: usize, pos: Vector, heading: f32) {
        let origin = self.origins[e];
        let body = &mut self.world.bodies[self.robots[e * self.n_robots + i]];
        body.set_position(Pose::new(origin + pos, heading), true);
        body.set_linvel(Vector::ZERO, true);
        body.set_angvel(0.0, true);
    }

    /// Moves moving obstacle `m` of env `e` to a site-local pose by the end of the next step.
    pub fn move_mover(&mut self, e: usize, m: usize, pos: Vector, heading: f32, teleport: bool) {
        let origin = self.origins[e];
        let body = &mut self.world.bodies[self.movers[e * self.n_movers + m]];
        let pose = Pose::new(origin + pos, heading);
        if teleport {
            body.set_position(pose, true);
        }
        body.set_next_kinematic_position(pose);
    }

    /// Site-local pose `(position, heading)` of robot `i` of env `e`.
    pub fn robot_pose(&self, e: usize, i: usize) -> (Vector, f32) {
        let (pos, heading, _) = self.robot_pose_facing(e, i);
        (pos, heading)
    }

    /// Like [`Physics::robot_pose`], with the heading also as a unit vector (no trigonometry).
    pub fn robot_pose_facing(&self, e: usize, i: usize) -> (Vector, f32, Vector) {
        let body = &self.world.bodies[self.robots[e * self.n_robots + i]];
        let rot = body.rotation();
        (body.translation() - self.origins[e], rot.angle(), Vector::new(rot.cos(), rot.sin()))
    }

    /// Advances the whole world by one step and appends each collision that started, as
    /// `(env, robot, other kind, other index)`, to `contacts`; a robot–robot collision is listed
    /// once for each robot.
    ///
    /// Rapier's collision events bracket the time two colliders are within its prediction
    /// distance; among those pairs, a collision starts when their distance after the step (a
    /// parry distance query) falls to [`TOUCH`].
    pub fn step(&mut self, contacts: &mut Vec<(u32, u32, BodyKind, u32)>) {
        self.world.step_with_events(&(), &self.collector);
        let mut events = self.collector.events.lock().unwrap_or_else(|p| p.into_inner());
        for (started, a, b) in events.drain(..) {
            if started {
                let (Some(ca), Some(cb)) = (self.world.colliders.get(a), self.world.colliders.get(b)) else { continue };
                let tags = (Tag::unpack(ca.user_data), Tag::unpack(cb.user_data));
                if tags.0.kind == BodyKind::Robot || tags.1.kind == BodyKind::Robot {
                    self.near.push(NearPair { a, b, tags, touching: false });
                }
            } else if let Some(k) = self.near.iter().position(|p| (p.a, p.b) == (a, b) || (p.a, p.b) == (b, a)) {
                self.near.swap_remove(k);
            }
        }
        drop(events);
        for pair in &mut self.near {
            // The narrow phase ran before this step's motion; measure the gap where the bodies
            // are now.
            let (Some(ca), Some(cb)) = (self.world.colliders.get(pair.a), self.world.colliders.get(pair.b)) else {
                continue;
            };
            let dist = parry2d::query::distance(ca.position(), ca.shape(), cb.position(), cb.shape())
                .map_or(f32::INFINITY, |d| d.distance);
            let touching = dist <= if pair.touching { RELEASE } else { TOUCH };
            if touching && !pair.touching {
                let (ta, tb) = pair.tags;
                if ta.kind == BodyKind::Robot {
                    contacts.push((ta.env, ta.index, tb.kind, tb.index));
                }
                if tb.kind == BodyKind::Robot {
                    contacts.push((tb.env, tb.index, ta.kind, ta.index));
                }
            }
            pair.touching = touching;
        }
    }
}
