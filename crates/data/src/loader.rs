//! In-memory training data and the prefetching batch loader.
//!
//! The loader runs on its own thread and stays `prefetch` batches ahead of the trainer; each
//! batch is a pure function of `(seed, step)`, so a resumed run sees exactly the batches an
//! uninterrupted one would. Images are cropped here (random in training, centred otherwise) and
//! converted to planar f32 in [0, 1], so the trainer receives ready buffers.

use crate::ground_truth::{Cut, FrameTruth, GroundTruth, TruthBatch};
use crate::normalizer::MinMax;
use crate::sampler::{BatchOrder, SequenceSampler};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// All frames of one camera, HWC u8.
#[derive(Clone, Debug)]
pub struct CameraFrames {
    /// Rows per frame.
    pub height: usize,
    /// Columns per frame.
    pub width: usize,
    /// `frames * height * width * 3` bytes.
    pub data: Vec<u8>,
}

impl CameraFrames {
    fn frame(&self, i: usize) -> &[u8] {
        let n = self.height * self.width * 3;
        &self.data[i * n..(i + 1) * n]
    }
}

/// Ground truth of the representation objectives for one camera, every frame, by kind (only
/// what training asks for).
pub type CameraAux = BTreeMap<GroundTruth, FrameTruth>;

/// Training data held in memory, low-dim and actions already normalised.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// Cumulative exclusive episode ends.
    pub episode_ends: Vec<usize>,
    /// One entry per camera.
    pub cameras: Vec<CameraFrames>,
    /// (frames, low_dim_dim), normalised.
    pub low_dim: Vec<f32>,
    /// Width of the low-dim observation.
    pub low_dim_dim: usize,
    /// (frames, action_dim), normalised.
    pub actions: Vec<f32>,
    /// Width of an action.
    pub action_dim: usize,
    /// Auxiliary ground truth per camera (empty when training has no auxiliary task).
    pub aux: Vec<CameraAux>,
}

impl Dataset {
    /// Normalise low-dim (when the policy has any) and actions with the given normalisers
    /// (fitted on training episodes).
    pub fn normalize(&mut self, low_dim: Option<&MinMax>, action: &MinMax) {
        if let Some(n) = low_dim {
            n.normalize(&mut self.low_dim);
        }
        action.normalize(&mut self.actions);
    }

    /// Rows of `values` (width `dim`) that belong to `episodes`.
    pub fn rows_of(&self, values: &[f32], dim: usize, episodes: &[usize]) -> Vec<f32> {
        let mut out = Vec::new();
        for &e in episodes {
            let start = if e == 0 { 0 } else { self.episode_ends[e - 1] };
            out.extend_from_slice(&values[start * dim..self.episode_ends[e] * dim]);
        }
        out
    }
}

/// How batches are cut.
#[derive(Clone, Debug)]
pub struct BatchSpec {
    /// Windows per batch.
    pub batch_size: usize,
    /// Observation frames per window (To).
    pub n_obs_steps: usize,
    /// Crop (height, width) applied to every camera; `None` keeps full frames.
    pub crop: Option<(usize, usize)>,
    /// Random crops (training) or centred crops.
    pub random_crop: bool,
    /// With random crops: one offset per window, shared by its frames, instead of one per
    /// frame. Per-frame offsets are Diffusion Policy's; a shared offset keeps the motion
    /// between a window's frames the scene's own, which is what the flow task learns.
    pub crop_per_window: bool,
}

/// Planar images of one camera for a batch: (n, 3, h, w) in [0, 1].
#[derive(Clone, Debug)]
pub struct ImageBatch {
    /// Images (batch * To).
    pub n: usize,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `n * 3 * height * width` values.
    pub data: Vec<f32>,
}

/// Targets of the representation objectives for one camera of a batch, cut like its images,
/// by kind ([`TruthBatch`]).
pub type AuxBatch = BTreeMap<GroundTruth, TruthBatch>;

/// One training batch.
#[derive(Clone, Debug)]
pub struct Batch {
    /// Training step this batch belongs to.
    pub step: usize,
    /// Windows in the batch.
    pub size: usize,
    /// The sampler's index of each window.
    pub indices: Vec<usize>,
    /// Per camera, the (top, left) crop offset of each of the B * To frames.
    pub crop_offsets: Vec<Vec<(usize, usize)>>,
    /// Per camera, (B * To, 3, h, w).
    pub images: Vec<ImageBatch>,
    /// (B * To, low_dim_dim).
    pub low_dim: Vec<f32>,
    /// (B, horizon, action_dim).
    pub actions: Vec<f32>,
    /// Per camera with auxiliary ground truth, its targets (empty otherwise).
    pub aux: Vec<AuxBatch>,
}

/// Copy an HWC u8 crop into planar f32 in [0, 1].
pub fn crop_to_planar(
    src: &[u8],
    w: usize,
    top: usize,
    left: usize,
    ch: usize,
    cw: usize,
    out: &mut Vec<f32>,
) {
    for c in 0..3 {
        for y in 0..ch {
            let row = (top + y) * w;
            for x in 0..cw {
                out.push(src[(row + left + x) * 3 + c] as f32 / 255.0);
            }
        }
    }
}

/// Build the batch of training step `step`.
pub fn make_batch(
    data: &Dataset,
    sampler: &SequenceSampler,
    order: &mut BatchOrder,
    spec: &BatchSpec,
    seed: u64,
    step: usize,
) -> Batch {
    batch_of(data, sampler, &order.indices(step), spec, seed, step)
}

/// Build the batch of the windows `idx` of `sampler`; `(seed, step)` draws its random crops.
pub fn batch_of(
    data: &Dataset,
    sampler: &SequenceSampler,
    idx: &[usize],
    spec: &BatchSpec,
    seed: u64,
    step: usize,
) -> Batch {
    let to = spec.n_obs_steps;
    let mut rng =
        ChaCha8Rng::seed_from_u64(seed.wrapping_add(0xC0FFEE) ^ (step as u64).rotate_left(17));
    let mut images = Vec::with_capacity(data.cameras.len());
    let mut offsets = Vec::with_capacity(data.cameras.len());
    for cam in &data.cameras {
        let (ch, cw) = spec.crop.unwrap_or((cam.height, cam.width));
        let mut buf = Vec::with_capacity(idx.len() * to * 3 * ch * cw);
        let mut cam_offsets = Vec::with_capacity(idx.len() * to);
        for &i in idx {
            let w = sampler.window(i);
            let mut draw = || {
                if spec.random_crop {
                    (
                        rng.random_range(0..=cam.height - ch),
                        rng.random_range(0..=cam.width - cw),
                    )
                } else {
                    ((cam.height - ch) / 2, (cam.width - cw) / 2)
                }
            };
            let shared = spec.crop_per_window.then(&mut draw);
            for t in 0..to {
                let (top, left) = shared.unwrap_or_else(&mut draw);
                cam_offsets.push((top, left));
                crop_to_planar(
                    cam.frame(w.frame(t)),
                    cam.width,
                    top,
                    left,
                    ch,
                    cw,
                    &mut buf,
                );
            }
        }
        images.push(ImageBatch {
            n: idx.len() * to,
            height: ch,
            width: cw,
            data: buf,
        });
        offsets.push(cam_offsets);
    }
    let aux = data
        .aux
        .iter()
        .zip(&data.cameras)
        .zip(&offsets)
        .map(|((gt, cam), offsets)| {
            let cut = Cut {
                frame: (cam.height, cam.width),
                crop: spec.crop.unwrap_or((cam.height, cam.width)),
                to,
                idx,
                offsets,
                sampler,
            };
            gt.iter()
                .filter_map(|(&kind, truth)| Some((kind, truth.cut(&cut)?)))
                .collect()
        })
        .collect();
    let (s, a) = (data.low_dim_dim, data.action_dim);
    let mut low_dim = Vec::with_capacity(idx.len() * to * s);
    let mut actions = Vec::with_capacity(idx.len() * sampler.horizon * a);
    for &i in idx {
        let w = sampler.window(i);
        for t in 0..to {
            let f = w.frame(t);
            low_dim.extend_from_slice(&data.low_dim[f * s..(f + 1) * s]);
        }
        for t in 0..sampler.horizon {
            let f = w.frame(t);
            actions.extend_from_slice(&data.actions[f * a..(f + 1) * a]);
        }
    }
    Batch {
        step,
        size: idx.len(),
        indices: idx.to_vec(),
        crop_offsets: offsets,
        images,
        low_dim,
        actions,
        aux,
    }
}

/// A background thread producing the batches of consecutive steps.
pub struct Loader {
    rx: Option<Receiver<Batch>>,
    handle: Option<JoinHandle<()>>,
}

impl Loader {
    /// Start producing batches for steps `start_step..`, keeping `prefetch` ready.
    pub fn spawn(
        data: Arc<Dataset>,
        sampler: Arc<SequenceSampler>,
        spec: BatchSpec,
        seed: u64,
        start_step: usize,
        prefetch: usize,
    ) -> Self {
        let (tx, rx): (SyncSender<Batch>, Receiver<Batch>) = sync_channel(prefetch.max(1));
        let handle = std::thread::Builder::new()
            .name("manirep-loader".into())
            .spawn(move || {
                let mut order = BatchOrder::new(seed, sampler.len(), spec.batch_size);
                for step in start_step.. {
                    let b = make_batch(&data, &sampler, &mut order, &spec, seed, step);
                    if tx.send(b).is_err() {
                        break; // the trainer hung up
                    }
                }
            })
            .expect("spawn loader thread");
        Self {
            rx: Some(rx),
            handle: Some(handle),
        }
    }

    /// The next batch, and how long the caller waited for it (zero when the loader is ahead).
    pub fn next_batch(&mut self) -> (Batch, Duration) {
        let t = Instant::now();
        let b = self
            .rx
            .as_ref()
            .expect("loader running")
            .recv()
            .expect("loader thread died");
        (b, t.elapsed())
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        drop(self.rx.take());
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One episode of `frames` 8 x 8 frames whose pixels hold their own coordinates (so a
    /// crop's offset can be read back from it), stored flow (1, 2) everywhere, and keypoints
    /// (4, 4), inside every 4 x 4 crop, and (50, 3), outside all of them.
    fn dataset(frames: usize) -> Dataset {
        let (h, w) = (8, 8);
        let mut data = Vec::new();
        for _ in 0..frames {
            for y in 0..h {
                for x in 0..w {
                    data.extend([y as u8, x as u8, 0]);
                }
            }
        }
        let aux = CameraAux::from([
            (
                GroundTruth::Flow,
                FrameTruth::Motion([1.0, 2.0].repeat(frames * h * w)),
            ),
            (
                GroundTruth::Keypoints,
                FrameTruth::Points {
                    points: [4.0, 4.0, 50.0, 3.0, 4.0, 4.0, 4.0, 4.0].repeat(frames),
                    valid: [1.0, 1.0, 1.0, 0.0].repeat(frames),
                    k: 4,
                },
            ),
        ]);
        Dataset {
            episode_ends: vec![frames],
            cameras: vec![CameraFrames {
                height: h,
                width: w,
                data,
            }],
            low_dim: vec![0.0; frames],
            low_dim_dim: 1,
            actions: vec![0.0; frames],
            action_dim: 1,
            aux: vec![aux],
        }
    }

    fn batch(per_window: bool, step: usize) -> Batch {
        let data = dataset(6);
        let sampler = SequenceSampler::new(&data.episode_ends, &[0], 2, 0, 0);
        let spec = BatchSpec {
            batch_size: 4,
            n_obs_steps: 2,
            crop: Some((4, 4)),
            random_crop: true,
            crop_per_window: per_window,
        };
        let mut order = BatchOrder::new(3, sampler.len(), spec.batch_size);
        make_batch(&data, &sampler, &mut order, &spec, 3, step)
    }

    /// (top, left) of image `n` of a batch, read from its first pixel.
    fn offset(b: &Batch, n: usize) -> (usize, usize) {
        let img = &b.images[0];
        let plane = img.height * img.width;
        let px = |c: usize| (img.data[n * 3 * plane + c * plane] * 255.0).round() as usize;
        (px(0), px(1))
    }

    #[test]
    fn shared_crops_leave_the_stored_flow_and_per_frame_crops_add_their_shift() {
        let mut shifted = 0;
        for step in 0..8 {
            let shared = batch(true, step);
            let flow = &shared.aux[0][&GroundTruth::Flow].values;
            for b in 0..shared.size {
                assert_eq!(offset(&shared, 2 * b), offset(&shared, 2 * b + 1));
                let f = &flow[b * 32..(b + 1) * 32];
                assert!(f[..16].iter().all(|&v| v == 1.0) && f[16..].iter().all(|&v| v == 2.0));
            }
            let own = batch(false, step);
            let flow = &own.aux[0][&GroundTruth::Flow].values;
            for b in 0..own.size {
                let ((t0, l0), (t1, l1)) = (offset(&own, 2 * b), offset(&own, 2 * b + 1));
                let want = [1.0 + l0 as f32 - l1 as f32, 2.0 + t0 as f32 - t1 as f32];
                assert_eq!([flow[b * 32], flow[b * 32 + 16]], want);
                shifted += usize::from((t0, l0) != (t1, l1));
            }
        }
        assert!(shifted > 0, "per-frame crops never differed");
    }

    #[test]
    fn keypoints_outside_the_crop_are_not_supervised() {
        let b = batch(false, 0);
        let valid = b.aux[0][&GroundTruth::Keypoints].valid.as_ref().unwrap();
        for s in 0..b.size {
            // In the crop and valid, outside it, in it, invalid in the store.
            assert_eq!(&valid[s * 4..s * 4 + 4], &[1.0, 0.0, 1.0, 0.0]);
        }
    }
}
