//! Ego4D's FHO annotations and videos into a store, on files written in their format here: a
//! video (OpenCV's FFmpeg encoder in the worker's Python) of a bright square moving right, a
//! state change / PNR file with a positive and a negative clip, and a detection file whose
//! PNR frame boxes the square and a hand. Needs the worker environment, as the robosuite tests.

use manirep_bridge::ego4d::{CAMERA, Ego4dOptions, import};
use manirep_data::store::{EpisodeStore, Values};
use serde_json::json;
use std::path::Path;
use std::process::Command;

const W: usize = 64;
const H: usize = 48;
const FRAMES: usize = 40;

/// The square's left edge at frame `t` (it is 10 x 10, rows 19..29).
fn square_x(t: usize) -> usize {
    4 + t
}

fn write_video(path: &Path) {
    let python = manirep_bridge::python::robosuite_python().unwrap_or_else(|e| panic!("{e}"));
    let script = format!(
        "import cv2, numpy as np\n\
         w = cv2.VideoWriter('{}', cv2.VideoWriter_fourcc(*'mp4v'), 30, ({W}, {H}))\n\
         assert w.isOpened()\n\
         for t in range({FRAMES}):\n\
         \x20   f = np.zeros(({H}, {W}, 3), np.uint8)\n\
         \x20   f[19:29, 4 + t:14 + t] = 255\n\
         \x20   w.write(f)\n\
         w.release()\n",
        path.display()
    );
    let ok = Command::new(python).args(["-c", &script]).status().unwrap();
    assert!(ok.success(), "writing the test video");
}

#[test]
fn clips_become_episodes_with_their_state_change_and_boxes() {
    let tmp = tempfile::tempdir().unwrap();
    let videos = tmp.path().join("videos");
    std::fs::create_dir_all(&videos).unwrap();
    write_video(&videos.join("v1.mp4"));
    let oscc = tmp.path().join("fho_oscc-pnr_train.json");
    let clip = |start: u64, end: u64, change: bool, pnr: Option<u64>| {
        json!({"clip_uid": null, "unique_id": format!("v1-{start}"), "video_uid": "v1",
               "parent_start_frame": start, "parent_end_frame": end, "state_change": change,
               "parent_pnr_frame": pnr})
    };
    let clips = json!({"clips": [clip(0, 28, true, Some(15)), clip(8, 36, false, None)]});
    std::fs::write(&oscc, clips.to_string()).unwrap();
    let scod = tmp.path().join("fho_scod_train.json");
    let bbox = |t: &str, x: usize, y: usize, w: usize, h: usize| json!({"object_type": t, "structured_noun": "x", "bbox": {"x": x, "y": y, "width": w, "height": h}});
    let pnr = json!({"frame_number": 16, "width": W, "height": H, "bbox": [
        bbox("object_of_change", square_x(16), 19, 10, 10),
        bbox("left_hand", 0, 0, 8, 8),
        bbox("right_hand", square_x(16) + 10, 20, 8, 8),
    ]});
    std::fs::write(
        &scod,
        json!({"clips": [{"video_uid": "v1", "clip_uid": "c", "pnr_frame": pnr}]}).to_string(),
    )
    .unwrap();

    let out = tmp.path().join("ego.zarr");
    let opts = Ego4dOptions {
        frames: 8,
        size: 32,
        limit: Some(1),
    };
    // One clip first, then a rerun appends the other.
    assert_eq!(
        import(&oscc, Some(&scod), &videos, &out, &opts, &mut |_, _| {}).unwrap(),
        (1, 1)
    );
    let all = Ego4dOptions {
        limit: None,
        ..opts.clone()
    };
    let err = import(&oscc, None, &videos, &out, &all, &mut |_, _| {}).unwrap_err();
    assert!(err.contains("was not made by this import"), "{err}");
    assert_eq!(
        import(&oscc, Some(&scod), &videos, &out, &all, &mut |_, _| {}).unwrap(),
        (1, 2)
    );

    let store = EpisodeStore::open(&out).unwrap();
    assert_eq!(store.num_episodes(), 2);
    assert_eq!(store.episode_range(0), 0..8);
    let Values::U8(flags) = store.read("state_change", 0..16).unwrap().values else {
        panic!()
    };
    // Clip 0 samples frames 0, 4, 8, 12, 16, 20, 24, 28: the PNR (15) is nearest frame 16.
    assert_eq!(&flags[..8], &[0, 0, 0, 0, 1, 0, 0, 0]);
    assert!(
        flags[8..].iter().all(|&f| f == 0),
        "the negative clip has no change"
    );
    let boxes = store.read_f32(&format!("boxes_{CAMERA}"), 0..16).unwrap().1;
    let valid = store
        .read_f32(&format!("boxes_valid_{CAMERA}"), 0..16)
        .unwrap()
        .1;
    // 64 x 48 to 32: scaled by 2/3 to 43 x 32 (rounded), 5 columns cut on the left.
    let (sx, ox) = (43.0 / 64.0, 5.0);
    let want_object = [
        ((square_x(16) as f64 + 5.0) * sx - ox) / 32.0,
        24.0 * (32.0 / 48.0) / 32.0,
    ];
    assert_eq!(&valid[8..10], &[1.0, 1.0], "boxes at sampled frame 4");
    let object = &boxes[(4 * 2 + 1) * 4..(4 * 2 + 2) * 4];
    assert!(
        (f64::from(object[0]) - want_object[0]).abs() < 1e-4,
        "{object:?}"
    );
    assert!(
        (f64::from(object[1]) - want_object[1]).abs() < 1e-4,
        "{object:?}"
    );
    // The hand nearest the object is the right one.
    let hand = &boxes[(4 * 2) * 4..(4 * 2 + 1) * 4];
    assert!(f64::from(hand[0]) > want_object[0], "{hand:?}");
    // Boxes only where annotated: frame 16 is also the negative clip's sample 2 (8, 12, 16, ...).
    assert_eq!(&valid[(8 + 2) * 2..(8 + 2) * 2 + 2], &[1.0, 1.0]);
    assert_eq!(valid.iter().sum::<f32>(), 4.0, "boxes only where annotated");
    // The decoded frames show the square where the video drew it (frame 16 at sample 4).
    let Values::U8(px) = store.read(&format!("image_{CAMERA}"), 4..5).unwrap().values else {
        panic!()
    };
    let at = |x: usize, y: usize| px[(y * 32 + x) * 3] as i32;
    let cx = (want_object[0] * 32.0) as usize;
    assert!(
        at(cx, 16) > 200 && at(2, 2) < 50,
        "square {} background {}",
        at(cx, 16),
        at(2, 2)
    );

    // A missing video is named.
    std::fs::remove_file(videos.join("v1.mp4")).unwrap();
    let err = import(
        &oscc,
        None,
        &videos,
        &tmp.path().join("other.zarr"),
        &all,
        &mut |_, _| {},
    )
    .unwrap_err();
    assert!(err.contains("v1.mp4") && err.contains("missing"), "{err}");
}
