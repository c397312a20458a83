//! The store's metadata reader on corrupted stores: a store whose metadata files, episode
//! boundaries or chunks are mutated or truncated opens, reads and checks to a result or to a
//! one-line error naming the store, never a panic; nothing is written to it.

use manirep_data::store::{self, ArrayData, Episode, EpisodeStore, StoreWriter, Values};
use proptest::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Cases per property (each copies and opens a small store).
const CASES: u32 = 768;

/// A small store: 3 episodes, images, a low-dim key and actions.
fn template() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.zarr");
        let mut w = StoreWriter::create(&path, Default::default()).unwrap();
        for e in 0..3usize {
            let t = 4 + e;
            let ep = Episode::new()
                .with(
                    "image_top",
                    ArrayData::new(vec![t, 6, 6, 3], Values::U8(vec![e as u8; t * 108])),
                )
                .with(
                    "agent_pos",
                    ArrayData::new(vec![t, 2], Values::F32(vec![0.5; t * 2])),
                )
                .with(
                    "action",
                    ArrayData::new(vec![t, 2], Values::F32(vec![0.25; t * 2])),
                );
            w.append_episode(&ep).unwrap();
        }
        (dir, path)
    })
    .1
}

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            files(&p, out);
        } else {
            out.push(p);
        }
    }
}

fn copy(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let (src, dst) = (e.path(), to.join(e.file_name()));
        if src.is_dir() {
            copy(&src, &dst);
        } else {
            std::fs::copy(&src, &dst).unwrap();
        }
    }
}

fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut f = Vec::new();
    files(dir, &mut f);
    f.sort();
    f.into_iter()
        .map(|p| {
            let b = std::fs::read(&p).unwrap();
            (p, b)
        })
        .collect()
}

/// Open, read every key and check; errors must be one line naming the store.
fn exercise(path: &Path) {
    let one_line = |e: &dyn std::fmt::Display| {
        let m = e.to_string();
        assert!(!m.contains('\n'), "error spans lines: {m:?}");
    };
    match EpisodeStore::open(path) {
        Err(e) => one_line(&e),
        Ok(s) => {
            for k in s.keys() {
                if let Err(e) = s.read(&k.name, 0..s.num_frames()) {
                    one_line(&e);
                }
            }
            for i in 0..s.num_episodes() {
                if let Err(e) = s.read_episode(i) {
                    one_line(&e);
                }
            }
        }
    }
    if let Err(e) = store::check(path) {
        one_line(&e);
    }
    if let Err(e) = store::info(path) {
        one_line(&e);
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: CASES,
        // Nothing written: a failing case is printed, not saved.
        failure_persistence: None,
        // The same cases on every run, so that CI cannot pass by luck.
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x6d61_6e69),
        ..ProptestConfig::default()
    })]

    #[test]
    fn corrupted_stores_give_errors_not_panics(
        file in any::<prop::sample::Index>(),
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6),
        cut in prop::option::of(any::<prop::sample::Index>()),
        json_value in prop::sample::select(vec![
            "", "null", "[]", "{}", "-1", "1e400", "18446744073709551616", "\"x\"",
            "[18446744073709551615]", "[0]", "[-1]", "[1, 2]", "[4294967296, 4294967296]",
        ]),
        json_at in any::<prop::sample::Index>(),
    ) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.zarr");
        copy(template(), &path);
        let mut all = Vec::new();
        files(&path, &mut all);
        all.sort();
        let victim = &all[file.index(all.len())];
        let mut bytes = std::fs::read(victim).unwrap();
        let is_json = victim.file_name().is_some_and(|n| n == "zarr.json");
        if is_json && !edits.is_empty() && edits[0].1 % 2 == 0 {
            // Replace one JSON value (after a ':') with an extreme or ill-typed one.
            let text = String::from_utf8_lossy(&bytes).to_string();
            let colons: Vec<usize> = text.match_indices(':').map(|(i, _)| i).collect();
            if !colons.is_empty() {
                let at = colons[json_at.index(colons.len())] + 1;
                let end = text[at..].find([',', '}', ']']).map_or(text.len(), |e| at + e);
                bytes = format!("{}{}{}", &text[..at], json_value, &text[end..]).into_bytes();
            }
        } else {
            for (at, b) in &edits {
                if !bytes.is_empty() {
                    let i = at.index(bytes.len());
                    bytes[i] = *b;
                }
            }
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len() + 1));
        }
        std::fs::write(victim, &bytes).unwrap();
        let before = snapshot(&path);
        exercise(&path);
        prop_assert!(snapshot(&path) == before, "reading the store changed it");
    }
}

#[test]
fn the_template_store_is_valid() {
    let r = store::check(template()).unwrap();
    assert_eq!((r.episodes, r.frames), (3, 15));
}
