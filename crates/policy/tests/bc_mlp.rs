//! The `bc-mlp` policy class through the shared trainer, validation and inference: it trains,
//! resumes bit for bit, scores deterministically, acts, and with a frozen encoder leaves the
//! encoder's weights (and EMA) exactly as they were, with no optimiser state for them.

mod common;
use common::{aux_store, config, opts, policy_tensors};
use manirep_data::{Image, Observation};
use manirep_nn::backend;
use manirep_policy::checkpoint;
use manirep_policy::train::{TrainOptions, metrics, train};
use manirep_policy::validation::validate_checkpoint;
use manirep_policy::{Inference, PolicyKind, load_policy};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;

fn bc(store: &Path, extra: &[&str]) -> manirep_policy::RunConfig {
    let mut sets = vec!["policy.kind=bc-mlp", "policy.mlp.hidden=[32, 16]"];
    sets.extend_from_slice(extra);
    let cfg = config(store, &sets);
    assert_eq!(cfg.policy.kind, PolicyKind::BcMlp);
    cfg
}

fn losses(run: &Path) -> Vec<(usize, u64)> {
    metrics(run)
        .unwrap()
        .iter()
        .map(|r| (r.step, r.loss.to_bits()))
        .collect()
}

#[test]
fn bc_mlp_trains_resumes_bit_for_bit_and_acts() {
    let dir = tempfile::tempdir().unwrap();
    let store = aux_store(dir.path(), false);
    let cfg = bc(&store, &["data.val_ratio=0.0", "data.val_last=1"]);
    let whole = dir.path().join("whole");
    train(&cfg, &opts(&whole, false)).unwrap();
    let rows = metrics(&whole).unwrap();
    assert_eq!(rows.len(), cfg.train.steps);
    assert!(rows.iter().all(|r| r.loss.is_finite() && r.loss > 0.0));
    assert!(
        rows.last().unwrap().val.is_some(),
        "the last checkpoint is scored"
    );

    let split = dir.path().join("split");
    let stopped = TrainOptions {
        stop_after: Some(3),
        ..opts(&split, false)
    };
    // Killed after step 3, its checkpoint; then resumed to the end.
    let mut c3 = cfg.clone();
    c3.train.checkpoint_every = 3;
    train(&c3, &stopped).unwrap();
    train(&c3, &opts(&split, true)).unwrap();
    assert_eq!(
        losses(&whole),
        losses(&split),
        "the resumed run's losses differ"
    );
    assert_eq!(
        policy_tensors(&whole),
        policy_tensors(&split),
        "the resumed run's weights differ"
    );

    // Held-out signals are a function of the checkpoint.
    let a = validate_checkpoint(&whole, None).unwrap();
    let b = validate_checkpoint(&whole, None).unwrap();
    assert_eq!(a, b);
    assert!(a.loss.is_finite() && a.action_mse.is_finite());

    // Inference: To frames in, Ta actions out, within the demonstrations' range; no sampler.
    let device = backend::device(cfg.device).unwrap();
    let policy = load_policy(&whole, true, Inference::AS_TRAINED, &device).unwrap();
    let image = Image {
        height: 24,
        width: 24,
        data: (0..24 * 24 * 3).map(|i| (i % 251) as u8).collect(),
    };
    let obs = Observation {
        images: vec![image; cfg.data.cameras.len()],
        low_dim: vec![0.5, 0.5],
        goal: Vec::new(),
    };
    let to = cfg.policy.n_obs_steps;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let chunk = policy.predict(&[vec![obs; to]], &mut rng).unwrap();
    assert_eq!(chunk[0].len(), cfg.policy.n_action_steps);
    assert!(chunk[0].iter().flatten().all(|a| a.is_finite()));
    let e = load_policy(
        &whole,
        true,
        Inference {
            sampler: Some("ddim-4".parse().unwrap()),
            action_steps: None,
        },
        &device,
    )
    .err()
    .expect("a BC policy has no sampler");
    assert!(e.to_string().contains("bc-mlp"), "{e}");
}

#[test]
fn a_frozen_encoder_keeps_its_weights_bit_for_bit_and_gets_no_optimiser_state() {
    let dir = tempfile::tempdir().unwrap();
    let store = aux_store(dir.path(), true);
    // A BC head and a mask probe on the frozen features.
    let cfg = bc(
        &store,
        &[
            "policy.encoder.frozen=true",
            "aux.tasks=[mask]",
            "aux.pictures=false",
        ],
    );
    let run = dir.path().join("frozen");
    let o = TrainOptions {
        checkpoint_initial: true,
        ..opts(&run, false)
    };
    train(&cfg, &o).unwrap();
    let read = |step: usize| {
        let side = run.join(format!("checkpoints/step_{step:08}.json"));
        let s = checkpoint::read_sidecar(&side).unwrap();
        checkpoint::read_safetensors(&side.with_file_name(&s.tensors)).unwrap()
    };
    let (first, last) = (read(0), read(cfg.train.steps));
    let encoder: Vec<&String> = first
        .keys()
        .filter(|k| k.starts_with("model/obs_encoder.") || k.starts_with("ema/obs_encoder."))
        .collect();
    assert!(!encoder.is_empty());
    for k in &encoder {
        assert_eq!(first[*k], last[*k], "{k} changed");
    }
    let moved = |prefix: &str| {
        first
            .keys()
            .filter(|k| k.starts_with(prefix))
            .any(|k| first[k] != last[k])
    };
    assert!(
        moved("model/hidden.") && moved("model/out."),
        "the head did not train"
    );
    assert!(moved("model/aux."), "the probe did not train");
    assert!(
        !last
            .keys()
            .any(|k| k.starts_with("adam_") && k.contains("/obs_encoder.")),
        "optimiser state for the frozen encoder"
    );
    assert!(last.keys().any(|k| k.starts_with("adam_m/hidden.")));
}
