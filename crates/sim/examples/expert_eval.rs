//! Success rate of the scripted PushT expert on physics alone (no rendering):
//! `cargo run --release -p manirep-sim --example expert_eval -- [SEEDS] [FIRST_SEED]`.

use manirep_sim::pusht::expert::{Expert, ExpertView};
use manirep_sim::pusht::geometry::{GOAL, SUCCESS_COVERAGE, coverage};
use manirep_sim::pusht::physics::{Physics, PhysicsConfig};
use manirep_sim::pusht::sample_scenario;

fn main() {
    let args: Vec<u64> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("a number"))
        .collect();
    let n = args.first().copied().unwrap_or(50);
    let first = args.get(1).copied().unwrap_or(0);
    let t0 = std::time::Instant::now();
    let (mut ok, mut steps_ok, mut best_sum) = (0, 0, 0.0);
    for seed in first..first + n {
        let mut phys = Physics::new(PhysicsConfig::default());
        let (agent, block) = sample_scenario(seed);
        phys.set_state(agent, block);
        let mut expert = Expert::jittered(seed);
        let env = |k: &str| {
            std::env::var(k)
                .ok()
                .map(|v| v.parse::<f64>().expect("number"))
        };
        if let Some(x) = env("PUSH") {
            expert.params.push_speed = x;
        }
        if let Some(x) = env("RHO") {
            expert.params.rho = x;
        }
        if let Some(x) = env("WALKW") {
            expert.params.walk_weight = x;
        }
        if let Some(x) = env("LSCALE") {
            for l in &mut expert.params.lengths {
                *l *= x;
            }
        }
        let mut best: f64 = 0.0;
        let mut done = None;
        for t in 0..300 {
            let view = ExpertView {
                agent: phys.agent_pos(),
                block: phys.block_pose(),
                agent_vel: phys.agent_vel(),
            };
            let a = expert.act(&view);
            phys.step(a);
            if std::env::var("TRACE").is_ok() && t % 5 == 0 {
                let b = phys.block_pose();
                let v = phys.block_vel();
                let ag = phys.agent_pos();
                println!(
                    "t {t:3} act ({:6.1},{:6.1}) agent ({:6.1},{:6.1}) block ({:6.1},{:6.1},{:5.2}) vel ({:6.1},{:6.1},{:5.2}) cov {:.3}",
                    a[0],
                    a[1],
                    ag[0],
                    ag[1],
                    b.x,
                    b.y,
                    b.angle,
                    v[0],
                    v[1],
                    v[2],
                    coverage(&b, &GOAL)
                );
            }
            let c = coverage(&phys.block_pose(), &GOAL);
            best = best.max(c);
            if c > SUCCESS_COVERAGE {
                done = Some(t + 1);
                break;
            }
        }
        best_sum += best;
        if let Some(t) = done {
            ok += 1;
            steps_ok += t;
        }
        if std::env::var("VERBOSE").is_ok() {
            let p = phys.block_pose();
            println!(
                "seed {seed}: {:?} best coverage {best:.3} final block ({:.1},{:.1},{:.2})",
                done, p.x, p.y, p.angle
            );
        }
    }
    println!(
        "success {ok}/{n} = {:.2}, mean steps on success {:.0}, mean best coverage {:.3}, {:.1} s",
        ok as f64 / n as f64,
        steps_ok as f64 / ok.max(1) as f64,
        best_sum / n as f64,
        t0.elapsed().as_secs_f64()
    );
}
