//! The fused GroupNorm (alone and with its ReLU) against burn's composed module and finite
//! differences: forward, input, gamma and beta gradients on 3-D (U-Net) and 4-D (encoder,
//! decoder) inputs, batch 1, one group and one channel per group.

use manirep_nn::burn::module::Param;
use manirep_nn::burn::nn::{GroupNorm, GroupNormConfig};
use manirep_nn::norm::{force_burn_group_norm, group_norm, group_norm_relu};
use manirep_nn::{Device, Tensor, TensorData};
use std::sync::Mutex;

mod common;
use common::{close, numbers, values};

/// The burn/fused switch is process-wide; tests that flip it take turns.
static SWITCH: Mutex<()> = Mutex::new(());

fn norm(c: usize, groups: usize, seed: u64, d: &Device) -> GroupNorm {
    let mut m = GroupNormConfig::new(groups, c).init(d);
    let t = |v: Vec<f32>| Param::from_tensor(Tensor::<1>::from_data(TensorData::new(v, [c]), d));
    m.gamma = Some(t(numbers(c, seed, 0.5, 1.0)));
    m.beta = Some(t(numbers(c, seed + 1, 0.5, 0.0)));
    m
}

/// GroupNorm, with its ReLU or without.
fn apply<const D: usize>(m: &GroupNorm, x: Tensor<D>, relu: bool) -> Tensor<D> {
    match relu {
        true => group_norm_relu(m, x),
        false => group_norm(m, x),
    }
}

/// <r, GN(x)> (or <r, relu(GN(x))>) and its gradients (x, gamma, beta), fused or burn's.
fn run<const D: usize>(dims: [usize; D], groups: usize, relu: bool, burn: bool) -> [Vec<f32>; 4] {
    let d = Device::flex().autodiff();
    let n: usize = dims.iter().product();
    // An offset and spread per test keep the statistics away from the trivial 0 / 1.
    let x =
        Tensor::<D>::from_data(TensorData::new(numbers(n, 7, 3.0, 2.0), dims), &d).require_grad();
    let m = norm(dims[1], groups, 3, &d);
    force_burn_group_norm(burn);
    let y = apply(&m, x.clone(), relu);
    force_burn_group_norm(false);
    let r = Tensor::<D>::from_data(TensorData::new(numbers(n, 9, 1.0, 0.0), dims), &d);
    let out = values(y.clone());
    let grads = (y * r).sum().backward();
    let gx = values(x.grad(&grads).unwrap());
    let gg = values(m.gamma.as_ref().unwrap().val().grad(&grads).unwrap());
    let gb = values(m.beta.as_ref().unwrap().val().grad(&grads).unwrap());
    [out, gx, gg, gb]
}

fn compare<const D: usize>(dims: [usize; D], groups: usize) {
    let _guard = SWITCH.lock().unwrap();
    for relu in [false, true] {
        let fused = run(dims, groups, relu, false);
        let reference = run(dims, groups, relu, true);
        if relu && dims[1] / groups * dims[2..].iter().product::<usize>() > 1 {
            // Normalised values of either sign: the mask is exercised.
            let zeros = reference[0].iter().filter(|&&v| v == 0.0).count();
            assert!(
                zeros > 0 && zeros < reference[0].len(),
                "{dims:?}: {zeros} zeros"
            );
        }
        for (k, name) in ["y", "dx", "dgamma", "dbeta"].iter().enumerate() {
            close(
                &fused[k],
                &reference[k],
                2e-4,
                &format!("{dims:?} g{groups} relu {relu} {name}"),
            );
        }
    }
}

#[test]
fn fused_group_norm_matches_burns_module() {
    compare([3, 8, 5], 4);
    compare([1, 6, 7], 1);
    compare([2, 4, 3, 5], 4);
    compare([1, 16, 6, 4], 8);
    compare([2, 3, 1, 1], 3);
}

#[test]
fn fused_input_gradient_matches_finite_differences() {
    let _guard = SWITCH.lock().unwrap();
    for relu in [false, true] {
        input_gradient_matches_finite_differences(relu);
    }
}

fn input_gradient_matches_finite_differences(relu: bool) {
    let dims = [2, 4, 3, 2];
    let n: usize = dims.iter().product();
    let d = Device::flex();
    let m = norm(4, 2, 3, &d);
    let r = numbers(n, 9, 1.0, 0.0);
    let loss = |x: &[f64]| -> f64 {
        let xs: Vec<f32> = x.iter().map(|&v| v as f32).collect();
        let y = apply(
            &m,
            Tensor::<4>::from_data(TensorData::new(xs, dims), &d),
            relu,
        );
        values(y)
            .iter()
            .zip(&r)
            .map(|(a, b)| *a as f64 * *b as f64)
            .sum()
    };
    let [_, gx, ..] = run(dims, 2, relu, false);
    let x0: Vec<f64> = numbers(n, 7, 3.0, 2.0).iter().map(|&v| v as f64).collect();
    let h = 1e-2;
    for j in [0, 5, n / 2, n - 1] {
        let (mut up, mut down) = (x0.clone(), x0.clone());
        up[j] += h;
        down[j] -= h;
        let fd = ((loss(&up) - loss(&down)) / (2.0 * h)) as f32;
        assert!(
            (gx[j] - fd).abs() < 2e-2 * (1.0 + fd.abs()),
            "relu {relu} dx[{j}]: {} vs {fd}",
            gx[j]
        );
    }
}
