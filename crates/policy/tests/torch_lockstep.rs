//! manirep's training step equals Diffusion Policy's in PyTorch: the fixture
//! (`tools/train_torch.py --lockstep`) holds a freshly initialised cpu-small model (a narrow
//! U-Net), six batches with their noise and diffusion steps, and what PyTorch computed for each
//! step (loss, gradient norm, learning rate) with the raw and EMA weights after the last one.
//! Its optimiser makes every term of the update visible: weight decay 0.05,
//! clipping at a norm of 4 (some steps above it, some below),
//! two warm-up steps then the cosine, and the EMA's first decays. Starting from the same
//! weights, manirep's loss, gradients (autodiff through every layer), AdamW, clipping, schedule
//! and EMA must follow PyTorch's step for step: the same loss, learning rate and gradient
//! norm at every step, the same gradients at the first, and the same change of every weight.

use manirep_nn::backend::seeded_module;
use manirep_nn::burn::module::Module;
use manirep_nn::{Device, Tensor, TensorData, params};
use manirep_policy::PolicyNet;
use manirep_policy::checkpoint::{self, TensorMap, add_module, load_module, read_safetensors};
use manirep_policy::model::{DiffusionModel, noise_prediction_loss};
use manirep_policy::optim::AdamState;
use manirep_policy::scheduler::NoiseSchedule;
use manirep_policy::train::apply_gradients;
use std::path::Path;

fn tensor<const D: usize>(io: &TensorMap, key: &str, device: &Device) -> Tensor<D> {
    let (shape, v) = io
        .get(key)
        .unwrap_or_else(|| panic!("steps.safetensors: no {key}"));
    let shape: [usize; D] = shape.as_slice().try_into().expect("rank");
    Tensor::<D>::from_data(TensorData::new(v.clone(), shape), device)
}

fn scalar(io: &TensorMap, key: &str) -> f64 {
    io.get(key)
        .unwrap_or_else(|| panic!("steps.safetensors: no {key}"))
        .1[0] as f64
}

fn close(got: f64, want: f64, rel: f64, what: &str) {
    assert!(
        (got - want).abs() <= rel * want.abs().max(1e-12),
        "{what}: manirep {got}, PyTorch {want}"
    );
}

fn l2(v: &[f32]) -> f64 {
    v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt()
}

/// Compare the first step's gradients with PyTorch's, parameter by parameter, and return the
/// parameters whose gradient is zero up to rounding on both sides: a bias that a GroupNorm of
/// one channel per group or the spatial softmax cancels exactly. Adam turns rounding noise
/// into full-size steps of either sign there, so their updates are not compared.
fn compare_gradients(grads: &[params::Named], io: &TensorMap) -> Vec<String> {
    let global = grads
        .iter()
        .map(|g| l2(&params::to_vec(&g.value)).powi(2))
        .sum::<f64>()
        .sqrt();
    let mut cancelled = Vec::new();
    for g in grads {
        let got = params::to_vec(&g.value);
        let want = &io
            .get(&format!("step_0/grad/{}", g.path))
            .unwrap_or_else(|| panic!("steps.safetensors: no gradient of {}", g.path))
            .1;
        let diff: Vec<f32> = got.iter().zip(want).map(|(a, b)| a - b).collect();
        let (norm, diff) = (l2(want), l2(&diff));
        if norm < 1e-6 * global {
            assert!(
                l2(&got) < 1e-6 * global,
                "{}: PyTorch's gradient is zero, manirep's is {}",
                g.path,
                l2(&got)
            );
            cancelled.push(g.path.clone());
        } else {
            assert!(
                diff < 1e-4 * norm,
                "{}: the gradients differ by {:.2e} of their norm",
                g.path,
                diff / norm
            );
        }
    }
    assert!(
        cancelled.len() < grads.len() / 4,
        "{} of {} gradients are zero",
        cancelled.len(),
        grads.len()
    );
    cancelled
}

/// How far manirep's change from the initial weights is from PyTorch's, relative to PyTorch's
/// change, over the parameters not `skipped`: the worst parameter's, and the whole model's.
fn update_difference(
    got: &TensorMap,
    want: &TensorMap,
    init: &TensorMap,
    side: &str,
    skipped: &[String],
) -> (f64, f64) {
    let (mut worst, mut diff_all, mut norm_all) = (0.0f64, 0.0f64, 0.0f64);
    for (key, (_, g)) in got {
        let path = key.split_once('/').expect("prefix").1;
        if skipped.iter().any(|s| s == path) {
            continue;
        }
        let w = &want
            .get(&format!("after/{side}/{path}"))
            .unwrap_or_else(|| panic!("steps.safetensors: no after/{side}/{path}"))
            .1;
        let w0 = &init[&format!("model/{path}")].1;
        assert_eq!(g.len(), w.len(), "{path}: sizes differ");
        let (mut diff, mut norm) = (0.0f64, 0.0f64);
        for ((&g, &w), &w0) in g.iter().zip(w).zip(w0) {
            diff += ((g - w) as f64).powi(2);
            norm += ((w - w0) as f64).powi(2);
        }
        assert!(
            norm > 0.0,
            "{side} {path}: PyTorch's step left it unchanged"
        );
        worst = worst.max((diff / norm).sqrt());
        diff_all += diff;
        norm_all += norm;
    }
    (worst, (diff_all / norm_all).sqrt())
}

#[test]
fn training_steps_follow_pytorch() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/torch_lockstep");
    let side_path = dir.join("step_00000000.json");
    let side = checkpoint::read_sidecar(&side_path).unwrap();
    let (cfg, dims) = (&side.config, side.dims);
    let io = read_safetensors(&dir.join("steps.safetensors")).unwrap();
    let init = read_safetensors(&dir.join(&side.tensors)).unwrap();
    let device = Device::flex().autodiff();
    let model = seeded_module(&device, 0, || DiffusionModel::build(cfg, dims, &device));
    let mut model = load_module(model, &init, "model", &device, &side_path).unwrap();
    let mut ema = model.valid();
    let mut adam = AdamState::default();
    let schedule = NoiseSchedule::new(cfg.policy.noise.clone());
    let (b, h) = (cfg.train.batch_size, cfg.policy.horizon);
    let mut cancelled = Vec::new();
    for step in 0..cfg.train.steps {
        let k = format!("step_{step}");
        let images = (0..dims.cameras)
            .map(|c| tensor::<4>(&io, &format!("{k}/images_{c}"), &device))
            .collect();
        let low = tensor::<2>(&io, &format!("{k}/low_dim"), &device);
        let actions = tensor::<3>(&io, &format!("{k}/actions"), &device);
        let noise = io[&format!("{k}/noise")].1.clone();
        assert_eq!(noise.len(), b * h * dims.action);
        let t: Vec<usize> = io[&format!("{k}/timesteps")]
            .1
            .iter()
            .map(|&x| x as usize)
            .collect();
        let cond = model.condition(images, low, b);
        let loss = noise_prediction_loss(&model, &schedule, cond, actions, noise, &t);
        let loss_v = loss.clone().into_scalar::<f32>() as f64;
        close(
            loss_v,
            scalar(&io, &format!("{k}/loss")),
            1e-4,
            &format!("step {step} loss"),
        );
        let grads = params::collect_grads(&model, &loss.backward());
        if step == 0 {
            cancelled = compare_gradients(&grads, &io);
        }
        let (m, e, lr, norm) = apply_gradients(model, ema, grads, &mut adam, cfg, step);
        (model, ema) = (m, e);
        close(
            lr,
            scalar(&io, &format!("{k}/lr")),
            1e-6,
            &format!("step {step} lr"),
        );
        close(
            norm,
            scalar(&io, &format!("{k}/grad_norm")),
            1e-3,
            &format!("step {step} grad norm"),
        );
    }
    for (side_name, module) in [("model", &model.valid()), ("ema", &ema)] {
        let mut got = TensorMap::new();
        add_module(&mut got, side_name, module);
        // Rounding alone leaves about 5e-4 of the update (the worst parameter about 1e-2, where
        // Adam divides small gradients by their own size); an EMA one update behind Diffusion
        // Policy's leaves 1e-1.
        let (worst, all) = update_difference(&got, &io, &init, side_name, &cancelled);
        assert!(
            all < 1e-3 && worst < 3e-2,
            "{side_name}: manirep's update differs from PyTorch's by {all:.2e} of its size \
             (worst parameter {worst:.2e})"
        );
    }
}
