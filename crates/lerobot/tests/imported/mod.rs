//! What the policy-import tests share: reading a fixture's `io.safetensors` and checking that
//! an imported policy computes what the PyTorch code recorded there.
#![allow(dead_code)] // each test file uses its own subset

use manirep_data::{Image, Observation};
use manirep_nn::{Device, Tensor, TensorData};
use manirep_policy::DiffusionPolicy;
use manirep_policy::checkpoint::TensorMap;

pub fn get<'a>(io: &'a TensorMap, k: &str) -> &'a (Vec<usize>, Vec<f32>) {
    io.get(k)
        .unwrap_or_else(|| panic!("io.safetensors: no {k}"))
}

/// Largest absolute difference, after checking the lengths agree.
pub fn worst(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len());
    got.iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max)
}

/// Frame `i` of a (.., 3, h, w) array of [0, 1] pixels that were k / 255, as an image.
pub fn image(shape: &[usize], values: &[f32], i: usize) -> Image {
    let (h, w) = (shape[shape.len() - 2], shape[shape.len() - 1]);
    let frame = &values[i * 3 * h * w..][..3 * h * w];
    let mut data = vec![0u8; 3 * h * w];
    for c in 0..3 {
        for p in 0..h * w {
            data[p * 3 + c] = (frame[c * h * w + p] * 255.0).round() as u8;
        }
    }
    Image {
        height: h,
        width: w,
        data,
    }
}

/// The imported `policy` computes from the observation histories `hist` the global
/// condition `want_cond` (the fixture's, in manirep's order), and from the fixture's `noisy`
/// chunks and `timesteps` its noise prediction `eps`, to 1e-4; its action normaliser maps
/// `action_norm` to `action_raw`.
pub fn check_outputs(
    name: &str,
    policy: &DiffusionPolicy,
    device: &Device,
    io: &TensorMap,
    hist: &[Vec<Observation>],
    want_cond: &[f32],
) {
    let b = hist.len();
    let (images, low) = policy.inputs(hist).unwrap();
    let cond = policy.model.condition(images, low, b);
    let got = manirep_nn::params::to_vec(&cond.clone().reshape([cond.dims()[0] * cond.dims()[1]]));
    let scale = want_cond.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let cond_err = worst(&got, want_cond);
    assert!(
        scale > 0.5,
        "{name}: the fixture's condition is degenerate (max {scale})"
    );
    assert!(
        cond_err < 1e-4,
        "{name}: the global condition differs by {cond_err} (max {scale})"
    );

    let (ns, nv) = get(io, "noisy");
    let sample = Tensor::<3>::from_data(TensorData::new(nv.clone(), [ns[0], ns[1], ns[2]]), device);
    let t = Tensor::<1>::from_floats(get(io, "timesteps").1.as_slice(), device);
    let eps = policy.model.unet.forward(sample, t, cond);
    let got = manirep_nn::params::to_vec(&eps.reshape([ns[0] * ns[1] * ns[2]]));
    let (_, want) = get(io, "eps");
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let eps_err = worst(&got, want);
    assert!(
        scale > 0.3,
        "{name}: the fixture's prediction is degenerate (max {scale})"
    );
    assert!(
        eps_err < 1e-4,
        "{name}: the noise prediction differs by {eps_err} (max {scale})"
    );

    let mut actions = get(io, "action_norm").1.clone();
    policy.normalizers.action.unnormalize(&mut actions);
    let act_err = worst(&actions, &get(io, "action_raw").1);
    assert!(
        act_err < 1e-3,
        "{name}: unnormalised actions differ by {act_err}"
    );
}
