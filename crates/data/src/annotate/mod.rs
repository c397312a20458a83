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

//! The files: `mask`, `keypoints`, `flow` (the algorithms, on plain buffers) and `store`
//! (planning and writing a store's annotation), `tfd` (seed 001's perceptual-task labels).

mod flow;
mod keypoints;
mod mask;
mod store;
mod tfd;

pub use flow::*;
pub use keypoints::*;
pub use mask::*;
pub use store::*;
pub use tfd::*;

pub use crate::ground_truth::GroundTruth;
use crate::keys::{self, CameraArray};
use std::collections::BTreeSet;
use std::fmt;
use std::path::{Path, PathBuf};

use serde_json::{Map, Value, json};

use crate::store::{DType, EpisodeStore, KeyInfo, StoreError, StoreWriter, Values};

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
    fn ground_truth_names() {
        for t in GroundTruth::ALL {
            assert_eq!(t.name().parse::<GroundTruth>().unwrap(), t);
        }
        assert!("depth".parse::<GroundTruth>().is_err());
    }
}
