//! robosuite demonstrations end to end through the real binary: the scripted expert records
//! episodes with their simulator states, and `annotate --aux mask` replays those states to
//! get instance ids and active-object masks. Needs the robosuite environment (`.ci/run`
//! makes it; the README's test command points MANIREP_ROBOSUITE_PYTHON at it).

use manirep_bridge::{RemoteEnv, remote_config};
use manirep_data::store::{EpisodeStore, Values};
use std::process::Command;

fn manirep(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_manirep"))
        .args(args)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "manirep {args:?} failed:\n{text}");
    text
}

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

    let report = manirep(&["annotate", store_arg, "--aux", "mask"]);
    assert!(report.contains("ids_agentview"), "{report}");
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
