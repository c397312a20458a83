//! `manirep data import robomimic` on a small file in robomimic's layout, written here with
//! h5py (the robosuite environment has it; the README's test command points
//! MANIREP_ROBOSUITE_PYTHON at it): every array lands under manirep's keys, images top-down,
//! filters as episode indices; bad input gets one line and leaves no store.

use manirep_data::store::{EpisodeStore, Values};
use std::path::Path;
use std::process::{Command, Output};

/// Two demonstrations (demo_10 listed before demo_2 in the file, to check numeric order) with
/// values that encode (demo, step, index), so that every copied element can be checked.
const WRITE: &str = r#"
import json, sys
import h5py, numpy as np
path, with_eef = sys.argv[1], sys.argv[2] == "1"
with h5py.File(path, "w") as f:
    data = f.create_group("data")
    data.attrs["env_args"] = json.dumps({"env_name": "NutAssemblySquare", "type": 1, "env_kwargs": {}})
    for d, n in [(10, 3), (2, 4)]:
        g = data.create_group(f"demo_{d}")
        g.attrs["num_samples"] = n
        t = np.arange(n, dtype=np.float64)[:, None]
        g["actions"] = d * 100 + t * 10 + np.arange(7)
        g["states"] = d * 1000 + t * 100 + np.arange(5)
        g["rewards"] = (t[:, 0] == n - 1).astype(np.float64)
        g["dones"] = (t[:, 0] == n - 1).astype(np.int64)
        o = g.create_group("obs")
        img = np.zeros((n, 6, 4, 3), dtype=np.uint8)
        img[:, :, :, 0] = np.arange(6, dtype=np.uint8)[None, :, None]  # red = stored row
        img[:, :, :, 1] = d
        o["agentview_image"] = img
        if with_eef:
            o["robot0_eef_pos"] = d + t + np.array([0.1, 0.2, 0.3])
        o["robot0_eef_quat"] = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        o["robot0_gripper_qpos"] = np.tile([0.04, -0.04], (n, 1))
        o["object"] = np.tile(np.arange(14, dtype=np.float64), (n, 1))
    f.create_group("mask")["valid"] = np.array([b"demo_2"])
"#;

fn python() -> Option<String> {
    std::env::var("MANIREP_ROBOSUITE_PYTHON").ok()
}

fn write_file(path: &Path, with_eef: bool) {
    let py = python().expect("MANIREP_ROBOSUITE_PYTHON names the robosuite environment");
    let out = Command::new(py)
        .args([
            "-c",
            WRITE,
            path.to_str().unwrap(),
            if with_eef { "1" } else { "0" },
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn import(file: &Path, out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_manirep"))
        .args(["data", "import", "robomimic", "--quiet", "--out"])
        .arg(out)
        .arg(file)
        .output()
        .unwrap()
}

fn f32s(store: &EpisodeStore, key: &str) -> Vec<f32> {
    match store.read(key, 0..store.num_frames()).unwrap().values {
        Values::F32(v) => v,
        other => panic!("{key}: {:?}", other.dtype()),
    }
}

#[test]
fn robomimic_file_imports_under_manirep_keys() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("square.hdf5");
    write_file(&file, true);
    let out = dir.path().join("square.zarr");
    let r = import(&file, &out);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(!dir.path().join("square.zarr.partial").exists());

    let store = EpisodeStore::open(&out).unwrap();
    // demo_2 (4 steps) before demo_10 (3 steps).
    assert_eq!(store.episode_ends(), &[4, 7]);
    let attrs = store.attrs();
    assert_eq!(attrs["demos"], serde_json::json!(["demo_2", "demo_10"]));
    assert_eq!(attrs["filters"]["valid"], serde_json::json!([0]));
    assert_eq!(attrs["source"]["task"], "robosuite:square");

    let action = f32s(&store, "action");
    assert_eq!(action.len(), 7 * 7);
    // Frame 5 is demo_10's step 1: 10 * 100 + 1 * 10 + j.
    assert_eq!(
        &action[5 * 7..6 * 7],
        &[1010., 1011., 1012., 1013., 1014., 1015., 1016.]
    );
    let agent = f32s(&store, "agent_pos");
    assert_eq!(
        &agent[9..18],
        &[3.1, 3.2, 3.3, 0.0, 0.0, 0.0, 1.0, 0.04, -0.04],
        "frame 1: demo_2 step 1, eef pos + quat + gripper"
    );
    let Values::F64(sim) = store.read("sim_state", 0..7).unwrap().values else {
        panic!("sim_state is float64");
    };
    // Five state values, then the step index the worker's set_state expects.
    assert_eq!(&sim[6..12], &[2100., 2101., 2102., 2103., 2104., 1.0]);
    assert_eq!(f32s(&store, "done"), vec![0., 0., 0., 1., 0., 0., 1.]);
    assert_eq!(f32s(&store, "obs_object").len(), 7 * 14);

    let img = store.read("image_agentview", 0..7).unwrap();
    assert_eq!(img.shape, vec![7, 6, 4, 3]);
    let Values::U8(px) = img.values else {
        panic!("images are uint8")
    };
    // Row 0 of the store is the file's last row (bottom-up -> top-down).
    let red = |f: usize, y: usize| px[((f * 6 + y) * 4) * 3];
    assert_eq!((red(0, 0), red(0, 5), px[1]), (5, 0, 2));

    // A second import into the same place is refused and changes nothing.
    let again = import(&file, &out);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("exists"));
}

#[test]
fn bad_robomimic_input_names_the_problem_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    type Make = Box<dyn Fn(&Path)>;
    let cases: [(&str, Make, &str); 3] = [
        ("missing.hdf5", Box::new(|_| ()), "no such file"),
        (
            "junk.hdf5",
            Box::new(|p| std::fs::write(p, b"not hdf5").unwrap()),
            "not an HDF5 file",
        ),
        (
            "no_eef.hdf5",
            Box::new(|p| write_file(p, false)),
            "data/demo_2/obs/robot0_eef_pos is missing",
        ),
    ];
    for (name, make, want) in cases {
        let file = dir.path().join(name);
        make(&file);
        let out = dir.path().join(format!("{name}.zarr"));
        let r = import(&file, &out);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success() && err.contains(want), "{name}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{name}: {err}");
        assert!(!out.exists(), "{name}: no store is left");
    }
}
