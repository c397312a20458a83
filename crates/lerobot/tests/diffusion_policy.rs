//! A checkpoint of Diffusion Policy's own code (tools/diffusion_policy_fixture.py builds
//! `DiffusionUnetHybridImagePolicy` with robomimic's encoder, saves it as a workspace `.ckpt`
//! and converts it with tools/convert_diffusion_policy.py) imported as a manirep checkpoint
//! computes what Diffusion Policy computed: from the same raw observations, through the path
//! `manirep eval` uses, the same global condition and noise prediction, and its actions
//! unnormalise like its normaliser.

mod imported;
mod pattern;

use imported::{check_outputs, get, image};

use manirep_data::Observation;
use manirep_lerobot::{ImportOptions, import_diffusion_policy};
use manirep_nn::Device;
use manirep_policy::DiffusionPolicy;
use manirep_policy::checkpoint::{TensorMap, read_safetensors};
use serde_json::Value;
use std::path::Path;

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
                            images.push(image(sh, v, i * to + t));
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
    let want = in_manirep_order(&get(&io, "global_cond").1, &inputs);
    check_outputs(name, &policy, &device, &io, &hist, &want);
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

    let mut ddim = edit("noise_scheduler", Value::Null);
    let ddpm = ddim.clone();
    ddim["_target_"] = "diffusers.schedulers.scheduling_ddim.DDIMScheduler".into();
    ddim["steps_offset"] = 1.into();
    edit("noise_scheduler", ddim);
    let e = err("e");
    assert!(e.contains("steps_offset"), "{e}");
    edit("noise_scheduler", ddpm);

    let wrong = ImportOptions {
        cameras: vec![("observation.image".into(), "top".into())],
    };
    let e = format!(
        "{:#}",
        import_diffusion_policy(&dir, &tmp.path().join("f"), &wrong).unwrap_err()
    );
    assert!(
        e.contains("observation.image") && e.contains("cameras: image"),
        "{e}"
    );

    let old = edit("n_groups", Value::Null);
    let e = err("d");
    assert!(e.contains("policy.n_groups"), "{e}");
    edit("n_groups", old);
}
