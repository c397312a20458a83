//! Tests of adding keys to a store (`StoreWriter::add_array` and friends) and of
//! `annotate::annotate_store` on a small PushT-like store.

use std::path::{Path, PathBuf};

use manirep_data::annotate::{
    self, AnnotateOptions, GroundTruth, global_matching_flow, patch_features, world_to_pixel,
};
use manirep_data::store::{
    self, ArrayData, CrashPoint, DType, Episode, EpisodeStore, StoreError, StoreWriter, Values,
};
use serde_json::{Map, Value, json};

const SIDE: usize = 8;
/// Contact flags of the two episodes: keypoints at frame 2 (the release at the last frame
/// gives none) and at frames 1 and 3.
const CONTACT: [&[f32]; 2] = [&[0., 0., 1., 1., 1., 0.], &[0., 1., 1., 0., 0.]];

fn agent(e: usize, t: usize) -> [f32; 2] {
    [
        100.0 + 10.0 * t as f32,
        200.0 + 5.0 * t as f32 + 50.0 * e as f32,
    ]
}

/// A textured image that moves one pixel right per frame.
fn image(e: usize, t: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(SIDE * SIDE * 3);
    for i in 0..SIDE {
        for j in 0..SIDE {
            let x = j as i64 - t as i64;
            for c in 0..3 {
                let h = (x * 73 + i as i64 * 151 + c * 37 + e as i64 * 11).rem_euclid(256);
                v.push(h as u8);
            }
        }
    }
    v
}

fn episode(e: usize) -> Episode {
    let t = CONTACT[e].len();
    let u8s = |shape: Vec<usize>, f: &dyn Fn(usize, usize) -> u8| {
        let n: usize = shape[1..].iter().product();
        let v = (0..t)
            .flat_map(|f_| (0..n).map(move |k| (f_, k)))
            .map(|(f_, k)| f(f_, k));
        ArrayData::new(shape, Values::U8(v.collect()))
    };
    let ids = |f: usize, k: usize| ((f + k + e) % 6) as u8;
    Episode::new()
        .with("ids_top", u8s(vec![t, SIDE, SIDE], &ids))
        .with("ids_wrist", u8s(vec![t, SIDE, SIDE], &|f, k| ids(f, k + 1)))
        .with(
            "image_top",
            ArrayData::new(
                vec![t, SIDE, SIDE, 3],
                Values::U8((0..t).flat_map(|f| image(e, f)).collect()),
            ),
        )
        .with(
            "image_wrist",
            ArrayData::new(
                vec![t, SIDE, SIDE, 3],
                Values::U8((0..t).flat_map(|f| image(e + 5, f)).collect()),
            ),
        )
        .with(
            "flow_top",
            ArrayData::new(
                vec![t, SIDE, SIDE, 2],
                Values::F32(vec![0.25; t * SIDE * SIDE * 2]),
            ),
        )
        .with(
            "agent_pos",
            ArrayData::new(
                vec![t, 2],
                Values::F32((0..t).flat_map(|f| agent(e, f)).collect()),
            ),
        )
        .with(
            "agent_contact",
            ArrayData::new(vec![t, 1], Values::F32(CONTACT[e].to_vec())),
        )
}

fn task_info() -> Value {
    json!({
        "task": "pusht",
        "cameras": {
            "top": {"width": SIDE, "height": SIDE, "span": 512.0, "center": [256.0, 256.0],
                    "follows": null,
                    "world_to_pixel": world_to_pixel([256.0, 256.0], 512.0, SIDE, SIDE)},
            "wrist": {"width": SIDE, "height": SIDE, "span": 128.0, "center": null,
                      "follows": "agent", "world_to_pixel": null},
        },
        "active_ids": [3, 2],
    })
}

fn make_store(info: Option<Value>) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.zarr");
    let mut attrs = Map::new();
    if let Some(i) = info {
        attrs.insert("task_info".into(), i);
    }
    let mut w = StoreWriter::create(&path, attrs).unwrap();
    w.set_sync(false);
    for e in 0..2 {
        w.append_episode(&episode(e)).unwrap();
    }
    (dir, path)
}

fn frames() -> usize {
    CONTACT.iter().map(|c| c.len()).sum()
}

fn extra(n: usize) -> ArrayData {
    ArrayData::new(
        vec![n, 3],
        Values::I32((0..n * 3).map(|i| i as i32 * 7 - 5).collect()),
    )
}

fn leftovers(path: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(path.join("data"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    v.sort();
    v
}

#[test]
fn add_array_round_trip_and_refusals() {
    let (_d, path) = make_store(None);
    let n = frames();
    let mut w = StoreWriter::open_append(&path).unwrap();
    let info = w.add_array("extra", &extra(n)).unwrap();
    assert_eq!(
        (info.name.as_str(), info.dtype, info.shape.clone()),
        ("extra", DType::I32, vec![n, 3])
    );
    drop(w);
    let r = EpisodeStore::open(&path).unwrap();
    assert_eq!(r.read("extra", 0..n).unwrap(), extra(n));
    assert_eq!(r.read("data/extra", 6..11).unwrap().shape, vec![5, 3]);
    assert!(store::check(&path).is_ok());
    assert!(leftovers(&path).is_empty());

    let mut w = StoreWriter::open_append(&path).unwrap();
    // An existing key is refused, and so is one already in the episodes.
    for key in ["extra", "agent_pos"] {
        let e = w.add_array(key, &extra(n)).unwrap_err().to_string();
        assert!(
            e.contains(&format!("key 'data/{key}'")) && e.contains("already exists"),
            "{e}"
        );
    }
    // Wrong frame counts: one line naming the key.
    for bad in [n - 1, n + 1] {
        let e = w.add_array("other", &extra(bad)).unwrap_err().to_string();
        assert_eq!(
            e,
            format!(
                "store {}: key 'data/other': has {bad} frames but the store has {n} (one value per frame)",
                path.display()
            )
        );
    }
    // Values that do not fill the shape.
    let torn = ArrayData::new(vec![n, 3], Values::I32(vec![0; 5]));
    assert!(w.add_array("other", &torn).is_err());
    // Invalid names.
    assert!(w.add_array(".hidden", &extra(n)).is_err());
    // Replacing may change dtype and shape.
    let f = ArrayData::new(
        vec![n],
        Values::F32((0..n).map(|i| i as f32 / 2.0).collect()),
    );
    w.replace_array("extra", &f).unwrap();
    drop(w);
    let r = EpisodeStore::open(&path).unwrap();
    assert_eq!(r.read("extra", 0..n).unwrap(), f);
    let report = store::check(&path).unwrap();
    assert!(
        report
            .keys
            .iter()
            .any(|k| k.name == "extra" && k.shape == vec![n])
    );
    assert!(leftovers(&path).is_empty());
}

#[test]
fn a_store_without_episodes_takes_no_keys() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("e.zarr");
    let mut w = StoreWriter::create(&path, Map::new()).unwrap();
    let e = w.add_array("x", &extra(0)).unwrap_err().to_string();
    assert!(e.contains("no episodes"), "{e}");
}

#[test]
fn chunked_writes_match_one_write() {
    // A key large enough for several chunks, written in uneven pieces.
    let (_d, path) = make_store(None);
    let n = frames();
    let side = 700; // 700 * 700 bytes a frame: 4 frames a chunk
    let values: Vec<u8> = (0..n * side * side).map(|i| (i % 253) as u8).collect();
    let mut w = StoreWriter::open_append(&path).unwrap();
    let mut new = w
        .begin_array("big", DType::U8, &[side, side], false)
        .unwrap();
    let per = side * side;
    for piece in [0..3, 3..4, 4..9, 9..11] {
        new.write(&Values::U8(
            values[piece.start * per..piece.end * per].to_vec(),
        ))
        .unwrap();
    }
    assert_eq!(new.frames_written(), n);
    // Too many frames are refused before anything is stored.
    assert!(new.write(&Values::U8(vec![0; per])).is_err());
    // A dtype mismatch too.
    assert!(new.write(&Values::F32(vec![0.0; per])).is_err());
    new.finish().unwrap();
    drop(w);
    let r = EpisodeStore::open(&path).unwrap();
    assert_eq!(r.read("big", 0..n).unwrap().values, Values::U8(values));
    store::check(&path).unwrap();
}

#[test]
fn unfinished_arrays_leave_nothing_behind() {
    let (_d, path) = make_store(None);
    let n = frames();
    let mut w = StoreWriter::open_append(&path).unwrap();
    {
        let mut new = w.begin_array("extra", DType::I32, &[3], false).unwrap();
        new.write(&Values::I32(vec![1; 3 * 4])).unwrap();
        // Too few frames: finish refuses and the drop removes the temporary array.
        let e = new.finish().unwrap_err().to_string();
        assert!(e.contains("has 4 frames but the store has 11"), "{e}");
    }
    assert!(leftovers(&path).is_empty());
    assert!(EpisodeStore::open(&path).unwrap().key("extra").is_none());
    // The writer still works.
    w.add_array("extra", &extra(n)).unwrap();
    store::check(&path).unwrap();
}

#[test]
fn appending_to_an_annotated_store_needs_the_new_keys() {
    let (_d, path) = make_store(None);
    let n = frames();
    let mut w = StoreWriter::open_append(&path).unwrap();
    w.add_array("extra", &extra(n)).unwrap();
    let ep = episode(0);
    let e = w.append_episode(&ep).unwrap_err().to_string();
    assert!(
        e.contains("key 'data/extra': is missing from the episode") && e.contains("annotat"),
        "{e}"
    );
    assert!(!e.contains('\n'));
    let t = ep.num_frames();
    w.append_episode(&ep.with("extra", extra(t))).unwrap();
    drop(w);
    // A fresh writer knows the key as well.
    let mut w = StoreWriter::open_append(&path).unwrap();
    assert!(w.append_episode(&episode(1)).is_err());
    drop(w);
    let report = store::check(&path).unwrap();
    assert_eq!((report.episodes, report.frames), (3, n + t));
}

/// A killed add leaves a store that passes `check` without the key, and the next add
/// (here through `annotate_store`) cleans up.
#[test]
fn crashes_while_adding_leave_a_sound_store() {
    for point in [CrashPoint::AddBeforeRename, CrashPoint::AddAfterRename] {
        let (_d, path) = make_store(Some(task_info()));
        let n = frames();
        let mut w = StoreWriter::open_append(&path).unwrap();
        w.crash_at(Some(point));
        let ids = EpisodeStore::open(&path)
            .unwrap()
            .read("ids_top", 0..n)
            .unwrap();
        let fake = ArrayData::new(ids.shape.clone(), ids.values);
        match w.add_array("mask_top", &fake) {
            Err(StoreError::Interrupted { point: p, .. }) => assert_eq!(p, point),
            other => panic!("{point:?}: {other:?}"),
        }
        drop(w);
        let data = path.join("data");
        match point {
            CrashPoint::AddBeforeRename => {
                assert_eq!(leftovers(&path).len(), 1, "{point:?}");
                assert!(!data.join("mask_top").exists());
            }
            _ => {
                assert!(leftovers(&path).is_empty());
                assert!(data.join("mask_top/zarr.json").is_file());
            }
        }
        let report = store::check(&path).unwrap();
        assert!(
            report.keys.iter().all(|k| k.name != "mask_top"),
            "{point:?}"
        );
        assert!(EpisodeStore::open(&path).unwrap().key("mask_top").is_none());

        // The next annotation neither trips over nor keeps the leftovers.
        annotate::annotate_store(&path, &[GroundTruth::Mask], 0.5, false).unwrap();
        assert!(leftovers(&path).is_empty(), "{point:?}");
        let r = EpisodeStore::open(&path).unwrap();
        let mask = r.read("mask_top", 0..n).unwrap();
        let Values::U8(m) = mask.values else { panic!() };
        assert!(
            m.iter().all(|&x| x <= 1),
            "the real mask, not the stale ids"
        );
        store::check(&path).unwrap();
    }
}

#[test]
fn a_write_cut_off_mid_array_is_ignored_then_cleaned() {
    let (_d, path) = make_store(Some(task_info()));
    let mut w = StoreWriter::open_append(&path).unwrap();
    // Frames of 700 x 700 bytes, 4 to a chunk: 5 frames store one chunk.
    let mut new = w
        .begin_array("mask_top", DType::U8, &[700, 700], false)
        .unwrap();
    new.write(&Values::U8(vec![1; 5 * 700 * 700])).unwrap();
    // As if the process died here: no drop, no metadata, a partial temporary array.
    std::mem::forget(new);
    drop(w);
    assert_eq!(leftovers(&path).len(), 1);
    store::check(&path).unwrap();
    assert!(EpisodeStore::open(&path).unwrap().key("mask_top").is_none());
    annotate::annotate_store(&path, &[GroundTruth::Mask], 0.5, false).unwrap();
    assert!(leftovers(&path).is_empty());
    store::check(&path).unwrap();
}

fn read_f32(r: &EpisodeStore, key: &str) -> Vec<f32> {
    r.read_f32(key, 0..r.num_frames()).unwrap().1
}

#[test]
fn annotate_store_writes_masks_keypoints_and_missing_flow() {
    let (_d, path) = make_store(Some(task_info()));
    let n = frames();
    let opts = AnnotateOptions {
        threads: 2,
        ..AnnotateOptions::default()
    };
    let mut calls = 0;
    let report = annotate::annotate_store_with(
        &path,
        &[GroundTruth::Flow, GroundTruth::Keypoints, GroundTruth::Mask],
        &opts,
        &mut |_, done, total| {
            assert!(done >= 1 && done <= total && total == 2);
            calls += 1;
        },
    )
    .unwrap();
    assert!(calls > 0);
    let written: Vec<(String, Vec<usize>)> = report
        .written
        .iter()
        .map(|k| (k.name.clone(), k.shape.clone()))
        .collect();
    assert_eq!(
        written,
        vec![
            ("mask_top".to_string(), vec![n, SIDE, SIDE]),
            ("mask_wrist".to_string(), vec![n, SIDE, SIDE]),
            ("keypoints_top".to_string(), vec![n, 4, 2]),
            ("keypoints_valid_top".to_string(), vec![n, 4]),
            ("keypoints_wrist".to_string(), vec![n, 4, 2]),
            ("keypoints_valid_wrist".to_string(), vec![n, 4]),
            ("flow_wrist".to_string(), vec![n, SIDE, SIDE, 2]),
        ]
    );
    assert_eq!(report.skipped.len(), 1);
    assert_eq!(report.skipped[0].key, "flow_top");
    assert_eq!(report.keypoints_per_episode, Some(vec![1, 2]));
    let text = report.to_string();
    assert!(text.contains("wrote mask_top uint8 [11, 8, 8]"), "{text}");
    assert!(text.contains("skipped flow_top: exists"), "{text}");
    store::check(&path).unwrap();

    let r = EpisodeStore::open(&path).unwrap();
    // Masks: ids 2 and 3 are active.
    for cam in ["top", "wrist"] {
        let ids = r.read(&format!("ids_{cam}"), 0..n).unwrap().values;
        let mask = r.read(&format!("mask_{cam}"), 0..n).unwrap().values;
        let (Values::U8(ids), Values::U8(mask)) = (ids, mask) else {
            panic!()
        };
        for (i, m) in ids.iter().zip(&mask) {
            assert_eq!(*m, u8::from(*i == 2 || *i == 3));
        }
    }
    // Keypoints of the top camera: the same for every frame of an episode.
    let kp = read_f32(&r, "keypoints_top");
    let valid = read_f32(&r, "keypoints_valid_top");
    let scale = SIDE as f32 / 512.0;
    let ends = [0, 6, 11];
    let kps: [&[usize]; 2] = [&[2], &[1, 3]];
    for e in 0..2 {
        for f in ends[e]..ends[e + 1] {
            let mut want = [0.0f32; 8];
            let mut want_valid = [0.0f32; 4];
            for (k, &t) in kps[e].iter().enumerate() {
                let a = agent(e, t);
                want[2 * k] = a[0] * scale;
                want[2 * k + 1] = a[1] * scale;
                want_valid[k] = 1.0;
            }
            assert_eq!(&kp[8 * f..8 * f + 8], &want, "frame {f}");
            assert_eq!(&valid[4 * f..4 * f + 4], &want_valid, "frame {f}");
        }
    }
    // Wrist: the keypoints seen by the camera of each frame (agent at the image centre).
    let kp = read_f32(&r, "keypoints_wrist");
    let valid = read_f32(&r, "keypoints_valid_wrist");
    let scale = SIDE as f32 / 128.0;
    for e in 0..2 {
        for f in ends[e]..ends[e + 1] {
            let here = agent(e, f - ends[e]);
            for (k, &t) in kps[e].iter().enumerate() {
                let a = agent(e, t);
                let u = (a[0] - here[0]) * scale + SIDE as f32 / 2.0;
                let v = (a[1] - here[1]) * scale + SIDE as f32 / 2.0;
                assert!((kp[8 * f + 2 * k] - u).abs() < 1e-4, "frame {f} kp {k}");
                assert!((kp[8 * f + 2 * k + 1] - v).abs() < 1e-4, "frame {f} kp {k}");
            }
            assert_eq!(
                valid[4 * f..4 * f + 4].iter().sum::<f32>(),
                kps[e].len() as f32
            );
        }
    }
    // Exact flow untouched; estimated flow is global matching of patch features.
    assert!(read_f32(&r, "flow_top").iter().all(|&x| x == 0.25));
    let flow = read_f32(&r, "flow_wrist");
    let images = r.read("image_wrist", 0..n).unwrap().values;
    let Values::U8(images) = images else { panic!() };
    let frame = SIDE * SIDE * 3;
    let fpix = SIDE * SIDE * 2;
    for f in 0..n {
        let got = &flow[f * fpix..(f + 1) * fpix];
        if f == 5 || f == 10 {
            assert!(
                got.iter().all(|&x| x == 0.0),
                "last frame {f} of an episode"
            );
            continue;
        }
        let (f1, d) = patch_features(&images[f * frame..][..frame], SIDE, SIDE, 2);
        let (f2, _) = patch_features(&images[(f + 1) * frame..][..frame], SIDE, SIDE, 2);
        let want = global_matching_flow(&f1, &f2, SIDE, SIDE, d, opts.flow_temperature);
        assert_eq!(got, want.as_slice(), "frame {f}");
    }
    // Provenance.
    let ann = &r.attrs()["annotations"];
    assert_eq!(ann["flow_wrist"]["method"], "global_matching");
    assert_eq!(ann["keypoints_top"]["epsilon"], 0.5);
    assert_eq!(ann["mask_top"]["active_ids"], json!([3, 2]));
    drop(r);

    // Again: refused as a whole, nothing written.
    let e = annotate::annotate_store(&path, &[GroundTruth::Mask, GroundTruth::Flow], 0.5, false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("already has mask_top, mask_wrist, flow_wrist") && e.contains("replace"),
        "{e}"
    );
    // With replace: masks and the estimated flow are rewritten, the exact flow kept.
    let report =
        annotate::annotate_store(&path, &[GroundTruth::Mask, GroundTruth::Flow], 0.5, true)
            .unwrap();
    let names: Vec<&str> = report.written.iter().map(|k| k.name.as_str()).collect();
    assert_eq!(names, ["mask_top", "mask_wrist", "flow_wrist"]);
    assert_eq!(report.skipped[0].key, "flow_top");
    store::check(&path).unwrap();
    let r = EpisodeStore::open(&path).unwrap();
    assert!(read_f32(&r, "flow_top").iter().all(|&x| x == 0.25));
    assert_eq!(read_f32(&r, "flow_wrist"), flow);
}

#[test]
fn annotate_store_says_what_is_missing() {
    // No task_info.
    let (_d, path) = make_store(None);
    let e = annotate::annotate_store(&path, &[GroundTruth::Mask], 0.5, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("task_info.cameras"), "{e}");

    // No contact trace.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.zarr");
    let mut attrs = Map::new();
    attrs.insert("task_info".into(), task_info());
    let mut w = StoreWriter::create(&path, attrs).unwrap();
    let mut ep = episode(0);
    ep.arrays.remove("agent_contact");
    w.append_episode(&ep).unwrap();
    drop(w);
    let e = annotate::annotate_store(&path, &[GroundTruth::Keypoints], 0.5, false)
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        format!(
            "store {}: has no key 'agent_contact' (the gripper/contact trace Algorithm 2 finds keypoints in)",
            path.display()
        )
    );
    // Masks still work there, and a camera without ids is reported, not an error.
    let mut info = task_info();
    info["cameras"]["side"] = json!({"width": 4});
    let dir2 = tempfile::tempdir().unwrap();
    let path2 = dir2.path().join("s.zarr");
    let mut attrs = Map::new();
    attrs.insert("task_info".into(), info);
    let mut w = StoreWriter::create(&path2, attrs).unwrap();
    w.append_episode(&episode(1)).unwrap();
    drop(w);
    let report = annotate::annotate_store(
        &path2,
        &[GroundTruth::Mask, GroundTruth::Keypoints],
        0.5,
        false,
    )
    .unwrap();
    let skipped: Vec<&str> = report.skipped.iter().map(|s| s.key.as_str()).collect();
    assert_eq!(skipped, ["mask_side", "keypoints_side"]);
}

#[test]
fn tfd_labels_mark_the_contact_transitions_and_box_the_agent_and_block() {
    let mut info = task_info();
    info["ids"] = json!([[2, "goal"], [3, "block"], [4, "agent"]]);
    let (_d, path) = make_store(Some(info));
    let report = annotate::annotate_tfd(&path, None, false).unwrap();
    assert_eq!(report.changes_per_episode, vec![1, 2]);
    let r = EpisodeStore::open(&path).unwrap();
    let Values::U8(flags) = r.read(annotate::STATE_CHANGE, 0..frames()).unwrap().values else {
        panic!("u8 flags")
    };
    // Episode 0's transition at frame 2, episode 1's (frames 6..11) at its frames 1 and 3.
    assert_eq!(flags, vec![0, 0, 1, 0, 0, 0, 0, 1, 0, 1, 0]);
    // Frame 0 of episode 0 on the top camera: id (k % 6) at pixel k (row k / 8, column
    // k % 8): the agent (4) in columns 0..=6 of every row, the block (3) in columns 1..=7.
    let boxes = r.read_f32("boxes_top", 0..1).unwrap().1;
    let s = SIDE as f32;
    let want = [3.5 / s, 0.5, 7.0 / s, 1.0, 4.5 / s, 0.5, 7.0 / s, 1.0];
    for (x, y) in boxes.iter().zip(want) {
        assert!((x - y).abs() < 1e-6, "{boxes:?}");
    }
    let valid = r.read_f32("boxes_valid_top", 0..frames()).unwrap().1;
    assert!(valid.iter().all(|&v| v == 1.0));
    // Written keys are refused a second time unless replaced.
    let e = annotate::annotate_tfd(&path, None, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("already has state_change"), "{e}");
    assert!(annotate::annotate_tfd(&path, None, true).is_ok());
    assert!(store::check(&path).is_ok());
}
