//! A Diffusion Policy trained in PyTorch loads as a manirep checkpoint: the fixture is a
//! freshly initialised PyTorch model of the cpu-small layout (a narrow U-Net, to keep it small)
//! written by `tools/train_torch.py --fixture`, with inputs and the noise prediction PyTorch
//! computed for them. Loading it through the checkpoint path `manirep eval` uses and running
//! the same inputs must give the same prediction.

use manirep_nn::{Device, Tensor, TensorData};
use manirep_policy::DiffusionPolicy;
use manirep_policy::checkpoint::read_safetensors;
use std::path::Path;

#[test]
fn pytorch_weights_predict_the_same_noise() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/torch_checkpoint");
    let device = Device::flex();
    let policy =
        DiffusionPolicy::load(&dir, true, &device).expect("the converted checkpoint loads");
    let io = read_safetensors(&dir.join("io.safetensors")).unwrap();
    let get = |k: &str| {
        io.get(k)
            .unwrap_or_else(|| panic!("io.safetensors: no {k}"))
            .clone()
    };
    let tensor4 = |k: &str| {
        let (shape, v) = get(k);
        Tensor::<4>::from_data(
            TensorData::new(v, [shape[0], shape[1], shape[2], shape[3]]),
            &device,
        )
    };
    let images = (0..policy.dims.cameras)
        .map(|c| tensor4(&format!("images_{c}")))
        .collect();
    let (ls, lv) = get("low_dim");
    let low = Tensor::<2>::from_data(TensorData::new(lv, [ls[0], ls[1]]), &device);
    let (ss, sv) = get("sample");
    let b = ss[0];
    let sample = Tensor::<3>::from_data(TensorData::new(sv, [b, ss[1], ss[2]]), &device);
    let (_, tv) = get("timesteps");
    let t = Tensor::<1>::from_floats(tv.as_slice(), &device);
    let cond = policy.model.condition(images, low, b);
    let eps = policy.model.unet.forward(sample, t, cond);
    let got = manirep_nn::params::to_vec(&eps.reshape([b * ss[1] * ss[2]]));
    let (_, want) = get("eps");
    assert_eq!(got.len(), want.len());
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    let scale = want.iter().map(|v| v.abs()).fold(0.0f32, f32::max);
    assert!(
        scale > 0.1,
        "the fixture's prediction is degenerate (max |eps| {scale})"
    );
    assert!(
        worst < 1e-4,
        "PyTorch and manirep differ by {worst} (max |eps| {scale})"
    );
}
