//! Against the real robosuite (CI installs it; locally `manirep setup robosuite` or
//! `MANIREP_ROBOSUITE_PYTHON`). These fail, with the command that fixes it, when no robosuite
//! interpreter is found: they are part of what manirep promises.

use manirep_bridge::protocol::Message;
use manirep_bridge::{RemoteEnv, remote_config};
use manirep_data::annotate::project;

fn start(task: &str) -> RemoteEnv {
    let config = remote_config(task).unwrap_or_else(|e| panic!("{e}"));
    RemoteEnv::start(config).unwrap_or_else(|e| panic!("{task}: {e}"))
}

fn instance(env: &RemoteEnv, name: &str) -> i32 {
    let names = manirep_sim::Env::describe(env)["instances"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let i = names.iter().position(|n| n.as_str() == Some(name));
    i.unwrap_or_else(|| panic!("no instance '{name}' in {names:?}")) as i32 + 1
}

fn seg(msg: &Message, cam: &str) -> Vec<i32> {
    msg.array(&format!("segmentation/{cam}"))
        .and_then(|a| a.to_i32())
        .expect("segmentation")
}

/// Make, reset, ten steps with both cameras and segmentation; state restore; projection.
fn exercise(task: &str, active: [&str; 2]) {
    let mut env = start(task);
    let spec = manirep_sim::Env::spec(&env).clone();
    assert_eq!(spec.cameras, ["agentview", "robot0_eye_in_hand"]);
    assert_eq!(
        (spec.image_size, spec.action_dim, spec.low_dim),
        ((84, 84), 7, 9)
    );
    let obs = env.try_reset(3).unwrap();
    for image in &obs.images {
        let distinct: std::collections::BTreeSet<u8> = image.data.iter().copied().collect();
        assert!(distinct.len() > 20, "{task}: a flat image");
    }
    let ids: Vec<i32> = active.iter().map(|n| instance(&env, n)).collect();
    let mut saved = None;
    for t in 0..10 {
        let step = env
            .try_step(&[0.3, 0.0, -0.2, 0.0, 0.0, 0.0, -1.0], true)
            .unwrap();
        assert_eq!(step.obs.images.len(), 2);
        let r = env.render(&[], true, false).unwrap();
        let s = seg(&r, "agentview");
        assert_eq!(s.len(), 84 * 84);
        for id in &ids {
            assert!(
                s.contains(id),
                "{task}: active instance {id} not in the agentview at step {t}"
            );
        }
        if t == 4 {
            saved = Some((env.get_state().unwrap(), step.obs.clone()));
        }
    }
    // Restoring a state reproduces its image exactly.
    let (state, obs_then) = saved.unwrap();
    let obs_again = env.set_state(&state, true).unwrap();
    let differing: usize = obs_again
        .images
        .iter()
        .zip(&obs_then.images)
        .map(|(a, b)| a.data.iter().zip(&b.data).filter(|(x, y)| x != y).count())
        .sum();
    assert_eq!(
        differing, 0,
        "{task}: the restored state renders {differing} bytes differently"
    );
    assert_eq!(obs_again.low_dim, obs_then.low_dim);

    // The end-effector, projected through the camera matrices, lies within the gripper's pixels.
    let eef = [
        f64::from(obs_again.low_dim[0]),
        f64::from(obs_again.low_dim[1]),
        f64::from(obs_again.low_dim[2]),
    ];
    let gripper = instance(&env, "PandaGripper0_right");
    let cams = env.cameras().unwrap();
    let r = env.render(&["agentview"], true, false).unwrap();
    let s = seg(&r, "agentview");
    let cam = cams.iter().find(|c| c.name == "agentview").unwrap();
    let [u, v] = project(&[eef], &cam.world_to_cam, &cam.intrinsics)[0];
    let pixels: Vec<(usize, usize)> = (0..84 * 84)
        .filter(|&i| s[i] == gripper)
        .map(|i| (i / 84, i % 84))
        .collect();
    assert!(!pixels.is_empty(), "{task}: gripper not visible");
    let (rmin, rmax) = (
        pixels.iter().map(|p| p.0).min().unwrap(),
        pixels.iter().map(|p| p.0).max().unwrap(),
    );
    let (cmin, cmax) = (
        pixels.iter().map(|p| p.1).min().unwrap(),
        pixels.iter().map(|p| p.1).max().unwrap(),
    );
    assert!(
        (rmin as f64 - 0.5..=rmax as f64 + 0.5).contains(&v)
            && (cmin as f64 - 0.5..=cmax as f64 + 0.5).contains(&u),
        "{task}: eef projects to (row {v:.1}, col {u:.1}), gripper pixels span rows {rmin}..={rmax}, cols {cmin}..={cmax}"
    );
}

#[test]
fn square_makes_renders_restores_and_projects() {
    exercise("robosuite:square", ["SquareNut", "peg1"]);
}

#[test]
fn can_in_clutter_makes_renders_restores_and_projects() {
    exercise("robosuite:can:clutter-shadow", ["Can", "VisualCan"]);
}

#[test]
fn the_scripted_expert_solves_can_in_clutter() {
    let mut env = start("robosuite:can:clutter-shadow");
    env.try_reset(1).unwrap();
    let mut solved = false;
    for _ in 0..400 {
        let a = env.try_expert_action().unwrap();
        let step = env.try_step(&a, false).unwrap();
        if step.done {
            solved = step.success;
            break;
        }
    }
    assert!(solved, "the expert did not place the can (seed 1)");
}
