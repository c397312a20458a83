//! `manirep_data::annotate` on a store of real PushT frames: the task's `describe()` is what
//! the annotator reads (camera models, active ids), and its output agrees with the ground
//! truth the environment records.

use manirep_data::annotate::{self, GroundTruth, active_mask, transition_indices};
use manirep_data::store::{self, ArrayData, Episode, EpisodeStore, StoreWriter, Values};
use manirep_sim::Env;
use manirep_sim::pusht::{PushT, PushTConfig, ids};
use serde_json::Map;

const SIDE: usize = 16;

/// One expert episode of seed 0, keyed as `manirep demos` stores it (the keys annotate uses).
fn episode(env: &mut PushT) -> Episode {
    let mut obs = env.reset(0);
    let mut keys: Vec<(String, Vec<ArrayData>)> = Vec::new();
    let mut push = |name: String, a: ArrayData| match keys.iter_mut().find(|(k, _)| *k == name) {
        Some((_, v)) => v.push(a),
        None => keys.push((name, vec![a])),
    };
    for _ in 0..300 {
        for (cam, img) in ["top", "wrist"].iter().zip(&obs.images) {
            push(
                format!("image_{cam}"),
                ArrayData::new(vec![SIDE, SIDE, 3], Values::U8(img.data.clone())),
            );
        }
        push(
            "agent_pos".into(),
            ArrayData::new(vec![2], Values::F32(obs.low_dim.clone())),
        );
        for (k, a) in env.frame_extras() {
            push(k, a);
        }
        let action = env.expert_action();
        let step = env.step(&action);
        for (k, a) in env.step_extras() {
            push(k, a);
        }
        obs = step.obs;
        if step.done {
            break;
        }
    }
    let mut ep = Episode::new();
    for (k, frames) in keys {
        ep.insert(k, ArrayData::stack(&frames).unwrap());
    }
    ep
}

#[test]
fn annotating_pusht_frames() {
    let mut env = PushT::new(PushTConfig {
        resolution: SIDE,
        ..PushTConfig::default()
    });
    let ep = episode(&mut env);
    let n = ep.num_frames();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pusht.zarr");
    let mut attrs = Map::new();
    attrs.insert("task_info".into(), env.describe());
    let mut w = StoreWriter::create(&path, attrs).unwrap();
    w.set_sync(false);
    w.append_episode(&ep).unwrap();
    drop(w);

    let report =
        annotate::annotate_store(&path, &GroundTruth::ALL, annotate::CONTACT_EPSILON, false)
            .unwrap();
    let skipped: Vec<&str> = report.skipped.iter().map(|s| s.key.as_str()).collect();
    assert_eq!(skipped, ["flow_top", "flow_wrist"], "exact flow is kept");
    assert_eq!(report.written.len(), 6);
    store::check(&path).unwrap();
    let r = EpisodeStore::open(&path).unwrap();

    // Masks: block and goal.
    for cam in ["top", "wrist"] {
        let Values::U8(i) = r.read(&format!("ids_{cam}"), 0..n).unwrap().values else {
            panic!()
        };
        let Values::U8(m) = r.read(&format!("mask_{cam}"), 0..n).unwrap().values else {
            panic!()
        };
        assert_eq!(m, active_mask(&i, &[ids::BLOCK, ids::GOAL]));
        assert!(m.contains(&1) && m.contains(&0));
    }

    // Keypoints: the expert pushes, so there are contact transitions.
    let (_, contact) = r.read_f32("agent_contact", 0..n).unwrap();
    let (_, pos) = r.read_f32("agent_pos", 0..n).unwrap();
    let trace: Vec<[f64; 2]> = contact.iter().map(|&c| [c as f64, c as f64]).collect();
    let idx = transition_indices(&trace, 0.5);
    assert!(
        !idx.is_empty(),
        "no contact transition in the expert's episode"
    );
    assert_eq!(report.keypoints_per_episode, Some(vec![idx.len()]));
    let (_, top) = r.read_f32("keypoints_top", 0..n).unwrap();
    let (_, wrist) = r.read_f32("keypoints_wrist", 0..n).unwrap();
    let (_, valid) = r.read_f32("keypoints_valid_wrist", 0..n).unwrap();
    let scale = SIDE as f32 / 512.0;
    for (k, &t) in idx.iter().take(4).enumerate() {
        // The top camera sees the agent at x * W / 512 in every frame.
        for f in 0..n {
            assert!((top[8 * f + 2 * k] - pos[2 * t] * scale).abs() < 1e-4);
            assert!((top[8 * f + 2 * k + 1] - pos[2 * t + 1] * scale).abs() < 1e-4);
            assert_eq!(valid[4 * f + k], 1.0);
        }
        // The wrist camera of the keypoint's own frame has the agent at its centre.
        let centre = SIDE as f32 / 2.0;
        assert!((wrist[8 * t + 2 * k] - centre).abs() < 1e-3, "keypoint {k}");
        assert!(
            (wrist[8 * t + 2 * k + 1] - centre).abs() < 1e-3,
            "keypoint {k}"
        );
        // And it agrees with the renderer's camera at any frame.
        let cam = manirep_sim::pusht::render::Camera {
            center: [pos[0] as f64, pos[1] as f64],
            span: 128.0,
            width: SIDE,
            height: SIDE,
        };
        let want = cam.world_to_pixel([pos[2 * t] as f64, pos[2 * t + 1] as f64]);
        assert!((wrist[2 * k] as f64 - want[0]).abs() < 1e-3);
        assert!((wrist[2 * k + 1] as f64 - want[1]).abs() < 1e-3);
    }
}
