//! `manirep policy draws` writes the draws the trainer trains on: the windows and crops of its
//! batches and the noise and diffusion steps that reproduce its logged loss from its initial
//! weights.

mod common;

use manirep_data::loader::make_batch;
use manirep_data::sampler::BatchOrder;
use manirep_nn::backend::seeded_module;
use manirep_nn::{Device, Tensor, TensorData};
use manirep_policy::PolicyNet;
use manirep_policy::checkpoint::{self, TensorMap, load_module, read_safetensors};
use manirep_policy::draws::record_draws;
use manirep_policy::model::{DiffusionModel, batch_inputs, noise_prediction_loss};
use manirep_policy::scheduler::NoiseSchedule;
use manirep_policy::train::{TrainOptions, load_data, read_metrics, train, training_windows};

fn row<'a>(t: &'a TensorMap, key: &str, step: usize) -> &'a [f32] {
    let (shape, v) = t.get(key).unwrap_or_else(|| panic!("draws: no '{key}'"));
    let n: usize = shape[1..].iter().product();
    &v[step * n..(step + 1) * n]
}

#[test]
fn draws_are_the_trainers() {
    let dir = tempfile::tempdir().unwrap();
    let store = common::aux_store(dir.path(), false);
    let cfg = common::config(&store, &["train.steps=4", "train.checkpoint_every=4"]);
    let run = dir.path().join("run");
    let opts = TrainOptions {
        checkpoint_initial: true,
        ..common::opts(&run, false)
    };
    train(&cfg, &opts).unwrap();
    let file = dir.path().join("draws.safetensors");
    record_draws(&cfg, 4, &file).unwrap();
    let draws = read_safetensors(&file).unwrap();
    let (b, to) = (cfg.train.batch_size, cfg.policy.n_obs_steps);
    assert_eq!(draws["noise"].0, vec![4, b, cfg.policy.horizon, 2]);
    assert_eq!(draws["crop_top_1"].0, vec![4, b * to]);

    // Windows and crops: those of the trainer's batches.
    let data = load_data(&cfg.data, &[], cfg.train.seed).unwrap();
    let (sampler, spec) = training_windows(&cfg, &data).unwrap();
    let mut order = BatchOrder::new(cfg.train.seed, sampler.len(), b);
    let batch = make_batch(
        &data.dataset,
        &sampler,
        &mut order,
        &spec,
        cfg.train.seed,
        0,
    );
    for (j, &i) in batch.indices.iter().enumerate() {
        let w = sampler.window(i);
        let e = row(&draws, "episode", 0)[j] as usize;
        assert!(data.train_episodes.contains(&e));
        let start = if e == 0 {
            0
        } else {
            data.dataset.episode_ends[e - 1]
        };
        assert_eq!(w.start, start, "window {j}: episode");
        assert_eq!(
            w.first - w.start as isize,
            row(&draws, "first", 0)[j] as isize,
            "window {j}: first frame"
        );
    }
    for (c, offsets) in batch.crop_offsets.iter().enumerate() {
        let top = row(&draws, &format!("crop_top_{c}"), 0);
        let left = row(&draws, &format!("crop_left_{c}"), 0);
        for (k, &(t, l)) in offsets.iter().enumerate() {
            assert_eq!(
                (top[k] as usize, left[k] as usize),
                (t, l),
                "camera {c} frame {k}"
            );
        }
    }
    let steps: Vec<f32> = (0..4)
        .flat_map(|s| row(&draws, "timesteps", s).to_vec())
        .collect();
    assert!(
        steps
            .iter()
            .all(|&t| (0.0..100.0).contains(&t) && t.fract() == 0.0)
    );
    assert!(steps.iter().any(|&t| t != steps[0]));

    // Noise and diffusion steps: the initial weights score the first batch with them at the
    // loss the trainer logged for step 1.
    let side_path = run.join("checkpoints/step_00000000.json");
    let side = checkpoint::read_sidecar(&side_path).unwrap();
    let init = read_safetensors(&side_path.with_file_name(&side.tensors)).unwrap();
    let device = Device::flex();
    let model = seeded_module(&device, 0, || {
        DiffusionModel::build(&cfg, data.dims, &device)
    });
    let model = load_module(model, &init, "model", &device, &side_path).unwrap();
    let (images, low_dim) = batch_inputs(&batch, data.dims, &device);
    let cond = model.condition(images, low_dim, b);
    let actions = Tensor::<3>::from_data(
        TensorData::new(batch.actions.clone(), [b, cfg.policy.horizon, 2]),
        &device,
    );
    let t: Vec<usize> = row(&draws, "timesteps", 0)
        .iter()
        .map(|&t| t as usize)
        .collect();
    let schedule = NoiseSchedule::new(cfg.policy.noise.clone());
    let noise = row(&draws, "noise", 0).to_vec();
    let loss = noise_prediction_loss(&model, &schedule, cond, actions, noise, &t);
    let got = loss.into_scalar::<f32>() as f64;
    let logged = read_metrics(&run.join("metrics.jsonl")).unwrap()[0].loss;
    assert!(
        (got - logged).abs() < 1e-5 * logged,
        "step 1: {got} from the draws, {logged} logged"
    );
}

#[test]
fn draws_refuse_what_they_do_not_record() {
    let dir = tempfile::tempdir().unwrap();
    let store = common::aux_store(dir.path(), true);
    let cfg = common::config(&store, &["aux.tasks=[mask]"]);
    let err = record_draws(&cfg, 2, &dir.path().join("d.safetensors")).unwrap_err();
    assert!(err.to_string().contains("aux.tasks"), "{err}");
    assert!(!dir.path().join("d.safetensors").exists());
}
