//! Against the real MetaWorld 3.1.1 and gymnasium-robotics 1.4.2 (Fetch, Kitchen), in the worker
//! environment robosuite's tests use (CI installs it; locally `manirep setup robosuite` or
//! `MANIREP_ROBOSUITE_PYTHON`). These fail, with the command that fixes it, when no such
//! interpreter is found.

use manirep_bridge::{RemoteEnv, remote_config};
use manirep_data::annotate::project;
use serde_json::json;

fn start(task: &str, options: serde_json::Value) -> RemoteEnv {
    let mut config = remote_config(task).unwrap_or_else(|e| panic!("{e}"));
    config.options = options;
    RemoteEnv::start(config).unwrap_or_else(|e| panic!("{task}: {e}"))
}

fn body(env: &RemoteEnv, name: &str) -> i32 {
    let names = manirep_sim::Env::describe(env)["instances"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let i = names.iter().position(|n| n.as_str() == Some(name));
    i.unwrap_or_else(|| panic!("no body '{name}' in {names:?}")) as i32 + 1
}

fn images(obs: &manirep_data::Observation) -> Vec<Vec<u8>> {
    obs.images.iter().map(|i| i.data.clone()).collect()
}

/// Seed `seed` twice gives the same pictures and seed `seed + 1` others; returns the first.
fn a_scenario_per_seed(env: &mut RemoteEnv, seed: u64, what: &str) -> manirep_data::Observation {
    let first = env.try_reset(seed).unwrap();
    let other = env.try_reset(seed + 1).unwrap();
    let again = env.try_reset(seed).unwrap();
    assert_eq!(images(&first), images(&again), "{what}: seed {seed} twice");
    assert_eq!(first.low_dim, again.low_dim, "{what}: seed {seed} twice");
    assert_ne!(
        images(&first),
        images(&other),
        "{what}: seeds {seed} and {}",
        seed + 1
    );
    first
}

/// `steps` expert steps, the state after step `at` saved and restored at the end: the restored
/// state renders what it rendered then. Returns (restored, then).
fn restores_midway(
    env: &mut RemoteEnv,
    steps: usize,
    at: usize,
) -> (manirep_data::Observation, manirep_data::Observation) {
    let mut saved = None;
    for t in 0..steps {
        let a = env.try_expert_action().unwrap();
        let step = env.try_step(&a, true).unwrap();
        if t == at {
            saved = Some((env.get_state().unwrap(), step.obs.clone()));
        }
    }
    let (state, then) = saved.unwrap();
    let restored = env.set_state(&state, true).unwrap();
    assert_eq!(
        images(&restored),
        images(&then),
        "restored state renders differently"
    );
    (restored, then)
}

/// Camera `cam`'s body ids in a render reply.
fn seg(reply: &manirep_bridge::protocol::Message, cam: &str) -> Vec<i32> {
    reply
        .array(&format!("segmentation/{cam}"))
        .and_then(|a| a.to_i32())
        .expect("segmentation")
}

/// The same seed gives the same scenario, another seed another; a restored state renders the
/// same pictures; the hand, projected through the served camera matrices, lands on the
/// gripper's pixels in every fixed view, those turned by 180 degrees to stand upright included.
#[test]
fn pick_place_seeds_renders_restores_and_projects() {
    let cams = ["corner2", "gripperPOV", "topview", "corner"];
    let mut env = start(
        "metaworld:pick-place:corner2+gripperPOV+topview+corner",
        json!({}),
    );
    let spec = manirep_sim::Env::spec(&env).clone();
    assert_eq!(spec.cameras, cams);
    assert_eq!(
        (spec.image_size, spec.action_dim, spec.low_dim),
        ((84, 84), 4, 4)
    );
    let describe = manirep_sim::Env::describe(&env);
    assert_eq!(describe["active_instances"], json!(["obj"]));
    let first = a_scenario_per_seed(&mut env, 5, "metaworld:pick-place");
    for image in &first.images {
        let distinct: std::collections::BTreeSet<u8> = image.data.iter().copied().collect();
        assert!(distinct.len() > 20, "a flat image");
    }
    let (restored, then) = restores_midway(&mut env, 12, 6);
    assert_eq!(restored.low_dim, then.low_dim);

    let hand = [
        f64::from(restored.low_dim[0]),
        f64::from(restored.low_dim[1]),
        f64::from(restored.low_dim[2]),
    ];
    // The hand and its fingers, and the wrist links that hide them from above.
    let gripper: Vec<i32> = [
        "hand",
        "rightclaw",
        "rightpad",
        "leftclaw",
        "leftpad",
        "right_hand",
        "right_l6",
        "right_l5",
    ]
    .iter()
    .map(|n| body(&env, n))
    .collect();
    let matrices = env.cameras().unwrap();
    let r = env.render(&[], true, false).unwrap();
    for cam in ["corner2", "topview", "corner"] {
        let seg = seg(&r, cam);
        let c = matrices.iter().find(|c| c.name == cam).unwrap();
        let [u, v] = project(&[hand], &c.world_to_cam, &c.intrinsics)[0];
        let pixels: Vec<(f64, f64)> = (0..84 * 84)
            .filter(|&i| gripper.contains(&seg[i]))
            .map(|i| ((i / 84) as f64, (i % 84) as f64))
            .collect();
        assert!(!pixels.is_empty(), "{cam}: gripper not visible");
        let near = pixels
            .iter()
            .map(|(row, col)| (row - v).abs().max((col - u).abs()))
            .fold(f64::INFINITY, f64::min);
        assert!(
            near <= 3.0,
            "{cam}: the hand projects to (row {v:.1}, col {u:.1}), {near:.1} px from the gripper's nearest pixel"
        );
    }
}

#[test]
fn the_shipped_expert_presses_the_button() {
    let mut env = start("metaworld:button-press", json!({}));
    env.try_reset(0).unwrap();
    let mut solved = false;
    for _ in 0..500 {
        let a = env.try_expert_action().unwrap();
        let step = env.try_step(&a, false).unwrap();
        if step.done {
            solved = step.success;
            break;
        }
    }
    assert!(
        solved,
        "MetaWorld's expert did not press the button (seed 0)"
    );
}

/// A worker that dies mid-episode is restarted and the episode replayed: the trajectory is the
/// one an uninterrupted worker gives.
#[test]
fn a_crash_mid_episode_gives_the_same_trajectory() {
    let rollout = |env: &mut RemoteEnv| {
        let mut lows = vec![env.try_reset(3).unwrap().low_dim];
        for _ in 0..8 {
            let a = env.try_expert_action().unwrap();
            lows.push(env.try_step(&a, false).unwrap().obs.low_dim);
        }
        lows
    };
    for task in ["metaworld:reach", "fetch:push", "kitchen:light"] {
        let clean = rollout(&mut start(task, json!({})));
        let dir = tempfile::tempdir().unwrap();
        let marker = dir.path().join("crashed");
        let mut env = start(task, json!({ "crash_at_step": 4, "marker": marker }));
        let got = rollout(&mut env);
        assert!(marker.exists(), "{task}: the worker did not crash");
        assert_eq!(env.restarts(), 1, "{task}");
        assert_eq!(got, clean, "{task}: the replayed episode diverged");
    }
}

#[test]
fn unknown_names_and_cameras_are_refused_in_one_line() {
    let e = remote_config("metaworld:fly").unwrap_err();
    assert!(
        e.contains("metaworld:fly") && e.contains("button-press"),
        "{e}"
    );
    let mut config = remote_config("metaworld:reach").unwrap();
    config.options = json!({ "cameras": ["nowhere"] });
    let e = RemoteEnv::start(config)
        .err()
        .expect("an unknown camera")
        .to_string();
    assert!(e.contains("nowhere") && e.contains("corner2"), "{e}");
}

/// The expert solves the scenario within the episode's limit.
fn expert_solves(task: &str, seed: u64) -> bool {
    let mut env = start(task, json!({}));
    env.try_reset(seed).unwrap();
    let limit = manirep_sim::Env::spec(&env).max_steps;
    for _ in 0..limit {
        let a = env.try_expert_action().unwrap();
        let step = env.try_step(&a, false).unwrap();
        if step.done {
            return step.success;
        }
    }
    false
}

#[test]
fn fetch_seeds_renders_restores_and_projects_the_object() {
    let mut env = start("fetch:pick-and-place", json!({}));
    let spec = manirep_sim::Env::spec(&env).clone();
    assert_eq!(spec.cameras, ["default", "external_camera_0"]);
    assert_eq!(
        (spec.image_size, spec.action_dim, spec.low_dim),
        ((84, 84), 4, 5)
    );
    a_scenario_per_seed(&mut env, 5, "fetch:pick-and-place");
    restores_midway(&mut env, 10, 5);

    // The object's position (privileged state 3..6), projected, lands on its pixels.
    let object = body(&env, "object0");
    let r = env.render(&[], true, false).unwrap();
    let p = manirep_sim::Env::state(&env);
    let at = [f64::from(p[3]), f64::from(p[4]), f64::from(p[5])];
    let matrices = env.cameras().unwrap();
    for cam in ["default", "external_camera_0"] {
        let seg = seg(&r, cam);
        let c = matrices.iter().find(|c| c.name == cam).unwrap();
        let [u, v] = project(&[at], &c.world_to_cam, &c.intrinsics)[0];
        let near = (0..84 * 84)
            .filter(|&i| seg[i] == object)
            .map(|i| ((i / 84) as f64 - v).abs().max(((i % 84) as f64 - u).abs()))
            .fold(f64::INFINITY, f64::min);
        assert!(
            near <= 2.0,
            "{cam}: the object projects to (row {v:.1}, col {u:.1}), {near:.1} px from its pixels"
        );
    }
}

#[test]
fn the_scripted_fetch_experts_push_and_place() {
    assert!(expert_solves("fetch:push", 0), "push, seed 0");
    assert!(
        expert_solves("fetch:pick-and-place", 0),
        "pick-and-place, seed 0"
    );
}

/// Kitchen: the seed places the kitchen (the same seed the same pictures), a state restores its
/// pictures and the rest of the episode (the observation noise's generator is in the state),
/// the moved part is in the body ids of every view, and the expert turns the light on and
/// opens the left door (R3M's subtask, in a placement of its own).
#[test]
fn kitchen_seeds_restores_segments_and_its_expert_switches_the_light() {
    let mut env = start("kitchen:light", json!({}));
    let spec = manirep_sim::Env::spec(&env).clone();
    assert_eq!(spec.cameras, ["left", "right"]);
    assert_eq!(
        (spec.image_size, spec.action_dim, spec.low_dim),
        ((84, 84), 9, 12)
    );
    let describe = manirep_sim::Env::describe(&env);
    assert_eq!(describe["active_instances"], json!(["lightswitchroot"]));
    a_scenario_per_seed(&mut env, 4, "kitchen:light");

    env.try_reset(4).unwrap();
    let steps = |env: &mut RemoteEnv, n: usize| -> Vec<Vec<f32>> {
        (0..n)
            .map(|_| {
                let a = env.try_expert_action().unwrap();
                env.try_step(&a, false).unwrap().obs.low_dim
            })
            .collect()
    };
    steps(&mut env, 5);
    let state = env.get_state().unwrap();
    let after = steps(&mut env, 5);
    env.try_reset(9).unwrap();
    env.set_state(&state, false).unwrap();
    assert_eq!(
        steps(&mut env, 5),
        after,
        "the episode diverged after a restore"
    );

    in_both_views(&mut env, "lightswitchroot");
    assert!(expert_solves("kitchen:light", 0), "light, seed 0");

    // The left door, in the kitchen's own placement for it: in view of both default cameras,
    // and opened by the expert.
    in_both_views(&mut start("kitchen:left-door", json!({})), "hingeleftdoor");
    assert!(expert_solves("kitchen:left-door", 0), "left door, seed 0");
}

/// The kitchen body `name` is in the segmentation of both default cameras.
fn in_both_views(env: &mut RemoteEnv, name: &str) {
    let id = body(env, name);
    let r = env.render(&[], true, false).unwrap();
    for cam in ["left", "right"] {
        assert!(seg(&r, cam).contains(&id), "{cam}: {name} is not in view");
    }
}

/// Adroit: seeded scenarios, restored states, the moved objects in the ids of both views, the
/// hand's proprioception; no expert, said in one line.
#[test]
fn adroit_seeds_restores_and_has_no_expert_yet() {
    let mut env = start("adroit:relocate", json!({}));
    let spec = manirep_sim::Env::spec(&env).clone();
    assert_eq!(spec.cameras, ["fixed", "vil_camera"]);
    assert_eq!(
        (spec.action_dim, spec.low_dim, spec.max_steps),
        (30, 30, 200)
    );
    a_scenario_per_seed(&mut env, 2, "adroit:relocate");
    env.try_reset(2).unwrap();
    let mut saved = None;
    for t in 0..6 {
        let a: Vec<f32> = (0..30).map(|i| ((i + t) % 7) as f32 / 7.0 - 0.5).collect();
        let step = env.try_step(&a, true).unwrap();
        if t == 3 {
            saved = Some((env.get_state().unwrap(), step.obs));
        }
    }
    let (state, then) = saved.unwrap();
    assert_eq!(images(&env.set_state(&state, true).unwrap()), images(&then));
    let ball = body(&env, "Object");
    let r = env.render(&[], true, false).unwrap();
    for cam in ["fixed", "vil_camera"] {
        assert!(
            seg(&r, cam).contains(&ball),
            "{cam}: the ball is not in view"
        );
    }
    let e = env.try_expert_action().unwrap_err().to_string();
    assert!(e.contains("no expert for Adroit yet"), "{e}");
}

/// The knobs: a scenario with a nuisance object and changed light looks the same every time it
/// is played and differs between seeds, the nuisance object is in view and in the ids, a state
/// restores its picture, and the expert still solves the task.
#[test]
fn out_of_distribution_knobs_are_drawn_per_scenario() {
    for task in [
        "metaworld:reach:ood-object:ood-light",
        "fetch:push:ood-object:ood-light",
        "kitchen:knob:ood-object:ood-light",
    ] {
        let mut env = start(task, json!({}));
        let nuisance = body(&env, "manirep_nuisance");
        let again = a_scenario_per_seed(&mut env, 2, task);
        let r = env.render(&[], true, false).unwrap();
        let cam = &manirep_sim::Env::spec(&env).cameras[0];
        let seg = seg(&r, cam);
        assert!(seg.contains(&nuisance), "{task}: no nuisance in {cam}");
        let state = env.get_state().unwrap();
        env.try_reset(5).unwrap();
        let restored = env.set_state(&state, true).unwrap();
        assert_eq!(images(&restored), images(&again), "{task}: restored");
        assert!(expert_solves(task, 2), "{task}: the expert failed seed 2");
    }
}
