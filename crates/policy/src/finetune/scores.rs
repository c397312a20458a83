//! Held-out scores of the three perceptual tasks, beside the trivial predictions they must
//! beat: state-change accuracy against the training clips' majority class, the PNR frame
//! error against a uniform distribution over the clip, detection AP at IoU 0.5 against the
//! training frames' mean box of each class.

use super::{Clip, Clips, FinetuneConfig, Tuned};
use crate::zoo::Preprocess;
use anyhow::Result;
use manirep_data::annotate::{HAND, OBJECT};
use manirep_nn::detection::{Target, iou};
use manirep_nn::tfd::CLASSES;
use manirep_nn::{Device, params};
use serde::Serialize;

/// Scores on a set of held-out clips (a task the run does not train is absent).
#[derive(Clone, Debug, Default, Serialize)]
pub struct HeldOut {
    /// Share of clips whose state change is predicted right.
    pub state_change_accuracy: Option<f64>,
    /// Mean distance, in clip frames, from the predicted PNR frame (the distribution's
    /// mode; for the uniform baseline its expectation) to the labelled one, over the clips
    /// with a change.
    pub pnr_frame_error: Option<f64>,
    /// Average precision at IoU 0.5 of the hand, the object, and their mean.
    pub ap50_hand: Option<f64>,
    pub ap50_object: Option<f64>,
    pub map50: Option<f64>,
}

/// A run's final scores.
#[derive(Clone, Debug, Serialize)]
pub struct Scores {
    pub held_out: HeldOut,
    /// The trivial predictions' scores on the same clips.
    pub baselines: HeldOut,
    pub train_clips_positive: f64,
    pub eval_clips: usize,
    pub frozen_units: usize,
    pub units: usize,
}

/// VOC's all-point average precision of scored detections `(score, is a true positive)` of
/// one class against `truths` ground-truth boxes.
pub fn average_precision(mut detections: Vec<(f32, bool)>, truths: usize) -> f64 {
    if truths == 0 {
        return 0.0;
    }
    detections.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut fp) = (0.0, 0.0);
    let mut curve: Vec<(f64, f64)> = Vec::new();
    for (_, hit) in detections {
        if hit {
            tp += 1.0;
        } else {
            fp += 1.0;
        }
        curve.push((tp / truths as f64, tp / (tp + fp)));
    }
    // Precision made monotone from the right, integrated over recall.
    let mut ap = 0.0;
    let mut best = 0.0f64;
    let mut prev_recall = curve.last().map_or(0.0, |c| c.0);
    for &(recall, precision) in curve.iter().rev() {
        ap += (prev_recall - recall) * best;
        best = best.max(precision);
        prev_recall = recall;
    }
    ap + prev_recall * best
}

/// Detections of one image `(class, score, box)` matched greedily, best score first, to the
/// image's unmatched truths of the class at IoU >= 0.5.
fn mark(dets: &mut [(usize, f32, [f32; 4])], truths: &[Target], out: &mut [Vec<(f32, bool)>; 2]) {
    dets.sort_by(|a, b| b.1.total_cmp(&a.1));
    let mut used = vec![false; truths.len()];
    for &(class, score, bbox) in dets.iter() {
        let hit = truths
            .iter()
            .enumerate()
            .find(|(i, t)| !used[*i] && t.class == class && iou(bbox, t.bbox) >= 0.5);
        if let Some((i, _)) = hit {
            used[i] = true;
        }
        out[class].push((score, hit.is_some()));
    }
}

fn ap_scores(per_class: [Vec<(f32, bool)>; 2], truths: [usize; 2], held: &mut HeldOut) {
    let [hand, object] = per_class;
    let (h, o) = (
        average_precision(hand, truths[HAND]),
        average_precision(object, truths[OBJECT]),
    );
    held.ap50_hand = Some(h);
    held.ap50_object = Some(o);
    held.map50 = Some((h + o) / 2.0);
}

fn truth_counts(clips: &Clips, set: &[Clip], cfg: &FinetuneConfig) -> [usize; 2] {
    let mut n = [0; 2];
    for &c in set {
        for t in clips.key_targets(c, cfg) {
            n[t.class] += 1;
        }
    }
    n
}

/// The model's scores on held-out clips `set`.
pub fn score(
    model: &Tuned,
    clips: &Clips,
    set: &[Clip],
    cfg: &FinetuneConfig,
    frozen: usize,
    prep: &Preprocess,
    device: &Device,
) -> Result<HeldOut> {
    let (mut right, mut pnr_err, mut positives) = (0usize, 0f64, 0usize);
    let mut dets: [Vec<(f32, bool)>; 2] = Default::default();
    for chunk in set.chunks(cfg.batch) {
        let batch = clips.batch(chunk, cfg, prep)?;
        let out = model.forward(&batch, frozen, device);
        if let (Some(oscc), Some(pnr)) = (&out.oscc, &out.pnr) {
            let (o, p) = (params::to_vec(oscc), params::to_vec(pnr));
            for (i, label) in batch.labels.iter().enumerate() {
                right += usize::from((o[2 * i + 1] > o[2 * i]) == label.changed);
                if label.changed {
                    let row = &p[i * cfg.frames..(i + 1) * cfg.frames];
                    let mode = (0..cfg.frames)
                        .max_by(|&a, &b| row[a].total_cmp(&row[b]))
                        .expect("frames > 0");
                    pnr_err += mode.abs_diff(label.key) as f64;
                    positives += 1;
                }
            }
        }
        if let (Some(logits), Some(boxes)) = (&out.det_logits, &out.det_boxes) {
            let probs = params::to_vec(&manirep_nn::burn::tensor::activation::softmax(
                logits.clone(),
                2,
            ));
            let bx = params::to_vec(boxes);
            let q = logits.dims()[1];
            for (i, truths) in batch.targets.iter().enumerate() {
                // Every query proposes its box for each class, scored by that class's
                // probability (DETR's evaluation keeps the top-scoring proposals).
                let mut mine = Vec::new();
                for j in 0..q {
                    let r = i * q + j;
                    let bbox = [bx[r * 4], bx[r * 4 + 1], bx[r * 4 + 2], bx[r * 4 + 3]];
                    for class in 0..CLASSES {
                        mine.push((class, probs[r * (CLASSES + 1) + class], bbox));
                    }
                }
                mark(&mut mine, truths, &mut dets);
            }
        }
    }
    let mut held = HeldOut::default();
    if cfg.tasks.time() {
        held.state_change_accuracy = Some(right as f64 / set.len().max(1) as f64);
        held.pnr_frame_error = Some(pnr_err / positives.max(1) as f64);
    }
    if cfg.tasks.space() {
        ap_scores(dets, truth_counts(clips, set, cfg), &mut held);
    }
    Ok(held)
}

/// The trivial predictions, fitted on the training episodes.
pub struct Baselines {
    majority_changed: bool,
    mean_boxes: [[f32; 4]; 2],
}

impl Baselines {
    pub fn fit(clips: &Clips, cfg: &FinetuneConfig) -> Self {
        Self {
            majority_changed: cfg.positive_ratio >= 0.5,
            mean_boxes: clips.mean_boxes(),
        }
    }

    /// Their scores on `set`.
    pub fn score(&self, clips: &Clips, set: &[Clip], cfg: &FinetuneConfig) -> HeldOut {
        let mut held = HeldOut::default();
        let labels: Vec<_> = set.iter().map(|&c| clips.label(c, cfg)).collect();
        if cfg.tasks.time() {
            let right = labels
                .iter()
                .filter(|l| l.changed == self.majority_changed)
                .count();
            held.state_change_accuracy = Some(right as f64 / set.len().max(1) as f64);
            let pos: Vec<_> = labels.iter().filter(|l| l.changed).collect();
            let t = cfg.frames;
            let err: f64 = pos
                .iter()
                .map(|l| (0..t).map(|f| f.abs_diff(l.key) as f64).sum::<f64>() / t as f64)
                .sum();
            held.pnr_frame_error = Some(err / pos.len().max(1) as f64);
        }
        if cfg.tasks.space() {
            let mut dets: [Vec<(f32, bool)>; 2] = Default::default();
            for &c in set {
                let mut mine: Vec<_> = (0..CLASSES).map(|k| (k, 1.0, self.mean_boxes[k])).collect();
                mark(&mut mine, &clips.key_targets(c, cfg), &mut dets);
            }
            ap_scores(dets, truth_counts(clips, set, cfg), &mut held);
        }
        held
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn average_precision_of_known_rankings() {
        // Perfect ranking: 1. Two truths, one hit ranked below a miss: recall 0.5 at
        // precision 0.5.
        assert!((average_precision(vec![(0.9, true), (0.8, true)], 2) - 1.0).abs() < 1e-12);
        assert!((average_precision(vec![(0.9, false), (0.8, true)], 2) - 0.25).abs() < 1e-12);
        // Hit, miss, hit of 2 truths: recall 0.5 at precision 1, then 1.0 at 2/3.
        let ap = average_precision(vec![(0.9, true), (0.8, false), (0.7, true)], 2);
        assert!((ap - (0.5 * 1.0 + 0.5 * 2.0 / 3.0)).abs() < 1e-12, "{ap}");
        assert_eq!(average_precision(vec![], 3), 0.0);
    }
}
