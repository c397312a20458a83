//! Pretraining by representation objectives alone (`aux.action_weight = 0`): the encoder
//! learns, the action head never moves, and a configuration without objectives is refused.

use manirep_data::store::{ArrayData, Episode, StoreWriter, Values};
use manirep_policy::RunConfig;
use manirep_policy::checkpoint::{read_safetensors, resolve};
use manirep_policy::train::{TrainOptions, train};
use std::path::{Path, PathBuf};

fn store(dir: &Path) -> PathBuf {
    let path = dir.join("s.zarr");
    let mut w = StoreWriter::create(&path, Default::default()).unwrap();
    let (t, side) = (14, 24);
    for e in 0..3usize {
        let img: Vec<u8> = (0..t * side * side * 3)
            .map(|i| ((i * 31 + e * 7) % 251) as u8)
            .collect();
        let f = |k: usize| {
            (0..t * 2)
                .map(|i| ((i * 7 + k * 13 + e * 5) % 17) as f32 / 17.0)
                .collect()
        };
        let ep = Episode::new()
            .with(
                "image_top",
                ArrayData::new(vec![t, side, side, 3], Values::U8(img)),
            )
            .with("agent_pos", ArrayData::new(vec![t, 2], Values::F32(f(3))))
            .with("action", ArrayData::new(vec![t, 2], Values::F32(f(4))));
        w.append_episode(&ep).unwrap();
    }
    path
}

fn config(store: &Path, extra: &[&str]) -> Result<RunConfig, String> {
    let mut o: Vec<String> = [
        "train.steps=6",
        "train.batch_size=4",
        "train.checkpoint_every=6",
        "policy.crop=[20, 20]",
        "data.cameras=[\"image_top\"]",
        "data.val_ratio=0.0",
        "aux.decoder_channels=16",
        "aux.pictures=false",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    o.extend(extra.iter().map(|s| s.to_string()));
    let mut cfg = RunConfig::load("reach", &o)?;
    cfg.data.store = store.to_path_buf();
    cfg.validate()?;
    Ok(cfg)
}

#[test]
fn only_the_encoder_and_the_objective_heads_learn() {
    let tmp = tempfile::tempdir().unwrap();
    let s = store(tmp.path());
    let err = config(&s, &["aux.action_weight=0"]).unwrap_err();
    assert!(err.contains("aux.action_weight = 0"), "{err}");

    let cfg = config(
        &s,
        &["aux.tasks=[image]", "aux.action_weight=0", "aux.weight=1"],
    )
    .unwrap();
    let out = tmp.path().join("run");
    let opts = TrainOptions {
        out_dir: out.clone(),
        resume: false,
        progress: false,
        stop_after: None,
        checkpoint_initial: true,
    };
    train(&cfg, &opts).unwrap();
    let ckpts = out.join("checkpoints");
    let first = read_safetensors(&ckpts.join("step_00000000.safetensors")).unwrap();
    let last_side = resolve(&out).unwrap();
    let last = read_safetensors(&last_side.with_extension("safetensors")).unwrap();
    let moved = |prefix: &str| {
        first
            .iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .map(|(k, (_, v))| (k.clone(), v != &last[k].1))
            .collect::<Vec<_>>()
    };
    let encoder = moved("model/obs_encoder.");
    assert!(
        !encoder.is_empty() && encoder.iter().any(|(_, m)| *m),
        "the encoder learns"
    );
    let unet = moved("model/unet.");
    assert!(!unet.is_empty(), "the checkpoint holds the action head");
    let changed: Vec<&String> = unet.iter().filter(|(_, m)| *m).map(|(k, _)| k).collect();
    assert!(changed.is_empty(), "the action head moved: {changed:?}");
}
