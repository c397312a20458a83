//! Mask extraction: the active object's mask of the current frame, binary cross-entropy on
//! logits (Algorithm 1's masks).

use super::picture::gray;
use super::score::{Loss, held_out_every};
use super::{HeadSpec, Latents, Objective, Truth};
use crate::config::AuxConfig;
use manirep_data::Image;
use manirep_data::ground_truth::GroundTruth;
use manirep_nn::decoders::{MapDecoder, bce_with_logits};
use manirep_nn::params;
use manirep_nn::{Device, Tensor};

pub struct MaskExtraction;

impl Objective for MaskExtraction {
    const NAME: &'static str = "mask";
    const TITLE: &'static str = "Mask Extraction";
    const GROUND_TRUTH: Option<GroundTruth> = Some(GroundTruth::Mask);
    const RELATIVE_COST: usize = 2;
    type Head = MapDecoder;
    /// (B, 1, h, w) logits.
    type Prediction = Tensor<4>;

    fn head(spec: &HeadSpec, device: &Device) -> MapDecoder {
        spec.map_decoder(spec.latent).init(1, device)
    }

    fn predict(head: &MapDecoder, _: &AuxConfig, latents: &Latents, c: usize) -> Tensor<4> {
        head.forward(latents.frame(c, 0), latents.hw)
    }

    fn loss(logits: Tensor<4>, truth: &Truth, c: usize) -> Tensor<1> {
        let (b, [h, w]) = (truth.batch.size, truth.hw());
        let t = &truth.of(c, GroundTruth::Mask).values;
        bce_with_logits(logits, truth.tensor(t, [b, 1, h, w]))
    }

    fn held_out(logits: &Tensor<4>, truth: &Truth, c: usize) -> (f64, f64) {
        let t = &truth.of(c, GroundTruth::Mask).values;
        held_out_every(&params::to_vec(logits), t, truth.batch.size, Loss::Bce)
    }

    fn picture(
        logits: &Tensor<4>,
        truth: &Truth,
        c: usize,
        count: usize,
    ) -> Vec<(String, Vec<Image>)> {
        let [h, w] = truth.hw();
        let hw = h * w;
        let p = params::to_vec(logits);
        let t = &truth.of(c, GroundTruth::Mask).values;
        let sigmoid = |x: &f32| 1.0 / (1.0 + (-x).exp());
        let truth_maps = (0..count).map(|b| gray(&t[b * hw..(b + 1) * hw], h, w));
        let predicted = (0..count).map(|b| {
            let probs: Vec<f32> = p[b * hw..(b + 1) * hw].iter().map(sigmoid).collect();
            gray(&probs, h, w)
        });
        vec![
            ("input".into(), truth.pictures(c, 0, count)),
            ("truth".into(), truth_maps.collect()),
            ("predicted".into(), predicted.collect()),
        ]
    }
}
