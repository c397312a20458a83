//! A Diffusion Policy saved by lerobot 0.4.4 (tools/lerobot_policy_fixture.py) imported as a
//! manirep checkpoint computes what lerobot computed: from the same raw observations, through
//! the path `manirep eval` uses (centre crop, normalisation, encoders), the same global
//! condition and noise prediction, and its actions unnormalise like lerobot's postprocessor.

mod imported;
mod pattern;

use imported::{check_outputs, get, image};

use manirep_data::Observation;
use manirep_lerobot::{ImportOptions, import_policy};
use manirep_nn::Device;
use manirep_policy::DiffusionPolicy;
use manirep_policy::checkpoint::{TensorMap, read_safetensors};
use std::path::Path;

/// Observation histories (B, To) from the fixture's raw arrays: images in [0, 1] as bytes
/// (they were k / 255), low-dim state then environment state.
fn histories(io: &TensorMap, cameras: &[String], with_env: bool) -> Vec<Vec<Observation>> {
    let (shape, state) = get(io, "state");
    let (b, to, s) = (shape[0], shape[1], shape[2]);
    (0..b)
        .map(|i| {
            (0..to)
                .map(|t| {
                    let images = cameras
                        .iter()
                        .map(|cam| {
                            let (sh, v) = get(io, cam);
                            image(sh, v, i * to + t)
                        })
                        .collect();
                    let mut low_dim = state[(i * to + t) * s..][..s].to_vec();
                    if with_env {
                        let (es, env) = get(io, "env");
                        let e = es[2];
                        low_dim.extend_from_slice(&env[(i * to + t) * e..][..e]);
                    }
                    Observation {
                        images,
                        low_dim,
                        goal: Vec::new(),
                    }
                })
                .collect()
        })
        .collect()
}

/// LeRobot's condition per observation step is (state, cameras, environment state), manirep's
/// (cameras, state, environment state): lerobot's, reordered to manirep's.
fn lerobot_condition_in_manirep_order(
    cond: &[f32],
    b: usize,
    to: usize,
    state: usize,
    images: usize,
) -> Vec<f32> {
    let per = cond.len() / (b * to);
    let mut out = Vec::with_capacity(cond.len());
    for frame in cond.chunks(per) {
        out.extend_from_slice(&frame[state..state + images]);
        out.extend_from_slice(&frame[..state]);
        out.extend_from_slice(&frame[state + images..]);
    }
    out
}

fn check(name: &str, with_env: bool) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = pattern::saved_policy(name, tmp.path());
    let out = tmp.path().join("run");
    let summary = import_policy(&dir, &out, &ImportOptions::default()).expect("the policy imports");
    let device = Device::flex();
    let policy = DiffusionPolicy::load(&out, true, &device).expect("the checkpoint loads");
    assert_eq!(
        policy.config.policy.inference,
        manirep_policy::scheduler::Sampler::Ddim { steps: 10 }
    );
    let io = read_safetensors(&dir.join("io.safetensors")).unwrap();
    let cameras = &policy.config.data.cameras;
    assert_eq!(cameras, &summary.cameras);

    let hist = histories(&io, cameras, with_env);
    let (b, to) = (hist.len(), hist[0].len());
    let state = get(&io, "state").0[2];
    let image_feats = cameras.len() * policy.config.policy.encoder.out_dim;
    let want =
        lerobot_condition_in_manirep_order(&get(&io, "global_cond").1, b, to, state, image_feats);
    check_outputs(name, &policy, &device, &io, &hist, &want);
}

#[test]
fn a_pusht_policy_from_lerobot_predicts_the_same_noise() {
    check("policy-pusht", false);
}

#[test]
fn separate_encoders_and_environment_state_import_too() {
    check("policy-separate", true);
}

#[test]
fn bad_policies_are_refused_naming_the_file_and_key() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = pattern::saved_policy("policy-pusht", tmp.path());
    let err = |dir: &Path, out: &str| {
        let e = import_policy(dir, &tmp.path().join(out), &ImportOptions::default())
            .expect_err("the import fails");
        assert!(
            !tmp.path().join(out).exists(),
            "a failed import leaves {out} behind"
        );
        format!("{e:#}")
    };
    let edit = |key: &str, value: serde_json::Value| {
        let path = dir.join("config.json");
        let mut cfg: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let old = cfg[key].clone();
        cfg[key] = value;
        std::fs::write(&path, serde_json::to_string(&cfg).unwrap()).unwrap();
        old
    };
    let old = edit("vision_backbone", "resnet50".into());
    let e = err(&dir, "a");
    assert!(
        e.contains("config.json") && e.contains("vision_backbone"),
        "{e}"
    );
    edit("vision_backbone", old);

    let old = edit("down_dims", serde_json::json!([32, 64, 256]));
    let e = err(&dir, "b");
    assert!(e.contains("model.safetensors") && e.contains("unet"), "{e}");
    edit("down_dims", old);

    std::fs::remove_file(dir.join("policy_preprocessor.json")).unwrap();
    let e = err(&dir, "c");
    assert!(
        e.contains("policy_preprocessor.json") && e.contains("migrate_policy_normalization"),
        "{e}"
    );
}

#[test]
fn the_import_refuses_a_directory_that_holds_something() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = pattern::saved_policy("policy-pusht", tmp.path());
    let e = import_policy(&dir, tmp.path(), &ImportOptions::default()).expect_err("refused");
    assert!(format!("{e:#}").contains("not empty"), "{e:#}");
}
