//! Held-out scores of an objective: its loss beside the loss of the best constant prediction
//! on the same windows, the targets' per-position mean over the batch. `skill = 1 - loss /
//! constant` is above 0 only where a head reads its input: one that has learned the dataset's
//! prior alone (a mean image, the usual mask, keypoints on the average spot, zero flow)
//! scores about 0.

/// One objective's held-out score on one camera.
#[derive(Clone, Debug, serde::Serialize)]
pub struct HeldOutScore {
    pub task: String,
    pub camera: String,
    pub loss: f64,
    pub constant: f64,
    pub skill: f64,
}

#[derive(Clone, Copy)]
pub enum Loss {
    L2,
    /// Binary cross-entropy on logits.
    Bce,
}

/// Weighted mean loss of `pred` against `target` (`weight` 0 leaves an element out); both hold
/// `n` samples of equal length.
fn mean_loss(pred: &[f32], target: &[f32], weight: &[f32], loss: Loss) -> f64 {
    let (mut sum, mut count) = (0.0f64, 0.0f64);
    for ((&p, &t), &w) in pred.iter().zip(target).zip(weight) {
        if w > 0.0 {
            let (p, t) = (p as f64, t as f64);
            sum += match loss {
                Loss::L2 => (p - t) * (p - t),
                Loss::Bce => p.max(0.0) - p * t + (-p.abs()).exp().ln_1p(),
            };
            count += 1.0;
        }
    }
    sum / count.max(1.0)
}

/// Score `pred` (in the loss's own space: logits for BCE) against the best constant prediction.
pub fn held_out(pred: &[f32], target: &[f32], weight: &[f32], n: usize, loss: Loss) -> (f64, f64) {
    let len = target.len() / n;
    let mut mean = vec![0.0f64; len];
    let mut count = vec![0.0f64; len];
    for (i, (&t, &w)) in target.iter().zip(weight).enumerate() {
        if w > 0.0 {
            mean[i % len] += t as f64;
            count[i % len] += 1.0;
        }
    }
    let constant: Vec<f32> = mean
        .iter()
        .zip(&count)
        .map(|(&m, &c)| {
            let m = m / c.max(1.0);
            match loss {
                Loss::L2 => m as f32,
                // The logit of the mean probability, kept finite where every target agrees.
                Loss::Bce => {
                    let q = m.clamp(1e-4, 1.0 - 1e-4);
                    (q / (1.0 - q)).ln() as f32
                }
            }
        })
        .collect();
    let constant: Vec<f32> = (0..n).flat_map(|_| constant.iter().copied()).collect();
    (
        mean_loss(pred, target, weight, loss),
        mean_loss(&constant, target, weight, loss),
    )
}

/// [`held_out`] with every element weighted.
pub fn held_out_every(pred: &[f32], target: &[f32], n: usize, loss: Loss) -> (f64, f64) {
    held_out(pred, target, &vec![1.0; target.len()], n, loss)
}

#[cfg(test)]
mod tests {
    use super::{Loss, held_out};

    #[test]
    fn the_constant_prediction_scores_zero_skill_and_the_truth_scores_one() {
        // Two samples of three positions; position 2 of sample 1 is left out.
        let t = [1.0, 0.0, 2.0, 3.0, 0.0, 9.0];
        let w = [1.0, 1.0, 1.0, 1.0, 1.0, 0.0];
        let (loss, constant) = held_out(&t, &t, &w, 2, Loss::L2);
        assert_eq!(loss, 0.0);
        // Per-position means 2, 0, 2 (the left-out 9 ignored): errors 1, 0, 0, 1, 0.
        assert!((constant - 2.0 / 5.0).abs() < 1e-12, "{constant}");
        let mean = [2.0, 0.0, 2.0, 2.0, 0.0, 2.0];
        let (loss, constant2) = held_out(&mean, &t, &w, 2, Loss::L2);
        assert!((loss - constant2).abs() < 1e-12);
    }

    #[test]
    fn cross_entropy_against_the_mean_probability() {
        // Position 0: targets 1 and 0 (mean 0.5); position 1: both 1 (constant kept finite).
        let t = [1.0, 1.0, 0.0, 1.0];
        let w = [1.0; 4];
        let logits = [20.0, 20.0, -20.0, 20.0];
        let (loss, constant) = held_out(&logits, &t, &w, 2, Loss::Bce);
        assert!(loss < 1e-8, "{loss}");
        let expected = (2.0 * 2f64.ln() + 2.0 * -(1.0f64 - 1e-4).ln()) / 4.0;
        assert!(
            (constant - expected).abs() < 1e-6,
            "{constant} vs {expected}"
        );
    }
}
