//! A Diffusion Policy saved by lerobot 0.4.4 (tools/lerobot_policy_fixture.py) imported as a
//! manirep checkpoint computes what lerobot computed: from the same raw observations, through
//! the path `manirep eval` uses (centre crop, normalisation, encoders), the same global
//! condition and noise prediction, and its actions unnormalise like lerobot's postprocessor.

mod pattern;

use manirep_data::{Image, Observation};
use manirep_lerobot::{ImportOptions, import_policy};
use manirep_nn::{Device, Tensor, TensorData};
use manirep_policy::DiffusionPolicy;
use manirep_policy::checkpoint::{TensorMap, read_safetensors};
use std::path::Path;

fn get<'a>(io: &'a TensorMap, k: &str) -> &'a (Vec<usize>, Vec<f32>) {
    io.get(k)
        .unwrap_or_else(|| panic!("io.safetensors: no {k}"))
}

/// Largest absolute difference, after checking the lengths agree.
fn worst(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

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
                            let (h, w) = (sh[3], sh[4]);
                            let frame = &v[(i * to + t) * 3 * h * w..][..3 * h * w];
                            let mut data = vec![0u8; 3 * h * w];
                            for c in 0..3 {
                                for p in 0..h * w {
                                    data[p * 3 + c] = (frame[c * h * w + p] * 255.0).round() as u8;
                                }
                            }
                            Image {
                                height: h,
                                width: w,
                                data,
                            }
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
    let (images, low) = policy.inputs(&hist).unwrap();
    let cond = policy.model.condition(images, low, b);
    let got = manirep_nn::params::to_vec(&cond.clone().reshape([cond.dims()[0] * cond.dims()[1]]));
    let (_, want) = get(&io, "global_cond");
    let state = get(&io, "state").0[2];
    let image_feats = cameras.len() * policy.config.policy.encoder.out_dim;
    let want = lerobot_condition_in_manirep_order(want, b, to, state, image_feats);
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let cond_err = worst(&got, &want);
    assert!(
        scale > 0.5,
        "{name}: the fixture's condition is degenerate (max {scale})"
    );
    assert!(
        cond_err < 1e-4,
        "{name}: the global condition differs by {cond_err} (max {scale})"
    );

    let (ns, nv) = get(&io, "noisy");
    let sample =
        Tensor::<3>::from_data(TensorData::new(nv.clone(), [ns[0], ns[1], ns[2]]), &device);
    let t = Tensor::<1>::from_floats(get(&io, "timesteps").1.as_slice(), &device);
    let eps = policy.model.unet.forward(sample, t, cond);
    let got = manirep_nn::params::to_vec(&eps.reshape([ns[0] * ns[1] * ns[2]]));
    let (_, want) = get(&io, "eps");
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let eps_err = worst(&got, want);
    assert!(
        scale > 0.3,
        "{name}: the fixture's prediction is degenerate (max {scale})"
    );
    assert!(
        eps_err < 1e-4,
        "{name}: the noise prediction differs by {eps_err} (max {scale})"
    );

    let mut actions = get(&io, "action_norm").1.clone();
    policy.normalizers.action.unnormalize(&mut actions);
    let act_err = worst(&actions, &get(&io, "action_raw").1);
    assert!(
        act_err < 1e-3,
        "{name}: unnormalised actions differ by {act_err}"
    );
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
