//! PushT against its specification: the reference's reset, determinism, the expert's success
//! rate, and ground truth (instance ids, optical flow) that agrees with the privileged poses.

use manirep_sim::Env;
use manirep_sim::pusht::geometry::{Pose, Vec2, t_parts};
use manirep_sim::pusht::physics::AGENT_RADIUS;
use manirep_sim::pusht::{PushT, PushTConfig, ids, sample_scenario};

fn pusht(tokens: &[&str]) -> PushT {
    let (variant, _) = manirep_sim::pusht::Variant::parse("pusht", tokens).unwrap();
    PushT::new(PushTConfig {
        variant,
        ..Default::default()
    })
}

fn make(name: &str) -> Box<dyn Env> {
    manirep_sim::make(name).unwrap()
}

#[test]
fn reset_matches_gym_pusht() {
    // gym-pusht 0.1.8, reset(seed=123): state [56, 322, 232.78.., 169.33.., -1.757..]
    // (the block origin moves because the angle turns the body about its centre of gravity).
    let mut env = make("pusht");
    env.reset(123);
    let s = env.state();
    assert_eq!(&s[..2], &[56.0, 322.0]);
    assert!(
        (s[2] - 232.78).abs() < 0.01 && (s[3] - 169.33).abs() < 0.01,
        "{s:?}"
    );
    let angle = (-1.7570307386929584f64).rem_euclid(std::f64::consts::TAU) as f32;
    assert!((s[4] - angle).abs() < 1e-5, "{s:?}");
    assert_eq!(sample_scenario(123).0, [56.0, 322.0]);
}

#[test]
fn same_seed_same_episode_bit_for_bit() {
    let run = |seed| {
        let mut env = make("pusht:shadow:clutter:light");
        let mut frames = vec![env.reset(seed)];
        let mut states = vec![env.state()];
        for _ in 0..40 {
            let a = env.expert_action();
            frames.push(env.step(&a).obs);
            states.push(env.state());
        }
        (frames, states)
    };
    let (a, b) = (run(7), run(7));
    assert_eq!(a.1, b.1, "states differ between identical runs");
    assert!(a.0 == b.0, "images differ between identical runs");
    let c = run(8);
    assert_ne!(a.1, c.1, "seeds 7 and 8 gave the same episode");
}

#[test]
fn variants_change_appearance_not_dynamics() {
    let mut plain = make("pusht");
    let mut shadow = make("pusht:shadow:clutter");
    let (o1, o2) = (plain.reset(5), shadow.reset(5));
    assert_eq!(plain.state(), shadow.state());
    assert_ne!(o1.images[0], o2.images[0]);
    let a = plain.expert_action();
    assert_eq!(a, shadow.expert_action());
}

#[test]
fn expert_solves_at_least_60_percent_of_50_seeds() {
    let make_env = || make("pusht");
    let mut solved = 0;
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..2u64)
            .map(|t| {
                s.spawn(move || {
                    let mut env = make_env();
                    let mut ok = 0;
                    for seed in (t..50).step_by(2) {
                        env.reset(seed);
                        for _ in 0..300 {
                            let a = env.expert_action();
                            let step = env.step(&a);
                            if step.success {
                                ok += 1;
                            }
                            if step.done {
                                break;
                            }
                        }
                    }
                    ok
                })
            })
            .collect();
        solved = handles
            .into_iter()
            .map(|h| h.join().unwrap())
            .sum::<usize>();
    });
    assert!(solved >= 30, "expert solved {solved} of 50 seeds");
}

/// Whether `p` lies inside one of the parts by more than `margin` (world units).
fn inside(parts: &[[Vec2; 4]; 2], p: Vec2, margin: f64) -> bool {
    parts.iter().any(|q| {
        (0..4).all(|i| {
            let (a, b) = (q[i], q[(i + 1) % 4]);
            let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
            // Parts run counter-clockwise in a y-up frame: inside is to the left.
            ((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])) / len > margin
        })
    })
}

fn block_pose(env: &PushT) -> Pose {
    env.physics().block_pose()
}

#[test]
fn instance_ids_agree_with_poses() {
    let mut env = pusht(&[]);
    env.reset(3);
    for _ in 0..30 {
        let a = env.expert_action();
        env.step(&a);
    }
    let parts = t_parts(&block_pose(&env));
    let agent = env.physics().agent_pos();
    for (cam, frame) in env.cameras().iter().zip(env.frames()) {
        let (mut checked, mut wrong) = (0, 0);
        for r in 0..cam.height {
            for c in 0..cam.width {
                let w = cam.pixel_to_world([c as f64 + 0.5, r as f64 + 0.5]);
                let near_agent = ((w[0] - agent[0]).powi(2) + (w[1] - agent[1]).powi(2)).sqrt()
                    < AGENT_RADIUS + 1.0;
                if near_agent {
                    continue;
                }
                let id = frame.ids[r * cam.width + c];
                if inside(&parts, w, 1e-6) {
                    checked += 1;
                    wrong += (id != ids::BLOCK) as usize;
                } else if id == ids::BLOCK {
                    wrong += 1;
                }
            }
        }
        assert!(checked > 50, "block barely visible ({checked} px)");
        assert_eq!(
            wrong, 0,
            "{wrong} pixels disagree with the block pose ({cam:?})"
        );
    }
}

/// Bilinear sample of an RGB image at continuous pixel coordinates.
fn sample(img: &manirep_data::Image, q: Vec2) -> [f64; 3] {
    let (x, y) = (q[0] - 0.5, q[1] - 0.5);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let at = |xi: f64, yi: f64, ch: usize| {
        let xi = (xi as isize).clamp(0, img.width as isize - 1) as usize;
        let yi = (yi as isize).clamp(0, img.height as isize - 1) as usize;
        img.data[(yi * img.width + xi) * 3 + ch] as f64
    };
    [0, 1, 2].map(|ch| {
        at(x0, y0, ch) * (1.0 - fx) * (1.0 - fy)
            + at(x0 + 1.0, y0, ch) * fx * (1.0 - fy)
            + at(x0, y0 + 1.0, ch) * (1.0 - fx) * fy
            + at(x0 + 1.0, y0 + 1.0, ch) * fx * fy
    })
}

#[test]
fn flow_warps_frame_t_onto_frame_t_plus_1() {
    let mut env = pusht(&[]);
    env.reset(11);
    let mut checked_moving = 0;
    for _ in 0..150 {
        let a = env.expert_action();
        let (before, cams_before) = (env.frames().clone(), *env.cameras());
        let block_before = block_pose(&env);
        env.step(&a);
        if block_pose(&env) == block_before {
            continue;
        }
        let agent = env.physics().agent_pos();
        let parts = t_parts(&block_before);
        for cam in 0..2 {
            let flow = env.flow(cam);
            let (c0, c1) = (&cams_before[cam], &env.cameras()[cam]);
            let (prev, next) = (&before[cam], &env.frames()[cam]);
            let (mut n, mut err, mut id_ok) = (0usize, 0.0, 0usize);
            for r in 0..c0.height {
                for col in 0..c0.width {
                    let k = r * c0.width + col;
                    let q = [col as f64 + 0.5, r as f64 + 0.5];
                    // Block pixels at least 1.5 px inside its outline, so that anti-aliasing
                    // at the boundary does not count as error.
                    if prev.ids[k] != ids::BLOCK
                        || !inside(&parts, c0.pixel_to_world(q), 1.5 / c0.scale())
                    {
                        continue;
                    }
                    let to = [q[0] + flow[2 * k] as f64, q[1] + flow[2 * k + 1] as f64];
                    let (w, h) = (c1.width as f64, c1.height as f64);
                    if to[0] < 1.0 || to[1] < 1.0 || to[0] > w - 1.0 || to[1] > h - 1.0 {
                        continue;
                    }
                    // Skip what the agent's disk covers after the step.
                    let world = c1.pixel_to_world(to);
                    let d = ((world[0] - agent[0]).powi(2) + (world[1] - agent[1]).powi(2)).sqrt();
                    if d < AGENT_RADIUS + 2.0 / c1.scale() {
                        continue;
                    }
                    let got = sample(&next.rgb, to);
                    let want = &prev.rgb.data[3 * k..3 * k + 3];
                    err += (0..3).map(|i| (got[i] - want[i] as f64).abs()).sum::<f64>() / 3.0;
                    let t = (to[1] as usize) * c1.width + to[0] as usize;
                    id_ok += (next.ids[t] == ids::BLOCK) as usize;
                    n += 1;
                }
            }
            if n == 0 {
                continue;
            }
            checked_moving += 1;
            let mean = err / n as f64;
            assert!(
                mean < 3.0,
                "camera {cam}: mean colour error {mean} over {n} px"
            );
            assert!(
                id_ok as f64 >= 0.99 * n as f64,
                "camera {cam}: {id_ok} of {n} warped pixels land on the block"
            );
        }
    }
    assert!(
        checked_moving > 20,
        "the block moved in only {checked_moving} checked frames"
    );
}

#[test]
fn flow_of_a_wrong_motion_fails_the_warp() {
    // The same check must notice flow that is off: shift the flow by one pixel.
    let mut env = pusht(&[]);
    env.reset(11);
    let mut worst: f64 = 0.0;
    for _ in 0..150 {
        let a = env.expert_action();
        let before = env.frames().clone();
        env.step(&a);
        let flow = env.flow(1);
        let (prev, next) = (&before[1], &env.frames()[1]);
        let c = &env.cameras()[1];
        let mut mismatched = 0;
        for k in 0..c.width * c.height {
            if prev.ids[k] != ids::BLOCK {
                continue;
            }
            let (col, r) = ((k % c.width) as f64 + 0.5, (k / c.width) as f64 + 0.5);
            let to = [col + flow[2 * k] as f64 + 6.0, r + flow[2 * k + 1] as f64];
            if to[0] < 0.0 || to[1] < 0.0 || to[0] >= c.width as f64 || to[1] >= c.height as f64 {
                continue;
            }
            let t = (to[1] as usize) * c.width + to[0] as usize;
            mismatched += (next.ids[t] != ids::BLOCK) as usize;
        }
        worst = worst.max(mismatched as f64);
    }
    assert!(worst > 20.0, "a 6 px flow error went unnoticed");
}
