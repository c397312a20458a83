//! Windows of consecutive frames for training, with Diffusion Policy's padding.
//!
//! A window covers `horizon` frames; it may start up to `pad_before` frames before an episode
//! and end up to `pad_after` frames after it, the missing frames being copies of the episode's
//! first or last frame. With `pad_before = To - 1` and `pad_after = Ta - 1` every real frame
//! can be the current observation and every executed action is covered.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// One training window: frames `first .. first + horizon`, clamped into `[start, end)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    /// First frame of the episode.
    pub start: usize,
    /// One past the episode's last frame.
    pub end: usize,
    /// Global index of the window's first frame (may precede `start`).
    pub first: isize,
}

impl Window {
    /// Global frame index of window position `t`, with edge padding.
    pub fn frame(&self, t: usize) -> usize {
        let f = self.first + t as isize;
        f.clamp(self.start as isize, self.end as isize - 1) as usize
    }
}

/// Every valid window over a set of episodes.
#[derive(Clone, Debug)]
pub struct SequenceSampler {
    /// Frames per window (the prediction horizon Tp).
    pub horizon: usize,
    windows: Vec<Window>,
}

impl SequenceSampler {
    /// Windows of `horizon` frames over the `episodes` (indices into `episode_ends`).
    pub fn new(
        episode_ends: &[usize],
        episodes: &[usize],
        horizon: usize,
        pad_before: usize,
        pad_after: usize,
    ) -> Self {
        let mut windows = Vec::new();
        for &e in episodes {
            let start = if e == 0 { 0 } else { episode_ends[e - 1] };
            let end = episode_ends[e];
            let len = (end - start) as isize;
            let lo = -(pad_before as isize);
            let hi = len - horizon as isize + pad_after as isize;
            for idx in lo..=hi {
                windows.push(Window {
                    start,
                    end,
                    first: start as isize + idx,
                });
            }
        }
        Self { horizon, windows }
    }

    /// Number of windows.
    pub fn len(&self) -> usize {
        self.windows.len()
    }

    /// Whether there are no windows (episodes too short for the horizon).
    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    /// Window `i`.
    pub fn window(&self, i: usize) -> Window {
        self.windows[i]
    }
}

/// Deterministic batch order: epoch `e` is a permutation seeded by `(seed, e)`, and step `s`
/// takes the next `batch` windows of it. The batch of a step depends only on the seed and the
/// step, which is what makes a resumed run identical to an uninterrupted one.
#[derive(Clone, Debug)]
pub struct BatchOrder {
    seed: u64,
    len: usize,
    batch: usize,
    epoch: Option<(usize, Vec<usize>)>,
}

impl BatchOrder {
    /// Order over `len` windows in batches of `batch`.
    pub fn new(seed: u64, len: usize, batch: usize) -> Self {
        assert!(len > 0 && batch > 0);
        Self {
            seed,
            len,
            batch,
            epoch: None,
        }
    }

    /// Steps per epoch (the last partial batch of an epoch is dropped).
    pub fn steps_per_epoch(&self) -> usize {
        (self.len / self.batch).max(1)
    }

    /// The window indices of training step `step`.
    pub fn indices(&mut self, step: usize) -> Vec<usize> {
        let spe = self.steps_per_epoch();
        let (epoch, within) = (step / spe, step % spe);
        if self.epoch.as_ref().map(|(e, _)| *e) != Some(epoch) {
            let mut perm: Vec<usize> = (0..self.len).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(
                self.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            perm.shuffle(&mut rng);
            self.epoch = Some((epoch, perm));
        }
        let perm = &self.epoch.as_ref().expect("set above").1;
        (0..self.batch)
            .map(|k| perm[(within * self.batch + k) % self.len])
            .collect()
    }
}

/// Split episodes into (train, validation): `val_ratio` of them (at least one when the ratio is
/// positive and there are two or more episodes) chosen at random with `seed`. Then keep only the
/// first `max_train` training episodes, if given (the sample-efficiency study's demo counts).
pub fn split_episodes(
    n: usize,
    val_ratio: f64,
    seed: u64,
    max_train: Option<usize>,
) -> (Vec<usize>, Vec<usize>) {
    let n_val = if val_ratio > 0.0 && n > 1 {
        ((n as f64 * val_ratio).round() as usize).clamp(1, n - 1)
    } else {
        0
    };
    let mut all: Vec<usize> = (0..n).collect();
    all.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    let mut val: Vec<usize> = all[..n_val].to_vec();
    val.sort_unstable();
    let mut train: Vec<usize> = (0..n).filter(|e| !val.contains(e)).collect();
    if let Some(k) = max_train {
        train.truncate(k);
    }
    (train, val)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_pad_like_diffusion_policy() {
        // One episode of 5 frames, horizon 4, To = 2, Ta = 2.
        let s = SequenceSampler::new(&[5], &[0], 4, 1, 1);
        // idx from -1 to 5 - 4 + 1 = 2: four windows.
        assert_eq!(s.len(), 4);
        let w = s.window(0);
        assert_eq!(
            (0..4).map(|t| w.frame(t)).collect::<Vec<_>>(),
            vec![0, 0, 1, 2]
        );
        let w = s.window(3);
        assert_eq!(
            (0..4).map(|t| w.frame(t)).collect::<Vec<_>>(),
            vec![2, 3, 4, 4]
        );
    }

    #[test]
    fn windows_stay_in_their_episode() {
        let s = SequenceSampler::new(&[3, 10], &[1], 4, 1, 3);
        for i in 0..s.len() {
            let w = s.window(i);
            assert!((0..4).all(|t| (3..10).contains(&w.frame(t))));
        }
    }

    #[test]
    fn batch_order_depends_only_on_seed_and_step() {
        let mut a = BatchOrder::new(7, 100, 8);
        let mut b = BatchOrder::new(7, 100, 8);
        let later = a.indices(30);
        assert_eq!(b.indices(30), later);
        assert_ne!(a.indices(0), later);
        let mut c = BatchOrder::new(8, 100, 8);
        assert_ne!(c.indices(30), later);
    }

    #[test]
    fn split_holds_out_and_truncates() {
        let (train, val) = split_episodes(100, 0.02, 1, None);
        assert_eq!(val.len(), 2);
        assert_eq!(train.len(), 98);
        assert!(train.iter().all(|e| !val.contains(e)));
        let (train, _) = split_episodes(100, 0.02, 1, Some(25));
        assert_eq!(train.len(), 25);
    }
}
