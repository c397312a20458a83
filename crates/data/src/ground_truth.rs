//! The ground truth representation objectives train on, by kind: the arrays that hold it in a
//! store, whether a store has it, how training reads it (one camera, every frame) and how a
//! batch's crops cut it. `manirep annotate` writes these kinds; an objective names the kind it
//! needs (none for image reconstruction, which reads the frames themselves).

use crate::keys::CameraArray;
use crate::sampler::SequenceSampler;
use crate::store::{EpisodeStore, Values};
use anyhow::{Result, anyhow, bail};
use std::fmt;
use std::str::FromStr;

/// A kind of per-camera ground truth.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum GroundTruth {
    /// Active-object mask of every frame: `mask_<cam>` uint8 (H, W), or derived at load time
    /// from `ids_<cam>` and the task's `active_ids` (Algorithm 1).
    Mask,
    /// The episode's (up to) four gripper-transition keypoints in each frame's camera:
    /// `keypoints_<cam>` float32 (4, 2) pixels and `keypoints_valid_<cam>` float32 (4)
    /// (Algorithm 2).
    Keypoints,
    /// Optical flow towards the next frame: `flow_<cam>` float32 (H, W, 2), pixels.
    Flow,
}

impl GroundTruth {
    /// Every kind, in the order `annotate` writes them.
    pub const ALL: [GroundTruth; 3] =
        [GroundTruth::Mask, GroundTruth::Keypoints, GroundTruth::Flow];

    /// The lowercase name `manirep annotate --aux` and reports use.
    pub fn name(self) -> &'static str {
        match self {
            GroundTruth::Mask => "mask",
            GroundTruth::Keypoints => "keypoints",
            GroundTruth::Flow => "flow",
        }
    }

    /// The per-camera arrays that hold it.
    pub fn arrays(self) -> &'static [CameraArray] {
        match self {
            GroundTruth::Mask => &[CameraArray::Mask],
            GroundTruth::Keypoints => &[CameraArray::Keypoints, CameraArray::KeypointsValid],
            GroundTruth::Flow => &[CameraArray::Flow],
        }
    }

    /// Whether `store` holds it for some camera, or what training derives it from (instance
    /// ids for masks).
    pub fn present(self, store: &EpisodeStore) -> bool {
        let has = |kind: CameraArray| store.keys().iter().any(|k| kind.matches(&k.name));
        match self {
            GroundTruth::Mask => has(CameraArray::Mask) || has(CameraArray::Ids),
            other => other.arrays().iter().all(|&a| has(a)),
        }
    }

    /// Every frame's ground truth of the camera whose images are `image_key`; an error names
    /// the store, the missing key and the `annotate` command that adds it.
    pub fn load(self, store: &EpisodeStore, image_key: &str) -> Result<FrameTruth> {
        let n = store.num_frames();
        let path = store.path().display();
        let missing = |key: &str| {
            anyhow!(
                "store {path}: no key '{key}' for the auxiliary task; run `manirep annotate STORE --aux {}`",
                self.name()
            )
        };
        let f32s = |key: &str| -> Result<Vec<f32>> {
            if store.key(key).is_none() {
                return Err(missing(key));
            }
            let v = store.read_f32(key, 0..n)?.1;
            first_non_finite(store, key, &v)?;
            Ok(v)
        };
        match self {
            GroundTruth::Mask => {
                let (mk, ik) = (
                    CameraArray::Mask.key_for_image(image_key),
                    CameraArray::Ids.key_for_image(image_key),
                );
                let active = active_ids(store);
                let labels = if store.key(&mk).is_some() {
                    bytes(store, &mk)?
                } else if store.key(&ik).is_some() && !active.is_empty() {
                    bytes(store, &ik)?
                        .iter()
                        .map(|i| active.contains(i) as u8)
                        .collect()
                } else {
                    return Err(missing(&mk));
                };
                Ok(FrameTruth::Labels(labels))
            }
            GroundTruth::Keypoints => {
                let points = f32s(&CameraArray::Keypoints.key_for_image(image_key))?;
                let valid = f32s(&CameraArray::KeypointsValid.key_for_image(image_key))?;
                Ok(FrameTruth::Points {
                    points,
                    valid,
                    k: 4,
                })
            }
            GroundTruth::Flow => Ok(FrameTruth::Motion(f32s(
                &CameraArray::Flow.key_for_image(image_key),
            )?)),
        }
    }
}

impl fmt::Display for GroundTruth {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for GroundTruth {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        GroundTruth::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| format!("unknown ground truth '{s}' (expected mask, keypoints or flow)"))
    }
}

/// The instance ids of the task's active object (`task_info.active_ids`; none if absent).
fn active_ids(store: &EpisodeStore) -> Vec<u8> {
    store
        .attrs()
        .get("task_info")
        .and_then(|i| i.get("active_ids"))
        .and_then(|a| a.as_array())
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_u64().map(|x| x as u8))
                .collect()
        })
        .unwrap_or_default()
}

fn bytes(store: &EpisodeStore, key: &str) -> Result<Vec<u8>> {
    match store.read(key, 0..store.num_frames())?.values {
        Values::U8(v) => Ok(v),
        other => bail!(
            "store {}: key '{key}' is {}, expected uint8",
            store.path().display(),
            other.dtype()
        ),
    }
}

/// An error naming the store, the key and the frame of the first non-finite value.
pub fn first_non_finite(store: &EpisodeStore, key: &str, values: &[f32]) -> Result<()> {
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        let width = values.len() / store.num_frames().max(1);
        bail!(
            "store {}: key '{key}' frame {} holds {} (non-finite)",
            store.path().display(),
            i / width.max(1),
            values[i]
        );
    }
    Ok(())
}

/// One camera's ground truth of one kind, every frame of the store.
#[derive(Clone, Debug)]
pub enum FrameTruth {
    /// A label per pixel, `frames * H * W`, 0 or 1.
    Labels(Vec<u8>),
    /// Up to `k` points per frame in pixels, `frames * k * 2`, and which exist, `frames * k`.
    Points {
        points: Vec<f32>,
        valid: Vec<f32>,
        k: usize,
    },
    /// A displacement per pixel towards the next frame, `frames * H * W * 2`, pixels.
    Motion(Vec<f32>),
}

/// A batch's targets of one kind for one camera, cut like its images. Per-frame kinds are
/// taken at each window's current frame (its last observation); motion at the frame before
/// it, towards the current one.
#[derive(Clone, Debug, Default)]
pub struct TruthBatch {
    /// Labels (B, 1, h, w); points (B, k, 2) in [-1, 1] crop coordinates; motion (B, 2, h, w)
    /// in crop pixels.
    pub values: Vec<f32>,
    /// Points only: (B, k), 1 where the point exists and lies inside the crop.
    pub valid: Option<Vec<f32>>,
}

/// Where a batch's windows and crops lie: the camera's frame size, the windows' sampler
/// indices, each frame's crop offset (`offsets[b * to + t]` = (top, left) of window b's frame
/// t) and the crop size.
pub struct Cut<'a> {
    pub frame: (usize, usize),
    pub crop: (usize, usize),
    pub to: usize,
    pub idx: &'a [usize],
    pub offsets: &'a [(usize, usize)],
    pub sampler: &'a SequenceSampler,
}

impl FrameTruth {
    /// The batch's targets, or none where the window holds too few frames (motion needs two).
    pub fn cut(&self, c: &Cut) -> Option<TruthBatch> {
        let ((h, w), (ch, cw), to) = (c.frame, c.crop, c.to);
        let cur = to - 1;
        let window_frame = |b: usize, t: usize| c.sampler.window(c.idx[b]).frame(t);
        match self {
            FrameTruth::Labels(labels) => {
                let mut buf = Vec::with_capacity(c.idx.len() * ch * cw);
                for b in 0..c.idx.len() {
                    let f = window_frame(b, cur);
                    let (top, left) = c.offsets[b * to + cur];
                    for y in 0..ch {
                        let row = (f * h + top + y) * w + left;
                        buf.extend(labels[row..row + cw].iter().map(|&m| m as f32));
                    }
                }
                Some(TruthBatch {
                    values: buf,
                    valid: None,
                })
            }
            FrameTruth::Points { points, valid, k } => {
                let k = *k;
                let mut pts = Vec::with_capacity(c.idx.len() * k * 2);
                let mut ok = Vec::with_capacity(c.idx.len() * k);
                for b in 0..c.idx.len() {
                    let f = window_frame(b, cur);
                    let (top, left) = c.offsets[b * to + cur];
                    for j in 0..k {
                        let (u, v) = (points[(f * k + j) * 2], points[(f * k + j) * 2 + 1]);
                        let (x, y) = (
                            (u - left as f32) / cw as f32 * 2.0 - 1.0,
                            (v - top as f32) / ch as f32 * 2.0 - 1.0,
                        );
                        pts.extend([x, y]);
                        // A point outside the crop is not in the picture the decoder sees (a
                        // wrist camera's view leaves most of the episode's contacts out).
                        let inside = x.abs() <= 1.0 && y.abs() <= 1.0;
                        ok.push(if inside { valid[f * k + j] } else { 0.0 });
                    }
                }
                Some(TruthBatch {
                    values: pts,
                    valid: Some(ok),
                })
            }
            FrameTruth::Motion(flow) => {
                if to < 2 {
                    return None;
                }
                // The stored flow plus the shift between the two crops. A window padded at the
                // episode start repeats a frame, which then does not move.
                let prev = to - 2;
                let plane = ch * cw;
                let mut buf = vec![0.0; c.idx.len() * 2 * plane];
                for b in 0..c.idx.len() {
                    let (f0, f1) = (window_frame(b, prev), window_frame(b, cur));
                    let (t0, l0) = c.offsets[b * to + prev];
                    let (t1, l1) = c.offsets[b * to + cur];
                    let shift = [l0 as f32 - l1 as f32, t0 as f32 - t1 as f32];
                    let moved = f0 != f1;
                    for y in 0..ch {
                        for x in 0..cw {
                            let src = ((f0 * h + t0 + y) * w + l0 + x) * 2;
                            for d in 0..2 {
                                let f = if moved { flow[src + d] } else { 0.0 };
                                buf[b * 2 * plane + d * plane + y * cw + x] = f + shift[d];
                            }
                        }
                    }
                }
                Some(TruthBatch {
                    values: buf,
                    valid: None,
                })
            }
        }
    }
}
