//! robosuite demonstrations end to end through the real binary: the scripted expert records
//! episodes with their simulator states, and `annotate --aux mask` replays those states to
//! get instance ids and active-object masks, and camera matrices for keypoints. Needs the robosuite environment (`.ci/run`
//! makes it; the README's test command points MANIREP_ROBOSUITE_PYTHON at it).

use manirep_bridge::{RemoteEnv, remote_config};
use manirep_data::store::{EpisodeStore, Values};

mod common;
use common::manirep_ok as manirep;

#[test]
fn can_demos_record_states_that_replay_to_the_same_images_and_masks() {
    let task = "robosuite:can:clutter-shadow";
    let dir = tempfile::tempdir().unwrap();
    let store_path = dir.path().join("can.zarr");
    let store_arg = store_path.to_str().unwrap();
    manirep(&[
        "demos",
        "--task",
        task,
        "--episodes",
        "1",
        "--seed",
        "1",
        "--threads",
        "1",
        "--quiet",
        "--out",
        store_arg,
    ]);
    let store = EpisodeStore::open(&store_path).unwrap();
    assert_eq!(store.num_episodes(), 1);
    let state = store
        .key("sim_state")
        .expect("simulator states are recorded");
    assert_eq!(state.dtype, manirep_data::store::DType::F64);

    // Replaying a stored state renders the stored image exactly.
    let mut env = RemoteEnv::start(remote_config(task).unwrap()).unwrap();
    let frames = store.episode_range(0);
    let pick = [
        frames.start,
        frames.start + frames.len() / 2,
        frames.end - 1,
    ];
    let states = store.read("sim_state", frames.clone()).unwrap();
    let Values::F64(states) = states.values else {
        panic!("sim_state is not f64")
    };
    let width = state.frame_shape()[0];
    for &f in &pick {
        let i = f - frames.start;
        let obs = env
            .set_state(&states[i * width..(i + 1) * width], true)
            .unwrap();
        let stored = store.read("image_agentview", f..f + 1).unwrap();
        let Values::U8(stored) = stored.values else {
            panic!("images are u8")
        };
        assert_eq!(
            obs.images[0].data, stored,
            "frame {f}: replay renders differently"
        );
    }
    drop(env);

    let report = manirep(&["annotate", store_arg, "--aux", "mask,keypoints,flow"]);
    assert!(report.contains("ids_agentview"), "{report}");
    assert!(report.contains("camera_robot0_eye_in_hand"), "{report}");
    assert!(report.contains("flow_robot0_eye_in_hand"), "{report}");
    check_keypoints(&store_path, &report);
    check_flow(&store_path);
    let store = EpisodeStore::open(&store_path).unwrap();
    for cam in ["agentview", "robot0_eye_in_hand"] {
        assert!(store.key(&format!("ids_{cam}")).is_some(), "no ids_{cam}");
    }
    // The can and its target marker are in the agentview mask at the first frame.
    let mask = store
        .read("mask_agentview", frames.start..frames.start + 1)
        .unwrap();
    let Values::U8(mask) = mask.values else {
        panic!("masks are u8")
    };
    let on = mask.iter().filter(|&&m| m == 1).count();
    assert!(on > 20 && on < 84 * 84 / 4, "{on} mask pixels at frame 0");
}

/// Algorithm 2 on the replayed store: keypoints are the end effector at gripper transitions,
/// projected through each frame's replayed camera matrices onto the gripper.
fn check_keypoints(store_path: &std::path::Path, report: &str) {
    let store = EpisodeStore::open(store_path).unwrap();
    let n = store.num_frames();
    let (_, kp) = store.read_f32("keypoints_agentview", 0..n).unwrap();
    let (_, valid) = store.read_f32("keypoints_valid_agentview", 0..n).unwrap();
    // The expert opens the gripper, closes it on the can and opens it over the bin: the
    // first two transitions at least (the release may fall on the last frame).
    let count = valid[0..4].iter().filter(|&&v| v > 0.5).count();
    assert!((2..=4).contains(&count), "{count} keypoints: {report}");
    // The agentview camera is fixed: every frame of the episode has the same targets.
    assert_eq!(&kp[0..8], &kp[(n - 1) * 8..n * 8]);
    // Each keypoint, projected at the frame where it was found, lands on the gripper in the
    // replayed instance segmentation (within a pixel: the segmentation is 84 x 84).
    let info = &store.attrs()["task_info"];
    let gripper = 1 + info["instances"]
        .as_array()
        .unwrap()
        .iter()
        .position(|v| v.as_str().unwrap().to_lowercase().contains("gripper"))
        .expect("a gripper instance") as u8;
    let (_, pos) = store.read_f32("agent_pos", 0..n).unwrap();
    let (_, cams) = {
        let a = store.read("camera_agentview", 0..n).unwrap();
        let Values::F64(v) = a.values else {
            panic!("camera matrices are f64")
        };
        (a.shape, v)
    };
    let Values::U8(ids) = store.read("ids_agentview", 0..n).unwrap().values else {
        panic!("ids are u8")
    };
    // The end effector through each frame's projection: within the gripper's extent in the
    // replayed segmentation (it lies between the fingers) in nearly every frame.
    let project = |t: usize| project_eef(&cams, &pos, t);
    let on_gripper = |t: usize| {
        let pixels: Vec<(f64, f64)> = (0..84 * 84)
            .filter(|&i| ids[t * 84 * 84 + i] == gripper)
            .map(|i| ((i % 84) as f64, (i / 84) as f64))
            .collect();
        let [u, v] = project(t);
        let within = |c: f64, f: fn(&(f64, f64)) -> f64| {
            let lo = pixels.iter().map(f).fold(f64::INFINITY, f64::min);
            let hi = pixels.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
            (lo - 0.5..=hi + 0.5).contains(&c)
        };
        !pixels.is_empty() && within(u, |p| p.0) && within(v, |p| p.1)
    };
    let hits = (0..n).filter(|&t| on_gripper(t)).count();
    assert!(
        hits * 10 >= n * 9,
        "end effector on the gripper in {hits} of {n} frames"
    );
    // Each keypoint is the end effector's pixel at one of the episode's frames.
    for k in 0..count {
        let target = [f64::from(kp[2 * k]), f64::from(kp[2 * k + 1])];
        let found = (0..n).any(|t| {
            let p = project(t);
            (p[0] - target[0]).abs() < 1e-3 && (p[1] - target[1]).abs() < 1e-3
        });
        assert!(
            found,
            "keypoint {k} at {target:?} is no frame's end effector"
        );
    }
}

/// Exact flow by replay on the fixed agentview camera: still objects do not move, the
/// gripper's pixels move as the end effector's projection does, the last frame is zero.
fn check_flow(store_path: &std::path::Path) {
    let store = EpisodeStore::open(store_path).unwrap();
    let n = store.num_frames();
    let (_, flow) = store.read_f32("flow_agentview", 0..n).unwrap();
    let (_, pos) = store.read_f32("agent_pos", 0..n).unwrap();
    let Values::F64(cams) = store.read("camera_agentview", 0..n).unwrap().values else {
        panic!("camera matrices are f64")
    };
    let Values::U8(ids) = store.read("ids_agentview", 0..n).unwrap().values else {
        panic!("ids are u8")
    };
    let names: Vec<String> = store.attrs()["task_info"]["instances"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    let id = |name: &str| 1 + names.iter().position(|x| x == name).unwrap() as u8;
    let (bin, gripper) = (id("bin2"), id("PandaGripper0_right"));
    let px = 84 * 84;
    let project = |t: usize| project_eef(&cams, &pos, t);
    let (mut checked, mut worst) = (0, 0.0f64);
    for t in 0..n - 1 {
        let f = &flow[t * px * 2..(t + 1) * px * 2];
        for i in 0..px {
            if ids[t * px + i] == bin || ids[t * px + i] == 0 {
                assert!(
                    f[2 * i].abs() < 1e-3 && f[2 * i + 1].abs() < 1e-3,
                    "frame {t}: still pixel {i} moves"
                );
            }
        }
        let [a, b] = [project(t), project(t + 1)];
        let motion = [b[0] - a[0], b[1] - a[1]];
        let on: Vec<usize> = (0..px).filter(|&i| ids[t * px + i] == gripper).collect();
        if motion[0].hypot(motion[1]) > 0.5 && on.len() > 20 {
            let mean = |c: usize| {
                on.iter().map(|&i| f64::from(f[2 * i + c])).sum::<f64>() / on.len() as f64
            };
            let err = (mean(0) - motion[0]).hypot(mean(1) - motion[1]);
            worst = worst.max(err / motion[0].hypot(motion[1]));
            checked += 1;
        }
    }
    assert!(
        checked >= 10,
        "only {checked} frames with the gripper visibly moving"
    );
    // The gripper turns a little as it moves: its mean flow follows the end effector's
    // projected motion to within 30 %.
    assert!(
        worst < 0.3,
        "gripper flow off the end effector's motion by {worst:.2} of it"
    );
    assert!(flow[(n - 1) * px * 2..].iter().all(|&x| x == 0.0));
}

/// Frame `t`'s end effector (`agent_pos[0:3]`, 9 values a frame) through its 3 x 4 camera
/// projection (`cams`, 12 values a frame): (column, row) pixels.
fn project_eef(cams: &[f64], pos: &[f32], t: usize) -> [f64; 2] {
    let p = &cams[t * 12..t * 12 + 12];
    let x = [0, 1, 2].map(|i| f64::from(pos[t * 9 + i]));
    let h: Vec<f64> = (0..3)
        .map(|i| p[i * 4 + 3] + (0..3).map(|j| p[i * 4 + j] * x[j]).sum::<f64>())
        .collect();
    [h[0] / h[2], h[1] / h[2]]
}

/// Width and height from a PNG's IHDR chunk.
fn png_size(path: &std::path::Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(&b[1..4], b"PNG", "{} is not a PNG", path.display());
    let be = |i: usize| u32::from_be_bytes(b[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

/// A live robosuite filmstrip needs no `--camera` (the task's first) and gets its id and mask
/// rows by rendering each recorded simulator state with segmentation.
#[test]
fn render_shows_a_live_robosuite_episode_with_ids_and_masks() {
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("plain.png");
    let overlaid = dir.path().join("overlaid.png");
    let task = "robosuite:square:64";
    let text = manirep(&[
        "render",
        "--task",
        task,
        "--frames",
        "3",
        "--out",
        plain.to_str().unwrap(),
    ]);
    assert!(text.contains("3 of"), "{text}");
    manirep(&[
        "render",
        "--task",
        task,
        "--frames",
        "3",
        "--overlay",
        "ids,mask",
        "--out",
        overlaid.to_str().unwrap(),
    ]);
    let (w0, h0) = png_size(&plain);
    let (w1, h1) = png_size(&overlaid);
    assert!(w1 >= w0, "the legend only widens the strip: {w0} -> {w1}");
    // One more row of 64-pixel frames (at least) for the ids, the mask drawn with them.
    assert!(h1 >= h0 + 64, "{h0} -> {h1}");
}
