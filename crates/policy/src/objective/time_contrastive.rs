//! Time-contrastive learning (R3M's family: representations for manipulation from the
//! temporal structure of demonstrations): the projections of a window's two latest frames are
//! a positive pair, every other window's previous frame in the batch a negative; InfoNCE at
//! temperature 0.1, both directions. Windows come from random episodes and times, so the
//! negatives are frames further apart in time than the positive. With one random crop per
//! frame (`policy.crop_per_window = false`) the two frames of a pair are also differently
//! cropped. Needs no ground truth; its picture shows, for each current frame, the previous
//! frame the head retrieves from the batch.

use super::picture::rgb;
use super::{HeadSpec, Latents, Objective, Truth};
use crate::config::AuxConfig;
use manirep_data::Image;
use manirep_data::ground_truth::GroundTruth;
use manirep_nn::decoders::{ProjectionHead, info_nce};
use manirep_nn::params;
use manirep_nn::{Device, Tensor};

pub struct TimeContrastive;

/// InfoNCE's temperature (SimCLR's and R3M's order of magnitude).
const TEMPERATURE: f64 = 0.1;

impl Objective for TimeContrastive {
    const NAME: &'static str = "time-contrastive";
    const TITLE: &'static str = "Time-Contrastive";
    const GROUND_TRUTH: Option<GroundTruth> = None;
    const RELATIVE_COST: usize = 0;
    const MIN_OBS_STEPS: usize = 2;
    type Head = ProjectionHead;
    /// (current, previous) projections, (B, 64) each.
    type Prediction = (Tensor<2>, Tensor<2>);

    fn head(spec: &HeadSpec, device: &Device) -> ProjectionHead {
        ProjectionHead::new(spec.latent, device)
    }

    fn predict(
        head: &ProjectionHead,
        _: &AuxConfig,
        latents: &Latents,
        c: usize,
    ) -> Self::Prediction {
        (
            head.forward(latents.frame(c, 0)),
            head.forward(latents.frame(c, 1)),
        )
    }

    fn loss((now, prev): Self::Prediction, _: &Truth, _: usize) -> Tensor<1> {
        info_nce(now, prev, TEMPERATURE)
    }

    /// The held-out InfoNCE beside that of projections that tell nothing apart (every
    /// similarity equal: ln B).
    fn held_out((now, prev): &Self::Prediction, truth: &Truth, _: usize) -> (f64, f64) {
        let loss: f32 = info_nce(now.clone(), prev.clone(), TEMPERATURE).into_scalar();
        (loss as f64, (truth.batch.size as f64).ln())
    }

    fn picture(
        (now, prev): &Self::Prediction,
        truth: &Truth,
        c: usize,
        count: usize,
    ) -> Vec<(String, Vec<Image>)> {
        let [h, w] = truth.hw();
        let n = truth.batch.size;
        let sim = params::to_vec(&now.clone().matmul(prev.clone().transpose()));
        let retrieved = (0..count.min(n)).map(|b| {
            let row = &sim[b * n..(b + 1) * n];
            let best = (0..n)
                .max_by(|&i, &j| row[i].total_cmp(&row[j]))
                .unwrap_or(b);
            rgb(truth.frame(c, best, truth.to - 2), h, w, |x| x)
        });
        vec![
            ("current".into(), truth.pictures(c, 0, count)),
            ("previous".into(), truth.pictures(c, 1, count)),
            ("retrieved".into(), retrieved.collect()),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use manirep_nn::TensorData;

    #[test]
    fn info_nce_of_orthogonal_pairs() {
        // Three orthonormal pairs: the positive's logit is 1 / T = 10, the negatives' 0, so
        // each row's cross-entropy is ln(e^10 + 2) - 10 in both directions.
        let device = Device::flex();
        let eye = |n: usize| {
            Tensor::<2>::from_data(
                TensorData::new(
                    (0..n * n)
                        .map(|i| if i % (n + 1) == 0 { 1.0f32 } else { 0.0 })
                        .collect(),
                    [n, n],
                ),
                &device,
            )
        };
        let got: f32 = info_nce(eye(3), eye(3), TEMPERATURE).into_scalar();
        let want = ((10f64).exp() + 2.0).ln() - 10.0;
        assert!((got as f64 - want).abs() < 1e-5, "{got} vs {want}");
        // Swapping two rows of one side makes those pairs negatives: the loss rises.
        let swapped = Tensor::<2>::from_data(
            TensorData::new(vec![0.0f32, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0], [3, 3]),
            &device,
        );
        let worse: f32 = info_nce(eye(3), swapped, TEMPERATURE).into_scalar();
        assert!(worse > 5.0, "{worse}");
    }
}
