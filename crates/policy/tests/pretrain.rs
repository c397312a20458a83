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

#[test]
fn policies_start_from_a_zoo_encoder_and_keep_it_frozen() {
    use manirep_policy::zoo;
    let tmp = tempfile::tempdir().unwrap();
    let store = common::aux_store(tmp.path(), false);
    let zoo_dir = tmp.path().join("zoo");
    let base = common::config(&store, &[]);
    let card =
        zoo::init_random(&base.policy.encoder, base.policy.crop, 5, &zoo_dir, "init").unwrap();
    let dir = zoo_dir.join(&card.name);
    let init = format!("policy.encoder_init=\"{}\"", dir.display());
    let cfg = common::config(&store, &[&init, "policy.encoder.frozen=true"]);
    let out = common::run(&cfg, &tmp.path().join("run"));
    let want = read_safetensors(&dir.join(zoo::WEIGHTS)).unwrap();
    let got = read_safetensors(&resolve(&out).unwrap().with_extension("safetensors")).unwrap();
    let mut checked = 0;
    for (k, (_, v)) in &got {
        let Some(rest) = k
            .strip_prefix("model/obs_encoder.cameras.")
            .and_then(|r| r.split_once('.'))
            .map(|(_, r)| r)
        else {
            continue;
        };
        assert_eq!(v, &want[&format!("encoder/{rest}")].1, "{k}");
        checked += 1;
    }
    assert!(checked > 0, "no camera encoder in the checkpoint");
    // Another network is refused, naming the encoder.
    let other = common::config(&store, &[&init, "policy.encoder.out_dim=16"]);
    let err = manirep_policy::train::train(&other, &common::opts(&tmp.path().join("run2"), false))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("policy.encoder_init") && err.contains("is not policy.encoder"),
        "{err}"
    );
}
