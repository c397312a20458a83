//! PushT's physics on Chipmunk 2D 7.0.3, the library pymunk 6 bundles and gym-pusht steps: a
//! kinematic disk agent under PD control pushing a dynamic T block inside four walls, built
//! exactly as gym-pusht builds its space (REFERENCE.md section 2).
//!
//! The library is Debian's `libchipmunk.so.7` (package `libchipmunk7`), or the file named by
//! `MANIREP_CHIPMUNK_LIB`, loaded at run time through a bindgen FFI (`tools/gen_chipmunk_ffi.sh`).
//! With the same library, the same shapes added in the same order and the same calls, the
//! trajectories are gym-pusht's bit for bit (`crates/sim/tests/gym_pusht.rs` replays recorded
//! ones). Chipmunk's semantics that matter and that a predictive solver does not share: each
//! step integrates positions with the last solved velocities before it detects contacts;
//! penetration is removed only through a bias velocity; `damping = 0` zeroes velocities before
//! each solve (the block moves only while pushed, but one step late); shapes are frictionless
//! (gym-pusht sets friction on the bodies, where pymunk ignores it); a block pinned against a
//! wall can pass through it.

use super::chipmunk_ffi::{Chipmunk, cpArbiter, cpBody, cpShape, cpSpace, cpTransform, cpVect};
use super::geometry::{Pose, Vec2};
use std::sync::OnceLock;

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
/// Wall segments (endpoints), in gym-pusht's order.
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
/// The T's two polygons with gym-pusht's vertex order (Chipmunk's hull starts from it, and
/// the order of contact points follows).
const T_POLYGONS: [[Vec2; 4]; 2] = [
    [[-60.0, 30.0], [60.0, 30.0], [60.0, 0.0], [-60.0, 0.0]],
    [[-15.0, 30.0], [-15.0, 120.0], [15.0, 120.0], [15.0, 30.0]],
];
/// Where the agent and the block start before a state is set, as in gym-pusht's `_setup`.
const AGENT_START: Vec2 = [256.0, 400.0];
const BLOCK_START: Vec2 = [256.0, 300.0];

/// Chipmunk, loaded once per process; the error says what to install.
fn library() -> Result<&'static Chipmunk, String> {
    static LIB: OnceLock<Result<Chipmunk, String>> = OnceLock::new();
    LIB.get_or_init(|| {
        let path =
            std::env::var("MANIREP_CHIPMUNK_LIB").unwrap_or_else(|_| "libchipmunk.so.7".into());
        // SAFETY: loading runs the library's initialisers; Chipmunk has none of note.
        let lib = unsafe { Chipmunk::new(&path) }.map_err(|e| {
            format!("PushT's physics needs Chipmunk 2D 7.0.3: {path}: {e} (apt-get install libchipmunk7)")
        })?;
        silence_banner(&lib);
        Ok(lib)
    })
    .as_ref()
    .map_err(Clone::clone)
}

/// Whether PushT's physics can run here; the error names the missing library.
pub fn available() -> Result<(), String> {
    library().map(|_| ())
}

/// Debian builds Chipmunk with its debug checks on, and the first space of a process prints a
/// banner on C's stdout; standard output belongs to the program (benchmarks print JSON there).
/// So the first space is made with file descriptor 1 pointed at /dev/null for the microseconds
/// it takes, and C's buffer flushed there. Output written by another thread in that window is
/// lost with it.
fn silence_banner(lib: &Chipmunk) {
    use std::io::Write as _;
    let _ = std::io::stdout().flush();
    // SAFETY: plain descriptor calls on 1 and on descriptors opened here; every one restored
    // or closed before returning.
    unsafe {
        let saved = libc::dup(1);
        let null = libc::open(c"/dev/null".as_ptr(), libc::O_WRONLY);
        if saved < 0 || null < 0 {
            return;
        }
        libc::dup2(null, 1);
        lib.cpSpaceFree(lib.cpSpaceNew());
        libc::fflush(std::ptr::null_mut());
        libc::dup2(saved, 1);
        libc::close(saved);
        libc::close(null);
    }
}

fn v(p: Vec2) -> cpVect {
    cpVect { x: p[0], y: p[1] }
}

/// One Chipmunk space holding the scene, freed with it.
struct Space {
    lib: &'static Chipmunk,
    space: *mut cpSpace,
    agent: *mut cpBody,
    block: *mut cpBody,
    shapes: Vec<*mut cpShape>,
}

impl Space {
    /// gym-pusht's `_setup`: walls, then the agent, then the block, each added as it does.
    fn new(cfg: &PhysicsConfig) -> Self {
        let lib = library().unwrap_or_else(|e| panic!("{e}"));
        // SAFETY: every pointer passed comes from Chipmunk's constructors just above it and
        // lives until `drop`; vertex arrays outlive the calls that copy them.
        unsafe {
            let space = lib.cpSpaceNew();
            lib.cpSpaceSetGravity(space, v([0.0, 0.0]));
            lib.cpSpaceSetDamping(space, cfg.damping);
            let mut shapes = Vec::with_capacity(7);
            let mut add = |shape: *mut cpShape| {
                lib.cpShapeSetFriction(shape, cfg.friction);
                lib.cpSpaceAddShape(space, shape);
                shapes.push(shape);
            };
            let ground = lib.cpSpaceGetStaticBody(space);
            for [a, b] in WALLS {
                add(lib.cpSegmentShapeNew(ground, v(a), v(b), WALL_RADIUS));
            }
            let agent = lib.cpBodyNewKinematic();
            lib.cpBodySetPosition(agent, v(AGENT_START));
            lib.cpSpaceAddBody(space, agent);
            add(lib.cpCircleShapeNew(agent, AGENT_RADIUS, v([0.0, 0.0])));
            let verts = T_POLYGONS.map(|p| p.map(v));
            // The reference's quirk: both parts' moments computed from the bar's vertices.
            let bar_moment =
                lib.cpMomentForPoly(BLOCK_MASS, 4, verts[0].as_ptr(), v([0.0, 0.0]), 0.0);
            let block = lib.cpBodyNew(BLOCK_MASS, bar_moment + bar_moment);
            let identity = cpTransform {
                a: 1.0,
                b: 0.0,
                c: 0.0,
                d: 1.0,
                tx: 0.0,
                ty: 0.0,
            };
            let parts = verts.map(|p| lib.cpPolyShapeNew(block, 4, p.as_ptr(), identity, 0.0));
            let [c1, c2] = verts.map(|p| lib.cpCentroidForPoly(4, p.as_ptr()));
            lib.cpBodySetCenterOfGravity(block, v([(c1.x + c2.x) / 2.0, (c1.y + c2.y) / 2.0]));
            lib.cpBodySetAngle(block, 0.0);
            lib.cpBodySetPosition(block, v(BLOCK_START));
            lib.cpSpaceAddBody(space, block);
            for p in parts {
                add(p);
            }
            Self {
                lib,
                space,
                agent,
                block,
                shapes,
            }
        }
    }
}

impl Drop for Space {
    fn drop(&mut self) {
        // SAFETY: the space's shapes and bodies, freed once, before the space itself; Chipmunk
        // does not free them with the space.
        unsafe {
            for &s in &self.shapes {
                self.lib.cpShapeFree(s);
            }
            self.lib.cpBodyFree(self.agent);
            self.lib.cpBodyFree(self.block);
            self.lib.cpSpaceFree(self.space);
        }
    }
}

/// The simulated world.
pub struct Physics {
    cfg: PhysicsConfig,
    world: Space,
    /// Contact points summed over the last action's substeps (all pairs).
    contact_points: usize,
    /// Whether the agent touched the block during the last action.
    agent_contact: bool,
}

// SAFETY: the space is reached only through this value (its pointers are never shared), and
// Chipmunk keeps no state between spaces, so a world may move to another thread.
unsafe impl Send for Physics {}

/// What the arbiter callback counts during one physics step.
struct Contacts {
    lib: &'static Chipmunk,
    agent: *mut cpBody,
    points: usize,
    agent_contact: bool,
}

unsafe extern "C" fn count_contacts(
    _block: *mut cpBody,
    arb: *mut cpArbiter,
    data: *mut std::ffi::c_void,
) {
    // SAFETY: `data` is the `Contacts` that `substep` passes for the duration of the call.
    let c = unsafe { &mut *data.cast::<Contacts>() };
    let (mut a, mut b) = (std::ptr::null_mut(), std::ptr::null_mut());
    // SAFETY: an arbiter Chipmunk hands to the callback, with out-pointers to locals.
    let n = unsafe {
        c.lib.cpArbiterGetBodies(arb, &mut a, &mut b);
        c.lib.cpArbiterGetCount(arb)
    };
    c.points += n.max(0) as usize;
    if n > 0 && (a == c.agent || b == c.agent) {
        c.agent_contact = true;
    }
}

impl Physics {
    /// A world with the agent at (256, 400) and the block at (256, 300), both at rest.
    pub fn new(cfg: PhysicsConfig) -> Self {
        let world = Space::new(&cfg);
        Self {
            cfg,
            world,
            contact_points: 0,
            agent_contact: false,
        }
    }

    fn lib(&self) -> &'static Chipmunk {
        self.world.lib
    }

    /// Agent centre.
    pub fn agent_pos(&self) -> Vec2 {
        // SAFETY: a body of this world.
        let p = unsafe { self.lib().cpBodyGetPosition(self.world.agent) };
        [p.x, p.y]
    }

    /// Agent velocity.
    pub fn agent_vel(&self) -> Vec2 {
        // SAFETY: a body of this world.
        let p = unsafe { self.lib().cpBodyGetVelocity(self.world.agent) };
        [p.x, p.y]
    }

    /// Block pose (body origin, the centre of the bar's top edge, and angle).
    pub fn block_pose(&self) -> Pose {
        // SAFETY: a body of this world.
        unsafe {
            let p = self.lib().cpBodyGetPosition(self.world.block);
            Pose::new(p.x, p.y, self.lib().cpBodyGetAngle(self.world.block))
        }
    }

    /// Block linear and angular velocity (of the centre of gravity).
    pub fn block_vel(&self) -> [f64; 3] {
        // SAFETY: a body of this world.
        unsafe {
            let l = self.lib().cpBodyGetVelocity(self.world.block);
            [
                l.x,
                l.y,
                self.lib().cpBodyGetAngularVelocity(self.world.block),
            ]
        }
    }

    /// Contact points summed over the last action's physics steps.
    pub fn contact_points(&self) -> usize {
        self.contact_points
    }

    /// Whether the agent touched the block during the last action.
    pub fn agent_contact(&self) -> bool {
        self.agent_contact
    }

    /// The reference's `_set_state` on a new world: the agent at `agent`, the block origin at
    /// (x, y) with its current angle, then the angle set, which turns the body about its centre
    /// of gravity (so the origin moves); then one physics step, as in the reference, which
    /// leaves both where they are (positions integrate with zero velocities before contacts are
    /// solved).
    pub fn set_state(&mut self, agent: Vec2, block: Pose) {
        let lib = self.lib();
        // SAFETY: bodies of this world.
        unsafe {
            lib.cpBodySetPosition(self.world.agent, v(agent));
            lib.cpBodySetPosition(self.world.block, v([block.x, block.y]));
            lib.cpBodySetAngle(self.world.block, block.angle);
        }
        self.space_step();
    }

    /// Put the agent (with a velocity) and the block exactly where asked, the block at rest, in
    /// a new world (no contact remembered from before).
    pub fn place(&mut self, agent: Vec2, agent_vel: Vec2, block: Pose) {
        self.world = Space::new(&self.cfg);
        let lib = self.lib();
        // SAFETY: bodies of this world. The angle first, so that the origin lands exactly.
        unsafe {
            lib.cpBodySetPosition(self.world.agent, v(agent));
            lib.cpBodySetVelocity(self.world.agent, v(agent_vel));
            lib.cpBodySetAngle(self.world.block, block.angle);
            lib.cpBodySetPosition(self.world.block, v([block.x, block.y]));
        }
    }

    /// Drive the agent towards `target` for one action (`substeps` physics steps).
    pub fn step(&mut self, target: Vec2) {
        self.contact_points = 0;
        self.agent_contact = false;
        for _ in 0..self.cfg.substeps {
            // PD control on the kinematic agent's velocity, in the reference's operation order.
            let (p, vel) = (self.agent_pos(), self.agent_vel());
            let dt = self.cfg.dt;
            let next = [0, 1].map(|i| {
                let acc = self.cfg.kp * (target[i] - p[i]) + self.cfg.kv * (0.0 - vel[i]);
                vel[i] + acc * dt
            });
            // SAFETY: a body of this world.
            unsafe { self.lib().cpBodySetVelocity(self.world.agent, v(next)) };
            self.space_step();
        }
    }

    /// One Chipmunk step, counting the contacts of every pair (all of them involve the block:
    /// a kinematic agent and static walls never collide).
    fn space_step(&mut self) {
        let lib = self.lib();
        let mut c = Contacts {
            lib,
            agent: self.world.agent,
            points: 0,
            agent_contact: false,
        };
        // SAFETY: the space and body of this world; `c` outlives the iteration.
        unsafe {
            lib.cpSpaceStep(self.world.space, self.cfg.dt);
            lib.cpBodyEachArbiter(
                self.world.block,
                Some(count_contacts),
                (&mut c as *mut Contacts).cast(),
            );
        }
        self.contact_points += c.points;
        self.agent_contact |= c.agent_contact;
    }
}
