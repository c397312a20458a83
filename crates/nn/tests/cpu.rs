//! What a run does on the CPU it lands on: the kernel width within `ONEDNN_MAX_CPU_ISA`, bf16
//! convolutions taken where oneDNN has them and refused with the reason elsewhere, and the
//! machine report. Its own binary: the convolution precision is process-wide.
//!
//! The expectations come from the CPU's features and the cap as this file reads them, so the
//! same assertions hold on an AVX2-only machine, an AVX-512 one, and either capped.

use manirep_nn::conv::{ConvPrecision, conv_precision, conv2d, set_conv_precision};
use manirep_nn::cpu;
use manirep_nn::simd::{Width, width};
use manirep_nn::{Device, Tensor};

mod common;
use common::{numbers, tensor, values};

fn has(f: &str) -> bool {
    cpu::features().contains(&f)
}

/// The CPU's widest width and whether it has `avx512_core`, before any cap.
fn hardware() -> (Width, bool) {
    let avx512 = ["avx512f", "avx512bw", "avx512dq", "avx512vl"]
        .iter()
        .all(|f| has(f));
    let w = if avx512 {
        Width::Avx512
    } else if has("avx2") && has("fma") {
        Width::Avx2
    } else {
        Width::Baseline
    };
    (w, avx512)
}

/// The cap from the environment.
fn cap() -> Option<manirep_nn::cpu::IsaCap> {
    cpu::isa_cap().expect("a known cap")
}

fn rank(w: Width) -> u8 {
    match w {
        Width::Baseline => 0,
        Width::Avx2 => 1,
        Width::Avx512 => 2,
    }
}

#[test]
fn kernels_take_the_widest_vectors_within_the_cap() {
    let (best, _) = hardware();
    let want = match cap() {
        Some(c) if rank(c.width) < rank(best) => c.width,
        _ => best,
    };
    assert_eq!(
        width(),
        want,
        "features {:?}, cap {:?}",
        cpu::features(),
        cap()
    );
    let r = cpu::report();
    assert_eq!(r.kernels, want.name());
    assert_eq!(r.max_isa, cap().map(|c| c.name));
    let line = r.to_string();
    assert!(
        line.contains(&format!("kernels {}", want.name())) && line.contains(&r.model),
        "{line}"
    );
}

#[test]
fn bf16_is_taken_where_onednn_has_it_and_refused_with_the_reason_elsewhere() {
    let (_, avx512_core) = hardware();
    let onednn = manirep_nn::conv::conv_path().starts_with("onednn");
    let expected = onednn && avx512_core && cap().is_none_or(|c| c.bf16);
    let got = set_conv_precision(ConvPrecision::Bf16);
    assert_eq!(got.is_ok(), expected, "{got:?}");
    assert_eq!(cpu::report().bf16_conv, expected);
    let d = Device::flex();
    let x: Tensor<4> = tensor(numbers(2 * 16 * 9 * 9, 1, 1.0, 0.0), [2, 16, 9, 9], &d);
    let w: Tensor<4> = tensor(numbers(8 * 16 * 9, 2, 1.0, 0.0), [8, 16, 3, 3], &d);
    let y = values(conv2d(x.clone(), w.clone(), None, 1, 1));
    match got {
        Ok(()) => {
            assert_eq!(conv_precision(), ConvPrecision::Bf16);
            set_conv_precision(ConvPrecision::F32).unwrap();
            let f32_y = values(conv2d(x, w, None, 1, 1));
            assert_ne!(y, f32_y, "bf16 convolution gave the f32 result bit for bit");
        }
        Err(e) => {
            // The refusal names what is missing and leaves the run in f32.
            let missing = if onednn { "AVX-512" } else { "oneDNN" };
            assert!(e.contains(missing) && e.contains("use f32"), "{e}");
            if let (true, Some(c)) = (onednn, cap()) {
                assert!(e.contains(&c.name), "{e}");
            }
            assert_eq!(conv_precision(), ConvPrecision::F32);
        }
    }
    set_conv_precision(ConvPrecision::F32).unwrap();
}
