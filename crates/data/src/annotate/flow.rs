//! Optical flow by global matching (eqs. (1)-(4)), with a feature extractor that needs no learning.

/// Lanes of the hand-blocked loops below (two SSE registers, one AVX register).
pub(super) const LANES: usize = 8;
/// Source pixels whose correlation rows are computed together.
pub(super) const SOURCES: usize = 4;
/// Targets per tile of those rows (4 rows of 1 KiB).
pub(super) const TILE: usize = 256;

/// `e^x` for `x <= 0` (relative error below 3e-7; `x` below -87 gives `e^-87`), with no
/// branch, call or checked arithmetic, so that loops over slices of it vectorise.
#[inline(always)]
pub(super) fn exp_nonpositive(x: f32) -> f32 {
    // e^x = 2^n e^r with n = round(x / ln 2) and r = x - n ln 2 in [-ln 2 / 2, ln 2 / 2];
    // ln 2 in two parts (the first exact in few bits) keeps r accurate for large |x|.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding 1.5 * 2^23 rounds to an integer held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let x = x.max(-87.0);
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let n = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let nf = t - ROUND;
    let r = (x - nf * LN2_HI) - nf * LN2_LO;
    // e^r, Taylor to degree 7 (|r| <= 0.35: error below 1e-8).
    let p = 1.0
        + r * (1.0
            + r * (1.0 / 2.0
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // 2^n from its exponent bits (n + 127 is in 1..=127).
    f32::from_bits((n.wrapping_add(127) as u32) << 23) * p
}

/// Optical flow by global matching (seed 000, eqs. (1)-(4)) between feature maps `f1` and
/// `f2`, both row-major `(h, w, d)`.
///
/// (1) correlation of every source pixel with every target pixel, `C = F1 F2^T / sqrt(d)`,
/// further divided by `temperature` (1 is the paper; smaller sharpens the matching);
/// (2) `M = softmax(C)` over the `h * w` target positions (numerically stable: the row's
/// maximum is subtracted first); (3) expected target coordinates `M G` under it (soft-argmax
/// over pixel-centre coordinates); (4) flow = expected - source. Returns `(h, w, 2)` values
/// `(du, dv)`, du along columns.
///
/// Source pixels whose features are all zero (e.g. flat patches from [`patch_features`])
/// match every target equally, so their flow points to the image centre; pixels on a
/// straight edge match the whole edge (the aperture problem), so theirs points to its
/// middle. With context-free features such as [`patch_features`] this makes the estimate
/// poor on PushT: worse than predicting no motion (`crates/sim/examples/flow_epe.rs`,
/// `docs/PUSHT.md`). It is as good as its features: learned, context-aware ones (the paper
/// uses GMFlow's) are what make it work.
///
/// Cost: `(h w)^2 d` multiply-adds and `(h w)^2` exponentials (about 0.15 G and 5 M at
/// 48 x 48 with d = 27); memory `O(h w d)`, the correlation is never held whole.
pub fn global_matching_flow(
    f1: &[f32],
    f2: &[f32],
    h: usize,
    w: usize,
    d: usize,
    temperature: f32,
) -> Vec<f32> {
    let n = h * w;
    assert!(
        d > 0,
        "global_matching_flow: feature width d must be positive"
    );
    assert_eq!(
        f1.len(),
        n * d,
        "global_matching_flow: f1 must be h * w * d"
    );
    assert_eq!(
        f2.len(),
        n * d,
        "global_matching_flow: f2 must be h * w * d"
    );
    assert!(
        temperature > 0.0 && temperature.is_finite(),
        "global_matching_flow: temperature must be positive, is {temperature}"
    );
    let mut flow = vec![0.0f32; 2 * n];
    if n == 0 {
        return flow;
    }
    let scale = 1.0 / ((d as f32).sqrt() * temperature);

    // Targets feature-major, f2t[k][q] = f2[q][k], so that a correlation row is built by
    // contiguous multiply-adds (the loop LLVM vectorises reliably).
    let width = n.div_ceil(LANES) * LANES;
    let mut f2t = vec![0.0f32; d * width];
    for (q, feat) in f2.chunks_exact(d).enumerate() {
        for (k, &x) in feat.iter().enumerate() {
            f2t[k * width + q] = x;
        }
    }
    // Pixel-centre coordinates of the targets; padding gets weight 0 below.
    let gx: Vec<f32> = (0..width).map(|q| (q % w) as f32 + 0.5).collect();
    let gy: Vec<f32> = (0..width).map(|q| (q / w) as f32 + 0.5).collect();

    let mut rows = vec![0.0f32; SOURCES * width];
    for s0 in (0..n).step_by(SOURCES) {
        let count = SOURCES.min(n - s0);

        // (1) C rows of `count` sources, a tile of targets at a time (the tile's rows stay
        // in L1 across the d passes).
        for t0 in (0..width).step_by(TILE) {
            let t1 = (t0 + TILE).min(width);
            for b in 0..count {
                rows[b * width + t0..b * width + t1].fill(0.0);
            }
            for k in 0..d {
                let target = &f2t[k * width + t0..k * width + t1];
                for b in 0..count {
                    let x = f1[(s0 + b) * d + k] * scale;
                    let row = &mut rows[b * width + t0..b * width + t1];
                    for (r, &t) in row.iter_mut().zip(target) {
                        *r += x * t;
                    }
                }
            }
        }

        // (2)-(4) per source.
        for b in 0..count {
            let (ex, ey) = soft_argmax(&mut rows[b * width..(b + 1) * width], n, &gx, &gy);
            let s = s0 + b;
            flow[2 * s] = (ex - ((s % w) as f64 + 0.5)) as f32;
            flow[2 * s + 1] = (ey - ((s / w) as f64 + 0.5)) as f32;
        }
    }
    flow
}

/// Expected coordinates `(sum_q M_q gx_q, sum_q M_q gy_q)` under `M = softmax(row[..n])`
/// (eqs. (2)-(3)); `row` (padded to a multiple of [`LANES`]) is overwritten.
#[inline(never)]
pub(super) fn soft_argmax(row: &mut [f32], n: usize, gx: &[f32], gy: &[f32]) -> (f64, f64) {
    let (head, tail) = row[..n].as_chunks::<LANES>();
    let mut m = [f32::NEG_INFINITY; LANES];
    for c in head {
        for (m, &x) in m.iter_mut().zip(c) {
            *m = m.max(x);
        }
    }
    let max = m
        .iter()
        .chain(tail)
        .copied()
        .fold(f32::NEG_INFINITY, f32::max);
    for x in row[..n].iter_mut() {
        *x = exp_nonpositive(*x - max);
    }
    row[n..].fill(0.0);
    let (e, _) = row.as_chunks::<LANES>();
    let (gx, _) = gx.as_chunks::<LANES>();
    let (gy, _) = gy.as_chunks::<LANES>();
    let (mut z, mut sx, mut sy) = ([0.0f32; LANES], [0.0f32; LANES], [0.0f32; LANES]);
    for ((e, x), y) in e.iter().zip(gx).zip(gy) {
        for l in 0..LANES {
            z[l] += e[l];
            sx[l] += e[l] * x[l];
            sy[l] += e[l] * y[l];
        }
    }
    let sum = |a: [f32; LANES]| a.iter().map(|&v| f64::from(v)).sum::<f64>();
    let z = sum(z);
    (sum(sx) / z, sum(sy) / z)
}

/// Mean Euclidean end-point error between flows `pred` and `truth` (both `(h, w, 2)`) over
/// the pixels where `mask` is non-zero (all pixels without a mask); NaN when none is
/// selected.
pub fn endpoint_error(pred: &[f32], truth: &[f32], mask: Option<&[u8]>) -> f64 {
    assert_eq!(
        pred.len(),
        truth.len(),
        "endpoint_error: flows differ in size"
    );
    assert!(
        pred.len().is_multiple_of(2),
        "endpoint_error: a flow has two values per pixel"
    );
    if let Some(m) = mask {
        assert_eq!(
            m.len() * 2,
            pred.len(),
            "endpoint_error: mask must have one value per pixel"
        );
    }
    let (mut sum, mut count) = (0.0f64, 0usize);
    for (i, (p, t)) in pred.chunks_exact(2).zip(truth.chunks_exact(2)).enumerate() {
        if mask.is_some_and(|m| m[i] == 0) {
            continue;
        }
        let du = f64::from(p[0]) - f64::from(t[0]);
        let dv = f64::from(p[1]) - f64::from(t[1]);
        sum += du.hypot(dv);
        count += 1;
    }
    if count == 0 {
        f64::NAN
    } else {
        sum / count as f64
    }
}

/// Per-pixel features for [`global_matching_flow`] without a learned extractor: the colours
/// of the `(2 radius + 1)^2` neighbourhood (edges replicated), row by row, RGB interleaved,
/// minus their mean (one mean over all the neighbourhood's values, so a patch of one colour
/// keeps its colour's departure from grey), scaled to unit norm. Patches with no variation
/// (a grey or white floor) are all zeros. `rgb` is `(h, w, 3)`; returns the `(h, w, d)`
/// features and `d = 3 (2 radius + 1)^2`.
pub fn patch_features(rgb: &[u8], h: usize, w: usize, radius: usize) -> (Vec<f32>, usize) {
    assert_eq!(
        rgb.len(),
        h * w * 3,
        "patch_features: rgb must be h * w * 3"
    );
    let side = 2 * radius + 1;
    let d = side * side * 3;
    let mut out = vec![0.0f32; h * w * d];
    if h == 0 || w == 0 {
        return (out, d);
    }
    for (s, feat) in out.chunks_exact_mut(d).enumerate() {
        let (i, j) = (s / w, s % w);
        let mut values = feat.chunks_exact_mut(3);
        for di in 0..side {
            let y = (i + di).saturating_sub(radius).min(h - 1);
            for dj in 0..side {
                let x = (j + dj).saturating_sub(radius).min(w - 1);
                let px = &rgb[(y * w + x) * 3..][..3];
                let v = values.next().expect("d values");
                for (v, &c) in v.iter_mut().zip(px) {
                    *v = f32::from(c) / 255.0;
                }
            }
        }
        let mean = feat.iter().sum::<f32>() / d as f32;
        let mut norm = 0.0f32;
        for v in feat.iter_mut() {
            *v -= mean;
            norm += *v * *v;
        }
        let norm = norm.sqrt();
        // The smallest real variation (one channel one level off) has a norm near 4e-3.
        if norm > 1e-4 {
            feat.iter_mut().for_each(|v| *v /= norm);
        } else {
            feat.fill(0.0);
        }
    }
    (out, d)
}
