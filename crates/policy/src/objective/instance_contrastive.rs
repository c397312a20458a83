//! Instance contrast (SimCLR / MoCo's family, seed 003's discriminative self-supervision): the
//! projections of a frame and of an augmented copy of it (shifted by up to 4 pixels with its
//! edges repeated, brightness and contrast scaled by up to 20 %: [`crate::aux::second_view`])
//! are a positive pair, the batch's other frames negatives; InfoNCE at temperature 0.1, both
//! directions. Needs no ground truth; its picture shows, for each frame, the frame of the batch
//! whose augmented copy the head matches to it.

use super::{HeadSpec, Latents, Objective, Truth, contrast};
use crate::config::AuxConfig;
use manirep_data::Image;
use manirep_data::ground_truth::GroundTruth;
use manirep_nn::decoders::ProjectionHead;
use manirep_nn::{Device, Tensor};

pub struct InstanceContrastive;

impl Objective for InstanceContrastive {
    const NAME: &'static str = "contrastive";
    const TITLE: &'static str = "Instance Contrast";
    const GROUND_TRUTH: Option<GroundTruth> = None;
    const RELATIVE_COST: usize = 1;
    const SECOND_VIEW: bool = true;
    type Head = ProjectionHead;
    /// (frame, augmented copy) projections of the current frames, (B, 64) each.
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
            head.forward(latents.second_frame(c, 0)),
        )
    }

    fn loss((a, b): Self::Prediction, _: &Truth, _: usize) -> Tensor<1> {
        contrast::loss(a, b)
    }

    /// The held-out InfoNCE beside that of projections that tell nothing apart (ln B).
    fn held_out((a, b): &Self::Prediction, truth: &Truth, _: usize) -> (f64, f64) {
        contrast::held_out(a, b, truth)
    }

    fn picture(
        (a, b): &Self::Prediction,
        truth: &Truth,
        c: usize,
        count: usize,
    ) -> Vec<(String, Vec<Image>)> {
        vec![
            ("frame".into(), truth.pictures(c, 0, count)),
            (
                "matched".into(),
                contrast::retrieved(a, b, truth, c, 0, count),
            ),
        ]
    }
}
