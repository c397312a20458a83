//! Behaviour cloning and reward-free IQL on a frozen encoder: trained from a store's cached embeddings, it learns
//! actions that depend on the frame, and the saved policy, run on observations the way
//! `manirep eval` runs it, acts as the trained head does on the cached embeddings.

use manirep_data::store::{ArrayData, Episode, StoreWriter, Values};
use manirep_data::{Image, Observation};
use manirep_nn::Device;
use manirep_policy::ChunkPolicy;
use manirep_policy::embedding::embed_store;
use manirep_policy::frozen::HeadConfig;
use manirep_policy::frozen_policy::{FrozenPolicy, Method, TrainSpec, train};
use manirep_policy::iql::IqlConfig;
use manirep_policy::runner::Inference;
use manirep_policy::zoo::{self, Encoder};
use rand::SeedableRng;
use std::path::Path;

const SIDE: usize = 48;

/// Frame t of episode e: a bright square whose column moves with t; the action is that column.
fn frame(e: usize, t: usize) -> (Vec<u8>, [f32; 2]) {
    let col = 4 + (t * 3 + e * 5) % 36;
    let mut px = vec![20u8; SIDE * SIDE * 3];
    for y in 16..28 {
        for x in col..col + 8 {
            for c in 0..3 {
                px[(y * SIDE + x) * 3 + c] = 230;
            }
        }
    }
    (px, [col as f32, (e % 3) as f32])
}

fn bc() -> Method {
    Method::Bc(HeadConfig {
        steps: 600,
        eval_every: 300,
        ..HeadConfig::bc()
    })
}

fn iql() -> Method {
    Method::Iql(IqlConfig {
        steps: 800,
        eval_every: 400,
        ..IqlConfig::default()
    })
}

#[test]
fn frozen_bc_learns_and_acts_as_trained() {
    learns_and_acts_as_trained(bc());
}

#[test]
fn frozen_iql_learns_and_acts_as_trained() {
    learns_and_acts_as_trained(iql());
}

/// Train `method` on a store whose action is the column of a square in the frame, then run
/// the saved policy on observations.
fn learns_and_acts_as_trained(method: Method) {
    let tmp = tempfile::tempdir().unwrap();
    let store = tmp.path().join("s.zarr");
    let mut w = StoreWriter::create(&store, Default::default()).unwrap();
    for e in 0..12 {
        let t = 30;
        let (img, act): (Vec<Vec<u8>>, Vec<[f32; 2]>) = (0..t).map(|i| frame(e, i)).unzip();
        let ep = Episode::new()
            .with(
                "image_top",
                ArrayData::new(vec![t, SIDE, SIDE, 3], Values::U8(img.concat())),
            )
            .with(
                "action",
                ArrayData::new(vec![t, 2], Values::F32(act.concat())),
            );
        w.append_episode(&ep).unwrap();
    }
    drop(w);
    let zoo_dir = tmp.path().join("zoo");
    let ckpt = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/torch_checkpoint");
    zoo::extract(&ckpt, None, false, &zoo_dir, "dp").unwrap();
    let device = Device::flex();
    let enc = Encoder::open(&zoo_dir.join("dp"), &device).unwrap();

    let out = tmp.path().join("bc");
    let spec = TrainSpec {
        val_ratio: 0.25,
        method,
        ..TrainSpec::default()
    };
    let err = train(&store, &zoo_dir.join("dp"), &out, &spec, &device)
        .unwrap_err()
        .to_string();
    assert!(err.contains("manirep encoder embed"), "{err}");
    embed_store(&store, &enc, None, false).unwrap();
    let card = train(&store, &zoo_dir.join("dp"), &out, &spec, &device).unwrap();
    assert_eq!((card.train_episodes, card.val_episodes), (9, 3));
    assert!(!card.inputs.goal);
    // Normalised actions spread over [-1, 1]: predicting their mean costs about 0.3 per value.
    let last = card.curve.last().unwrap();
    assert!(
        last.val_loss < 0.1,
        "{}: validation loss {} after {} steps",
        card.method.name(),
        last.val_loss,
        last.step
    );
    assert!(
        train(&store, &zoo_dir.join("dp"), &out, &spec, &device).is_err(),
        "refuses to overwrite"
    );

    let policy = FrozenPolicy::load(&out, &device).unwrap();
    // The evaluator's loader finds it, and refuses sampler settings it has no use for.
    let loaded = manirep_policy::load_policy(&out, true, Inference::AS_TRAINED, &device).unwrap();
    assert_eq!(loaded.config().policy.n_action_steps, 1);
    let steps = Inference {
        action_steps: Some(4),
        ..Inference::AS_TRAINED
    };
    let refused = manirep_policy::load_policy(&out, true, steps, &device)
        .err()
        .unwrap()
        .to_string();
    assert!(refused.contains("does not sample"), "{refused}");
    assert_eq!(policy.config().data.cameras, vec!["image_top"]);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let (mut err_sum, mut n) = (0.0, 0);
    for e in 9..12 {
        for t in [0, 10, 20] {
            let (px, act) = frame(e, t);
            let obs = Observation {
                images: vec![Image {
                    height: SIDE,
                    width: SIDE,
                    data: px,
                }],
                low_dim: vec![],
                goal: vec![],
            };
            let a = policy.predict(&[vec![obs]], &mut rng).unwrap();
            assert_eq!((a.len(), a[0].len(), a[0][0].len()), (1, 1, 2));
            err_sum += (a[0][0][0] - act[0]).abs();
            n += 1;
        }
    }
    // Columns span 4..40 pixels: the policy places the square within a few.
    assert!(
        err_sum / (n as f32) < 4.0,
        "{}: mean column error {}",
        card.method.name(),
        err_sum / n as f32
    );
}
