//! LeRobot datasets in and out, against datasets the `lerobot` package wrote and what it read
//! back from them (`tools/lerobot_fixture.py write`: format v3 by lerobot 0.4.4, v2.1 by lerobot
//! 0.3.3, the `-v21` fixtures; the export side is also loaded by `lerobot` itself with
//! `tools/lerobot_fixture.py check-export`, docs/LEROBOT.md).
//! Needs FFmpeg's `ffmpeg` and `ffprobe` (tools/setup-tests.sh installs them).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use arrow_array::{
    Array, ArrayRef, BooleanArray, Float64Array, Int64Array, ListArray, RecordBatch,
};
use arrow_schema::DataType;
use manirep_data::store::{EpisodeStore, Values};
use manirep_lerobot::{ExportOptions, ImageStorage, ImportOptions, export, import};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn none() -> ImportOptions {
    ImportOptions::default()
}

/// Export options with every default.
fn options(images: ImageStorage) -> ExportOptions {
    ExportOptions {
        images,
        fps: None,
        task: None,
        robot_type: None,
        keys: None,
    }
}

fn quiet() -> impl FnMut(usize, usize) {
    |_, _| {}
}

fn expected(name: &str) -> Value {
    let text = std::fs::read_to_string(fixtures().join(format!("{name}.expected.json"))).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// What lerobot decoded for camera `feature`, frame after frame (H x W x 3 each).
fn expected_frames(name: &str, feature: &str) -> Vec<u8> {
    let path = fixtures().join(format!("{name}.{feature}.png"));
    image::open(&path).unwrap().to_rgb8().into_raw()
}

/// The store's arrays equal what `LeRobotDataset` returned for every frame: numbers exactly,
/// camera frames within `pixel_tolerance` (video decoders may round colour conversion
/// differently; with the same FFmpeg they agree exactly).
fn assert_matches_lerobot(store: &Path, name: &str, pixel_tolerance: u8) {
    let s = EpisodeStore::open(store).unwrap();
    let exp = expected(name);
    let frames = exp["frames"].as_array().unwrap();
    assert_eq!(s.num_frames(), frames.len());
    // Episode bounds and frame order: episode_index and frame_index of each stored frame.
    let mut e = 0;
    for (i, f) in frames.iter().enumerate() {
        if i == s.episode_ends()[e] {
            e += 1;
        }
        assert_eq!(
            f["episode_index"][0].as_u64().unwrap() as usize,
            e,
            "frame {i}"
        );
        let start = s.episode_range(e).start;
        assert_eq!(
            f["frame_index"][0].as_u64().unwrap() as usize,
            i - start,
            "frame {i}"
        );
    }
    let keys: serde_json::Map<String, Value> =
        serde_json::from_value(s.attrs()["lerobot"]["keys"].clone()).unwrap();
    let tasks = s.attrs()["tasks"].as_array().unwrap();
    let task_index = s
        .read("task_index", 0..s.num_frames())
        .unwrap()
        .values
        .to_f64();
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f["task"], tasks[task_index[i] as usize], "frame {i}");
    }
    for (key, feature) in &keys {
        let feature = feature.as_str().unwrap();
        let stored = s.read(key, 0..s.num_frames()).unwrap();
        if exp["cameras"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c == feature)
        {
            let Values::U8(px) = stored.values else {
                panic!("{key} is not uint8")
            };
            let want = expected_frames(name, feature);
            assert_eq!(px.len(), want.len(), "{key}");
            let worst = px
                .iter()
                .zip(&want)
                .map(|(a, b)| a.abs_diff(*b))
                .max()
                .unwrap();
            assert!(
                worst <= pixel_tolerance,
                "{key}: pixels differ by up to {worst}"
            );
            continue;
        }
        let got = stored.values.to_f64();
        let per = got.len() / frames.len();
        for (i, f) in frames.iter().enumerate() {
            let want: Vec<f64> = f[feature]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().or(v.as_bool().map(|b| b as u8 as f64)).unwrap())
                .collect();
            assert_eq!(&got[i * per..(i + 1) * per], &want[..], "{key} frame {i}");
        }
    }
}

#[test]
fn import_gives_what_lerobot_reads() {
    let dir = tempfile::tempdir().unwrap();
    let all = [
        ("video", 2),
        ("image", 1),
        ("video-v21", 2),
        ("image-v21", 1),
    ];
    for (name, cameras) in all {
        let out = dir.path().join(format!("{name}.zarr"));
        let s = import(&fixtures().join(name), &out, &none(), &mut quiet()).unwrap();
        assert_eq!((s.episodes, s.frames, s.cameras.len()), (3, 19, cameras));
        assert_matches_lerobot(&out, name, 2);
        let st = EpisodeStore::open(&out).unwrap();
        assert_eq!(st.episode_ends(), &[5, 13, 19]);
        assert_eq!(st.attrs()["fps"], 10.0);
    }
}

/// Every array of two stores, key by key.
fn arrays(store: &Path) -> Vec<(String, Values)> {
    let s = EpisodeStore::open(store).unwrap();
    s.keys()
        .into_iter()
        .map(|k| {
            (
                k.name.clone(),
                s.read(&k.name, 0..s.num_frames()).unwrap().values,
            )
        })
        .collect()
}

#[test]
fn a_camera_can_be_named_for_the_task_that_evaluates_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("named.zarr");
    let opts = ImportOptions {
        cameras: vec![("observation.image".into(), "top".into())],
    };
    let s = import(&fixtures().join("image"), &out, &opts, &mut quiet()).unwrap();
    assert_eq!(s.cameras, ["top"]);
    let st = EpisodeStore::open(&out).unwrap();
    assert!(st.key("image_top").is_some() && st.key("image_image").is_none());
    assert_eq!(st.attrs()["cameras"], serde_json::json!(["top"]));
    assert_matches_lerobot(&out, "image", 0);
    let bad = ImportOptions {
        cameras: vec![("observation.state".into(), "top".into())],
    };
    let e = import(
        &fixtures().join("image"),
        &dir.path().join("x"),
        &bad,
        &mut quiet(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no camera feature 'observation.state'"), "{e}");
}

#[test]
fn export_round_trips_through_the_format() {
    let dir = tempfile::tempdir().unwrap();
    let first = dir.path().join("first.zarr");
    import(&fixtures().join("image"), &first, &none(), &mut quiet()).unwrap();
    let opts = ExportOptions {
        robot_type: Some("pusht-like".into()),
        ..options(ImageStorage::Png)
    };
    let exported = dir.path().join("exported");
    let s = export(&first, &exported, &opts, &mut quiet()).unwrap();
    assert_eq!((s.episodes, s.frames), (3, 19));
    assert!(!dir.path().join("exported.partial").exists());
    // The files LeRobot looks for, with the original names.
    let info: Value =
        serde_json::from_str(&std::fs::read_to_string(exported.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["features"]["observation.image"]["dtype"], "image");
    assert_eq!(info["features"]["next.done"]["dtype"], "bool");
    assert_eq!(info["total_tasks"], 2);
    for f in [
        "meta/tasks.parquet",
        "meta/stats.json",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ] {
        assert!(exported.join(f).is_file(), "{f}");
    }
    // Importing the export gives the same arrays: PNG is lossless.
    let second = dir.path().join("second.zarr");
    import(&exported, &second, &none(), &mut quiet()).unwrap();
    assert_eq!(arrays(&first), arrays(&second));
    assert_matches_lerobot(&second, "image", 0);
}

/// Every row of a Parquet file as one batch.
fn read_parquet(path: &Path) -> RecordBatch {
    let file = std::fs::File::open(path).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<RecordBatch> = reader.map(|b| b.unwrap()).collect();
    arrow_select::concat::concat_batches(&batches[0].schema(), &batches).unwrap()
}

/// The columns of a Parquet file, by name.
fn parquet_columns(path: &Path) -> BTreeMap<String, ArrayRef> {
    let batch = read_parquet(path);
    batch
        .schema()
        .fields()
        .iter()
        .zip(batch.columns())
        .map(|(f, c)| (f.name().clone(), c.clone()))
        .collect()
}

/// Every number of row `row` of a column of (nested) lists, in order; booleans as 0 and 1.
fn row_numbers(col: &dyn Array, row: usize) -> Vec<f64> {
    fn all(a: &dyn Array, out: &mut Vec<f64>) {
        if let Some(l) = a.as_any().downcast_ref::<ListArray>() {
            (0..l.len()).for_each(|i| all(l.value(i).as_ref(), out));
        } else if let Some(f) = a.as_any().downcast_ref::<Float64Array>() {
            out.extend(f.values().iter());
        } else if let Some(n) = a.as_any().downcast_ref::<Int64Array>() {
            out.extend(n.values().iter().map(|&v| v as f64));
        } else if let Some(b) = a.as_any().downcast_ref::<BooleanArray>() {
            out.extend(b.iter().map(|v| v.unwrap() as u8 as f64));
        } else {
            panic!("unexpected leaf type {:?}", a.data_type());
        }
    }
    let list = col
        .as_any()
        .downcast_ref::<ListArray>()
        .expect("a list column");
    let mut out = Vec::new();
    all(list.value(row).as_ref(), &mut out);
    out
}

/// An export writes each episode's statistics as the `stats/<feature>/<name>` columns LeRobot
/// writes (its tools recompute a dataset's statistics from them when episodes are removed or
/// datasets merged): the same columns with the same types as in the dataset lerobot wrote,
/// min, max, mean, std and count equal to lerobot's (but for the cameras' std, below), the
/// quantiles exact (numpy's linear ones, where lerobot estimates them from a histogram) and so
/// ordered inside [min, max].
#[test]
fn export_writes_each_episodes_statistics_as_lerobot_does() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store.zarr");
    import(&fixtures().join("image"), &store, &none(), &mut quiet()).unwrap();
    let exported = dir.path().join("exported");
    export(&store, &exported, &options(ImageStorage::Png), &mut quiet()).unwrap();
    let episodes = "meta/episodes/chunk-000/file-000.parquet";
    let theirs = parquet_columns(&fixtures().join("image").join(episodes));
    let ours = parquet_columns(&exported.join(episodes));
    let mut compared = 0;
    for (name, want) in theirs.iter().filter(|(n, _)| n.starts_with("stats/")) {
        let got = ours
            .get(name)
            .unwrap_or_else(|| panic!("the export has no column {name}"));
        assert_eq!(got.data_type(), want.data_type(), "{name}");
        let stat = name.rsplit('/').next().unwrap();
        for row in 0..want.len() {
            let (g, w) = (
                row_numbers(got.as_ref(), row),
                row_numbers(want.as_ref(), row),
            );
            assert_eq!(g.len(), w.len(), "{name} row {row}");
            if stat.starts_with('q') {
                continue;
            }
            // lerobot 0.4.4 writes each episode's camera std as 0 (the images' spread is lost
            // in its per-frame reduction; lerobot issue #3682); the export writes the pixels'.
            let camera = matches!(want.data_type(), DataType::List(f) if f.data_type().is_nested());
            if camera && stat == "std" {
                assert!(w.iter().all(|&v| v == 0.0), "{name}: lerobot's is {w:?}");
                assert!(g.iter().all(|&v| v > 0.0), "{name}: {g:?}");
                compared += 1;
                continue;
            }
            for (a, b) in g.iter().zip(&w) {
                assert!(
                    (a - b).abs() <= 1e-6 * b.abs().max(1.0),
                    "{name} episode {row}: {g:?}, lerobot {w:?}"
                );
            }
            compared += 1;
        }
    }
    assert!(compared > 50, "only {compared} statistics compared");
    for (name, min) in ours.iter().filter(|(n, _)| n.ends_with("/min")) {
        let feature = name.trim_end_matches("/min");
        let max = &ours[&format!("{feature}/max")];
        for row in 0..min.len() {
            let (lo, hi) = (
                row_numbers(min.as_ref(), row),
                row_numbers(max.as_ref(), row),
            );
            let mut below = lo.clone();
            for q in ["q01", "q10", "q50", "q90", "q99"] {
                let v = row_numbers(ours[&format!("{feature}/{q}")].as_ref(), row);
                for d in 0..v.len() {
                    assert!(
                        below[d] <= v[d] && v[d] <= hi[d],
                        "{feature}/{q} episode {row}: {v:?} outside [{lo:?}, {hi:?}] or out of order"
                    );
                }
                below = v;
            }
        }
    }
}

#[test]
fn video_export_encodes_av1_that_decodes_close_to_the_frames() {
    let dir = tempfile::tempdir().unwrap();
    let first = dir.path().join("first.zarr");
    import(&fixtures().join("video"), &first, &none(), &mut quiet()).unwrap();
    let opts = options(ImageStorage::Video);
    let exported = dir.path().join("exported");
    export(&first, &exported, &opts, &mut quiet()).unwrap();
    for cam in ["top", "wrist"] {
        let f = format!("videos/observation.images.{cam}/chunk-000/file-000.mp4");
        assert!(exported.join(&f).is_file(), "{f}");
    }
    let second = dir.path().join("second.zarr");
    import(&exported, &second, &none(), &mut quiet()).unwrap();
    for ((k1, v1), (k2, v2)) in arrays(&first).into_iter().zip(arrays(&second)) {
        assert_eq!(k1, k2);
        if !k1.starts_with("image_") {
            assert_eq!(v1, v2, "{k1}");
            continue;
        }
        let (Values::U8(a), Values::U8(b)) = (v1, v2) else {
            panic!("{k1} is not uint8")
        };
        assert_eq!(a.len(), b.len());
        // AV1 at LeRobot's CRF 30 loses 2 to 3 levels on average on these 64 x 80 frames;
        // consecutive frames differ by 4 to 17 (the block moves), so every decoded frame
        // must be nearer its own original than its neighbours'.
        let frame = 64 * 80 * 3;
        let d = |i: usize, j: usize| {
            mean_diff(
                &b[i * frame..(i + 1) * frame],
                &a[j * frame..(j + 1) * frame],
            )
        };
        let n = a.len() / frame;
        for i in 0..n {
            let own = d(i, i);
            assert!(own < 4.0, "{k1} frame {i}: mean pixel difference {own}");
            for j in [i.wrapping_sub(1), i + 1].into_iter().filter(|&j| j < n) {
                assert!(
                    own < d(i, j),
                    "{k1}: frame {i} is nearer frame {j} ({own} against {})",
                    d(i, j)
                );
            }
        }
    }
}

#[test]
fn a_native_store_exports_with_its_frame_rate_and_task() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("first.zarr");
    import(&fixtures().join("image"), &store, &none(), &mut quiet()).unwrap();
    // Without the attributes an import records, the store is like one `manirep demos` wrote.
    let plain = dir.path().join("plain.zarr");
    {
        let s = EpisodeStore::open(&store).unwrap();
        let mut attrs = serde_json::Map::new();
        attrs.insert("task".into(), "pusht".into());
        let mut w = manirep_data::store::StoreWriter::create(&plain, attrs).unwrap();
        for e in 0..s.num_episodes() {
            let mut ep = s.read_episode(e).unwrap();
            ep.arrays.remove("task_index");
            ep.arrays.remove("timestamp");
            w.append_episode(&ep).unwrap();
        }
    }
    let out = dir.path().join("exported");
    let mut opts = options(ImageStorage::Png);
    let e = export(&plain, &out, &opts, &mut quiet())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("does not record its frame rate; pass --fps"),
        "{e}"
    );
    assert!(!out.exists() && !dir.path().join("exported.partial").exists());
    opts.fps = Some(20.0);
    export(&plain, &out, &opts, &mut quiet()).unwrap();
    // A NaN is refused with the key and the frame named, and nothing is left behind.
    let nan = dir.path().join("nan.zarr");
    {
        let s = EpisodeStore::open(&plain).unwrap();
        let mut w = manirep_data::store::StoreWriter::create(&nan, s.attrs().clone()).unwrap();
        let mut ep = s.read_episode(0).unwrap();
        if let Some(Values::F32(v)) = ep.arrays.get_mut("reward").map(|a| &mut a.values) {
            v[3] = f32::NAN;
        }
        w.append_episode(&ep).unwrap();
    }
    let bad = dir.path().join("nan-out");
    let e = export(&nan, &bad, &opts, &mut quiet())
        .unwrap_err()
        .to_string();
    assert!(
        e.ends_with("'reward' is not finite at frame 3 of episode 0"),
        "{e}"
    );
    assert!(!bad.exists() && !dir.path().join("nan-out.partial").exists());
    let info: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(info["fps"], 20);
    assert_eq!(
        info["features"]["observation.state"]["shape"],
        serde_json::json!([2])
    );
    assert_eq!(
        info["features"]["observation.images.image"]["dtype"],
        "image"
    );
    opts.keys = Some(vec!["agent_pos".into(), "nope".into()]);
    let e = export(&plain, &dir.path().join("some"), &opts, &mut quiet()).unwrap_err();
    assert!(e.to_string().contains("no key 'nope' to export"), "{e}");
    opts.keys = Some(vec!["agent_pos".into()]);
    export(&plain, &dir.path().join("some"), &opts, &mut quiet()).unwrap();
    let some: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("some/meta/info.json")).unwrap(),
    )
    .unwrap();
    let mut names: Vec<&String> = some["features"].as_object().unwrap().keys().collect();
    names.sort();
    assert_eq!(
        names,
        [
            "action",
            "episode_index",
            "frame_index",
            "index",
            "observation.state",
            "task_index",
            "timestamp"
        ]
    );
    let back = dir.path().join("back.zarr");
    import(&out, &back, &none(), &mut quiet()).unwrap();
    let b = EpisodeStore::open(&back).unwrap();
    assert_eq!(b.attrs()["tasks"], serde_json::json!(["pusht"]));
    let ts = b
        .read("timestamp", b.episode_range(1))
        .unwrap()
        .values
        .to_f64();
    assert_eq!(ts[..3], [0.0, 0.05000000074505806, 0.10000000149011612]);
}

fn mean_diff(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y) as f64)
        .sum::<f64>()
        / a.len() as f64
}

/// A copy of fixture `name` to break.
fn copy_fixture(name: &str, to: &Path) -> PathBuf {
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap().flatten() {
            let target = to.join(e.file_name());
            if e.path().is_dir() {
                copy(&e.path(), &target);
            } else {
                std::fs::copy(e.path(), target).unwrap();
            }
        }
    }
    let dir = to.join(name);
    copy(&fixtures().join(name), &dir);
    dir
}

fn import_error(dir: &Path, out: &Path) -> String {
    let e = import(dir, out, &none(), &mut quiet()).unwrap_err();
    assert!(
        !out.exists(),
        "{} written by a failed import",
        out.display()
    );
    format!("{e:#}")
}

#[test]
fn bad_datasets_are_refused_with_the_file_named() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out.zarr");
    let ds = copy_fixture("video", tmp.path());

    let e = import_error(&tmp.path().join("nothing"), &out);
    assert!(e.contains("nothing/meta/info.json: cannot read"), "{e}");

    let info_path = ds.join("meta/info.json");
    let info = std::fs::read_to_string(&info_path).unwrap();
    std::fs::write(&info_path, info.replace("\"v3.0\"", "\"v1.6\"")).unwrap();
    let e = import_error(&ds, &out);
    assert!(
        e.contains("codebase_version v1.6; manirep reads LeRobot v2.0, v2.1 and v3"),
        "{e}"
    );
    std::fs::write(&info_path, &info).unwrap();

    let video = ds.join("videos/observation.images.wrist/chunk-000/file-000.mp4");
    let bytes = std::fs::read(&video).unwrap();
    std::fs::remove_file(&video).unwrap();
    let e = import_error(&ds, &out);
    assert!(
        e.contains("episode 0") && e.contains("file-000.mp4: no such video file"),
        "{e}"
    );
    std::fs::write(&video, &bytes).unwrap();

    let data = ds.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    let e = import_error(&ds, &out);
    assert!(
        e.contains("data/chunk-000/file-000.parquet: not a readable Parquet file"),
        "{e}"
    );
    std::fs::write(&data, &bytes).unwrap();

    let shifted = info.replace("\"shape\": [\n                2\n            ],\n            \"names\": [\n                \"x\"", "\"shape\": [\n                3\n            ],\n            \"names\": [\n                \"x\"");
    assert_ne!(shifted, info, "the fixture's info.json changed layout");
    std::fs::write(&info_path, shifted).unwrap();
    let e = import_error(&ds, &out);
    assert!(
        e.contains("column 'observation.state' row 0: 2 values, info.json's shape has 3"),
        "{e}"
    );
    std::fs::write(&info_path, &info).unwrap();

    // The repaired copy imports; a second import into the same place is refused.
    import(&ds, &out, &none(), &mut quiet()).unwrap();
    let e = import(&ds, &out, &none(), &mut quiet())
        .unwrap_err()
        .to_string();
    assert!(e.contains("exists; choose a new --out"), "{e}");
}

#[test]
fn a_killed_import_resumes_from_its_partial_store() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = copy_fixture("image", tmp.path());
    let out = tmp.path().join("out.zarr");
    // Episode 2's rows missing: the import stops there, keeping episodes 0 and 1.
    let data = ds.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    let episodes = ds.join("meta/episodes/chunk-000/file-000.parquet");
    let whole = tmp.path().join("whole.parquet");
    std::fs::copy(&data, &whole).unwrap();
    truncate_rows(&whole, &data, 13);
    let e = import_error(&ds, &out);
    assert!(
        e.contains("episode 2") && e.contains("no row with index 13"),
        "{e}"
    );
    let partial = tmp.path().join("out.zarr.partial");
    assert_eq!(EpisodeStore::open(&partial).unwrap().num_episodes(), 2);
    std::fs::write(&data, &bytes).unwrap();
    assert!(episodes.is_file());
    import(&ds, &out, &none(), &mut quiet()).unwrap();
    assert!(!partial.exists());
    assert_matches_lerobot(&out, "image", 0);
}

/// Writes the first `rows` rows of Parquet file `from` to `to`.
fn truncate_rows(from: &Path, to: &Path, rows: usize) {
    use parquet::arrow::ArrowWriter;
    let all = read_parquet(from);
    let mut w =
        ArrowWriter::try_new(std::fs::File::create(to).unwrap(), all.schema(), None).unwrap();
    w.write(&all.slice(0, rows)).unwrap();
    w.close().unwrap();
}

#[test]
fn images_kept_outside_the_parquet_files_import_like_embedded_ones() {
    let dir = tempfile::tempdir().unwrap();
    let embedded = dir.path().join("embedded.zarr");
    import(&fixtures().join("image"), &embedded, &none(), &mut quiet()).unwrap();
    let paths = dir.path().join("paths.zarr");
    import(
        &fixtures().join("image-paths"),
        &paths,
        &none(),
        &mut quiet(),
    )
    .unwrap();
    assert_eq!(arrays(&paths), arrays(&embedded));

    // A missing image file is named, and nothing is left behind.
    let copy = copy_fixture("image-paths", dir.path());
    let gone = copy.join("images/observation.image/episode_000001/frame_000003.png");
    std::fs::remove_file(&gone).unwrap();
    let out = dir.path().join("broken.zarr");
    let e = format!(
        "{:#}",
        import(&copy, &out, &none(), &mut quiet()).unwrap_err()
    );
    assert!(
        e.contains("frame_000003.png") && e.contains("observation.image"),
        "{e}"
    );
    assert!(!out.exists());
}
