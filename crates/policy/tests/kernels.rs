//! Training on manirep's CPU kernels (oneDNN convolutions, fused GroupNorm and Mish) follows
//! the loss curve of training on burn's own kernels. A separate test binary: the kernel
//! switches are process-wide.

use manirep_data::store::{ArrayData, Episode, StoreWriter, Values};
use manirep_nn::act::force_burn_activations;
use manirep_nn::conv::{conv_path, force_burn_kernels};
use manirep_nn::norm::force_burn_group_norm;
use manirep_policy::RunConfig;
use manirep_policy::train::{TrainOptions, metrics, train};
use std::path::{Path, PathBuf};

fn store(dir: &Path) -> PathBuf {
    let path = dir.join("s.zarr");
    let mut w = StoreWriter::create(&path, Default::default()).unwrap();
    let (t, h, wd) = (14, 24, 24);
    for e in 0..3usize {
        let f = |n: usize, k: usize| {
            (0..n)
                .map(move |i| ((i * 7 + k * 13 + e * 5) % 17) as f32 / 17.0)
                .collect::<Vec<f32>>()
        };
        let mut ep = Episode::new();
        for (c, cam) in ["top", "wrist"].iter().enumerate() {
            let img: Vec<u8> = (0..t * h * wd * 3)
                .map(|i| ((i * 31 + e * 7 + c * 3) % 251) as u8)
                .collect();
            ep.insert(
                format!("image_{cam}"),
                ArrayData::new(vec![t, h, wd, 3], Values::U8(img)),
            );
        }
        ep.insert(
            "agent_pos",
            ArrayData::new(vec![t, 2], Values::F32(f(t * 2, 3))),
        );
        ep.insert(
            "action",
            ArrayData::new(vec![t, 2], Values::F32(f(t * 2, 4))),
        );
        w.append_episode(&ep).unwrap();
    }
    path
}

fn losses(store: &Path, out: &Path) -> Vec<f64> {
    let o: Vec<String> = [
        "train.steps=12",
        "train.batch_size=4",
        "train.log_every=1",
        "train.checkpoint_every=12",
        "policy.crop=[20, 20]",
        "data.val_ratio=0.0",
        "aux.tasks=[image]",
        "aux.decoder_channels=16",
        "aux.pictures=false",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut cfg = RunConfig::load("reach", &o).unwrap();
    cfg.data.store = store.to_path_buf();
    let opts = TrainOptions {
        out_dir: out.to_path_buf(),
        resume: false,
        progress: false,
        stop_after: None,
        checkpoint_initial: false,
    };
    train(&cfg, &opts).unwrap();
    metrics(out).unwrap().iter().map(|r| r.loss).collect()
}

fn use_burn_kernels(on: bool) {
    force_burn_kernels(on);
    force_burn_group_norm(on);
    force_burn_activations(on);
}

#[test]
fn fast_kernels_follow_the_reference_loss_curve() {
    assert!(
        conv_path().starts_with("onednn"),
        "convolutions run on '{}'",
        conv_path()
    );
    let dir = tempfile::tempdir().unwrap();
    let s = store(dir.path());
    let fast = losses(&s, &dir.path().join("fast"));
    use_burn_kernels(true);
    let reference = losses(&s, &dir.path().join("reference"));
    use_burn_kernels(false);
    assert_eq!(fast.len(), 12);
    assert_eq!(fast.len(), reference.len());
    for (i, (a, b)) in fast.iter().zip(&reference).enumerate() {
        // Different summation orders, compounded over the steps: float tolerance, not bits.
        assert!(
            (a - b).abs() <= 1e-3 * (1.0 + b.abs()),
            "step {}: {a} vs {b}",
            i + 1
        );
    }
    assert!(
        fast.iter().zip(&reference).any(|(a, b)| a != b),
        "the two paths were the same path"
    );
}
