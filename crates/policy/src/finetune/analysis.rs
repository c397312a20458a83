//! Seed 001 §5's pictures of what fine-tuning changed: Grad-CAM of an encoder's last
//! convolutional feature map (attention rollout for a ViT), and the frames' phase (before or after the episode's first
//! state change) that its t-SNE plots colour by.
//!
//! Grad-CAM needs a target; an encoder alone has no class, so the target is the squared norm
//! of the embedding: the map shows which cells the embedding's magnitude depends on, the same
//! for the base and the fine-tuned encoder.

use crate::zoo::Encoder;
use anyhow::{Result, bail};
use manirep_data::Image;
use manirep_nn::burn::tensor::activation::relu;
use manirep_nn::params;

/// Grad-CAM maps of frames (B, 3, H, W) in [0, 1]: per frame its map (h, w) of the last
/// feature map, scaled to [0, 1], and the frame as the encoder saw it (after its crop and
/// resize, normalisation undone), planar.
pub struct Cams {
    pub maps: Vec<f32>,
    pub map_hw: [usize; 2],
    pub frames: Vec<f32>,
    pub frame_hw: [usize; 2],
}

/// Grad-CAM of `encoder` (opened on an autodiff device) on `b` frames.
pub fn grad_cam(encoder: &Encoder, frames: &[f32], b: usize, h: usize, w: usize) -> Result<Cams> {
    let x = encoder.prepare(frames, b, h, w)?;
    let [_, _, ih, iw] = x.dims();
    let net = encoder.net();
    let (cam, [mh, mw]) = match net.last_map(x.clone()) {
        Some(map) => {
            let map = map.detach().require_grad();
            let e = net.pool_map(map.clone());
            let grads = (e.clone() * e).sum().backward();
            let g = map.grad(&grads).expect("the map is a leaf of the target");
            let [_, c, mh, mw] = map.dims();
            let alpha = g.reshape([b, c, mh * mw]).mean_dim(2).reshape([b, c, 1, 1]);
            let cam = relu((map.detach() * alpha).sum_dim(1)).reshape([b, mh * mw]);
            (cam, [mh, mw])
        }
        None => match net.attention_rollout(x.clone()) {
            Some((rollout, grid)) => (rollout.detach(), grid),
            None => bail!(
                "encoder '{}': neither a convolutional feature map nor attention to show",
                encoder.card.name
            ),
        },
    };
    let mut maps = params::to_vec(&cam);
    for m in maps.chunks_mut(mh * mw) {
        let hi = m.iter().copied().fold(0.0f32, f32::max);
        if hi > 0.0 {
            m.iter_mut().for_each(|v| *v /= hi);
        }
    }
    let p = &encoder.card.preprocess;
    let mut shown = params::to_vec(&x);
    for (i, v) in shown.iter_mut().enumerate() {
        let ch = (i / (ih * iw)) % 3;
        *v = *v * p.std[ch] + p.mean[ch];
    }
    Ok(Cams {
        maps,
        map_hw: [mh, mw],
        frames: shown,
        frame_hw: [ih, iw],
    })
}

/// A blue-to-red colour of `t` in [0, 1].
fn heat(t: f32) -> [f32; 3] {
    let t = t.clamp(0.0, 1.0);
    [
        t.min(0.5) * 2.0,
        1.0 - (2.0 * t - 1.0).abs(),
        (1.0 - t).min(0.5) * 2.0,
    ]
}

impl Cams {
    /// Frame `i` with its map laid over it (bilinear up to the frame, half opacity).
    pub fn overlay(&self, i: usize) -> Image {
        let ([h, w], [mh, mw]) = (self.frame_hw, self.map_hw);
        let frame = &self.frames[i * 3 * h * w..(i + 1) * 3 * h * w];
        let map = &self.maps[i * mh * mw..(i + 1) * mh * mw];
        let sample = |y: usize, x: usize| {
            let fy = ((y as f32 + 0.5) * mh as f32 / h as f32 - 0.5).clamp(0.0, (mh - 1) as f32);
            let fx = ((x as f32 + 0.5) * mw as f32 / w as f32 - 0.5).clamp(0.0, (mw - 1) as f32);
            let (y0, x0) = (fy as usize, fx as usize);
            let (y1, x1) = ((y0 + 1).min(mh - 1), (x0 + 1).min(mw - 1));
            let (ly, lx) = (fy - y0 as f32, fx - x0 as f32);
            let at = |a: usize, b: usize| map[a * mw + b];
            (at(y0, x0) * (1.0 - lx) + at(y0, x1) * lx) * (1.0 - ly)
                + (at(y1, x0) * (1.0 - lx) + at(y1, x1) * lx) * ly
        };
        let data = (0..h * w)
            .flat_map(|k| {
                let c = heat(sample(k / w, k % w));
                [0, 1, 2].map(|ch| {
                    let v = 0.5 * frame[ch * h * w + k].clamp(0.0, 1.0) + 0.5 * c[ch];
                    (v * 255.0).round() as u8
                })
            })
            .collect();
        Image {
            height: h,
            width: w,
            data,
        }
    }

    /// Frame `i` as the encoder saw it.
    pub fn frame(&self, i: usize) -> Image {
        let [h, w] = self.frame_hw;
        crate::objective::picture::rgb(
            &self.frames[i * 3 * h * w..(i + 1) * 3 * h * w],
            h,
            w,
            |x| x,
        )
    }
}

/// Each frame's phase in its episode: `false` before the first state change, `true` from it
/// on (episodes are given by their frame counts; `changes[e]` episode-relative).
pub fn phases(lengths: &[usize], changes: &[Vec<usize>]) -> Vec<bool> {
    lengths
        .iter()
        .zip(changes)
        .flat_map(|(&n, c)| {
            let first = c.first().copied().unwrap_or(n);
            (0..n).map(move |t| t >= first)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_turn_at_the_first_change() {
        let p = phases(&[4, 3], &[vec![2, 3], vec![]]);
        assert_eq!(p, [false, false, true, true, false, false, false]);
    }
}
