//! What the policy crate's integration tests share: a small store with every ground-truth
//! array, configurations and run helpers.

#![allow(dead_code)] // each test file uses its own subset

use manirep_data::store::{ArrayData, Episode, StoreWriter, Values};
use manirep_policy::RunConfig;
use manirep_policy::checkpoint;
use manirep_policy::train::{TrainOptions, train};
use std::path::{Path, PathBuf};

/// A small store with everything the auxiliary tasks read: images, masks, flow, keypoints.
pub fn aux_store(dir: &Path, truth: bool) -> PathBuf {
    let path = dir.join(if truth { "aux.zarr" } else { "plain.zarr" });
    let mut w = StoreWriter::create(&path, Default::default()).unwrap();
    let (h, wd) = (24, 24);
    for e in 0..3usize {
        let t = 12;
        let f =
            |n: usize, k: usize| (0..n).map(move |i| ((i * 7 + k * 13 + e * 5) % 17) as f32 / 17.0);
        let img: Vec<u8> = (0..t * h * wd * 3)
            .map(|i| ((i * 31 + e * 7) % 251) as u8)
            .collect();
        let mut ep = Episode::new();
        for cam in ["top", "wrist"] {
            ep.insert(
                format!("image_{cam}"),
                ArrayData::new(vec![t, h, wd, 3], Values::U8(img.clone())),
            );
            if !truth {
                continue;
            }
            let mask: Vec<u8> = (0..t * h * wd).map(|i| ((i / 5) % 2) as u8).collect();
            ep.insert(
                format!("mask_{cam}"),
                ArrayData::new(vec![t, h, wd], Values::U8(mask)),
            );
            ep.insert(
                format!("flow_{cam}"),
                ArrayData::new(
                    vec![t, h, wd, 2],
                    Values::F32(f(t * h * wd * 2, 1).map(|x| x - 0.5).collect()),
                ),
            );
            ep.insert(
                format!("keypoints_{cam}"),
                ArrayData::new(
                    vec![t, 4, 2],
                    Values::F32(f(t * 8, 2).map(|x| x * 24.0).collect()),
                ),
            );
            let valid: Vec<f32> = (0..t * 4)
                .map(|i| if i % 4 < 3 { 1.0 } else { 0.0 })
                .collect();
            ep.insert(
                format!("keypoints_valid_{cam}"),
                ArrayData::new(vec![t, 4], Values::F32(valid)),
            );
        }
        ep.insert(
            "agent_pos",
            ArrayData::new(vec![t, 2], Values::F32(f(t * 2, 3).collect())),
        );
        ep.insert(
            "action",
            ArrayData::new(vec![t, 2], Values::F32(f(t * 2, 4).collect())),
        );
        w.append_episode(&ep).unwrap();
    }
    path
}

pub fn config(store: &Path, extra: &[&str]) -> RunConfig {
    let mut o: Vec<String> = [
        "train.steps=6",
        "train.batch_size=4",
        "train.log_every=1",
        "train.checkpoint_every=6",
        "policy.crop=[20, 20]",
        "data.val_ratio=0.0",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    o.extend(extra.iter().map(|s| s.to_string()));
    let mut cfg = RunConfig::load("reach", &o).unwrap();
    cfg.data.store = store.to_path_buf();
    cfg
}

pub fn opts(dir: &Path, resume: bool) -> TrainOptions {
    TrainOptions {
        out_dir: dir.to_path_buf(),
        resume,
        progress: false,
        stop_after: None,
        checkpoint_initial: false,
    }
}

pub fn run(cfg: &RunConfig, dir: &Path) -> PathBuf {
    train(cfg, &opts(dir, false)).unwrap();
    dir.to_path_buf()
}

/// The policy's own tensors (encoders and U-Net) of a run's final checkpoint.
pub fn policy_tensors(run: &Path) -> Vec<(String, Vec<f32>)> {
    let side = checkpoint::resolve(run).unwrap();
    let s = checkpoint::read_sidecar(&side).unwrap();
    let t = checkpoint::read_safetensors(&side.with_file_name(&s.tensors)).unwrap();
    let mut v: Vec<(String, Vec<f32>)> = t
        .into_iter()
        .filter(|(k, _)| (k.starts_with("model/") || k.starts_with("ema/")) && !k.contains("/aux."))
        .map(|(k, (_, v))| (k, v))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}
