//! PushT's physics against gym-pusht 0.1.8 itself: trajectories recorded by
//! `tools/record_gym_pusht.py` (64 cases x 50 actions: pushes from changing sides, blocks
//! pinned against each wall, expert-like strokes; and 4 whole demonstrations of manirep's
//! expert; `tests/fixtures/gym_pusht_trajectories.json`)
//! replayed from the same reset states with the same targets. The agent, the block pose, the
//! coverage and whether anything touched must agree at the reset and after every step.

use manirep_sim::pusht::geometry::{GOAL, Pose, coverage};
use manirep_sim::pusht::physics::{Physics, PhysicsConfig};
use manirep_sim::pusht::sample_scenario;
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    versions: serde_json::Value,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    kind: String,
    seed: u64,
    reset_to_state: Option<[f64; 5]>,
    targets: Vec<[f64; 2]>,
    reset: Record,
    steps: Vec<Record>,
}

#[derive(Deserialize)]
struct Record {
    agent: [f64; 2],
    block: [f64; 3],
    coverage: f64,
    n_contacts: usize,
}

/// Largest difference of agent position, block position and block angle.
fn errors(p: &Physics, r: &Record) -> [f64; 3] {
    let (a, b) = (p.agent_pos(), p.block_pose());
    [
        (a[0] - r.agent[0]).hypot(a[1] - r.agent[1]),
        (b.x - r.block[0]).hypot(b.y - r.block[1]),
        (b.angle - r.block[2]).abs(),
    ]
}

#[test]
fn trajectories_are_gym_pushts() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/gym_pusht_trajectories.json"
    );
    let fixture: Fixture = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert!(fixture.cases.len() >= 50, "{}", fixture.versions);
    let (mut worst, mut steps, mut contact_steps) = ([0.0f64; 3], 0, 0);
    let mut worst_coverage = 0.0f64;
    for c in &fixture.cases {
        let mut p = Physics::new(PhysicsConfig::default());
        let [ax, ay, bx, by, angle] = c.reset_to_state.unwrap_or_else(|| {
            let (agent, block) = sample_scenario(c.seed);
            [agent[0], agent[1], block.x, block.y, block.angle]
        });
        p.set_state([ax, ay], Pose::new(bx, by, angle));
        let e = errors(&p, &c.reset);
        assert!(
            e.iter().all(|&e| e == 0.0),
            "{} {}: reset off by {e:?}",
            c.kind,
            c.seed
        );
        for (k, (t, r)) in c.targets.iter().zip(&c.steps).enumerate() {
            p.step(*t);
            let e = errors(&p, r);
            for i in 0..3 {
                worst[i] = worst[i].max(e[i]);
            }
            assert!(
                e[1] < 1e-6 && e[2] < 1e-6 && e[0] < 1e-6,
                "{} {}, step {}: agent / block / angle off by {e:?}",
                c.kind,
                c.seed,
                k + 1
            );
            let cov = coverage(&p.block_pose(), &GOAL);
            worst_coverage = worst_coverage.max((cov - r.coverage).abs());
            // gym-pusht reports ceil(points / 1000): 1 exactly when anything touched.
            assert_eq!(
                p.contact_points() > 0,
                r.n_contacts > 0,
                "{} {}, step {}: contact",
                c.kind,
                c.seed,
                k + 1
            );
            steps += 1;
            contact_steps += (r.n_contacts > 0) as usize;
        }
    }
    assert!(worst_coverage < 1e-9, "coverage off by {worst_coverage}");
    assert!(
        contact_steps * 2 > steps,
        "{contact_steps} of {steps} steps had contact"
    );
    eprintln!(
        "{steps} steps ({contact_steps} with contact): largest agent {:.1e} px, block {:.1e} px, angle {:.1e} rad, coverage {worst_coverage:.1e}",
        worst[0], worst[1], worst[2]
    );
}
