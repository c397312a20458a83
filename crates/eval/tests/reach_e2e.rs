//! The policy stack end to end on the synthetic reach task: demonstrations into a store,
//! training, checkpoints, resume, evaluation, and the errors bad input must give.

use manirep_data::store::{ArrayData, Episode, StoreWriter, Values};
use manirep_eval::{collect_demos, evaluate};
use manirep_nn::{Device, backend};
use manirep_policy::checkpoint;
use manirep_policy::model::DiffusionModel;
use manirep_policy::runner::Runner;
use manirep_policy::train::{TrainOptions, metrics, train};
use manirep_policy::{DiffusionPolicy, Policy, RunConfig};
use manirep_sim::Env;
use manirep_sim::reach::{Reach, ReachConfig};
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

fn demo_store(dir: &Path, episodes: usize) -> PathBuf {
    let path = dir.join("reach.zarr");
    let mut w = StoreWriter::create(&path, Default::default()).unwrap();
    let make = || Box::new(Reach::new(ReachConfig::default())) as Box<dyn Env>;
    let done = collect_demos(make, &mut w, episodes, 0, episodes * 5, 2, |_| ()).unwrap();
    assert_eq!(done.kept, episodes);
    path
}

fn config(store: &Path, overrides: &[&str]) -> RunConfig {
    let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    let mut cfg = RunConfig::load("reach", &o).unwrap();
    cfg.data.store = store.to_path_buf();
    cfg
}

fn opts(dir: &Path) -> TrainOptions {
    TrainOptions {
        out_dir: dir.to_path_buf(),
        resume: false,
        progress: false,
        stop_after: None,
        checkpoint_initial: false,
    }
}

/// One trained run shared by the tests that need it (training is the slow part).
fn trained() -> &'static (tempfile::TempDir, PathBuf) {
    static RUN: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    RUN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let store = demo_store(dir.path(), 60);
        let run = dir.path().join("run");
        train(&config(&store, &[]), &opts(&run)).unwrap();
        (dir, run)
    })
}

/// Mean final distance to the target over seeded scenarios.
fn mean_final_distance(policy: Arc<DiffusionPolicy>, seeds: &[u64]) -> f64 {
    let make_env = || Box::new(Reach::new(ReachConfig::default())) as Box<dyn Env>;
    let make_policy = |_: &_| Box::new(Runner::new(policy.clone())) as Box<dyn Policy>;
    let results = evaluate(make_env, make_policy, seeds, 2);
    results
        .iter()
        .map(|r| {
            let s = r.trajectory.last().unwrap();
            (((s[0] - s[2]).powi(2) + (s[1] - s[3]).powi(2)) as f64).sqrt()
        })
        .sum::<f64>()
        / seeds.len() as f64
}

#[test]
fn synthetic_task_is_learned() {
    let (_dir, run) = trained();
    let device = Device::flex();
    let trained = Arc::new(DiffusionPolicy::load(run, true, &device).unwrap());
    let side = checkpoint::read_sidecar(&checkpoint::resolve(run).unwrap()).unwrap();
    let fresh = backend::seeded_module(&device, 7, || {
        DiffusionModel::new(&side.config.policy, side.dims, &device)
    });
    let untrained = Arc::new(DiffusionPolicy::from_parts(fresh, &side, device));
    let seeds: Vec<u64> = (100_000..100_024).collect();
    let (d_trained, d_untrained) = (
        mean_final_distance(trained, &seeds),
        mean_final_distance(untrained, &seeds),
    );
    eprintln!("mean final distance: trained {d_trained:.3}, untrained {d_untrained:.3}");
    assert!(
        d_trained < 0.5 * d_untrained,
        "trained {d_trained:.3} is not well below untrained {d_untrained:.3}"
    );
    assert!(
        d_trained < 0.15,
        "trained policy ends {d_trained:.3} from the target on average"
    );
}

#[test]
fn checkpoint_round_trip_is_bit_identical() {
    let (_dir, run) = trained();
    let side_path = checkpoint::resolve(run).unwrap();
    let side = checkpoint::read_sidecar(&side_path).unwrap();
    let tensor_path = side_path.with_file_name(&side.tensors);
    let original = std::fs::read(&tensor_path).unwrap();
    let tensors = checkpoint::read_safetensors(&tensor_path).unwrap();
    let device = Device::flex();
    let model = DiffusionModel::new(&side.config.policy, side.dims, &device);
    let model = checkpoint::load_module(model, &tensors, "model", &device, &side_path).unwrap();
    let ema = checkpoint::load_module(model.clone(), &tensors, "ema", &device, &side_path).unwrap();
    let adam = checkpoint::load_adam(&tensors, side.adam_t, &device);
    let mut again = checkpoint::TensorMap::new();
    checkpoint::add_module(&mut again, "model", &model);
    checkpoint::add_module(&mut again, "ema", &ema);
    checkpoint::add_adam(&mut again, &adam);
    assert_eq!(again.len(), tensors.len());
    assert!(
        checkpoint::to_safetensors(&again).unwrap() == original,
        "re-saved checkpoint differs from the file"
    );
}

#[test]
fn kill_and_resume_gives_the_same_loss_curve() {
    let dir = tempfile::tempdir().unwrap();
    let store = demo_store(dir.path(), 12);
    let cfg = config(
        &store,
        &[
            "train.steps=30",
            "train.checkpoint_every=10",
            "train.log_every=2",
            "train.batch_size=8",
        ],
    );
    let full = dir.path().join("full");
    train(&cfg, &opts(&full)).unwrap();

    let broken = dir.path().join("broken");
    // Dies at step 25: the checkpoint of step 20 and metrics up to 24 exist.
    train(
        &cfg,
        &TrainOptions {
            stop_after: Some(25),
            ..opts(&broken)
        },
    )
    .unwrap();
    assert!(
        train(&cfg, &opts(&broken)).is_err(),
        "restarting without --resume must refuse"
    );
    train(
        &cfg,
        &TrainOptions {
            resume: true,
            ..opts(&broken)
        },
    )
    .unwrap();

    let (a, b) = (metrics(&full).unwrap(), metrics(&broken).unwrap());
    assert_eq!(a.len(), 15);
    let steps =
        |m: &[manirep_policy::train::MetricsRow]| m.iter().map(|r| r.step).collect::<Vec<_>>();
    assert_eq!(
        steps(&a),
        steps(&b),
        "resumed run lost or duplicated metric rows"
    );
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(
            x.loss.to_bits(),
            y.loss.to_bits(),
            "step {}: loss {} vs {} after resume",
            x.step,
            x.loss,
            y.loss
        );
        assert_eq!(
            x.grad_norm.to_bits(),
            y.grad_norm.to_bits(),
            "step {}: grad norm",
            x.step
        );
    }
    let read =
        |run: &Path| std::fs::read(run.join("checkpoints/step_00000030.safetensors")).unwrap();
    assert!(read(&full) == read(&broken), "final checkpoints differ");
}

#[test]
fn unknown_config_key_is_named() {
    let err = RunConfig::load("reach", &["train.bach_size=3".to_string()]).unwrap_err();
    assert!(err.contains("bach_size"), "{err}");
    let err = RunConfig::load("reach", &["policy.horizon=7".to_string()]).unwrap_err();
    assert!(err.contains("horizon"), "{err}");
}

#[test]
fn missing_store_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nowhere.zarr");
    let err = train(&config(&missing, &[]), &opts(&dir.path().join("run"))).unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("nowhere.zarr"), "{msg}");
    assert!(
        !dir.path().join("run").exists(),
        "a failed run left a directory behind"
    );
}

#[test]
fn nan_in_actions_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nan.zarr");
    let mut w = StoreWriter::create(&path, Default::default()).unwrap();
    for e in 0..2 {
        let t = 10;
        let mut actions = vec![0.5f32; t * 2];
        if e == 1 {
            actions[7] = f32::NAN; // frame 13 overall (10 + 3), second column
        }
        let img = || ArrayData::new(vec![t, 24, 24, 3], Values::U8(vec![128; t * 24 * 24 * 3]));
        let ep = Episode::new()
            .with("image_top", img())
            .with("image_wrist", img())
            .with(
                "agent_pos",
                ArrayData::new(vec![t, 2], Values::F32(vec![0.3; t * 2])),
            )
            .with("action", ArrayData::new(vec![t, 2], Values::F32(actions)));
        w.append_episode(&ep).unwrap();
    }
    drop(w);
    let err = train(&config(&path, &[]), &opts(&dir.path().join("run"))).unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("'action'") && msg.contains("frame 13"),
        "{msg}"
    );
}
