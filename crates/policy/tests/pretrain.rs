//! Pretraining by representation objectives alone (`aux.action_weight = 0`): the encoder
//! learns, the action head never moves, and a configuration without objectives is refused.

mod common;

use manirep_policy::RunConfig;
use manirep_policy::checkpoint::{read_safetensors, resolve};
use manirep_policy::train::{TrainOptions, train};

#[test]
fn only_the_encoder_and_the_objective_heads_learn() {
    let tmp = tempfile::tempdir().unwrap();
    let store = common::aux_store(tmp.path(), false);
    let err = RunConfig::load("reach", &["aux.action_weight=0".into()]).unwrap_err();
    assert!(err.contains("aux.action_weight = 0"), "{err}");

    let extra = [
        "aux.tasks=[image]",
        "aux.action_weight=0",
        "aux.weight=1",
        "aux.decoder_channels=16",
        "aux.pictures=false",
    ];
    let cfg = common::config(&store, &extra);
    cfg.validate().unwrap();
    let out = tmp.path().join("run");
    let opts = TrainOptions {
        checkpoint_initial: true,
        ..common::opts(&out, false)
    };
    train(&cfg, &opts).unwrap();
    let first = read_safetensors(&out.join("checkpoints/step_00000000.safetensors")).unwrap();
    let last = read_safetensors(&resolve(&out).unwrap().with_extension("safetensors")).unwrap();
    let moved = |prefix: &str| -> Vec<(String, bool)> {
        first
            .iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .map(|(k, (_, v))| (k.clone(), v != &last[k].1))
            .collect()
    };
    let encoder = moved("model/obs_encoder.");
    assert!(encoder.iter().any(|(_, m)| *m), "the encoder learns");
    let unet = moved("model/unet.");
    assert!(!unet.is_empty(), "the checkpoint holds the action head");
    let changed: Vec<&String> = unet.iter().filter(|(_, m)| *m).map(|(k, _)| k).collect();
    assert!(changed.is_empty(), "the action head moved: {changed:?}");
}
