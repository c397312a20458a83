//! manirep's CPU kernels give the same bits at every vector width the CPU offers (baseline SSE2,
//! AVX2, AVX-512): GroupNorm (alone and with its ReLU) forward and gradients, Mish and the
//! residual ReLU with their gradients, AdamW and the EMA.
//! A width this CPU lacks, or `ONEDNN_MAX_CPU_ISA` excludes, is skipped by `limit_width` (it never
//! goes wider than either); the test checks that it compared every width the machine can run.
//!
//! The width is process-wide; since every width gives the same results, the other tests of
//! this binary are unaffected by the switches here.

use manirep_nn::burn::module::Param;
use manirep_nn::burn::nn::GroupNormConfig;
use manirep_nn::optim_kernels::{AdamScalars, adamw, ema};
use manirep_nn::simd::{Width, limit_width, width};
use manirep_nn::{Device, Tensor, act, norm};

mod common;
use common::{numbers, tensor, values};

/// Outputs of every kernel at the current width, as bits.
fn run_kernels() -> Vec<Vec<u32>> {
    let d = Device::flex().autodiff();
    let mut out = Vec::new();
    // GroupNorm: an odd spatial size and two channels per group; large enough (> 2^15 values)
    // to take the parallel path too.
    for dims in [[3usize, 4, 5, 7], [5, 16, 23, 19]] {
        let n: usize = dims.iter().product();
        let mut m = GroupNormConfig::new(2, dims[1]).init(&d);
        m.gamma = Some(Param::from_tensor(tensor(
            numbers(dims[1], 1, 0.5, 1.0),
            [dims[1]],
            &d,
        )));
        let x = tensor(numbers(n, 2, 3.0, 1.0), dims, &d).require_grad();
        let r = tensor(numbers(n, 3, 1.0, 0.0), dims, &d);
        for y in [
            norm::group_norm(&m, x.clone()),
            norm::group_norm_relu(&m, x.clone()),
        ] {
            out.push(values(y.clone()));
            let g = (y * r.clone()).sum().backward();
            out.push(values(x.grad(&g).unwrap()));
            out.push(values(m.gamma.as_ref().unwrap().val().grad(&g).unwrap()));
        }
    }
    // Mish over its whole range, small and parallel.
    for n in [301usize, 70_001] {
        let x = tensor(numbers(n, 4, 30.0, 0.0), [n], &d).require_grad();
        let y = act::mish(x.clone());
        out.push(values(y.clone()));
        let r = tensor(numbers(n, 5, 1.0, 0.0), [n], &d);
        out.push(values(x.grad(&(y * r.clone()).sum().backward()).unwrap()));
        let b = tensor(numbers(n, 6, 20.0, 0.0), [n], &d);
        let y = act::add_relu(x.clone(), b);
        out.push(values(y.clone()));
        out.push(values(x.grad(&(y * r).sum().backward()).unwrap()));
    }
    // AdamW and EMA on a parameter longer than one parallel chunk.
    let p = Device::flex();
    let n = 100_003;
    let t = |seed, scale, offset| tensor::<1>(numbers(n, seed, scale, offset), [n], &p);
    let s = AdamScalars {
        b1: 0.9,
        b2: 0.999,
        step_size: 1e-3,
        bc2_sqrt: 0.3,
        eps: 1e-8,
        decay: 0.9999,
        clip: 0.7,
    };
    let (np, nm, nv) = adamw(
        t(6, 1.0, 0.0),
        &t(7, 1.0, 0.0),
        t(8, 0.1, 0.0),
        t(9, 0.01, 0.02),
        s,
    )
    .unwrap_or_else(|_| panic!("fused AdamW applies on flex"));
    out.extend([np, nm, nv].map(values));
    let e: Tensor<1> = ema(t(10, 1.0, 0.0), &t(11, 1.0, 0.0), 0.995)
        .unwrap_or_else(|_| panic!("fused EMA applies on flex"));
    out.push(values(e));
    out.into_iter()
        .map(|v| v.into_iter().map(f32::to_bits).collect())
        .collect()
}

/// The widths this machine can run within `ONEDNN_MAX_CPU_ISA`, from its features as read
/// here.
fn runnable_widths() -> Vec<Width> {
    let f = manirep_nn::cpu::features();
    let has = |names: &[&str]| names.iter().all(|n| f.contains(n));
    let cap = manirep_nn::cpu::isa_cap()
        .expect("a known cap")
        .map(|c| c.width);
    let mut widths = vec![Width::Baseline];
    if has(&["avx2", "fma"]) && cap != Some(Width::Baseline) {
        widths.push(Width::Avx2);
        if has(&["avx512f", "avx512bw", "avx512dq", "avx512vl"])
            && cap.is_none_or(|c| c == Width::Avx512)
        {
            widths.push(Width::Avx512);
        }
    }
    widths
}

#[test]
fn every_vector_width_gives_the_same_bits() {
    let best = width();
    limit_width(Width::Baseline);
    assert_eq!(width(), Width::Baseline);
    let reference = run_kernels();
    let mut ran = vec![Width::Baseline];
    for w in [Width::Avx2, Width::Avx512] {
        limit_width(w);
        if ran.contains(&width()) {
            continue; // narrower than asked: this CPU or the cap stops below `w`
        }
        ran.push(width());
        let got = run_kernels();
        for (k, (a, b)) in got.iter().zip(&reference).enumerate() {
            if let Some(i) = (0..a.len()).find(|&i| a[i] != b[i]) {
                panic!(
                    "output {k} at {:?}, index {i}: {} vs baseline {}",
                    width(),
                    f32::from_bits(a[i]),
                    f32::from_bits(b[i])
                );
            }
        }
    }
    assert_eq!(ran, runnable_widths(), "widths compared");
    assert_eq!(
        ran.last(),
        Some(&best),
        "the default is the widest runnable"
    );
    limit_width(best);
    assert_eq!(width(), best);
}
