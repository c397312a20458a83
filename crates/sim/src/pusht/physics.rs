//! PushT's physics on rapier2d: a kinematic disk agent under PD control pushing a dynamic
//! T block inside four walls, with the reference's constants (REFERENCE.md section 2).
//!
//! Faithful to the reference's behaviour, not only its intent: no gravity; pymunk's
//! `damping = 0`, which keeps *no* velocity from one physics step to the next (pymunk scales
//! velocities by damping^dt), so the block moves only while it is pushed; every shape
//! frictionless (the reference assigns friction to the bodies, where pymunk ignores it;
//! [`PhysicsConfig::friction`] changes that); and setting a block state turns the body about
//! its centre of gravity.

use super::geometry::{Pose, T_COG, T_PARTS, Vec2};
use rapier2d_f64::prelude::*;

/// Physical constants.
#[derive(Clone, Debug, PartialEq)]
pub struct PhysicsConfig {
    /// Physics step, seconds.
    pub dt: f64,
    /// Physics steps per action.
    pub substeps: usize,
    /// Proportional gain of the agent's PD controller.
    pub kp: f64,
    /// Derivative gain.
    pub kv: f64,
    /// Friction coefficient of every shape (the reference's effective value is 0).
    pub friction: f64,
    /// Fraction of the block's velocity kept per second, pymunk's `damping` (0: none kept).
    pub damping: f64,
}

impl Default for PhysicsConfig {
    fn default() -> Self {
        Self {
            dt: 0.01,
            substeps: 10,
            kp: 100.0,
            kv: 20.0,
            friction: 0.0,
            damping: 0.0,
        }
    }
}

/// Agent disk radius.
pub const AGENT_RADIUS: f64 = 15.0;
/// Wall segments (endpoints) and their radius.
pub const WALLS: [[Vec2; 2]; 4] = [
    [[5.0, 506.0], [5.0, 5.0]],
    [[5.0, 5.0], [506.0, 5.0]],
    [[506.0, 5.0], [506.0, 506.0]],
    [[5.0, 506.0], [506.0, 506.0]],
];
/// Radius of the wall segments.
pub const WALL_RADIUS: f64 = 2.0;
/// Block mass.
pub const BLOCK_MASS: f64 = 1.0;
/// Moment of inertia about the centre of gravity: twice the bar's moment about the origin.
pub const BLOCK_INERTIA: f64 = 3000.0;

/// The simulated world.
pub struct Physics {
    cfg: PhysicsConfig,
    world: PhysicsWorld,
    agent: RigidBodyHandle,
    block: RigidBodyHandle,
    agent_collider: ColliderHandle,
    block_colliders: [ColliderHandle; 2],
    /// Contact points summed over the last action's substeps (all pairs).
    contact_points: usize,
    /// Whether the agent touched the block during the last action.
    agent_contact: bool,
}

fn v(p: Vec2) -> Vector {
    Vector::new(p[0], p[1])
}

impl Physics {
    /// A world with the agent at (256, 400) and the block at (256, 300), both at rest.
    pub fn new(cfg: PhysicsConfig) -> Self {
        let mut world = PhysicsWorld {
            gravity: Vector::ZERO,
            ..Default::default()
        };
        world.integration_parameters.dt = cfg.dt;
        // Tolerances scale with the typical object size; ours are ~100 world units.
        world.integration_parameters.length_unit = 100.0;
        let shape = |b: ColliderBuilder| {
            b.friction(cfg.friction)
                .friction_combine_rule(CoefficientCombineRule::Multiply)
                .restitution(0.0)
        };
        let ground = world.insert_body(RigidBodyBuilder::fixed());
        for [a, b] in WALLS {
            let c = shape(ColliderBuilder::capsule_from_endpoints(
                v(a),
                v(b),
                WALL_RADIUS,
            ));
            world.insert_collider(c, Some(ground));
        }
        let agent = world.insert_body(
            RigidBodyBuilder::kinematic_velocity_based()
                .translation(Vector::new(256.0, 400.0))
                .can_sleep(false),
        );
        let agent_collider =
            world.insert_collider(shape(ColliderBuilder::ball(AGENT_RADIUS)), Some(agent));
        let block = world.insert_body(
            RigidBodyBuilder::dynamic()
                .translation(Vector::new(256.0, 300.0))
                .additional_mass_properties(MassProperties::new(
                    v(T_COG),
                    BLOCK_MASS,
                    BLOCK_INERTIA,
                ))
                .can_sleep(false),
        );
        let block_colliders = T_PARTS.map(|part| {
            let pts: Vec<Vector> = part.iter().map(|&p| v(p)).collect();
            let c = ColliderBuilder::convex_hull(&pts).expect("the T's parts are convex");
            world.insert_collider(shape(c.density(0.0)), Some(block))
        });
        Self {
            cfg,
            world,
            agent,
            block,
            agent_collider,
            block_colliders,
            contact_points: 0,
            agent_contact: false,
        }
    }

    /// Agent centre.
    pub fn agent_pos(&self) -> Vec2 {
        let t = self.world.bodies[self.agent].translation();
        [t.x, t.y]
    }

    /// Agent velocity.
    pub fn agent_vel(&self) -> Vec2 {
        let l = self.world.bodies[self.agent].linvel();
        [l.x, l.y]
    }

    /// Block pose (body origin, the centre of the bar's top edge, and angle).
    pub fn block_pose(&self) -> Pose {
        let p = self.world.bodies[self.block].position();
        Pose::new(p.translation.x, p.translation.y, p.rotation.angle())
    }

    /// Block linear and angular velocity (of the centre of gravity).
    pub fn block_vel(&self) -> [f64; 3] {
        let b = &self.world.bodies[self.block];
        [b.linvel().x, b.linvel().y, b.angvel()]
    }

    /// Contact points summed over the last action's physics steps.
    pub fn contact_points(&self) -> usize {
        self.contact_points
    }

    /// Whether the agent touched the block during the last action.
    pub fn agent_contact(&self) -> bool {
        self.agent_contact
    }

    /// Place agent and block as the reference's `_set_state` does: the agent at `agent`, the
    /// block origin at (x, y) with its current angle, then the angle set by turning the body
    /// about its centre of gravity. Velocities are zeroed. One physics step follows, as in the
    /// reference.
    pub fn set_state(&mut self, agent: Vec2, block: Pose) {
        let old = self.block_pose();
        let cog = Pose::new(block.x, block.y, old.angle).apply(T_COG);
        let turned = Pose::new(0.0, 0.0, block.angle).rotate(T_COG);
        let origin = [cog[0] - turned[0], cog[1] - turned[1]];
        self.place(
            agent,
            [0.0, 0.0],
            Pose::new(origin[0], origin[1], block.angle),
        );
        self.substep(agent, false);
    }

    /// Put the agent (with a velocity) and the block exactly where asked, the block at rest.
    pub fn place(&mut self, agent: Vec2, agent_vel: Vec2, block: Pose) {
        let a = &mut self.world.bodies[self.agent];
        a.set_translation(v(agent), true);
        a.set_linvel(v(agent_vel), true);
        let b = &mut self.world.bodies[self.block];
        b.set_position(
            rapier2d_f64::math::Pose::new(Vector::new(block.x, block.y), block.angle),
            true,
        );
        b.set_linvel(Vector::ZERO, true);
        b.set_angvel(0.0, true);
    }

    /// Drive the agent towards `target` for one action (`substeps` physics steps).
    pub fn step(&mut self, target: Vec2) {
        self.contact_points = 0;
        self.agent_contact = false;
        for _ in 0..self.cfg.substeps {
            self.substep(target, true);
        }
    }

    fn substep(&mut self, target: Vec2, control: bool) {
        if control {
            // PD control on the kinematic agent's velocity, as the reference does.
            let (p, vel) = (self.agent_pos(), self.agent_vel());
            let acc = [
                self.cfg.kp * (target[0] - p[0]) - self.cfg.kv * vel[0],
                self.cfg.kp * (target[1] - p[1]) - self.cfg.kv * vel[1],
            ];
            let dt = self.cfg.dt;
            let next = Vector::new(vel[0] + acc[0] * dt, vel[1] + acc[1] * dt);
            self.world.bodies[self.agent].set_linvel(next, true);
        }
        let keep = self.cfg.damping.powf(self.cfg.dt);
        let b = &mut self.world.bodies[self.block];
        let (lin, ang) = (b.linvel() * keep, b.angvel() * keep);
        b.set_linvel(lin, false);
        b.set_angvel(ang, false);
        self.world.step();
        for pair in self.world.narrow_phase.contact_pairs() {
            let n: usize = pair
                .manifolds()
                .iter()
                .map(|m| m.data.solver_contacts.len())
                .sum();
            self.contact_points += n;
            let with_agent =
                pair.collider1 == self.agent_collider || pair.collider2 == self.agent_collider;
            let with_block = self
                .block_colliders
                .iter()
                .any(|&c| pair.collider1 == c || pair.collider2 == c);
            if with_agent && with_block && n > 0 {
                self.agent_contact = true;
            }
        }
    }
}
