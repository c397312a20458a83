//! A checkpoint of Diffusion Policy's own code (tools/diffusion_policy_fixture.py builds
//! `DiffusionUnetHybridImagePolicy` with robomimic's encoder, saves it as a workspace `.ckpt`
//! and converts it with tools/convert_diffusion_policy.py) imported as a manirep checkpoint
//! computes what Diffusion Policy computed: from the same raw observations, through the path
//! `manirep eval` uses, the same global condition and noise prediction, and its actions
//! unnormalise like its normaliser.

mod pattern;

use manirep_data::{Image, Observation};
use manirep_lerobot::{ImportOptions, import_diffusion_policy};
use manirep_nn::{Device, Tensor, TensorData};
use manirep_policy::DiffusionPolicy;
use manirep_policy::checkpoint::{TensorMap, read_safetensors};
use serde_json::Value;
use std::path::Path;

fn get<'a>(io: &'a TensorMap, k: &str) -> &'a (Vec<usize>, Vec<f32>) {
    io.get(k)
        .unwrap_or_else(|| panic!("io.safetensors: no {k}"))
}

fn worst(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

/// `shape_meta.obs` in its order: (key, is a camera, width of its features).
fn inputs(dir: &Path, feature: usize) -> Vec<(String, bool, usize)> {
    let cfg: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    cfg["shape_meta"]["obs"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            let camera = v["type"] == "rgb";
            let width = if camera {
                feature
            } else {
                v["shape"][0].as_u64().unwrap() as usize
            };
            (k.clone(), camera, width)
        })
        .collect()
}

/// Observation histories (B, To) from the fixture's raw arrays (images were k / 255).
fn histories(io: &TensorMap, inputs: &[(String, bool, usize)]) -> Vec<Vec<Observation>> {
    let (shape, _) = get(io, &format!("obs.{}", inputs[0].0));
    let (b, to) = (shape[0], shape[1]);
    (0..b)
        .map(|i| {
            (0..to)
                .map(|t| {
                    let mut images = Vec::new();
                    let mut low_dim = Vec::new();
                    for (key, camera, _) in inputs {
                        let (sh, v) = get(io, &format!("obs.{key}"));
                        if *camera {
                            let (h, w) = (sh[3], sh[4]);
                            let frame = &v[(i * to + t) * 3 * h * w..][..3 * h * w];
                            let mut data = vec![0u8; 3 * h * w];
                            for c in 0..3 {
                                for p in 0..h * w {
                                    data[p * 3 + c] = (frame[c * h * w + p] * 255.0).round() as u8;
                                }
                            }
                            images.push(Image {
                                height: h,
                                width: w,
                                data,
                            });
                        } else {
                            let n = sh[2];
                            low_dim.extend_from_slice(&v[(i * to + t) * n..][..n]);
                        }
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

/// robomimic's condition per observation step is in `shape_meta` order; manirep's has the
/// cameras first.
fn in_manirep_order(cond: &[f32], inputs: &[(String, bool, usize)]) -> Vec<f32> {
    let per: usize = inputs.iter().map(|i| i.2).sum();
    let mut out = Vec::with_capacity(cond.len());
    for frame in cond.chunks(per) {
        for cameras_first in [true, false] {
            let mut at = 0;
            for (_, camera, width) in inputs {
                if *camera == cameras_first {
                    out.extend_from_slice(&frame[at..at + width]);
                }
                at += width;
            }
        }
    }
    out
}

fn check(name: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = pattern::saved_policy(name, tmp.path());
    let out = tmp.path().join("run");
    let summary =
        import_diffusion_policy(&dir, &out, &ImportOptions::default()).expect("the policy imports");
    let device = Device::flex();
    let policy = DiffusionPolicy::load(&out, true, &device).expect("the checkpoint loads");
    assert_eq!(
        policy.config.policy.inference,
        manirep_policy::scheduler::Sampler::Ddpm { steps: 100 }
    );
    assert!(policy.config.policy.encoder.keypoint_relu);
    let io = read_safetensors(&dir.join("io.safetensors")).unwrap();
    assert_eq!(&policy.config.data.cameras, &summary.cameras);
    let inputs = inputs(&dir, policy.config.policy.encoder.out_dim);

    let hist = histories(&io, &inputs);
    let b = hist.len();
    let (images, low) = policy.inputs(&hist).unwrap();
    let cond = policy.model.condition(images, low, b);
    let got = manirep_nn::params::to_vec(&cond.clone().reshape([cond.dims()[0] * cond.dims()[1]]));
    let want = in_manirep_order(&get(&io, "global_cond").1, &inputs);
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
fn a_pusht_policy_from_diffusion_policy_predicts_the_same_noise() {
    check("dp-pusht");
}

#[test]
fn cameras_and_low_dim_inputs_in_any_order_import_too() {
    check("dp-interleaved");
}

#[test]
fn bad_checkpoints_are_refused_naming_the_file_and_key() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = pattern::saved_policy("dp-pusht", tmp.path());
    let err = |out: &str| {
        let e = import_diffusion_policy(&dir, &tmp.path().join(out), &ImportOptions::default())
            .expect_err("the import fails");
        assert!(
            !tmp.path().join(out).exists(),
            "a failed import leaves {out} behind"
        );
        format!("{e:#}")
    };
    let edit = |key: &str, value: Value| {
        let path = dir.join("config.json");
        let mut cfg: Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let old = cfg["policy"][key].clone();
        cfg["policy"][key] = value;
        std::fs::write(&path, serde_json::to_string(&cfg).unwrap()).unwrap();
        old
    };
    let old = edit("obs_encoder_group_norm", false.into());
    let e = err("a");
    assert!(
        e.contains("config.json") && e.contains("obs_encoder_group_norm"),
        "{e}"
    );
    edit("obs_encoder_group_norm", old);

    let old = edit(
        "_target_",
        "diffusion_policy.policy.diffusion_unet_image_policy.DiffusionUnetImagePolicy".into(),
    );
    let e = err("b");
    assert!(e.contains("policy._target_"), "{e}");
    edit("_target_", old);

    let old = edit("down_dims", serde_json::json!([32, 64, 256]));
    let e = err("c");
    assert!(e.contains("model.safetensors") && e.contains("unet"), "{e}");
    edit("down_dims", old);

    let old = edit("n_groups", Value::Null);
    let e = err("d");
    assert!(e.contains("policy.n_groups"), "{e}");
    edit("n_groups", old);
}
