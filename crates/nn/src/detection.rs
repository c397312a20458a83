//! DETR's set-prediction loss for the Task Fusion Decoder's detection queries (Carion et al.,
//! ECCV 2020), as seed 001's SCOD task uses it: each ground-truth box is matched to one query
//! by the Hungarian algorithm on a cost of `5 L1 - 2 GIoU - p(class)`; matched queries learn
//! the box's class, its L1 and its generalised IoU, every other query learns "no object"
//! with weight 0.1.
//!
//! Boxes are normalised `(cx, cy, w, h)` in [0, 1]. The assignment is pathfinding's
//! Kuhn-Munkres on integer costs (micro-units).

use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Tensor, TensorData};
use pathfinding::kuhn_munkres::kuhn_munkres_min;
use pathfinding::matrix::Matrix;

use crate::params;

/// DETR's loss and matching weights.
pub const CLASS_WEIGHT: f32 = 1.0;
pub const L1_WEIGHT: f32 = 5.0;
pub const GIOU_WEIGHT: f32 = 2.0;
/// The "no object" class's weight in the classification loss.
pub const NO_OBJECT_WEIGHT: f32 = 0.1;

/// A ground-truth box of one image: its class and normalised `(cx, cy, w, h)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Target {
    pub class: usize,
    pub bbox: [f32; 4],
}

fn corners([cx, cy, w, h]: [f32; 4]) -> [f32; 4] {
    [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0]
}

/// Intersection over union of two boxes.
pub fn iou(a: [f32; 4], b: [f32; 4]) -> f32 {
    let (a, b) = (corners(a), corners(b));
    let inter =
        (a[2].min(b[2]) - a[0].max(b[0])).max(0.0) * (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter;
    if union > 0.0 { inter / union } else { 0.0 }
}

/// Generalised IoU: the IoU less the share of the smallest enclosing box that neither box
/// covers; in [-1, 1].
pub fn giou(a: [f32; 4], b: [f32; 4]) -> f32 {
    let (ca, cb) = (corners(a), corners(b));
    let inter = (ca[2].min(cb[2]) - ca[0].max(cb[0])).max(0.0)
        * (ca[3].min(cb[3]) - ca[1].max(cb[1])).max(0.0);
    let union = a[2] * a[3] + b[2] * b[3] - inter;
    let enclosing = (ca[2].max(cb[2]) - ca[0].min(cb[0])) * (ca[3].max(cb[3]) - ca[1].min(cb[1]));
    let iou = if union > 0.0 { inter / union } else { 0.0 };
    if enclosing > 0.0 {
        iou - (enclosing - union) / enclosing
    } else {
        iou
    }
}

/// GIoU of matching rows of two box tensors (M, 4), differentiable.
pub fn giou_tensor(a: Tensor<2>, b: Tensor<2>) -> Tensor<1> {
    let [m, _] = a.dims();
    let col = |t: &Tensor<2>, i: usize| t.clone().slice([0..m, i..i + 1]).reshape([m]);
    let bounds = |t: &Tensor<2>| {
        let (cx, cy, w, h) = (col(t, 0), col(t, 1), col(t, 2), col(t, 3));
        let (hw, hh) = (w.clone() / 2.0, h.clone() / 2.0);
        (
            cx.clone() - hw.clone(),
            cy.clone() - hh.clone(),
            cx + hw,
            cy + hh,
            w * h,
        )
    };
    let (ax0, ay0, ax1, ay1, area_a) = bounds(&a);
    let (bx0, by0, bx1, by1, area_b) = bounds(&b);
    let iw = (ax1.clone().min_pair(bx1.clone()) - ax0.clone().max_pair(bx0.clone())).clamp_min(0.0);
    let ih = (ay1.clone().min_pair(by1.clone()) - ay0.clone().max_pair(by0.clone())).clamp_min(0.0);
    let inter = iw * ih;
    let union = area_a + area_b - inter.clone();
    let ew = ax1.max_pair(bx1) - ax0.min_pair(bx0);
    let eh = ay1.max_pair(by1) - ay0.min_pair(by0);
    let enclosing = ew * eh;
    let eps = 1e-7;
    let iou = inter / (union.clone() + eps);
    iou - (enclosing.clone() - union) / (enclosing + eps)
}

/// The matching cost of one query's prediction (class probabilities, box) for a target.
pub fn match_cost(probs: &[f32], bbox: [f32; 4], t: &Target) -> f32 {
    let l1: f32 = bbox.iter().zip(t.bbox).map(|(p, q)| (p - q).abs()).sum();
    L1_WEIGHT * l1 - GIOU_WEIGHT * giou(bbox, t.bbox) - CLASS_WEIGHT * probs[t.class]
}

/// The query matched to each target (distinct queries, least total cost), from a cost
/// matrix with one row per target and one column per query (at least as many queries as
/// targets).
pub fn hungarian(cost: &[Vec<f32>]) -> Vec<usize> {
    let Some(first) = cost.first() else {
        return Vec::new();
    };
    let (rows, cols) = (cost.len(), first.len());
    assert!(rows <= cols, "{rows} targets for {cols} queries");
    let micro: Vec<i64> = cost
        .iter()
        .flatten()
        .map(|&c| (f64::from(c) * 1e6).round() as i64)
        .collect();
    let m = Matrix::from_vec(rows, cols, micro).expect("rows of equal length");
    kuhn_munkres_min(&m).1
}

/// The parts of the set loss of a batch, each already weighted.
#[derive(Clone, Debug)]
pub struct SetLoss {
    pub class: Tensor<1>,
    pub l1: Tensor<1>,
    pub giou: Tensor<1>,
}

impl SetLoss {
    pub fn total(&self) -> Tensor<1> {
        self.class.clone() + self.l1.clone() + self.giou.clone()
    }
}

/// DETR's set loss of a batch: `logits` (B, Q, C + 1) with class C "no object", `boxes`
/// (B, Q, 4), `targets[b]` the ground truth of image b. The L1 and GIoU terms are averaged
/// over the batch's targets; the classification term is the weighted mean cross-entropy.
pub fn set_loss(logits: Tensor<3>, boxes: Tensor<3>, targets: &[Vec<Target>]) -> SetLoss {
    let [b, q, k] = logits.dims();
    assert_eq!(targets.len(), b, "one target list per image");
    let device = logits.device();
    let matches = match_batch(&logits, &boxes, targets);
    let no_object = k - 1;
    let mut onehot = vec![0f32; b * q * k];
    let mut weight = vec![NO_OBJECT_WEIGHT; b * q];
    for i in 0..b * q {
        onehot[i * k + no_object] = 1.0;
    }
    let mut select = Vec::new();
    let mut matched = Vec::new();
    for (bi, (ts, m)) in targets.iter().zip(&matches).enumerate() {
        for (t, &query) in ts.iter().zip(m) {
            let row = bi * q + query;
            onehot[row * k + no_object] = 0.0;
            onehot[row * k + t.class] = 1.0;
            weight[row] = 1.0;
            select.push(row);
            matched.extend(t.bbox);
        }
    }
    let host = |v: Vec<f32>, shape: [usize; 2], d: &Device| {
        Tensor::<2>::from_data(TensorData::new(v, shape), d)
    };
    let logp = log_softmax(logits.reshape([b * q, k]), 1);
    let total_weight: f32 = weight.iter().sum();
    let w = host(weight, [b * q, 1], &device);
    let nll = (logp * host(onehot, [b * q, k], &device)).sum_dim(1).neg();
    let class = (nll * w).sum() / total_weight * CLASS_WEIGHT;
    let n = select.len();
    if n == 0 {
        let zero = Tensor::<1>::zeros([1], &device);
        return SetLoss {
            class,
            l1: zero.clone(),
            giou: zero,
        };
    }
    let mut pick = vec![0f32; n * b * q];
    for (i, &row) in select.iter().enumerate() {
        pick[i * b * q + row] = 1.0;
    }
    let pred = host(pick, [n, b * q], &device).matmul(boxes.reshape([b * q, 4]));
    let truth = host(matched, [n, 4], &device);
    let l1 = (pred.clone() - truth.clone()).abs().sum() / n as f32 * L1_WEIGHT;
    let giou = (giou_tensor(pred, truth).neg() + 1.0).sum() / n as f32 * GIOU_WEIGHT;
    SetLoss { class, l1, giou }
}

/// The Hungarian matching of every image of a batch.
pub fn match_batch(
    logits: &Tensor<3>,
    boxes: &Tensor<3>,
    targets: &[Vec<Target>],
) -> Vec<Vec<usize>> {
    let [_, q, k] = logits.dims();
    let probs = params::to_vec(&burn::tensor::activation::softmax(logits.clone(), 2));
    let bx = params::to_vec(boxes);
    targets
        .iter()
        .enumerate()
        .map(|(bi, ts)| {
            let cost: Vec<Vec<f32>> = ts
                .iter()
                .map(|t| {
                    (0..q)
                        .map(|j| {
                            let r = bi * q + j;
                            let bbox = [bx[r * 4], bx[r * 4 + 1], bx[r * 4 + 2], bx[r * 4 + 3]];
                            match_cost(&probs[r * k..(r + 1) * k], bbox, t)
                        })
                        .collect()
                })
                .collect();
            hungarian(&cost)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn brute_force(cost: &[Vec<f32>]) -> f32 {
        fn go(cost: &[Vec<f32>], row: usize, used: &mut Vec<bool>) -> f32 {
            if row == cost.len() {
                return 0.0;
            }
            let mut best = f32::INFINITY;
            for j in 0..used.len() {
                if !used[j] {
                    used[j] = true;
                    best = best.min(cost[row][j] + go(cost, row + 1, used));
                    used[j] = false;
                }
            }
            best
        }
        go(cost, 0, &mut vec![false; cost[0].len()])
    }

    #[test]
    fn hungarian_matches_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for case in 0..300 {
            let rows = 1 + case % 4;
            let cols = rows + rng.random_range(0..4);
            let cost: Vec<Vec<f32>> = (0..rows)
                .map(|_| (0..cols).map(|_| rng.random_range(-3.0..3.0)).collect())
                .collect();
            let a = hungarian(&cost);
            let mut seen = a.clone();
            seen.sort();
            seen.dedup();
            assert_eq!(seen.len(), rows, "distinct queries: {a:?}");
            let total: f32 = a.iter().enumerate().map(|(r, &c)| cost[r][c]).sum();
            assert!(
                (total - brute_force(&cost)).abs() < 1e-4,
                "case {case}: {total} vs {}",
                brute_force(&cost)
            );
        }
    }

    #[test]
    fn giou_of_hand_computed_boxes() {
        // Unit squares offset by half a side: intersection 0.5, union 1.5, enclosing 2.
        let a = [0.5, 0.5, 1.0, 1.0];
        let b = [1.0, 0.5, 1.0, 1.0];
        assert!((iou(a, b) - 1.0 / 3.0).abs() < 1e-6);
        assert!((giou(a, b) - 1.0 / 3.0).abs() < 1e-6);
        // Disjoint: [0,1]^2 and [2,3]x[0,1]: IoU 0, enclosing 3, union 2: GIoU -1/3.
        let c = [2.5, 0.5, 1.0, 1.0];
        assert_eq!(iou(a, c), 0.0);
        assert!((giou(a, c) + 1.0 / 3.0).abs() < 1e-6);
        // Identical boxes: 1; one inside another of 4x its area: 1/4.
        assert!((giou(a, a) - 1.0).abs() < 1e-6);
        assert!((giou([1.0, 1.0, 2.0, 2.0], [1.0, 1.0, 1.0, 1.0]) - 0.25).abs() < 1e-6);
        // The tensor form agrees.
        let device = Device::default();
        let rows = |v: &[[f32; 4]]| {
            let flat: Vec<f32> = v.iter().flatten().copied().collect();
            Tensor::<1>::from_floats(flat.as_slice(), &device).reshape([v.len(), 4])
        };
        let g = params::to_vec(&giou_tensor(rows(&[a, a, a]), rows(&[b, c, a])));
        for (x, y) in g.iter().zip([1.0 / 3.0, -1.0 / 3.0, 1.0]) {
            assert!((x - y).abs() < 1e-5, "{g:?}");
        }
    }

    #[test]
    fn set_loss_is_small_when_the_prediction_is_the_target() {
        let device = Device::default();
        let t = Target {
            class: 1,
            bbox: [0.3, 0.6, 0.2, 0.1],
        };
        // Query 2 predicts the target confidently, the others "no object".
        let mut logits = vec![0f32; 4 * 3];
        let mut boxes = vec![0.5f32; 4 * 4];
        for q in 0..4 {
            logits[q * 3 + 2] = 8.0;
        }
        logits[2 * 3 + 2] = 0.0;
        logits[2 * 3 + 1] = 8.0;
        boxes[8..12].copy_from_slice(&t.bbox);
        let l = Tensor::<1>::from_floats(logits.as_slice(), &device).reshape([1, 4, 3]);
        let b = Tensor::<1>::from_floats(boxes.as_slice(), &device).reshape([1, 4, 4]);
        assert_eq!(match_batch(&l, &b, &[vec![t]]), vec![vec![2]]);
        let loss = set_loss(l, b, &[vec![t]]);
        assert!(params::to_vec(&loss.total())[0] < 1e-2);
    }
}
