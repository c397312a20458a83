//! Tests of the episode store (`manirep_data::store`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

use manirep_data::store::{
    self, ArrayData, CrashPoint, DType, Episode, EpisodeStore, StoreError, StoreWriter, Values,
};
use serde_json::{Map, Value, json};

fn attrs(pairs: &[(&str, Value)]) -> Map<String, Value> {
    pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect()
}

/// A frame-indexed value generator: deterministic, different for every (frame, element).
fn h(seed: u64, frame: usize, elem: usize) -> u64 {
    let mut x = seed
        ^ (frame as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (elem as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    x ^= x >> 33;
    x = x.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    x ^= x >> 33;
    x
}

const SPECIAL_F32: [f32; 6] = [
    -0.0,
    f32::MIN_POSITIVE / 2.0,
    f32::MAX,
    f32::MIN,
    1.0e-30,
    2.718_281_7e10,
];

/// An episode covering every dtype; `first` is the global index of its first frame.
fn episode(first: usize, t: usize) -> Episode {
    let frames = first..first + t;
    let img: Vec<u8> = frames
        .clone()
        .flat_map(|f| (0..4 * 5 * 3).map(move |e| h(1, f, e) as u8))
        .collect();
    let pos: Vec<f32> = frames
        .clone()
        .flat_map(|f| {
            (0..2).map(move |e| {
                let k = h(2, f, e);
                if k.is_multiple_of(5) {
                    SPECIAL_F32[(k / 5 % 6) as usize]
                } else {
                    (k % 100_000) as f32 / 7.0 - 5000.0
                }
            })
        })
        .collect();
    let count: Vec<i32> = frames
        .clone()
        .map(|f| match f % 4 {
            0 => i32::MIN,
            1 => i32::MAX,
            _ => h(3, f, 0) as i32,
        })
        .collect();
    let stamp: Vec<i64> = frames
        .clone()
        .flat_map(|f| {
            [
                h(4, f, 0) as i64,
                if f % 2 == 0 { i64::MIN } else { i64::MAX },
            ]
        })
        .collect();
    // float64 with values f32 cannot hold exactly (simulator states restore bit for bit).
    let state: Vec<f64> = frames
        .clone()
        .flat_map(|f| [f as f64 + 1e-12, -(h(5, f, 0) as f64) / 3.0, 1.0 / 3.0])
        .collect();
    // 1 MiB per frame: 2 frames a chunk, so the odd episode lengths straddle chunk boundaries.
    let big: Vec<f32> = frames
        .clone()
        .flat_map(|f| (0..256 * 1024).map(move |e| (f * 1000 + e % 977) as f32 + 0.5))
        .collect();
    Episode::new()
        .with("img", ArrayData::new(vec![t, 4, 5, 3], Values::U8(img)))
        .with("pos", ArrayData::new(vec![t, 2], Values::F32(pos)))
        .with("count", ArrayData::new(vec![t], Values::I32(count)))
        .with("stamp", ArrayData::new(vec![t, 2], Values::I64(stamp)))
        .with("state", ArrayData::new(vec![t, 3], Values::F64(state)))
        .with("big", ArrayData::new(vec![t, 256, 1024], Values::F32(big)))
}

/// Bit-exact comparison (f32 through its bits, so -0.0 and NaN payloads count).
fn assert_bits_eq(got: &ArrayData, want: &ArrayData, what: &str) {
    assert_eq!(got.shape, want.shape, "{what}: shape");
    match (&got.values, &want.values) {
        (Values::F32(a), Values::F32(b)) => {
            assert_eq!(a.len(), b.len(), "{what}: len");
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert_eq!(x.to_bits(), y.to_bits(), "{what}: element {i}: {x} vs {y}");
            }
        }
        (a, b) => assert!(
            a == b,
            "{what}: values differ ({:?} vs {:?})",
            a.dtype(),
            b.dtype()
        ),
    }
}

fn assert_episode_eq(store: &EpisodeStore, i: usize, want: &Episode) {
    let r = store.episode_range(i);
    for (key, a) in &want.arrays {
        let got = store.read(key, r.clone()).unwrap();
        assert_bits_eq(&got, a, &format!("episode {i} key {key}"));
    }
}

const LENGTHS: [usize; 3] = [3, 7, 5];

fn write_three(path: &Path) -> Vec<Episode> {
    let mut w =
        StoreWriter::create(path, attrs(&[("env", json!("test")), ("fps", json!(10))])).unwrap();
    let mut eps = Vec::new();
    let mut first = 0;
    for &t in &LENGTHS {
        let ep = episode(first, t);
        w.append_episode(&ep).unwrap();
        eps.push(ep);
        first += t;
    }
    assert_eq!(w.num_episodes(), 3);
    eps
}

fn tmp_store() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.zarr");
    (dir, path)
}

fn read_json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

#[test]
fn round_trip_every_dtype_bit_exact() {
    let (_d, path) = tmp_store();
    let eps = write_three(&path);
    let s = EpisodeStore::open(&path).unwrap();
    assert_eq!(s.path(), path.as_path());
    assert_eq!(s.episode_ends(), &[3, 10, 15]);
    assert_eq!(s.num_episodes(), 3);
    assert_eq!(s.num_frames(), 15);
    assert_eq!(s.episode_range(1), 3..10);
    assert_eq!(s.attrs()["env"], json!("test"));
    assert_eq!(s.attrs()["fps"], json!(10));
    assert_eq!(s.attrs()["manirep_store"], json!(1));
    let keys = s.keys();
    let got: Vec<(&str, DType, &[usize])> = keys
        .iter()
        .map(|k| (k.name.as_str(), k.dtype, k.shape.as_slice()))
        .collect();
    assert_eq!(
        got,
        vec![
            ("big", DType::F32, &[15, 256, 1024][..]),
            ("count", DType::I32, &[15][..]),
            ("img", DType::U8, &[15, 4, 5, 3][..]),
            ("pos", DType::F32, &[15, 2][..]),
            ("stamp", DType::I64, &[15, 2][..]),
            ("state", DType::F64, &[15, 3][..]),
        ]
    );
    for (i, ep) in eps.iter().enumerate() {
        assert_episode_eq(&s, i, ep);
        assert_eq!(&s.read_episode(i).unwrap(), ep);
    }
    // A range across episodes and chunk boundaries, and the "data/" spelling of a key.
    let all = s.read("data/big", 2..13).unwrap();
    let want: Vec<f32> = (2..13)
        .flat_map(|f| (0..256 * 1024).map(move |e| (f * 1000 + e % 977) as f32 + 0.5))
        .collect();
    assert_bits_eq(
        &all,
        &ArrayData::new(vec![11, 256, 1024], Values::F32(want)),
        "big 2..13",
    );
    // read_f32 converts.
    let (shape, v) = s.read_f32("count", 0..4).unwrap();
    assert_eq!(shape, vec![4]);
    assert_eq!(v[0], i32::MIN as f32);
    assert_eq!(v[1], i32::MAX as f32);
    let (shape, v) = s.read_f32("img", 3..4).unwrap();
    assert_eq!(shape, vec![1, 4, 5, 3]);
    assert_eq!(v[7], (h(1, 3, 7) as u8) as f32);
    // Empty ranges are fine; out-of-range and unknown keys are errors naming the key.
    assert_eq!(s.read("pos", 15..15).unwrap().shape, vec![0, 2]);
    let e = s.read("pos", 10..16).unwrap_err().to_string();
    assert!(e.contains("data/pos") && e.contains("10..16"), "{e}");
    let e = s.read("nope", 0..1).unwrap_err().to_string();
    assert!(e.contains("data/nope") && !e.contains('\n'), "{e}");
    // The layout is the documented one.
    let root = read_json(&path.join("zarr.json"));
    assert_eq!(root["node_type"], "group");
    assert_eq!(root["zarr_format"], 3);
    let ends = read_json(&path.join("meta/episode_ends/zarr.json"));
    assert_eq!(ends["data_type"], "int64");
    assert_eq!(ends["shape"], json!([3]));
    let big = read_json(&path.join("data/big/zarr.json"));
    assert_eq!(
        big["chunk_grid"]["configuration"]["chunk_shape"],
        json!([2, 256, 1024])
    );
    assert!(
        big["codecs"].to_string().contains("zstd"),
        "{}",
        big["codecs"]
    );
    store::check(&path).unwrap();
}

#[test]
fn reopen_and_append() {
    let (_d, path) = tmp_store();
    let mut w = StoreWriter::create(&path, Map::new()).unwrap();
    let e0 = episode(0, 5);
    let e1 = episode(5, 3);
    w.append_episode(&e0).unwrap();
    w.append_episode(&e1).unwrap();
    drop(w);
    let mut w = StoreWriter::open_append(&path).unwrap();
    assert_eq!(w.num_episodes(), 2);
    let e2 = episode(8, 9);
    w.set_sync(false);
    w.append_episode(&e2).unwrap();
    w.set_attr("note", json!({"a": [1, 2]})).unwrap();
    assert!(w.set_attr("manirep_store", json!(2)).is_err());
    assert_eq!(w.num_episodes(), 3);
    drop(w);
    let s = EpisodeStore::open(&path).unwrap();
    assert_eq!(s.episode_ends(), &[5, 8, 17]);
    assert_eq!(s.attrs()["note"], json!({"a": [1, 2]}));
    assert_eq!(s.attrs()["manirep_store"], json!(1));
    for (i, ep) in [e0, e1, e2].iter().enumerate() {
        assert_episode_eq(&s, i, ep);
    }
    let report = store::check(&path).unwrap();
    assert_eq!(
        (report.episodes, report.frames, report.keys.len()),
        (3, 17, 6)
    );
}

#[test]
fn one_writer_at_a_time_and_readers_are_shareable() {
    fn send_sync<T: Send + Sync>() {}
    send_sync::<EpisodeStore>();
    send_sync::<StoreWriter>();
    let (_d, path) = tmp_store();
    let mut w = StoreWriter::create(&path, Map::new()).unwrap();
    w.append_episode(&episode(0, 2)).unwrap();
    let e = StoreWriter::open_append(&path).unwrap_err().to_string();
    assert!(e.contains("another StoreWriter"), "{e}");
    // Readers are not blocked, and see the finished episodes.
    assert_eq!(EpisodeStore::open(&path).unwrap().num_episodes(), 1);
    drop(w);
    let w = StoreWriter::open_append(&path).unwrap();
    assert_eq!(w.num_episodes(), 1);
}

#[test]
fn create_refuses_a_non_empty_path() {
    let (d, path) = tmp_store();
    std::fs::create_dir_all(&path).unwrap();
    StoreWriter::create(&path, Map::new()).unwrap(); // empty directory: fine
    let e = StoreWriter::create(&path, Map::new()).unwrap_err();
    assert!(matches!(e, StoreError::AlreadyExists { .. }), "{e}");
    let file = d.path().join("file");
    std::fs::write(&file, b"x").unwrap();
    assert!(StoreWriter::create(&file, Map::new()).is_err());
}

/// Appending is stopped at every crash point in turn; each time the store must show
/// only the finished episodes, and `open_append` must truncate the unfinished one.
#[test]
fn simulated_crash_at_every_point_leaves_finished_episodes() {
    for point in [
        CrashPoint::AfterData,
        CrashPoint::AfterFirstShape,
        CrashPoint::AfterShapes,
        CrashPoint::AfterEndsData,
    ] {
        let (_d, path) = tmp_store();
        let mut w = StoreWriter::create(&path, Map::new()).unwrap();
        let e0 = episode(0, 3);
        let e1 = episode(3, 4);
        w.append_episode(&e0).unwrap();
        w.append_episode(&e1).unwrap();
        w.crash_at(Some(point));
        let e = w.append_episode(&episode(7, 5)).unwrap_err();
        assert!(
            matches!(e, StoreError::Interrupted { .. }),
            "{point:?}: {e}"
        );
        assert!(
            w.append_episode(&episode(7, 5)).is_err(),
            "an interrupted writer refuses more work"
        );
        drop(w);

        let s = EpisodeStore::open(&path).unwrap();
        assert_eq!(s.episode_ends(), &[3, 7], "{point:?}");
        assert!(
            s.keys().iter().all(|k| k.shape[0] == 7),
            "{point:?}: {:?}",
            s.keys()
        );
        assert_episode_eq(&s, 0, &e0);
        assert_episode_eq(&s, 1, &e1);
        assert!(s.read("pos", 7..8).is_err());
        store::check(&path).unwrap();
        if point != CrashPoint::AfterData {
            // The unfinished episode's frames are in the metadata: hidden, and reported by info.
            assert_eq!(
                read_json(&path.join("data/big/zarr.json"))["shape"][0],
                json!(12),
                "{point:?}"
            );
            let text = store::info(&path).unwrap();
            assert!(text.contains("past the last episode end"), "{text}");
        }
        drop(s);

        let mut w = StoreWriter::open_append(&path).unwrap();
        assert_eq!(w.num_episodes(), 2);
        for key in ["big", "count", "img", "pos", "stamp"] {
            assert_eq!(
                read_json(&path.join(format!("data/{key}/zarr.json")))["shape"][0],
                json!(7),
                "{point:?} {key}"
            );
        }
        // A different third episode: no stale frame of the cut-off one may show through.
        let e2 = episode(100, 4);
        w.append_episode(&e2).unwrap();
        drop(w);
        let s = EpisodeStore::open(&path).unwrap();
        assert_eq!(s.episode_ends(), &[3, 7, 11]);
        for (i, ep) in [&e0, &e1, &e2].into_iter().enumerate() {
            assert_episode_eq(&s, i, ep);
        }
        store::check(&path).unwrap();
    }
}

#[test]
fn simulated_crash_in_the_first_episode() {
    let (_d, path) = tmp_store();
    let mut w = StoreWriter::create(&path, Map::new()).unwrap();
    w.crash_at(Some(CrashPoint::AfterShapes));
    assert!(w.append_episode(&episode(0, 3)).is_err());
    drop(w);
    let s = EpisodeStore::open(&path).unwrap();
    assert_eq!(s.num_episodes(), 0);
    assert!(s.keys().iter().all(|k| k.shape[0] == 0));
    drop(s);
    // The first finished episode fixes the key set afresh.
    let mut w = StoreWriter::open_append(&path).unwrap();
    let ep = Episode::new().with("only", ArrayData::new(vec![2, 1], Values::I32(vec![4, 5])));
    w.append_episode(&ep).unwrap();
    drop(w);
    let s = EpisodeStore::open(&path).unwrap();
    assert_eq!(
        s.keys().iter().map(|k| k.name.as_str()).collect::<Vec<_>>(),
        vec!["only"]
    );
    assert_episode_eq(&s, 0, &ep);
}

/// Episodes of the killed-process test: content decided by the episode index alone.
fn kill_episode(i: usize) -> Episode {
    let t = 3 + i % 5;
    let mut ep = episode(i * 10, t);
    ep.arrays.insert(
        "index".into(),
        ArrayData::new(vec![t], Values::I64(vec![i as i64; t])),
    );
    ep
}

/// Child process of `killed_writer_leaves_finished_episodes` (does nothing when run alone).
#[test]
#[ignore]
fn child_writer_loop() {
    let Ok(path) = std::env::var("MANIREP_STORE_CHILD") else {
        return;
    };
    let path = PathBuf::from(path);
    let mut w = if path.exists() {
        StoreWriter::open_append(&path).unwrap()
    } else {
        StoreWriter::create(&path, Map::new()).unwrap()
    };
    for i in w.num_episodes()..10_000 {
        w.append_episode(&kill_episode(i)).unwrap();
    }
}

/// A real crash: a child process appends in a loop and is killed (SIGKILL) mid-way,
/// five times over the same store. Every finished episode must survive intact.
#[test]
fn killed_writer_leaves_finished_episodes() {
    let (_d, path) = tmp_store();
    let exe = std::env::current_exe().unwrap();
    let mut seen = 0;
    for round in 0..5 {
        let mut child = Command::new(&exe)
            .args([
                "--exact",
                "child_writer_loop",
                "--ignored",
                "--test-threads=1",
            ])
            .env("MANIREP_STORE_CHILD", &path)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Wait until it has finished a few more episodes, then kill at an odd moment.
        let start = Instant::now();
        loop {
            let n = std::fs::read(path.join("meta/episode_ends/zarr.json"))
                .ok()
                .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
                .and_then(|v| v["shape"][0].as_u64())
                .unwrap_or(0) as usize;
            if n >= seen + 2 {
                break;
            }
            assert!(
                child.try_wait().unwrap().is_none(),
                "child writer exited early"
            );
            assert!(
                start.elapsed() < Duration::from_secs(120),
                "child writer too slow"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        std::thread::sleep(Duration::from_millis(3 + 11 * round as u64));
        child.kill().unwrap();
        child.wait().unwrap();

        let s = EpisodeStore::open(&path).unwrap();
        assert!(
            s.num_episodes() >= seen + 2,
            "round {round}: {} episodes",
            s.num_episodes()
        );
        seen = s.num_episodes();
        for i in 0..seen {
            assert_episode_eq(&s, i, &kill_episode(i));
        }
        store::check(&path).unwrap();
    }
    let mut w = StoreWriter::open_append(&path).unwrap();
    w.append_episode(&kill_episode(seen)).unwrap();
    drop(w);
    let s = EpisodeStore::open(&path).unwrap();
    assert_eq!(s.num_episodes(), seen + 1);
    assert_episode_eq(&s, seen, &kill_episode(seen));
    store::check(&path).unwrap();
}

#[test]
fn check_names_nan_key_and_frame() {
    for (bad, what) in [
        (f32::NAN, "NaN"),
        (f32::INFINITY, "inf"),
        (f32::NEG_INFINITY, "-inf"),
    ] {
        let (_d, path) = tmp_store();
        let mut w = StoreWriter::create(&path, Map::new()).unwrap();
        let mut first = 0;
        for t in [9, 11] {
            let mut action: Vec<f32> = (0..t * 2).map(|i| i as f32).collect();
            if first > 0 {
                action[(17 - first) * 2 + 1] = bad; // global frame 17
            }
            let ep = Episode::new()
                .with("action", ArrayData::new(vec![t, 2], Values::F32(action)))
                .with(
                    "img",
                    ArrayData::new(vec![t, 2, 2], Values::U8(vec![7; t * 4])),
                );
            w.append_episode(&ep).unwrap();
            first += t;
        }
        drop(w);
        let e = store::check(&path).unwrap_err();
        assert!(
            matches!(&e, StoreError::NonFinite { key, frame: 17, .. } if key == "data/action"),
            "{e:?}"
        );
        assert_eq!(
            e.to_string(),
            format!(
                "store {}: key 'data/action' frame 17 is {what}",
                path.display()
            )
        );
        // Opening and reading still work: check is the validator.
        assert!(
            EpisodeStore::open(&path)
                .unwrap()
                .read("action", 17..18)
                .unwrap()
                .values
                .to_f32()[1]
                .to_bits()
                == bad.to_bits()
        );
    }
}

#[test]
fn check_catches_a_missing_array_and_a_missing_chunk() {
    let (_d, path) = tmp_store();
    write_three(&path);
    // A lost chunk file of a multi-chunk array.
    std::fs::remove_file(path.join("data/big/c/3/0/0")).unwrap();
    let e = store::check(&path).unwrap_err().to_string();
    assert!(
        e.contains("data/big") && e.contains("missing") && e.contains("6..8"),
        "{e}"
    );
    // A whole array.
    std::fs::remove_dir_all(path.join("data/pos")).unwrap();
    let e = store::check(&path).unwrap_err();
    assert!(
        matches!(&e, StoreError::Key { key, .. } if key == "data/pos"),
        "{e:?}"
    );
    assert!(e.to_string().contains("missing"), "{e}");
    assert!(EpisodeStore::open(&path).is_err());
    // The episode ends.
    std::fs::remove_dir_all(path.join("meta/episode_ends")).unwrap();
    let e = store::check(&path).unwrap_err().to_string();
    assert!(
        e.contains("meta/episode_ends") && e.contains("missing"),
        "{e}"
    );
}

/// Rewrites `meta/episode_ends` behind the store's back, through zarrs directly.
fn overwrite_ends(path: &Path, ends: &[i64]) {
    use zarrs::array::{Array, ArraySubset};
    let fs = Arc::new(zarrs::filesystem::FilesystemStore::new(path).unwrap());
    let mut a = Array::open(fs, "/meta/episode_ends").unwrap();
    a.set_shape(vec![ends.len() as u64]).unwrap();
    a.store_array_subset(
        &ArraySubset::new_with_start_shape(vec![0], vec![ends.len() as u64]).unwrap(),
        ends,
    )
    .unwrap();
    a.store_metadata().unwrap();
}

#[test]
fn check_catches_bad_episode_ends() {
    let (_d, path) = tmp_store();
    write_three(&path);
    overwrite_ends(&path, &[3, 10, 9]);
    let e = store::check(&path).unwrap_err();
    assert!(
        matches!(e, StoreError::EpisodeEnds { index: 2, .. }),
        "{e:?}"
    );
    assert_eq!(
        e.to_string(),
        format!(
            "store {}: meta/episode_ends[2] = 9 is not greater than meta/episode_ends[1] = 10",
            path.display()
        )
    );
    overwrite_ends(&path, &[3, 3, 15]);
    assert!(matches!(
        store::check(&path).unwrap_err(),
        StoreError::EpisodeEnds { index: 1, .. }
    ));
    overwrite_ends(&path, &[0, 15]);
    assert!(matches!(
        store::check(&path).unwrap_err(),
        StoreError::EpisodeEnds { index: 0, .. }
    ));
    // Past the arrays' length.
    overwrite_ends(&path, &[3, 10, 16]);
    let e = store::check(&path).unwrap_err().to_string();
    assert!(
        e.contains("key 'data/") && e.contains("has 15 frames but meta/episode_ends ends at 16"),
        "{e}"
    );
    overwrite_ends(&path, &[3, 10, 15]);
    store::check(&path).unwrap();
}

#[test]
fn open_missing_path_is_a_one_line_error_naming_it() {
    let (_d, path) = tmp_store();
    let e = EpisodeStore::open(&path).unwrap_err();
    assert!(matches!(e, StoreError::NotFound { .. }));
    assert_eq!(
        e.to_string(),
        format!("store {}: not found", path.display())
    );
    for e in [
        store::check(&path).unwrap_err(),
        store::info(&path).unwrap_err(),
        StoreWriter::open_append(&path).unwrap_err(),
    ] {
        assert_eq!(
            e.to_string(),
            format!("store {}: not found", path.display())
        );
    }
    // An existing directory that is not a store.
    std::fs::create_dir_all(&path).unwrap();
    let e = EpisodeStore::open(&path).unwrap_err().to_string();
    assert!(
        e.starts_with(&format!("store {}: ", path.display())) && !e.contains('\n'),
        "{e}"
    );
}

#[test]
fn mismatched_second_episode_names_the_key() {
    let (_d, path) = tmp_store();
    let mut w = StoreWriter::create(&path, Map::new()).unwrap();
    let e0 = episode(0, 3);
    w.append_episode(&e0).unwrap();

    let mut bad = episode(3, 4);
    bad.insert(
        "img",
        ArrayData::new(vec![4, 5, 4, 3], Values::U8(vec![0; 4 * 60])),
    );
    let e = w.append_episode(&bad).unwrap_err();
    assert!(
        matches!(&e, StoreError::Key { key, .. } if key == "data/img"),
        "{e:?}"
    );
    let msg = e.to_string();
    assert!(
        msg.contains("[5, 4, 3]") && msg.contains("[4, 5, 3]") && !msg.contains('\n'),
        "{msg}"
    );

    let mut bad = episode(3, 4);
    bad.insert("count", ArrayData::new(vec![4], Values::I64(vec![0; 4])));
    let msg = w.append_episode(&bad).unwrap_err().to_string();
    assert!(
        msg.contains("'data/count'") && msg.contains("int64") && msg.contains("int32"),
        "{msg}"
    );

    let mut bad = episode(3, 4);
    bad.arrays.remove("pos");
    let msg = w.append_episode(&bad).unwrap_err().to_string();
    assert!(
        msg.contains("'data/pos'") && msg.contains("missing"),
        "{msg}"
    );

    let mut bad = episode(3, 4);
    bad.insert("extra", ArrayData::new(vec![4], Values::U8(vec![0; 4])));
    let msg = w.append_episode(&bad).unwrap_err().to_string();
    assert!(
        msg.contains("'data/extra'") && msg.contains("not in the store"),
        "{msg}"
    );

    let mut bad = episode(3, 4);
    bad.insert(
        "pos",
        ArrayData::new(vec![5, 2], Values::F32(vec![0.0; 10])),
    );
    let msg = w.append_episode(&bad).unwrap_err().to_string();
    assert!(
        msg.contains("'data/pos'") && msg.contains("5 frames"),
        "{msg}"
    );

    let mut bad = episode(3, 4);
    bad.insert("pos", ArrayData::new(vec![4, 2], Values::F32(vec![0.0; 7])));
    let msg = w.append_episode(&bad).unwrap_err().to_string();
    assert!(
        msg.contains("'data/pos'") && msg.contains("7 values"),
        "{msg}"
    );

    // Nothing was written by the refused episodes; the writer still works.
    let e1 = episode(3, 4);
    w.append_episode(&e1).unwrap();
    drop(w);
    let s = EpisodeStore::open(&path).unwrap();
    assert_eq!(s.episode_ends(), &[3, 7]);
    assert_episode_eq(&s, 0, &e0);
    assert_episode_eq(&s, 1, &e1);
    store::check(&path).unwrap();
}

#[test]
fn info_summarises() {
    let (_d, path) = tmp_store();
    write_three(&path);
    let text = store::info(&path).unwrap();
    for want in [
        path.display().to_string(),
        "env: \"test\"".into(),
        "episodes: 3".into(),
        "frames: 15".into(),
        "min 3, median 5, max 7".into(),
        "img".into(),
        "uint8".into(),
        "[15, 4, 5, 3]".into(),
        "int64".into(),
    ] {
        assert!(text.contains(&want), "missing {want:?} in\n{text}");
    }
}

// --- the reference Diffusion Policy layout (Zarr v2, Blosc lz4) -------------------------------

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pusht_v2_small.zarr")
}

/// The formulas of tools/make_zarr_v2_fixture.py.
fn fixture_value(key: &str, i: usize, idx: &[usize]) -> f32 {
    let i = i as i64;
    match key {
        "img" => {
            ((7 * i + 3 * idx[0] as i64 + 5 * idx[1] as i64 + 11 * idx[2] as i64) % 256) as f32
        }
        "state" => (10 * i + idx[0] as i64) as f32 + 0.5,
        "action" => i as f32 + 0.25 * idx[0] as f32,
        "keypoint" => (100 * i + 2 * idx[0] as i64 + idx[1] as i64) as f32,
        "n_contacts" => (i % 3) as f32,
        _ => unreachable!(),
    }
}

fn unravel(mut e: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for d in (0..shape.len()).rev() {
        idx[d] = e % shape[d];
        e /= shape[d];
    }
    idx
}

#[test]
fn reads_the_reference_v2_layout() {
    let path = fixture();
    let expected = read_json(&path.with_file_name("pusht_v2_small.expected.json"));
    let s = EpisodeStore::open(&path).unwrap();
    assert_eq!(s.zarr_version(), 2);
    assert!(!s.is_manirep_store());
    let ends: Vec<usize> = serde_json::from_value(expected["episode_ends"].clone()).unwrap();
    assert_eq!(s.episode_ends(), ends.as_slice());
    assert_eq!(s.episode_ends(), &[5, 12, 20]);
    assert_eq!(s.num_frames(), 20);
    assert_eq!(s.episode_range(2), 12..20);
    let keys = s.keys();
    assert_eq!(keys.len(), 5);
    for k in &keys {
        let want = &expected["keys"][&k.name];
        assert_eq!(
            k.dtype.to_string(),
            want["dtype"].as_str().unwrap(),
            "{}",
            k.name
        );
        let shape: Vec<usize> = serde_json::from_value(want["shape"].clone()).unwrap();
        assert_eq!(k.shape, shape, "{}", k.name);
        // Every value, read per episode (img has 8-frame chunks: episodes straddle them).
        for ep in 0..s.num_episodes() {
            let r = s.episode_range(ep);
            let a = s.read(&k.name, r.clone()).unwrap();
            let Values::F32(v) = &a.values else {
                panic!("{} is not float32", k.name)
            };
            let per: usize = k.frame_shape().iter().product();
            for (e, x) in v.iter().enumerate() {
                let f = r.start + e / per;
                let want = fixture_value(&k.name, f, &unravel(e % per, k.frame_shape()));
                assert_eq!(
                    x.to_bits(),
                    want.to_bits(),
                    "{} frame {f} element {}",
                    k.name,
                    e % per
                );
            }
        }
    }
    // The literal samples the script wrote.
    for (name, want) in expected["samples"].as_object().unwrap() {
        let (key, rest) = name.split_once('[').unwrap();
        let idx: Vec<usize> = rest
            .trim_end_matches(']')
            .split(',')
            .map(|x| x.parse().unwrap())
            .collect();
        let (shape, v) = s.read_f32(key, idx[0]..idx[0] + 1).unwrap();
        let flat = idx[1..]
            .iter()
            .zip(&shape[1..])
            .fold(0, |acc, (i, d)| acc * d + i);
        assert_eq!(v[flat] as f64, want.as_f64().unwrap(), "{name}");
    }
    let report = store::check(&path).unwrap();
    assert_eq!((report.episodes, report.frames), (3, 20));
    assert!(store::info(&path).unwrap().contains("zarr v2"));
    // Only manirep's own stores are appended to.
    let e = StoreWriter::open_append(&path).unwrap_err().to_string();
    assert!(e.contains("not a manirep store"), "{e}");
}

/// Python's zarr 3 reads what we write. MANIREP_ZARR3_PYTHON names a Python with zarr>=3;
/// `.ci/run` creates one in `.venv-ci` and the README's test command points at it.
#[test]
fn python_zarr3_reads_our_store() {
    let python = std::env::var("MANIREP_ZARR3_PYTHON").expect(
        "set MANIREP_ZARR3_PYTHON to a Python with zarr>=3 (tools/setup-tests.sh creates .venv-ci)",
    );
    let (_d, path) = tmp_store();
    let eps = write_three(&path);
    // What Python must see: the sums of every key and a few exact values.
    let mut want = Map::new();
    for key in ["img", "pos", "count", "stamp", "big", "state"] {
        let all: Vec<f64> = eps
            .iter()
            .flat_map(|e| match &e.arrays[key].values {
                Values::U8(v) => v.iter().map(|&x| x as f64).collect::<Vec<_>>(),
                Values::F32(v) => v.iter().map(|&x| x as f64).collect(),
                Values::I32(v) => v.iter().map(|&x| x as f64).collect(),
                Values::I64(v) => v.iter().map(|&x| x as f64).collect(),
                Values::F64(v) => v.clone(),
            })
            .collect();
        want.insert(
            key.into(),
            json!({"first": all[0], "last": all[all.len() - 1], "len": all.len()}),
        );
    }
    let script = r#"
import json, sys, zarr, numpy as np
path, want = sys.argv[1], json.loads(sys.argv[2])
root = zarr.open_group(path, mode="r")
assert root.attrs["manirep_store"] == 1 and root.attrs["env"] == "test", dict(root.attrs)
ends = root["meta/episode_ends"][:]
assert ends.dtype == np.int64 and ends.tolist() == [3, 10, 15], ends
dtypes = {"img": "uint8", "pos": "float32", "count": "int32", "stamp": "int64", "big": "float32", "state": "float64"}
for key, w in want.items():
    a = root["data/" + key]
    assert str(a.dtype) == dtypes[key], (key, a.dtype)
    v = a[:].ravel()
    assert v.size == w["len"], (key, v.size)
    assert float(v[0]) == w["first"] and float(v[-1]) == w["last"], (key, v[0], v[-1], w)
print("ok")
"#;
    let out = Command::new(python)
        .arg("-c")
        .arg(script)
        .arg(&path)
        .arg(Value::Object(want).to_string())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.trim() == "ok",
        "python: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The other dtypes of Diffusion Policy stores: uint8 images, float64 (read as float32) and
/// int32 arrays; Blosc zstd with bit-shuffle; '/' chunk keys.
#[test]
fn reads_v2_uint8_float64_int32() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dp_v2_mixed.zarr");
    let s = EpisodeStore::open(&path).unwrap();
    assert_eq!(s.episode_ends(), &[2, 5]);
    let keys: Vec<(String, DType, Vec<usize>)> = s
        .keys()
        .into_iter()
        .map(|k| (k.name, k.dtype, k.shape))
        .collect();
    assert_eq!(
        keys,
        vec![
            ("action".into(), DType::F32, vec![5, 2]),
            ("img".into(), DType::U8, vec![5, 4, 4, 3]),
            ("step".into(), DType::I32, vec![5]),
        ]
    );
    let img = s.read("img", 1..4).unwrap();
    let want: Vec<u8> = (1..4u8)
        .flat_map(|i| {
            (0..4u8)
                .flat_map(move |y| (0..4u8).flat_map(move |x| (0..3u8).map(move |c| i + y + x + c)))
        })
        .collect();
    assert_eq!(img.values, Values::U8(want));
    let action = s.read("action", 0..5).unwrap();
    let want: Vec<f32> = (0..5).flat_map(|i| [i as f32, i as f32 + 0.125]).collect();
    assert_eq!(action.values, Values::F32(want));
    assert_eq!(
        s.read("step", 0..5).unwrap().values,
        Values::I32(vec![-2, -1, 0, 1, 2])
    );
    assert_eq!(store::check(&path).unwrap().frames, 5);
}
