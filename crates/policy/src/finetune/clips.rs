//! Clips of a store's episodes with seed 001's labels: every frame of one camera in memory,
//! the episodes' state-change frames, and the hand and object boxes of every frame.

use super::FinetuneConfig;
use crate::zoo::Preprocess;
use anyhow::{Result, bail};
use manirep_data::annotate::{ClipLabel, HAND, OBJECT, STATE_CHANGE};
use manirep_data::keys::CameraArray;
use manirep_data::loader::crop_to_planar;
use manirep_data::sampler::split_episodes;
use manirep_data::store::{EpisodeStore, Values};
use manirep_nn::detection::Target;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::ops::Range;

/// A clip: episode and first frame (episode-relative).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Clip {
    pub episode: usize,
    pub start: usize,
}

/// One camera's frames and the labels of a store.
pub struct Clips {
    pixels: Vec<u8>,
    hw: [usize; 2],
    episodes: Vec<Range<usize>>,
    transitions: Vec<Vec<usize>>,
    boxes: Vec<f32>,
    valid: Vec<f32>,
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    /// The training clips with a state change and those without.
    train_clips: (Vec<Clip>, Vec<Clip>),
}

/// A batch of clips as the encoder reads them.
pub struct ClipBatch {
    /// Preprocessed frames, clip by clip, (B * T, 3, H, W).
    pub pixels: Vec<f32>,
    pub shape: [usize; 4],
    pub frames: usize,
    pub labels: Vec<ClipLabel>,
    /// The key frame's boxes of each clip.
    pub targets: Vec<Vec<Target>>,
}

impl Clips {
    /// The frames of `cfg.camera` and the labels `manirep annotate --aux tfd` wrote; a
    /// missing key is an error naming the store and the command that adds it.
    pub fn load(store: &EpisodeStore, cfg: &FinetuneConfig) -> Result<Self> {
        let path = store.path().display();
        let cam = manirep_data::keys::camera_name(&cfg.camera);
        let image = CameraArray::Image.key(cam);
        let (boxes_key, valid_key) = (
            CameraArray::Boxes.key(cam),
            CameraArray::BoxesValid.key(cam),
        );
        for k in [&image, &boxes_key, &valid_key, &STATE_CHANGE.to_string()] {
            if store.key(k).is_none() {
                bail!("store {path}: no key '{k}'; run `manirep annotate {path} --aux tfd`");
            }
        }
        let info = store.key(&image).expect("checked");
        let hw = [info.shape[1], info.shape[2]];
        let n = store.num_frames();
        let Values::U8(pixels) = store.read(&image, 0..n)?.values else {
            bail!("store {path}: '{image}' is not u8 frames");
        };
        let Values::U8(flags) = store.read(STATE_CHANGE, 0..n)?.values else {
            bail!("store {path}: '{STATE_CHANGE}' is not u8 flags");
        };
        let boxes = store.read_f32(&boxes_key, 0..n)?.1;
        let valid = store.read_f32(&valid_key, 0..n)?.1;
        if let Some(i) = boxes.iter().position(|v| !v.is_finite()) {
            bail!(
                "store {path}: '{boxes_key}' has a non-finite value at frame {}",
                i / 8
            );
        }
        let episodes: Vec<Range<usize>> = (0..store.num_episodes())
            .map(|e| store.episode_range(e))
            .collect();
        let transitions = episodes
            .iter()
            .map(|r| (0..r.len()).filter(|&t| flags[r.start + t] != 0).collect())
            .collect();
        let (train, val) = split_episodes(episodes.len(), cfg.val_ratio, cfg.seed, None);
        if val.is_empty() || train.is_empty() {
            bail!(
                "store {path}: fine-tuning needs at least two episodes and val_ratio > 0 (one held out)"
            );
        }
        let mut clips = Self {
            pixels,
            hw,
            episodes,
            transitions,
            boxes,
            valid,
            train,
            val,
            train_clips: Default::default(),
        };
        clips.train_clips = clips.starts(&clips.train, cfg);
        let held = clips.starts(&clips.val, cfg);
        if held.0.is_empty() && held.1.is_empty() {
            bail!(
                "store {path}: no held-out episode is long enough for a clip of {} frames (stride {})",
                cfg.frames,
                cfg.stride
            );
        }
        let (pos, neg) = &clips.train_clips;
        if pos.is_empty() || neg.is_empty() {
            bail!(
                "store {path}: the training episodes have {} clips of {} frames (stride {}) with a state change and {} without; both kinds are needed",
                pos.len(),
                cfg.frames,
                cfg.stride,
                neg.len()
            );
        }
        Ok(clips)
    }

    /// Frames per stored image, (h, w).
    pub fn hw(&self) -> [usize; 2] {
        self.hw
    }

    /// The state-change frames of episode `e`, episode-relative.
    pub fn transitions(&self, e: usize) -> &[usize] {
        &self.transitions[e]
    }

    /// A clip's labels.
    pub fn label(&self, c: Clip, cfg: &FinetuneConfig) -> ClipLabel {
        ClipLabel::of(
            &self.transitions[c.episode],
            c.start,
            cfg.frames,
            cfg.stride,
        )
    }

    /// Every clip of `episodes` with a state change, and every one without.
    pub fn starts(&self, episodes: &[usize], cfg: &FinetuneConfig) -> (Vec<Clip>, Vec<Clip>) {
        let span = (cfg.frames - 1) * cfg.stride + 1;
        let (mut pos, mut neg) = (Vec::new(), Vec::new());
        for &e in episodes {
            for start in 0..(self.episodes[e].len() + 1).saturating_sub(span) {
                let c = Clip { episode: e, start };
                if self.label(c, cfg).changed {
                    pos.push(c);
                } else {
                    neg.push(c);
                }
            }
        }
        (pos, neg)
    }

    /// The training clips of step `step`: each with a state change with probability
    /// `positive_ratio`; drawn from the seed and the step alone, so a resumed run draws what
    /// the uninterrupted one would.
    pub fn sample(&self, cfg: &FinetuneConfig, step: usize) -> Vec<Clip> {
        let (pos, neg) = &self.train_clips;
        let mut rng =
            ChaCha8Rng::seed_from_u64(cfg.seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        (0..cfg.batch)
            .map(|_| {
                let from = if rng.random_bool(cfg.positive_ratio) {
                    pos
                } else {
                    neg
                };
                from[rng.random_range(0..from.len())]
            })
            .collect()
    }

    /// Up to `count` held-out clips, half of them with a state change where there are
    /// enough, spread evenly over the candidates: the same set for every evaluation.
    pub fn eval_set(&self, cfg: &FinetuneConfig, count: usize) -> Vec<Clip> {
        let (pos, neg) = self.starts(&self.val, cfg);
        let half = (count / 2)
            .min(pos.len())
            .max(usize::from(count > 0 && !pos.is_empty()));
        let rest = (count - half.min(count)).min(neg.len());
        let spread =
            |v: &[Clip], k: usize| -> Vec<Clip> { (0..k).map(|i| v[i * v.len() / k]).collect() };
        let mut set = spread(&pos, half.min(count));
        set.extend(spread(&neg, rest));
        set
    }

    /// The key frame's boxes of a clip (absolute frame `frame`).
    fn targets(&self, frame: usize) -> Vec<Target> {
        [HAND, OBJECT]
            .into_iter()
            .filter(|&k| self.valid[frame * 2 + k] > 0.5)
            .map(|k| {
                let b = &self.boxes[(frame * 2 + k) * 4..(frame * 2 + k + 1) * 4];
                Target {
                    class: k,
                    bbox: [b[0], b[1], b[2], b[3]],
                }
            })
            .collect()
    }

    /// The absolute index of clip frame `i`.
    pub fn frame(&self, c: Clip, i: usize, cfg: &FinetuneConfig) -> usize {
        self.episodes[c.episode].start + c.start + i * cfg.stride
    }

    /// The key frame's ground-truth boxes of a clip.
    pub fn key_targets(&self, c: Clip, cfg: &FinetuneConfig) -> Vec<Target> {
        self.targets(self.frame(c, self.label(c, cfg).key, cfg))
    }

    /// The clips' frames, preprocessed for the encoder, and their labels.
    pub fn batch(
        &self,
        clips: &[Clip],
        cfg: &FinetuneConfig,
        prep: &Preprocess,
    ) -> Result<ClipBatch> {
        let [h, w] = self.hw;
        let size = h * w * 3;
        let mut planar = Vec::with_capacity(clips.len() * cfg.frames * size);
        for &c in clips {
            for i in 0..cfg.frames {
                let f = self.frame(c, i, cfg);
                crop_to_planar(
                    &self.pixels[f * size..(f + 1) * size],
                    w,
                    0,
                    0,
                    h,
                    w,
                    &mut planar,
                );
            }
        }
        let n = clips.len() * cfg.frames;
        let (pixels, [ih, iw]) = prep.apply(&planar, n, h, w)?;
        Ok(ClipBatch {
            pixels,
            shape: [n, 3, ih, iw],
            frames: cfg.frames,
            labels: clips.iter().map(|&c| self.label(c, cfg)).collect(),
            targets: clips.iter().map(|&c| self.key_targets(c, cfg)).collect(),
        })
    }

    /// The mean box of each class over the training episodes' frames that show it.
    pub fn mean_boxes(&self) -> [[f32; 4]; 2] {
        let mut sum = [[0f64; 4]; 2];
        let mut n = [0f64; 2];
        for &e in &self.train {
            for f in self.episodes[e].clone() {
                for k in [HAND, OBJECT] {
                    if self.valid[f * 2 + k] > 0.5 {
                        n[k] += 1.0;
                        for (s, &b) in sum[k]
                            .iter_mut()
                            .zip(&self.boxes[(f * 2 + k) * 4..(f * 2 + k + 1) * 4])
                        {
                            *s += f64::from(b);
                        }
                    }
                }
            }
        }
        [0, 1].map(|k| sum[k].map(|s| (s / n[k].max(1.0)) as f32))
    }
}
