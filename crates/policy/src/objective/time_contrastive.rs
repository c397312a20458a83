//! Time-contrastive learning (R3M's family: representations for manipulation from the
//! temporal structure of demonstrations): the projections of a window's two latest frames are
//! a positive pair, every other window's previous frame in the batch a negative; InfoNCE at
//! temperature 0.1, both directions. Windows come from random episodes and times, so the
//! negatives are frames further apart in time than the positive. With one random crop per
//! frame (`policy.crop_per_window = false`) the two frames of a pair are also differently
//! cropped. Needs no ground truth; its picture shows, for each current frame, the previous
//! frame the head retrieves from the batch.

use super::{HeadSpec, Latents, Objective, Truth, contrast};
use crate::config::AuxConfig;
use manirep_data::Image;
use manirep_data::ground_truth::GroundTruth;
use manirep_nn::decoders::ProjectionHead;
use manirep_nn::{Device, Tensor};

pub struct TimeContrastive;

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
        contrast::loss(now, prev)
    }

    /// The held-out InfoNCE beside that of projections that tell nothing apart (ln B).
    fn held_out((now, prev): &Self::Prediction, truth: &Truth, _: usize) -> (f64, f64) {
        contrast::held_out(now, prev, truth)
    }

    fn picture(
        (now, prev): &Self::Prediction,
        truth: &Truth,
        c: usize,
        count: usize,
    ) -> Vec<(String, Vec<Image>)> {
        vec![
            ("current".into(), truth.pictures(c, 0, count)),
            ("previous".into(), truth.pictures(c, 1, count)),
            (
                "retrieved".into(),
                contrast::retrieved(now, prev, truth, c, 1, count),
            ),
        ]
    }
}
