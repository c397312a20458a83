//! `manirep view` writes an .rrd that rerun's SDK reads back with every camera array and the
//! action and state vectors as entities, over every frame of the episode. Needs the worker
//! environment (MANIREP_ROBOSUITE_PYTHON, with rerun-sdk; `tools/setup-tests.sh` makes it).

use std::process::Command;

mod common;
use common::manirep_ok as manirep;

#[test]
fn a_stored_episode_round_trips_through_rerun() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("pusht.zarr");
    let store_arg = store.to_str().unwrap();
    manirep(&[
        "demos",
        "--task",
        "pusht:48",
        "--episodes",
        "1",
        "--seed",
        "3",
        "--out",
        store_arg,
        "--quiet",
    ]);
    manirep(&["annotate", store_arg, "--aux", "mask,keypoints"]);
    let rrd = dir.path().join("episode.rrd");
    let said = manirep(&["view", "--store", store_arg, "--out", rrd.to_str().unwrap()]);
    let count = |word: &str| -> usize {
        let at = said.find(word).unwrap_or_else(|| panic!("{said}"));
        said[..at]
            .split_whitespace()
            .last()
            .unwrap()
            .parse()
            .unwrap()
    };
    let (entities, frames) = (count(" entities"), count(" frames"));
    let length = manirep_data::store::EpisodeStore::open(&store)
        .unwrap()
        .episode_range(0)
        .len();
    assert_eq!(frames, length);

    let python = std::env::var("MANIREP_ROBOSUITE_PYTHON").expect(
        "set MANIREP_ROBOSUITE_PYTHON to the worker environment (tools/setup-tests.sh makes .venv-robosuite)",
    );
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tools/read_rrd.py");
    let out = Command::new(python).arg(script).arg(&rrd).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let read: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let paths: Vec<&str> = read["entities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_str().unwrap())
        .collect();
    for camera in ["top", "wrist"] {
        for array in ["rgb", "ids", "mask", "flow", "keypoints"] {
            let path = format!("/cameras/{camera}/{array}");
            assert!(paths.contains(&path.as_str()), "no {path} in {paths:?}");
        }
    }
    for vector in ["/action", "/state", "/agent_pos"] {
        assert!(paths.contains(&vector), "no {vector} in {paths:?}");
    }
    // Every entity manirep logged, and the annotation context at the root.
    assert_eq!(
        paths.iter().filter(|p| **p != "/").count(),
        entities,
        "{paths:?}"
    );
    assert_eq!(read["frames"].as_u64().unwrap() as usize, frames);
    assert!(
        !rrd.with_extension(format!("rrd.tmp{}", std::process::id()))
            .exists()
    );
}
