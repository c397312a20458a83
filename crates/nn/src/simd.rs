//! manirep's own CPU kernels (GroupNorm, Mish, AdamW, EMA) compiled for the widest vectors the
//! CPU has, chosen at run time.
//!
//! The workspace builds for baseline x86-64, where LLVM vectorises these loops with 128-bit SSE
//! only; oneDNN and the `gemm` crate pick AVX-512 at run time themselves, and [`wide`] does the
//! same for ours: the kernel body is inlined into a function compiled with AVX-512 (or AVX2)
//! enabled and called when the CPU has it. Rust never contracts `a * b + c` into a fused
//! multiply-add nor reorders float sums, so every path computes the same operations in the same
//! order and gives bit-identical results (tested); only the vector width differs.

use std::sync::atomic::{AtomicU8, Ordering};

/// The widest vector extension a kernel may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Width {
    /// Baseline x86-64 (SSE2), or any other architecture.
    Baseline,
    /// AVX2 and FMA: 256-bit vectors.
    Avx2,
    /// AVX-512 F/BW/DQ/VL: 512-bit vectors.
    Avx512,
}

impl Width {
    /// "baseline", "avx2" or "avx512".
    pub fn name(self) -> &'static str {
        match self {
            Width::Baseline => "baseline",
            Width::Avx2 => "avx2",
            Width::Avx512 => "avx512",
        }
    }
}

/// 0: not detected yet; otherwise 1 + the index of the chosen width.
static CHOSEN: AtomicU8 = AtomicU8::new(0);

/// The width [`wide`] uses: the CPU's best within the run's instruction-set cap
/// ([`crate::cpu::isa_cap`]), unless [`limit_width`] set a narrower one.
pub fn width() -> Width {
    match CHOSEN.load(Ordering::Relaxed) {
        0 => {
            let w = detect();
            CHOSEN.store(encode(w), Ordering::Relaxed);
            w
        }
        1 => Width::Baseline,
        2 => Width::Avx2,
        _ => Width::Avx512,
    }
}

/// Use at most `w` from now on (for tests and side-by-side measurements); never wider than the
/// CPU supports or the cap allows.
pub fn limit_width(w: Width) {
    let best = detect();
    let chosen = if encode(w) < encode(best) { w } else { best };
    CHOSEN.store(encode(chosen), Ordering::Relaxed);
}

fn encode(w: Width) -> u8 {
    match w {
        Width::Baseline => 1,
        Width::Avx2 => 2,
        Width::Avx512 => 3,
    }
}

/// The CPU's widest vectors within the cap; an unknown cap is ignored here, as oneDNN ignores
/// it (the command-line program refuses it before any kernel runs).
fn detect() -> Width {
    let best = hardware();
    match crate::cpu::isa_cap() {
        Ok(Some(cap)) if encode(cap.width) < encode(best) => cap.width,
        _ => best,
    }
}

/// The CPU's widest vectors.
pub fn hardware() -> Width {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512dq")
            && is_x86_feature_detected!("avx512vl")
        {
            return Width::Avx512;
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return Width::Avx2;
        }
    }
    Width::Baseline
}

/// `f()`, compiled for the chosen [`width`]. `f` and what it calls must inline into it (small
/// loops over slices do; calls into rayon do not, so call this inside each parallel task).
#[inline(always)]
pub(crate) fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        match width() {
            // SAFETY: `width` chose these only where the CPU reported the features.
            Width::Avx512 => return unsafe { avx512(f) },
            Width::Avx2 => return unsafe { avx2(f) },
            Width::Baseline => {}
        }
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512dq,avx512vl")]
unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// e^x for f32 without a library call, so that loops around it vectorise: x = k ln2 + r with
/// |r| <= ln2 / 2, e^r by its Taylor polynomial to degree 7, 2^k through the exponent bits.
/// Relative error below 5e-7 (tested); x is clamped to [-87, 88], where 2^k stays a normal float.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Adding and subtracting 1.5 * 2^23 rounds to the nearest integer in any vector width.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let k = shifted - ROUND;
    // k as an integer from the shifted value's low mantissa bits: unlike `k as i32` (which
    // saturates, lane by lane) this stays in vector registers.
    let k_int = shifted.to_bits() as i32 - ROUND.to_bits() as i32;
    let r = (x - k * LN2_HI) - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    p * f32::from_bits(((k_int + 127) as u32) << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_close_to_libm_over_the_range_mish_uses() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 + i as f32 * (175.0 / 200_000.0);
            let (ours, libm) = (exp(x) as f64, (x as f64).exp());
            worst = worst.max(((ours - libm) / libm).abs());
        }
        assert!(worst < 5e-7, "largest relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1e4) > 0.0 && exp(-1e4) < 1e-37 && exp(1e4).is_finite());
    }
}
