//! Ground truth for the auxiliary tasks of joint training (seed 000, section III-B), and
//! [`annotate_store`], which adds it to an episode store as new keys.
//!
//! - Active-object masks (Algorithm 1): [`active_mask`] over an instance-id buffer.
//! - Keypoints (Algorithm 2): [`transition_indices`] finds the frames where the gripper state
//!   changed and then held; the gripper's 3-D position at those frames is taken to each
//!   camera by [`project`] (extrinsic `T_cam<-world`, then intrinsic `K`), and
//!   [`keypoint_target`] makes the 4 x 2 regression target with its validity mask.
//!   [`orthographic`] writes a 2-D orthographic camera (PushT's) in that form.
//! - Optical flow by global matching (eqs. (1)-(4)): [`global_matching_flow`] over any pair
//!   of feature maps, with [`patch_features`] as a feature extractor that needs no learning,
//!   for stores without exact flow. [`endpoint_error`] measures flow against a reference.
//!
//! Pixel coordinates follow the renderer: `u` is the column, `v` the row, and the pixel in
//! row `i`, column `j` covers `[j, j + 1) x [i, i + 1)`, so its centre is `(j + 0.5, i + 0.5)`.
//!
//! Annotation runs after collection: a store with annotated keys takes further episodes only
//! if they supply those keys too (see [`crate::store`]).

use crate::keys::{self, CameraArray};
use std::collections::BTreeSet;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde_json::{Map, Value, json};

use crate::store::{DType, EpisodeStore, KeyInfo, StoreError, StoreWriter, Values};

// ---------------------------------------------------------------------------------------------
// Masks (Algorithm 1)
// ---------------------------------------------------------------------------------------------

/// Algorithm 1: 1 where the instance id is one of `active`, else 0 (same length as `ids`).
pub fn active_mask(ids: &[u8], active: &[u8]) -> Vec<u8> {
    let mut table = [0u8; 256];
    for &a in active {
        table[a as usize] = 1;
    }
    ids.iter().map(|&i| table[i as usize]).collect()
}

// ---------------------------------------------------------------------------------------------
// Keypoints (Algorithm 2)
// ---------------------------------------------------------------------------------------------

/// A threshold for a gripper trace that is a 0/1 flag (PushT's `agent_contact`): any value
/// strictly between 0 and 1 finds the same transitions.
pub const CONTACT_EPSILON: f64 = 0.5;

/// Algorithm 2's transition indices, exactly as its pseudo-code reads. `trace[t]` is the
/// gripper state `(q1, q2)` of frame `t`.
///
/// For `j = 1 ..= |D| - 1`: a change of either component by strictly more than `epsilon`
/// from frame `j - 1` raises a flag; while the flag is up and `j` is not the last frame, `j`
/// is a keypoint if both components differ from frame `j + 1` by strictly less than
/// `epsilon`, which lowers the flag. So a transition is reported at the first frame after it
/// that is stable, and a transition at the very last frame yields nothing. With
/// `epsilon = 0` the stability test never holds: no keypoints.
pub fn transition_indices(trace: &[[f64; 2]], epsilon: f64) -> Vec<usize> {
    let n = trace.len();
    let mut indices = Vec::new();
    let mut changed = false;
    for j in 1..n {
        let (prev, cur) = (trace[j - 1], trace[j]);
        if (cur[0] - prev[0]).abs() > epsilon || (cur[1] - prev[1]).abs() > epsilon {
            changed = true;
        }
        if changed && j < n - 1 {
            let next = trace[j + 1];
            if (cur[0] - next[0]).abs() < epsilon && (cur[1] - next[1]).abs() < epsilon {
                indices.push(j);
                changed = false;
            }
        }
    }
    indices
}

fn mat_vec<const C: usize>(m: &[[f64; C]; 3], x: &[f64; C]) -> [f64; 3] {
    m.map(|row| row.iter().zip(x).map(|(a, b)| a * b).sum())
}

/// Pinhole projection of world points: `x_cam = T [x; 1]` with `extrinsic` = `T_cam<-world`
/// (3 x 4), then `z [u v 1]^T = K x_cam` with `intrinsic` = `K` (3 x 3): `(u, v)` is `K x_cam`
/// divided by its third component. A point on the camera plane (third component 0) gives
/// non-finite coordinates.
pub fn project(
    points_world: &[[f64; 3]],
    extrinsic: &[[f64; 4]; 3],
    intrinsic: &[[f64; 3]; 3],
) -> Vec<[f64; 2]> {
    points_world
        .iter()
        .map(|p| {
            let cam = mat_vec(extrinsic, &[p[0], p[1], p[2], 1.0]);
            let q = mat_vec(intrinsic, &cam);
            [q[0] / q[2], q[1] / q[2]]
        })
        .collect()
}

/// A 2-D orthographic camera (a world -> pixel matrix over floor points `(x, y, 1)`, such as
/// PushT's `task_info.cameras.<cam>.world_to_pixel`) as the (extrinsic, intrinsic) pair of
/// [`project`]: the extrinsic maps world `(x, y, z)` to camera `(x, y, 1)` (it drops the
/// height, which an orthographic view from above does not see) and `K = world_to_pixel`, so
/// `project` gives `world_to_pixel * (x, y, 1)`, the camera's own pixel coordinates.
pub fn orthographic(world_to_pixel: [[f64; 3]; 3]) -> ([[f64; 4]; 3], [[f64; 3]; 3]) {
    let extrinsic = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    (extrinsic, world_to_pixel)
}

/// The world -> pixel matrix of an axis-aligned orthographic camera looking down at the
/// floor, as PushT's cameras are built: `width / span` pixels per world unit, world point
/// `center` at the image centre `(width / 2, height / 2)`. For PushT's top camera (centre
/// (256, 256), span 512) it is the store's `world_to_pixel`; for the agent-following wrist
/// camera it is the camera of one frame, with `center` the agent's position in that frame.
pub fn world_to_pixel(center: [f64; 2], span: f64, width: usize, height: usize) -> [[f64; 3]; 3] {
    let k = width as f64 / span;
    [
        [k, 0.0, width as f64 / 2.0 - center[0] * k],
        [0.0, k, height as f64 / 2.0 - center[1] * k],
        [0.0, 0.0, 1.0],
    ]
}

/// The keypoint regression target: the first four of `pixels` as a 4 x 2 row-major array
/// `(u, v)` (zeros after the last one present), and per row 1 where a keypoint is present
/// (0 for missing or non-finite ones, whose row stays zero).
pub fn keypoint_target(pixels: &[[f64; 2]]) -> ([f32; 8], [f32; 4]) {
    let mut target = [0.0; 8];
    let mut valid = [0.0; 4];
    for (k, p) in pixels.iter().take(4).enumerate() {
        if p[0].is_finite() && p[1].is_finite() {
            target[2 * k] = p[0] as f32;
            target[2 * k + 1] = p[1] as f32;
            valid[k] = 1.0;
        }
    }
    (target, valid)
}

// ---------------------------------------------------------------------------------------------
// Optical flow by global matching (eqs. (1)-(4))
// ---------------------------------------------------------------------------------------------

/// Lanes of the hand-blocked loops below (two SSE registers, one AVX register).
const LANES: usize = 8;
/// Source pixels whose correlation rows are computed together.
const SOURCES: usize = 4;
/// Targets per tile of those rows (4 rows of 1 KiB).
const TILE: usize = 256;

/// `e^x` for `x <= 0` (relative error below 3e-7; `x` below -87 gives `e^-87`), with no
/// branch, call or checked arithmetic, so that loops over slices of it vectorise.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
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
fn soft_argmax(row: &mut [f32], n: usize, gx: &[f32], gy: &[f32]) -> (f64, f64) {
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

// ---------------------------------------------------------------------------------------------
// Annotating a store
// ---------------------------------------------------------------------------------------------

/// One kind of auxiliary ground truth [`annotate_store`] can write.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum AuxGt {
    /// `mask_<cam>`: uint8 (H, W) active-object masks from `ids_<cam>` (Algorithm 1).
    Mask,
    /// `keypoints_<cam>` float32 (4, 2) and `keypoints_valid_<cam>` float32 (4): the
    /// episode's gripper-transition keypoints in the camera of each frame (Algorithm 2).
    Keypoints,
    /// `flow_<cam>`: float32 (H, W, 2), by global matching of `image_<cam>` frames where the
    /// store has no (exact) flow. With patch features this is a rough estimate (see
    /// [`global_matching_flow`]); prefer exact flow where the simulator gives it.
    Flow,
}

impl AuxGt {
    pub const ALL: [AuxGt; 3] = [AuxGt::Mask, AuxGt::Keypoints, AuxGt::Flow];

    pub fn name(self) -> &'static str {
        match self {
            AuxGt::Mask => "mask",
            AuxGt::Keypoints => "keypoints",
            AuxGt::Flow => "flow",
        }
    }
}

impl fmt::Display for AuxGt {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for AuxGt {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        AuxGt::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| format!("unknown ground truth '{s}' (expected mask, keypoints or flow)"))
    }
}

/// Settings of [`annotate_store_with`].
#[derive(Clone, Debug, PartialEq)]
pub struct AnnotateOptions {
    /// Algorithm 2's threshold on the gripper trace; `None` takes the store's
    /// `task_info.keypoints.epsilon`, else [`CONTACT_EPSILON`].
    pub epsilon: Option<f64>,
    /// Overwrite keys the store already has (exact simulator flow is never overwritten).
    pub replace: bool,
    /// [`patch_features`] radius for estimated flow.
    pub flow_radius: usize,
    /// [`global_matching_flow`] temperature for estimated flow.
    pub flow_temperature: f32,
    /// Threads for estimated flow (frame pairs in parallel); 0 = all available.
    pub threads: usize,
}

impl Default for AnnotateOptions {
    fn default() -> Self {
        Self {
            epsilon: None,
            replace: false,
            flow_radius: DEFAULT_FLOW_RADIUS,
            flow_temperature: DEFAULT_FLOW_TEMPERATURE,
            threads: 0,
        }
    }
}

/// Patch radius of estimated flow: the better of 1 and 2 in
/// `cargo run -p manirep-sim --example flow_epe` (PushT 48 x 48, against exact flow).
pub const DEFAULT_FLOW_RADIUS: usize = 2;
/// Temperature of estimated flow, from the same measurement: with unit-norm patch features
/// the correlations span only `+-1 / sqrt(d)`, so the paper's temperature 1 leaves the
/// softmax almost uniform (EPE about 15-19 px there); 0.001 is near the best of those
/// tried, and lower changes little.
pub const DEFAULT_FLOW_TEMPERATURE: f32 = 0.001;

/// A key [`annotate_store`] did not write, and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Skipped {
    pub key: String,
    pub reason: String,
}

/// What [`annotate_store`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AnnotateReport {
    /// Keys written, with their full shapes (frames first).
    pub written: Vec<KeyInfo>,
    /// Keys not written (for instance exact flow already present).
    pub skipped: Vec<Skipped>,
    /// Keypoints found per episode (Algorithm 2's transition count; at most four are kept),
    /// when keypoints were asked for.
    pub keypoints_per_episode: Option<Vec<usize>>,
}

impl fmt::Display for AnnotateReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for k in &self.written {
            writeln!(f, "wrote {} {} {:?}", k.name, k.dtype, k.shape)?;
        }
        for s in &self.skipped {
            writeln!(f, "skipped {}: {}", s.key, s.reason)?;
        }
        if let Some(counts) = &self.keypoints_per_episode {
            let total: usize = counts.iter().sum();
            let with = counts.iter().filter(|&&c| c > 0).count();
            let over = counts.iter().filter(|&&c| c > 4).count();
            write!(
                f,
                "keypoints: {total} transitions in {} episodes ({with} with at least one, {over} with more than 4, of which the first 4 are kept)",
                counts.len()
            )?;
        }
        Ok(())
    }
}

/// Errors of [`annotate_store`]: the store's, or a one-line reason the store cannot be
/// annotated as asked.
#[derive(Debug, thiserror::Error)]
pub enum AnnotateError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("store {}: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
}

/// Root attribute recording how each annotated key was made (a JSON object per key).
pub const ANNOTATIONS_ATTR: &str = "annotations";

/// Columns `from..to` of a store key's per-frame vector.
#[derive(Clone, Debug, PartialEq)]
struct Columns {
    key: String,
    from: usize,
    to: usize,
}

impl Columns {
    fn parse(v: &Value) -> Option<Columns> {
        let key = v.get("key")?.as_str()?.to_string();
        let cols = v.get("columns")?.as_array()?;
        let col = |i: usize| cols.get(i)?.as_u64().map(|x| x as usize);
        let (from, to) = (col(0)?, col(1)?);
        (from < to).then_some(Columns { key, from, to })
    }

    fn describe(&self) -> String {
        format!("{}[{}..{}]", self.key, self.from, self.to)
    }

    /// The columns of every frame in `range`, checked against the key's width.
    fn read(
        &self,
        store: &EpisodeStore,
        range: std::ops::Range<usize>,
    ) -> Result<Vec<Vec<f64>>, StoreError> {
        let (shape, v) = store.read_f32(&self.key, range)?;
        let width = shape[1..].iter().product::<usize>().max(1);
        Ok(v.chunks_exact(width)
            .map(|row| {
                row[self.from..self.to]
                    .iter()
                    .map(|&x| f64::from(x))
                    .collect()
            })
            .collect())
    }
}

/// Where Algorithm 2 reads the gripper: `task_info.keypoints` (`trace` and `position`, each
/// `{"key", "columns": [from, to]}`, and `epsilon`), as the robosuite worker describes its
/// tasks; without it PushT's: the contact flag `agent_contact` (used as `(c, c)`) and the
/// agent's position `agent_pos` at height 0.
#[derive(Clone, Debug, PartialEq)]
struct GripperSource {
    /// One column (used twice) or two (Algorithm 2's (q1, q2)).
    trace: Columns,
    /// Two columns (height 0) or three.
    position: Columns,
    epsilon: Option<f64>,
}

impl GripperSource {
    fn from_task_info(info: &Value) -> GripperSource {
        let k = info.get("keypoints");
        let cols = |name: &str| k.and_then(|k| k.get(name)).and_then(Columns::parse);
        let pusht = |key: &str, to| Columns {
            key: key.into(),
            from: 0,
            to,
        };
        GripperSource {
            trace: cols("trace").unwrap_or_else(|| pusht("agent_contact", 1)),
            position: cols("position").unwrap_or_else(|| pusht(keys::AGENT_POS, 2)),
            epsilon: k.and_then(|k| k.get("epsilon")).and_then(Value::as_f64),
        }
    }
}

/// How a camera maps the floor to pixels.
#[derive(Clone, Debug, PartialEq)]
enum CameraModel {
    /// One world -> pixel matrix for every frame.
    Fixed([[f64; 3]; 3]),
    /// A pinhole camera whose 3 x 4 projection `K [R | t]` is stored per frame in a key
    /// (`camera_<cam>`, written by replaying the simulator states).
    PerFrame { key: String },
    /// Centred on the agent in every frame.
    FollowsAgent {
        span: f64,
        width: usize,
        height: usize,
    },
    /// No model in the store.
    Unknown,
}

fn parse_matrix(v: &Value) -> Option<[[f64; 3]; 3]> {
    let rows = v.as_array().filter(|r| r.len() == 3)?;
    let mut m = [[0.0; 3]; 3];
    for (mr, r) in m.iter_mut().zip(rows) {
        let r = r.as_array().filter(|r| r.len() == 3)?;
        for (x, v) in mr.iter_mut().zip(r) {
            *x = v.as_f64()?;
        }
    }
    Some(m)
}

fn parse_camera(name: &str, v: &Value) -> CameraModel {
    if let Some(m) = v.get("world_to_pixel").and_then(parse_matrix) {
        return CameraModel::Fixed(m);
    }
    if v.get("model").and_then(Value::as_str) == Some("pinhole") {
        return CameraModel::PerFrame {
            key: CameraArray::Projection.key(name),
        };
    }
    let num = |k: &str| v.get(k).and_then(Value::as_f64);
    match (
        v.get("follows").and_then(Value::as_str),
        num("span"),
        num("width"),
        num("height"),
    ) {
        (Some("agent"), Some(span), Some(width), Some(height))
            if span > 0.0 && width >= 1.0 && height >= 1.0 =>
        {
            CameraModel::FollowsAgent {
                span,
                width: width as usize,
                height: height as usize,
            }
        }
        _ => CameraModel::Unknown,
    }
}

enum Job {
    Mask { cam: String },
    Keypoints { cam: String, model: CameraModel },
    Flow { cam: String, h: usize, w: usize },
}

impl Job {
    fn keys(&self) -> Vec<String> {
        match self {
            Job::Mask { cam } => vec![CameraArray::Mask.key(cam)],
            Job::Keypoints { cam, .. } => {
                vec![
                    CameraArray::Keypoints.key(cam),
                    CameraArray::KeypointsValid.key(cam),
                ]
            }
            Job::Flow { cam, .. } => vec![CameraArray::Flow.key(cam)],
        }
    }
}

/// [`annotate_store_with`] with default flow settings and no progress reports.
pub fn annotate_store(
    path: &Path,
    tasks: &[AuxGt],
    epsilon: f64,
    replace: bool,
) -> Result<AnnotateReport, AnnotateError> {
    let opts = AnnotateOptions {
        epsilon: Some(epsilon),
        replace,
        ..AnnotateOptions::default()
    };
    annotate_store_with(path, tasks, &opts, &mut |_, _, _| {})
}

/// Adds auxiliary ground truth to the manirep store at `path`, for every camera of its
/// `task_info.cameras` attribute (as `manirep demos` writes it):
///
/// - [`AuxGt::Mask`]: `mask_<cam>` from `ids_<cam>` and `task_info.active_ids`.
/// - [`AuxGt::Keypoints`]: per episode, [`transition_indices`] on the gripper trace (PushT:
///   `(agent_contact, agent_contact)`; robosuite: `robot0_gripper_qpos`, columns 7..9 of
///   `agent_pos`, as `task_info.keypoints` says); the keypoints are the gripper's positions
///   at those frames (PushT: the agent's `(x, y, 0)`; robosuite: the end effector),
///   projected with [`project`] through the camera of each frame: the fixed
///   `world_to_pixel` camera (via [`orthographic`]) gives the same target for every frame
///   of the episode; an agent-following camera (`"follows": "agent"`, with its `span`) is
///   rebuilt per frame by [`world_to_pixel`] around that frame's position; a pinhole camera
///   (`"model": "pinhole"`) uses the frame's 3 x 4 projection in `camera_<cam>` (written by
///   replaying the simulator states). Cameras with none of these are skipped.
/// - [`AuxGt::Flow`]: nothing where `flow_<cam>` exists and was not written by this function
///   (exact simulator flow); else [`global_matching_flow`] of [`patch_features`] of frames
///   `t` and `t + 1` of `image_<cam>`, zeros at each episode's last frame.
///
/// Every key to be written is checked first: if any exists and `replace` is not asked,
/// nothing is written. Each key is added crash-safely (see [`crate::store`]) and recorded
/// in the root attribute [`ANNOTATIONS_ATTR`]. `progress(key, episodes done, episodes)` is
/// called as work proceeds.
pub fn annotate_store_with(
    path: &Path,
    tasks: &[AuxGt],
    opts: &AnnotateOptions,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<AnnotateReport, AnnotateError> {
    let invalid = |msg: String| AnnotateError::Invalid {
        path: path.to_path_buf(),
        msg,
    };
    // The writer first: it holds the lock and truncates an unfinished append.
    let mut writer = StoreWriter::open_append(path)?;
    let store = EpisodeStore::open(path)?;
    if store.num_episodes() == 0 {
        return Err(invalid(
            "has no episodes to annotate (annotate after collecting)".into(),
        ));
    }
    let info = store
        .attrs()
        .get("task_info")
        .cloned()
        .unwrap_or(Value::Null);
    let cameras: Vec<(String, CameraModel)> = match info.get("cameras").and_then(Value::as_object) {
        Some(c) if !c.is_empty() => c
            .iter()
            .map(|(name, v)| (name.clone(), parse_camera(name, v)))
            .collect(),
        _ => {
            return Err(invalid(
                "has no task_info.cameras attribute (as `manirep demos` writes), so its cameras are unknown".into(),
            ));
        }
    };
    let annotations: Map<String, Value> = store
        .attrs()
        .get(ANNOTATIONS_ATTR)
        .and_then(Value::as_object)
        .cloned()
        .unwrap_or_default();
    let tasks: BTreeSet<AuxGt> = tasks.iter().copied().collect();
    let gripper = GripperSource::from_task_info(&info);
    let epsilon = opts.epsilon.or(gripper.epsilon).unwrap_or(CONTACT_EPSILON);

    // Plan.
    let mut jobs = Vec::new();
    let mut report = AnnotateReport::default();
    let skip = |report: &mut AnnotateReport, key: String, reason: String| {
        report.skipped.push(Skipped { key, reason });
    };
    let mut active: Vec<u8> = Vec::new();
    for &task in &tasks {
        match task {
            AuxGt::Mask => {
                active = info
                    .get("active_ids")
                    .and_then(Value::as_array)
                    .and_then(|a| {
                        a.iter()
                            .map(|v| v.as_u64().and_then(|x| u8::try_from(x).ok()))
                            .collect::<Option<Vec<u8>>>()
                    })
                    .ok_or_else(|| {
                        invalid(
                            "has no task_info.active_ids (a list of instance ids 0-255), needed for masks".into(),
                        )
                    })?;
                for (cam, _) in &cameras {
                    let ids = CameraArray::Ids.key(cam);
                    match store.key(&ids) {
                        Some(k) if k.dtype == DType::U8 && k.frame_shape().len() == 2 => {
                            jobs.push(Job::Mask { cam: cam.clone() });
                        }
                        Some(k) => {
                            return Err(invalid(format!(
                                "key '{ids}' is {} {:?} per frame; masks need uint8 (H, W) instance ids",
                                k.dtype,
                                k.frame_shape()
                            )));
                        }
                        None => skip(
                            &mut report,
                            CameraArray::Mask.key(cam),
                            format!("no key '{ids}'"),
                        ),
                    }
                }
            }
            AuxGt::Keypoints => {
                let width = |c: &Columns, what: &str| -> Result<usize, AnnotateError> {
                    let k = store
                        .key(&c.key)
                        .ok_or_else(|| invalid(format!("has no key '{}' ({what})", c.key)))?;
                    let w = k.frame_shape().iter().product::<usize>().max(1);
                    if c.to > w {
                        return Err(invalid(format!(
                            "key '{}' has {w} values per frame; {what} reads columns {}..{}",
                            c.key, c.from, c.to
                        )));
                    }
                    Ok(c.to - c.from)
                };
                let t = width(
                    &gripper.trace,
                    "the gripper/contact trace Algorithm 2 finds keypoints in",
                )?;
                let p = width(
                    &gripper.position,
                    "the gripper position keypoints are taken at",
                )?;
                if t > 2 || !(2..=3).contains(&p) {
                    return Err(invalid(format!(
                        "Algorithm 2 needs a trace of 1 or 2 values and a position of 2 or 3; task_info gives {} and {}",
                        gripper.trace.describe(),
                        gripper.position.describe()
                    )));
                }
                for (cam, model) in &cameras {
                    let missing = match model {
                        CameraModel::Unknown => Some("no camera model in task_info (neither world_to_pixel, pinhole nor follows agent with span)".to_string()),
                        CameraModel::PerFrame { key } if store.key(key).is_none() => Some(format!(
                            "no per-frame camera matrices '{key}' (replay the simulator states: `manirep annotate` does for worker tasks)"
                        )),
                        _ => None,
                    };
                    match missing {
                        Some(reason) => skip(&mut report, CameraArray::Keypoints.key(cam), reason),
                        None => jobs.push(Job::Keypoints {
                            cam: cam.clone(),
                            model: model.clone(),
                        }),
                    }
                }
            }
            AuxGt::Flow => {
                for (cam, _) in &cameras {
                    let key = CameraArray::Flow.key(cam);
                    let estimated = annotations
                        .get(&key)
                        .and_then(|a| a.get("method"))
                        .and_then(Value::as_str)
                        == Some("global_matching");
                    if store.key(&key).is_some() && !estimated {
                        skip(
                            &mut report,
                            key,
                            "exists (exact simulator flow is kept)".into(),
                        );
                        continue;
                    }
                    let image = CameraArray::Image.key(cam);
                    match store.key(&image) {
                        Some(k)
                            if k.dtype == DType::U8
                                && k.frame_shape().len() == 3
                                && k.frame_shape()[2] == 3 =>
                        {
                            jobs.push(Job::Flow {
                                cam: cam.clone(),
                                h: k.frame_shape()[0],
                                w: k.frame_shape()[1],
                            });
                        }
                        Some(k) => {
                            return Err(invalid(format!(
                                "key '{image}' is {} {:?} per frame; flow needs uint8 (H, W, 3) images",
                                k.dtype,
                                k.frame_shape()
                            )));
                        }
                        None => skip(&mut report, key, format!("no key '{image}'")),
                    }
                }
            }
        }
    }
    let existing: Vec<String> = jobs
        .iter()
        .flat_map(Job::keys)
        .filter(|k| store.key(k).is_some())
        .collect();
    if !existing.is_empty() && !opts.replace {
        return Err(invalid(format!(
            "already has {} (ask to replace to overwrite)",
            existing.join(", ")
        )));
    }

    // Work.
    let mut annotations = annotations;
    let episodes = store.num_episodes();
    for job in &jobs {
        let (written, record) = match job {
            Job::Mask { cam } => {
                let key = CameraArray::Mask.key(cam);
                let ids = CameraArray::Ids.key(cam);
                let shape = store.key(&ids).expect("planned").frame_shape().to_vec();
                let mut new = writer.begin_array(&key, DType::U8, &shape, opts.replace)?;
                for e in 0..episodes {
                    let a = store.read(&ids, store.episode_range(e))?;
                    let Values::U8(v) = a.values else {
                        unreachable!("checked uint8")
                    };
                    new.write(&Values::U8(active_mask(&v, &active)))?;
                    progress(&key, e + 1, episodes);
                }
                let record = json!({
                    "task": "mask", "from": ids, "active_ids": active,
                    "method": "active ids (the auxiliary-task paper's Algorithm 1)",
                });
                (vec![new.finish()?], vec![(key, record)])
            }
            Job::Keypoints { cam, model } => {
                let key = CameraArray::Keypoints.key(cam);
                let valid_key = CameraArray::KeypointsValid.key(cam);
                let n = store.num_frames();
                let (mut kp, mut valid) = (Vec::with_capacity(n * 8), Vec::with_capacity(n * 4));
                let mut counts = Vec::with_capacity(episodes);
                for e in 0..episodes {
                    let r = store.episode_range(e);
                    let trace: Vec<[f64; 2]> = gripper
                        .trace
                        .read(&store, r.clone())?
                        .iter()
                        .map(|q| [q[0], *q.last().expect("1 or 2 columns")])
                        .collect();
                    let pos = gripper.position.read(&store, r.clone())?;
                    let idx = transition_indices(&trace, epsilon);
                    counts.push(idx.len());
                    let points: Vec<[f64; 3]> = idx
                        .iter()
                        .take(4)
                        .map(|&k| [pos[k][0], pos[k][1], pos[k].get(2).copied().unwrap_or(0.0)])
                        .collect();
                    let per_frame = match model {
                        CameraModel::PerFrame { key } => match store.read(key, r.clone())?.values {
                            Values::F64(v) if v.len() == r.len() * 12 => Some(v),
                            _ => {
                                return Err(invalid(format!(
                                    "key '{key}' must hold one float64 3 x 4 projection per frame"
                                )));
                            }
                        },
                        _ => None,
                    };
                    for (t, here) in pos.iter().enumerate() {
                        let (ext, k) = match model {
                            CameraModel::Fixed(m) => orthographic(*m),
                            CameraModel::FollowsAgent {
                                span,
                                width,
                                height,
                            } => orthographic(world_to_pixel(
                                [here[0], here[1]],
                                *span,
                                *width,
                                *height,
                            )),
                            CameraModel::PerFrame { .. } => {
                                let m =
                                    &per_frame.as_ref().expect("read above")[t * 12..t * 12 + 12];
                                let p: [[f64; 4]; 3] =
                                    std::array::from_fn(|i| std::array::from_fn(|j| m[i * 4 + j]));
                                (p, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
                            }
                            CameraModel::Unknown => unreachable!("not planned"),
                        };
                        let (target, mask) = keypoint_target(&project(&points, &ext, &k));
                        kp.extend_from_slice(&target);
                        valid.extend_from_slice(&mask);
                    }
                    progress(&key, e + 1, episodes);
                }
                report.keypoints_per_episode = Some(counts);
                let put = |w: &mut StoreWriter, key: &str, shape: Vec<usize>, v: Vec<f32>| {
                    let data = crate::store::ArrayData::new(shape, Values::F32(v));
                    if opts.replace {
                        w.replace_array(key, &data)
                    } else {
                        w.add_array(key, &data)
                    }
                };
                let a = put(&mut writer, &key, vec![n, 4, 2], kp)?;
                let b = put(&mut writer, &valid_key, vec![n, 4], valid)?;
                let camera = match model {
                    CameraModel::Fixed(m) => json!({"world_to_pixel": m}),
                    CameraModel::FollowsAgent { span, .. } => {
                        json!({"follows": "agent", "span": span, "center": gripper.position.key})
                    }
                    CameraModel::PerFrame { key } => json!({"projection_per_frame": key}),
                    CameraModel::Unknown => Value::Null,
                };
                let record = json!({
                    "task": "keypoints", "method": "gripper transitions (the auxiliary-task paper's Algorithm 2)",
                    "trace": gripper.trace.describe(), "epsilon": epsilon,
                    "points": format!("{} at the transition frames (height 0 if 2-D), first 4", gripper.position.describe()),
                    "camera": camera, "valid": valid_key,
                });
                let valid_record = json!({"task": "keypoints", "validity_of": key});
                (vec![a, b], vec![(key, record), (valid_key, valid_record)])
            }
            Job::Flow { cam, h, w } => {
                let key = CameraArray::Flow.key(cam);
                let image = CameraArray::Image.key(cam);
                let (h, w) = (*h, *w);
                let mut new = writer.begin_array(&key, DType::F32, &[h, w, 2], opts.replace)?;
                for e in 0..episodes {
                    let a = store.read(&image, store.episode_range(e))?;
                    let Values::U8(v) = a.values else {
                        unreachable!("checked uint8")
                    };
                    let flows = episode_flow(&v, h, w, opts);
                    new.write(&Values::F32(flows))?;
                    progress(&key, e + 1, episodes);
                }
                let record = json!({
                    "task": "flow", "method": "global_matching", "from": image,
                    "features": "patch_features", "patch_radius": opts.flow_radius,
                    "temperature": opts.flow_temperature,
                    "note": "the auxiliary-task paper's eqs. (1)-(4); frame t to t + 1, zeros at each episode's last frame",
                });
                (vec![new.finish()?], vec![(key, record)])
            }
        };
        report.written.extend(written);
        for (k, r) in record {
            annotations.insert(k, r);
        }
        writer.set_attr(ANNOTATIONS_ATTR, Value::Object(annotations.clone()))?;
    }
    Ok(report)
}

/// Global-matching flow of every frame of one episode (`images` = T frames of (h, w, 3)),
/// frame pairs spread over threads; zeros for the last frame.
fn episode_flow(images: &[u8], h: usize, w: usize, opts: &AnnotateOptions) -> Vec<f32> {
    let frame = h * w * 3;
    let t = images.len() / frame.max(1);
    let mut out = vec![0.0f32; t * h * w * 2];
    if t < 2 || h * w == 0 {
        return out;
    }
    let threads = match opts.threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    }
    .clamp(1, t - 1);
    let per = (t - 1).div_ceil(threads);
    std::thread::scope(|s| {
        for (c, chunk) in out.chunks_mut(per * h * w * 2).enumerate() {
            s.spawn(move || {
                let first = c * per;
                let mut next: Option<Vec<f32>> = None;
                for (i, flow) in chunk.chunks_exact_mut(h * w * 2).enumerate() {
                    let f = first + i;
                    if f + 1 >= t {
                        break;
                    }
                    let feats = |k: usize| {
                        patch_features(&images[k * frame..(k + 1) * frame], h, w, opts.flow_radius)
                    };
                    let (f1, d) = match next.take() {
                        Some(f1) => (f1, 3 * (2 * opts.flow_radius + 1).pow(2)),
                        None => feats(f),
                    };
                    let (f2, _) = feats(f + 1);
                    flow.copy_from_slice(&global_matching_flow(
                        &f1,
                        &f2,
                        h,
                        w,
                        d,
                        opts.flow_temperature,
                    ));
                    next = Some(f2);
                }
            });
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mask_marks_only_active_ids() {
        let ids = [0u8, 1, 2, 3, 4, 3, 255, 2];
        assert_eq!(active_mask(&ids, &[3, 2]), vec![0, 0, 1, 1, 0, 1, 0, 1]);
        assert_eq!(active_mask(&ids, &[]), vec![0; 8]);
        assert_eq!(active_mask(&ids, &[255]), vec![0, 0, 0, 0, 0, 0, 1, 0]);
    }

    fn flag(values: &[f64]) -> Vec<[f64; 2]> {
        values.iter().map(|&c| [c, c]).collect()
    }

    #[test]
    fn no_transition_no_keypoint() {
        assert!(transition_indices(&flag(&[0.0; 10]), 0.5).is_empty());
        assert!(transition_indices(&flag(&[1.0; 10]), 0.5).is_empty());
        assert!(transition_indices(&[], 0.5).is_empty());
        assert!(transition_indices(&flag(&[1.0]), 0.5).is_empty());
    }

    #[test]
    fn one_transition_is_reported_where_it_lands() {
        // 0 0 0 1 1 1: the change is seen at j = 3 and frame 4 agrees with it.
        assert_eq!(
            transition_indices(&flag(&[0., 0., 0., 1., 1., 1.]), 0.5),
            vec![3]
        );
        // Release: 1 -> 0.
        assert_eq!(transition_indices(&flag(&[1., 1., 0., 0.]), 0.5), vec![2]);
    }

    #[test]
    fn several_transitions() {
        let t = flag(&[0., 0., 1., 1., 1., 0., 0., 0., 1., 1.]);
        assert_eq!(transition_indices(&t, 0.5), vec![2, 5, 8]);
    }

    #[test]
    fn a_transition_waits_for_stability() {
        // 0 1 0 0: changes at 1 (unstable: frame 2 differs), flag stays up, at 2 it changes
        // back and frame 3 agrees: one keypoint at 2.
        assert_eq!(transition_indices(&flag(&[0., 1., 0., 0.]), 0.5), vec![2]);
        // A gradual ramp is reported once, at its first frame within epsilon of the next
        // (0.9, next 1.0), not where it ends.
        let ramp = flag(&[0., 0., 0.3, 0.6, 0.9, 1.0, 1.0]);
        assert_eq!(transition_indices(&ramp, 0.25), vec![4]);
    }

    #[test]
    fn noise_within_epsilon_is_no_keypoint() {
        let t: Vec<[f64; 2]> = (0..50)
            .map(|i| {
                let x = 0.01 * ((i * 7919) % 13) as f64 / 13.0;
                [x, -x]
            })
            .collect();
        assert!(transition_indices(&t, 0.05).is_empty());
    }

    #[test]
    fn change_test_is_strict_and_uses_either_component() {
        // A step of exactly epsilon is not a change.
        assert!(transition_indices(&flag(&[0., 0.5, 0.5]), 0.5).is_empty());
        // q2 alone changes.
        let t = [[0.0, 0.0], [0.0, 1.0], [0.0, 1.0]];
        assert_eq!(transition_indices(&t, 0.5), vec![1]);
        // Stability is strict too: a next frame exactly epsilon away is not stable.
        assert!(transition_indices(&flag(&[0., 1., 1.5]), 0.5).is_empty());
    }

    #[test]
    fn transition_at_the_last_frame_is_no_keypoint() {
        assert!(transition_indices(&flag(&[0., 0., 0., 1.]), 0.5).is_empty());
        // An earlier one still counts.
        assert_eq!(transition_indices(&flag(&[0., 1., 1., 0.]), 0.5), vec![1]);
    }

    #[test]
    fn pinhole_projection() {
        // Camera 2 units behind the world origin along z, rotated 90 degrees about z
        // (x_cam = -y_world, y_cam = x_world), f = 100, principal point (320, 240).
        let t = [
            [0.0, -1.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 2.0],
        ];
        let k = [[100.0, 0.0, 320.0], [0.0, 100.0, 240.0], [0.0, 0.0, 1.0]];
        let pts = [[0.0, 0.0, 0.0], [1.0, 2.0, 2.0], [0.5, -0.5, -1.0]];
        let px = project(&pts, &t, &k);
        // (0,0,0): cam (0, 0, 2) -> centre.
        assert_eq!(px[0], [320.0, 240.0]);
        // (1,2,2): cam (-2, 1, 4) -> (320 - 50, 240 + 25).
        assert!((px[1][0] - 270.0).abs() < 1e-12 && (px[1][1] - 265.0).abs() < 1e-12);
        // (0.5,-0.5,-1): cam (0.5, 0.5, 1) -> (370, 290).
        assert!((px[2][0] - 370.0).abs() < 1e-12 && (px[2][1] - 290.0).abs() < 1e-12);
        // On the camera plane: not finite.
        let bad = project(&[[0.0, 0.0, -2.0]], &t, &k);
        assert!(!bad[0][0].is_finite());
    }

    #[test]
    fn orthographic_reproduces_the_2d_camera() {
        // PushT's top camera at 96 x 96: u = x * 96 / 512, whatever the height.
        let m = world_to_pixel([256.0, 256.0], 512.0, 96, 96);
        assert_eq!(m[0][2], 0.0);
        assert_eq!(m[0][0], 96.0 / 512.0);
        let (ext, k) = orthographic(m);
        let px = project(&[[256.0, 128.0, 0.0], [0.0, 512.0, 30.0]], &ext, &k);
        assert_eq!(px, vec![[48.0, 24.0], [0.0, 96.0]]);
        // The wrist camera of a frame: the agent at the image centre, 128 units across.
        let m = world_to_pixel([100.0, 300.0], 128.0, 48, 48);
        let (ext, k) = orthographic(m);
        let px = project(&[[100.0, 300.0, 0.0], [132.0, 284.0, 0.0]], &ext, &k);
        assert_eq!(px, vec![[24.0, 24.0], [36.0, 18.0]]);
    }

    #[test]
    fn keypoint_target_pads_and_masks() {
        let (t, v) = keypoint_target(&[[1.0, 2.0], [3.0, 4.0]]);
        assert_eq!(t, [1.0, 2.0, 3.0, 4.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(v, [1.0, 1.0, 0.0, 0.0]);
        let many: Vec<[f64; 2]> = (0..6).map(|i| [i as f64, -(i as f64)]).collect();
        let (t, v) = keypoint_target(&many);
        assert_eq!(t, [0.0, -0.0, 1.0, -1.0, 2.0, -2.0, 3.0, -3.0]);
        assert_eq!(v, [1.0; 4]);
        let (t, v) = keypoint_target(&[[f64::NAN, 1.0], [5.0, 6.0]]);
        assert_eq!(t, [0.0, 0.0, 5.0, 6.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(v, [0.0, 1.0, 0.0, 0.0]);
        assert_eq!(keypoint_target(&[]), ([0.0; 8], [0.0; 4]));
    }

    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let got = f64::from(exp_nonpositive(x));
            let want = f64::from(x).exp();
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert!(exp_nonpositive(-1000.0) < 1e-37);
        assert!(exp_nonpositive(f32::NEG_INFINITY) < 1e-37);
    }

    /// Smooth features: Gaussian bumps of width `s` on a grid of centres (spacing `gap`),
    /// evaluated at `(x - shift.0, y - shift.1)`, unit norm per pixel. The correlation of
    /// two pixels depends (away from the grid's edge) only on their distance and peaks at 0.
    fn bumps(h: usize, w: usize, shift: (f64, f64)) -> (Vec<f32>, usize) {
        let (s, gap, margin) = (2.5f64, 1.5f64, 8.0f64);
        let cx: Vec<f64> = (0..)
            .map(|i| -margin + i as f64 * gap)
            .take_while(|&c| c <= w as f64 + margin)
            .collect();
        let cy: Vec<f64> = (0..)
            .map(|i| -margin + i as f64 * gap)
            .take_while(|&c| c <= h as f64 + margin)
            .collect();
        let d = cx.len() * cy.len();
        let mut f = Vec::with_capacity(h * w * d);
        for i in 0..h {
            for j in 0..w {
                let (x, y) = (j as f64 + 0.5 - shift.0, i as f64 + 0.5 - shift.1);
                let start = f.len();
                for &c in &cy {
                    for &b in &cx {
                        let r2 = (x - b).powi(2) + (y - c).powi(2);
                        f.push((-r2 / (2.0 * s * s)).exp() as f32);
                    }
                }
                let norm = f[start..].iter().map(|v| v * v).sum::<f32>().sqrt();
                f[start..].iter_mut().for_each(|v| *v /= norm);
            }
        }
        (f, d)
    }

    fn interior_mean(flow: &[f32], h: usize, w: usize, border: usize) -> (f64, f64, f64) {
        let (mut su, mut sv, mut worst, mut n) = (0.0, 0.0, 0.0f64, 0.0);
        for i in border..h - border {
            for j in border..w - border {
                let (u, v) = (flow[2 * (i * w + j)], flow[2 * (i * w + j) + 1]);
                su += f64::from(u);
                sv += f64::from(v);
                worst = worst.max(f64::from(u).abs().max(f64::from(v).abs()));
                n += 1.0;
            }
        }
        (su / n, sv / n, worst)
    }

    #[test]
    fn global_matching_recovers_a_subpixel_shift() {
        let (h, w) = (24, 28);
        let (f1, d) = bumps(h, w, (0.0, 0.0));
        // f2 at q equals f1 at q - (0.4, -0.3): pixel p of frame 1 is at p + (0.4, -0.3).
        let (f2, _) = bumps(h, w, (0.4, -0.3));
        // Logit range: correlations in [0, 1] spread over 1 / (sqrt(d) T) = 40.
        let temperature = 1.0 / (40.0 * (d as f32).sqrt());
        let flow = global_matching_flow(&f1, &f2, h, w, d, temperature);
        let (u, v, _) = interior_mean(&flow, h, w, 5);
        assert!((u - 0.4).abs() < 0.1, "mean du {u}");
        assert!((v + 0.3).abs() < 0.1, "mean dv {v}");
        // Every interior pixel, not only the mean, is close.
        for i in 5..h - 5 {
            for j in 5..w - 5 {
                let (du, dv) = (flow[2 * (i * w + j)], flow[2 * (i * w + j) + 1]);
                assert!(
                    (du - 0.4).abs() < 0.1 && (dv + 0.3).abs() < 0.1,
                    "pixel ({i}, {j}): ({du}, {dv})"
                );
            }
        }
        // The same maps give no flow, and a large shift is found as well.
        let still = global_matching_flow(&f1, &f1, h, w, d, temperature);
        let (u, v, worst) = interior_mean(&still, h, w, 5);
        assert!(
            u.abs() < 0.02 && v.abs() < 0.02 && worst < 0.05,
            "{u} {v} {worst}"
        );
        let (f3, _) = bumps(h, w, (-3.0, 2.0));
        let far = global_matching_flow(&f1, &f3, h, w, d, temperature);
        let (u, v, _) = interior_mean(&far, h, w, 6);
        assert!((u + 3.0).abs() < 0.1 && (v - 2.0).abs() < 0.1, "{u} {v}");
    }

    #[test]
    fn global_matching_is_the_plain_formula() {
        // A small case against a direct evaluation of eqs. (1)-(4) in f64.
        let (h, w, d) = (3, 5, 3);
        let f1: Vec<f32> = (0..h * w * d)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 4.0)
            .collect();
        let f2: Vec<f32> = (0..h * w * d)
            .map(|i| ((i * 53 % 13) as f32 - 6.0) / 5.0)
            .collect();
        let temp = 0.7f32;
        let got = global_matching_flow(&f1, &f2, h, w, d, temp);
        let n = h * w;
        for p in 0..n {
            let c: Vec<f64> = (0..n)
                .map(|q| {
                    (0..d)
                        .map(|k| f64::from(f1[p * d + k]) * f64::from(f2[q * d + k]))
                        .sum::<f64>()
                        / (d as f64).sqrt()
                        / f64::from(temp)
                })
                .collect();
            let m = c.iter().copied().fold(f64::MIN, f64::max);
            let e: Vec<f64> = c.iter().map(|x| (x - m).exp()).collect();
            let z: f64 = e.iter().sum();
            let gx: f64 = e
                .iter()
                .enumerate()
                .map(|(q, e)| e * ((q % w) as f64 + 0.5))
                .sum::<f64>()
                / z;
            let gy: f64 = e
                .iter()
                .enumerate()
                .map(|(q, e)| e * ((q / w) as f64 + 0.5))
                .sum::<f64>()
                / z;
            let (u, v) = (gx - ((p % w) as f64 + 0.5), gy - ((p / w) as f64 + 0.5));
            assert!(
                (f64::from(got[2 * p]) - u).abs() < 1e-4,
                "p {p}: {} vs {u}",
                got[2 * p]
            );
            assert!((f64::from(got[2 * p + 1]) - v).abs() < 1e-4, "p {p}");
        }
        // Huge logits stay finite (the maximum is subtracted).
        let big = global_matching_flow(&f1, &f2, h, w, d, 1e-6);
        assert!(big.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn patch_features_are_normalised_and_edge_replicated() {
        let (h, w) = (4, 5);
        let rgb: Vec<u8> = (0..h * w * 3).map(|i| (i * 29 % 251) as u8).collect();
        let (f, d) = patch_features(&rgb, h, w, 1);
        assert_eq!(d, 27);
        assert_eq!(f.len(), h * w * d);
        for feat in f.chunks_exact(d) {
            let mean: f32 = feat.iter().sum::<f32>() / d as f32;
            let norm: f32 = feat.iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!(mean.abs() < 1e-6 && (norm - 1.0).abs() < 1e-5);
        }
        // Corner pixel (0, 0): its patch's first row is row 0 repeated (row -1 replicated),
        // its first column column 0 repeated. Compare raw orderings through a helper that
        // builds the patch directly.
        let raw = |i: usize, j: usize| -> Vec<f32> {
            let mut v = Vec::new();
            for di in -1i64..=1 {
                for dj in -1i64..=1 {
                    let y = (i as i64 + di).clamp(0, h as i64 - 1) as usize;
                    let x = (j as i64 + dj).clamp(0, w as i64 - 1) as usize;
                    v.extend(
                        rgb[(y * w + x) * 3..][..3]
                            .iter()
                            .map(|&c| f32::from(c) / 255.0),
                    );
                }
            }
            let m = v.iter().sum::<f32>() / v.len() as f32;
            v.iter_mut().for_each(|x| *x -= m);
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.iter().map(|x| x / n).collect()
        };
        for (i, j) in [(0, 0), (3, 4), (1, 2), (0, 4)] {
            let want = raw(i, j);
            let got = &f[(i * w + j) * d..][..d];
            for (a, b) in got.iter().zip(&want) {
                assert!((a - b).abs() < 1e-6, "pixel ({i}, {j})");
            }
        }
        // A white image has no features; a uniformly coloured one does (colour vs grey).
        let (f, _) = patch_features(&[255; 2 * 2 * 3], 2, 2, 1);
        assert!(f.iter().all(|&x| x == 0.0));
        let blue: Vec<u8> = [65u8, 105, 225].repeat(4);
        let (f, d) = patch_features(&blue, 2, 2, 2);
        assert_eq!(d, 75);
        let norm: f32 = f[..d].iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5);
    }

    #[test]
    fn endpoint_error_is_the_mean_distance() {
        let pred = [0.0, 0.0, 3.0, 4.0, 1.0, 1.0];
        let truth = [0.0, 0.0, 0.0, 0.0, 1.0, 2.0];
        assert!((endpoint_error(&pred, &truth, None) - 2.0).abs() < 1e-12);
        assert!((endpoint_error(&pred, &truth, Some(&[0, 1, 1])) - 3.0).abs() < 1e-12);
        assert!(endpoint_error(&pred, &truth, Some(&[0, 0, 0])).is_nan());
    }

    #[test]
    fn aux_gt_names() {
        for t in AuxGt::ALL {
            assert_eq!(t.name().parse::<AuxGt>().unwrap(), t);
        }
        assert!("depth".parse::<AuxGt>().is_err());
    }
}
