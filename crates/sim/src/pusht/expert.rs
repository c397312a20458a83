//! The scripted PushT expert: from privileged state, plan one push stroke at a time with the
//! simulator itself, walk to its start without touching the block, execute it, repeat.
//!
//! The reference zeroes velocities before each solve and has frictionless contacts, so the
//! block moves only while pushed (one physics step late), and only along contact normals. That makes pushing a search
//! problem: the block stays where the last stroke left it while the agent walks, so a stroke
//! simulated from the current state predicts its outcome well. Each plan scores candidate
//! strokes (a contact on the T's outline, a push direction in its normal cone, a length) by
//! the simulated outcome's pose error plus the walk needed to reach the stroke's start.
//! Per-episode jitter of speed and stroke lengths gives demonstrations some natural variety.

use super::geometry::{GOAL, Pose, SUCCESS_COVERAGE, T_COG, T_PARTS, Vec2, coverage};
use super::physics::{AGENT_RADIUS, Physics, PhysicsConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// What the expert sees (privileged state).
#[derive(Clone, Copy, Debug)]
pub struct ExpertView {
    /// Agent centre.
    pub agent: Vec2,
    /// Agent velocity.
    pub agent_vel: Vec2,
    /// Block pose.
    pub block: Pose,
}

/// Parameters of one demonstrator.
#[derive(Clone, Debug)]
pub struct ExpertParams {
    /// Pushing speed (units/s).
    pub push_speed: f64,
    /// Walking speed limit away from the block (units/s).
    pub walk_speed: f64,
    /// Distance from which a stroke starts, outside contact.
    pub clearance: f64,
    /// Length weighing rotation error against position error (units per radian).
    pub rho: f64,
    /// Cost of walking, in pose-error units per unit walked.
    pub walk_weight: f64,
    /// Stroke lengths tried (units pushed past first contact).
    pub lengths: Vec<f64>,
}

impl Default for ExpertParams {
    fn default() -> Self {
        Self {
            push_speed: 60.0,
            walk_speed: 250.0,
            clearance: 6.0,
            rho: 90.0,
            walk_weight: 0.03,
            lengths: vec![2.4, 6.4, 16.0, 40.0, 80.0],
        }
    }
}

/// A planned push: start point and world direction, how far to push from the start.
#[derive(Clone, Copy, Debug)]
struct Stroke {
    start: Vec2,
    dir: Vec2,
    travel: f64,
    /// Block pose when planned; a disturbed block invalidates the plan.
    planned_for: Pose,
    pushing: Option<Vec2>,
}

/// The scripted demonstrator.
pub struct Expert {
    /// Speeds, lengths and weights of this demonstrator.
    pub params: ExpertParams,
    sim: Physics,
    stroke: Option<Stroke>,
}

fn sub(a: Vec2, b: Vec2) -> Vec2 {
    [a[0] - b[0], a[1] - b[1]]
}
fn add(a: Vec2, b: Vec2) -> Vec2 {
    [a[0] + b[0], a[1] + b[1]]
}
fn scale(a: Vec2, s: f64) -> Vec2 {
    [a[0] * s, a[1] * s]
}
fn dot(a: Vec2, b: Vec2) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}
fn norm(a: Vec2) -> f64 {
    dot(a, a).sqrt()
}

/// Angle difference wrapped to (-pi, pi].
pub fn wrap(a: f64) -> f64 {
    let t = a.rem_euclid(std::f64::consts::TAU);
    if t > std::f64::consts::PI {
        t - std::f64::consts::TAU
    } else {
        t
    }
}

/// Candidate contacts in body coordinates: (point on the outline, outward push normal).
fn body_contacts() -> Vec<(Vec2, Vec2)> {
    // Exposed edges (the bar's lower edge only outside the stem), sampled along their length.
    let edges: [(Vec2, Vec2, Vec2); 8] = [
        ([-60.0, 0.0], [60.0, 0.0], [0.0, -1.0]),
        ([60.0, 0.0], [60.0, 30.0], [1.0, 0.0]),
        ([-60.0, 0.0], [-60.0, 30.0], [-1.0, 0.0]),
        ([15.0, 30.0], [60.0, 30.0], [0.0, 1.0]),
        ([-60.0, 30.0], [-15.0, 30.0], [0.0, 1.0]),
        ([15.0, 30.0], [15.0, 120.0], [1.0, 0.0]),
        ([-15.0, 30.0], [-15.0, 120.0], [-1.0, 0.0]),
        ([-15.0, 120.0], [15.0, 120.0], [0.0, 1.0]),
    ];
    let mut out = Vec::new();
    for (a, b, n) in edges {
        let len = norm(sub(b, a));
        let inset = 3.0;
        let count = ((len - 2.0 * inset) / 12.0).ceil().max(1.0) as usize;
        for i in 0..=count {
            let t = inset + (len - 2.0 * inset) * i as f64 / count as f64;
            out.push((add(a, scale(sub(b, a), t / len)), n));
        }
    }
    // The six convex corners, pushed along directions inside their normal cones.
    let corners: [(Vec2, f64); 6] = [
        ([-60.0, 0.0], 180.0),
        ([60.0, 0.0], 270.0),
        ([60.0, 30.0], 0.0),
        ([-60.0, 30.0], 90.0),
        ([15.0, 120.0], 0.0),
        ([-15.0, 120.0], 90.0),
    ];
    for (p, from) in corners {
        for k in 1..4 {
            let a = (from + 90.0 * k as f64 / 4.0).to_radians();
            out.push((p, [a.cos(), a.sin()]));
        }
    }
    out
}

/// Pose error the planner minimises: COG distance plus weighted angle error; 0 once solved.
fn pose_cost(block: &Pose, rho: f64) -> f64 {
    if coverage(block, &GOAL) > SUCCESS_COVERAGE {
        return 0.0;
    }
    let e = sub(GOAL.apply(T_COG), block.apply(T_COG));
    norm(e) + rho * wrap(GOAL.angle - block.angle).abs()
}

impl Expert {
    /// The default demonstrator.
    pub fn new(params: ExpertParams) -> Self {
        Self {
            params,
            sim: Physics::new(PhysicsConfig::default()),
            stroke: None,
        }
    }

    /// A demonstrator whose speeds and stroke lengths are jittered by `seed`, for variety.
    pub fn jittered(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_e4e7);
        let mut p = ExpertParams::default();
        p.push_speed *= rng.random_range(0.8..1.2);
        p.walk_speed *= rng.random_range(0.8..1.2);
        p.clearance *= rng.random_range(0.8..1.3);
        for l in &mut p.lengths {
            *l *= rng.random_range(0.85..1.15);
        }
        Self::new(p)
    }

    /// The action (agent target position) for the current state.
    pub fn act(&mut self, s: &ExpertView) -> Vec2 {
        let stale = self.stroke.as_ref().is_some_and(|k| {
            k.pushing.is_none()
                && (norm(sub(
                    [k.planned_for.x, k.planned_for.y],
                    [s.block.x, s.block.y],
                )) > 1.0
                    || wrap(k.planned_for.angle - s.block.angle).abs() > 0.01)
        });
        if self.stroke.is_none() || stale {
            self.stroke = Some(self.plan(s));
        }
        let p = &self.params;
        let k = self.stroke.as_mut().expect("planned above");
        if let Some(from) = k.pushing {
            if dot(sub(s.agent, from), k.dir) >= k.travel {
                self.stroke = None;
                return velocity_target(s, [0.0, 0.0]);
            }
            return velocity_target(s, scale(k.dir, p.push_speed));
        }
        let to_start = sub(k.start, s.agent);
        if norm(to_start) < 2.5 && norm(s.agent_vel) < 40.0 {
            k.pushing = Some(s.agent);
            return velocity_target(s, scale(k.dir, p.push_speed));
        }
        let way = walk_waypoint(s, k.start);
        let d = sub(way, s.agent);
        let near = distance_to_block(s.agent, &s.block) < AGENT_RADIUS + 20.0;
        let top = if near { NEAR_SPEED } else { p.walk_speed };
        velocity_target(s, sat_len(scale(d, 5.0), top))
    }

    /// Choose the stroke with the best simulated outcome plus walking cost.
    fn plan(&mut self, s: &ExpertView) -> Stroke {
        let p = self.params.clone();
        let mut best: Option<(f64, Stroke)> = None;
        for (pt, n) in body_contacts() {
            let point = s.block.apply(pt);
            let normal = s.block.rotate(n);
            let start = add(point, scale(normal, AGENT_RADIUS + p.clearance));
            if !inside_arena(start) || distance_to_block(start, &s.block) < AGENT_RADIUS + 1.0 {
                continue;
            }
            let walk = path_length(s, start);
            let dir = scale(normal, -1.0);
            for &len in &p.lengths {
                let travel = p.clearance + len;
                let outcome = self.simulate(start, dir, travel, s.block);
                let cost = pose_cost(&outcome, p.rho) + p.walk_weight * walk;
                if best.as_ref().is_none_or(|b| cost < b.0) {
                    let stroke = Stroke {
                        start,
                        dir,
                        travel,
                        planned_for: s.block,
                        pushing: None,
                    };
                    best = Some((cost, stroke));
                }
            }
        }
        best.map(|b| b.1).unwrap_or(Stroke {
            start: s.agent,
            dir: [0.0, 0.0],
            travel: 0.0,
            planned_for: s.block,
            pushing: None,
        })
    }

    /// Block pose after pushing from `start` along `dir` for `travel` units, then stopping.
    fn simulate(&mut self, start: Vec2, dir: Vec2, travel: f64, block: Pose) -> Pose {
        let speed = self.params.push_speed;
        self.sim.place(start, [0.0, 0.0], block);
        let steps = (travel / (speed * 0.1)).ceil() as usize + 3;
        for i in 0..steps {
            let view = ExpertView {
                agent: self.sim.agent_pos(),
                agent_vel: self.sim.agent_vel(),
                block: self.sim.block_pose(),
            };
            let pushed = dot(sub(view.agent, start), dir);
            let v = if pushed < travel && i < steps - 2 {
                scale(dir, speed)
            } else {
                [0.0, 0.0]
            };
            self.sim.step(velocity_target(&view, v));
            if coverage(&self.sim.block_pose(), &GOAL) > SUCCESS_COVERAGE {
                break;
            }
        }
        self.sim.block_pose()
    }
}

/// Walking speed limit close to the block, where a bump would disturb it (units/s).
const NEAR_SPEED: f64 = 100.0;

/// The PD target that brings the agent to velocity `v` within about one action: with
/// acc = kp (target - p) - kv v' this gives acc = kv (v - v') + (v - v') / 0.1 s.
fn velocity_target(s: &ExpertView, v: Vec2) -> Vec2 {
    clamp_arena(add(s.agent, sub(scale(v, 0.3), scale(s.agent_vel, 0.1))))
}

fn sat_len(v: Vec2, m: f64) -> Vec2 {
    let n = norm(v);
    if n > m { scale(v, m / n) } else { v }
}

fn inside_arena(p: Vec2) -> bool {
    let (lo, hi) = (7.0 + AGENT_RADIUS, 504.0 - AGENT_RADIUS);
    (lo..=hi).contains(&p[0]) && (lo..=hi).contains(&p[1])
}

fn clamp_arena(p: Vec2) -> Vec2 {
    let (lo, hi) = (7.0 + AGENT_RADIUS, 504.0 - AGENT_RADIUS);
    [p[0].clamp(lo, hi), p[1].clamp(lo, hi)]
}

/// Distance from `p` to the block's outline (0 inside).
fn distance_to_block(p: Vec2, block: &Pose) -> f64 {
    let l = block.inverse_apply(p);
    T_PARTS
        .iter()
        .map(|part| {
            let dx = (part[0][0] - l[0]).max(l[0] - part[1][0]).max(0.0);
            let dy = (part[0][1] - l[1]).max(l[1] - part[2][1]).max(0.0);
            (dx * dx + dy * dy).sqrt()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Whether the agent's disk, swept from `a` to `b`, comes within `margin` of the block.
fn sweep_hits(a: Vec2, b: Vec2, block: &Pose, margin: f64) -> bool {
    let n = (norm(sub(b, a)) / 3.0).ceil().max(1.0) as usize;
    (0..=n).any(|i| {
        let p = add(a, scale(sub(b, a), i as f64 / n as f64));
        distance_to_block(p, block) < AGENT_RADIUS + margin
    })
}

/// Waypoints of a shortest path around the block from the agent to `goal` (exclusive of the
/// agent's position): a ring of points around the block's centre, joined where the sweep is
/// clear, searched with Dijkstra.
fn walk_path(s: &ExpertView, goal: Vec2) -> Vec<Vec2> {
    let margin = 2.0;
    // Touching the block already: first step straight away from it.
    let from = if distance_to_block(s.agent, &s.block) < AGENT_RADIUS + margin {
        let cog = s.block.apply(T_COG);
        let away = sub(s.agent, cog);
        add(s.agent, scale(away, 12.0 / norm(away).max(1e-9)))
    } else {
        s.agent
    };
    if !sweep_hits(from, goal, &s.block, margin) {
        return vec![from, goal];
    }
    let cog = s.block.apply(T_COG);
    let ring = 75.0 + AGENT_RADIUS + 8.0;
    let mut nodes = vec![from, goal];
    for k in 0..16 {
        let a = std::f64::consts::TAU * k as f64 / 16.0;
        let p = clamp_arena(add(cog, [ring * a.cos(), ring * a.sin()]));
        if distance_to_block(p, &s.block) >= AGENT_RADIUS + margin {
            nodes.push(p);
        }
    }
    let n = nodes.len();
    let mut dist = vec![f64::INFINITY; n];
    let mut prev = vec![usize::MAX; n];
    let mut done = vec![false; n];
    dist[0] = 0.0;
    for _ in 0..n {
        let Some(u) = (0..n)
            .filter(|&i| !done[i])
            .min_by(|&i, &j| dist[i].total_cmp(&dist[j]))
        else {
            break;
        };
        if dist[u].is_infinite() || u == 1 {
            break;
        }
        done[u] = true;
        for w in 0..n {
            if !done[w] && !sweep_hits(nodes[u], nodes[w], &s.block, margin) {
                let d = dist[u] + norm(sub(nodes[w], nodes[u]));
                if d < dist[w] {
                    dist[w] = d;
                    prev[w] = u;
                }
            }
        }
    }
    if dist[1].is_infinite() {
        // No clear way (the block pinned against a wall): go straight and accept a nudge.
        return vec![from, goal];
    }
    let mut path = vec![goal];
    let mut at = 1;
    while prev[at] != usize::MAX {
        at = prev[at];
        path.push(nodes[at]);
    }
    path.reverse();
    path
}

/// Length of the walk to `goal`.
fn path_length(s: &ExpertView, goal: Vec2) -> f64 {
    let path = walk_path(s, goal);
    let mut len = norm(sub(path[0], s.agent));
    for w in path.windows(2) {
        len += norm(sub(w[1], w[0]));
    }
    len
}

/// Where to head now on the way to `goal`.
fn walk_waypoint(s: &ExpertView, goal: Vec2) -> Vec2 {
    let path = walk_path(s, goal);
    // Head for the first waypoint not yet nearly reached (the last one is the goal itself).
    let last = path.len() - 1;
    path.iter()
        .enumerate()
        .find(|&(i, &p)| i == last || norm(sub(p, s.agent)) > 12.0)
        .map_or(goal, |(_, &p)| p)
}
