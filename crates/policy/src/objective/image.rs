//! Image reconstruction: the current frame decoded from its latent, L2 on pixels in [-1, 1]
//! (the auxiliary-task paper's normalisation). Needs no ground truth.

use super::picture::rgb;
use super::score::{Loss, held_out_every};
use super::{HeadSpec, Latents, Objective, Truth};
use crate::config::AuxConfig;
use manirep_data::Image;
use manirep_data::ground_truth::GroundTruth;
use manirep_nn::decoders::{MapDecoder, mse};
use manirep_nn::params;
use manirep_nn::{Device, Tensor};

pub struct ImageReconstruction;

impl Objective for ImageReconstruction {
    const NAME: &'static str = "image";
    const TITLE: &'static str = "Image Reconstruction";
    const GROUND_TRUTH: Option<GroundTruth> = None;
    const RELATIVE_COST: usize = 2;
    type Head = MapDecoder;
    /// (B, 3, h, w) in [-1, 1].
    type Prediction = Tensor<4>;

    fn head(spec: &HeadSpec, device: &Device) -> MapDecoder {
        spec.map_decoder(spec.latent).init(3, device)
    }

    fn predict(head: &MapDecoder, _: &AuxConfig, latents: &Latents, c: usize) -> Tensor<4> {
        head.forward(latents.frame(c, 0), latents.hw)
    }

    fn loss(pred: Tensor<4>, truth: &Truth, c: usize) -> Tensor<1> {
        let (b, to, [h, w]) = (truth.batch.size, truth.to, truth.hw());
        let cur = truth.images[c].clone().reshape([b, to, 3, h, w]).slice([
            0..b,
            to - 1..to,
            0..3,
            0..h,
            0..w,
        ]);
        mse(pred, cur.reshape([b, 3, h, w]) * 2.0 - 1.0)
    }

    fn held_out(pred: &Tensor<4>, truth: &Truth, c: usize) -> (f64, f64) {
        let n = truth.batch.size;
        let t: Vec<f32> = (0..n)
            .flat_map(|b| truth.frame(c, b, truth.to - 1))
            .map(|&x| x * 2.0 - 1.0)
            .collect();
        held_out_every(&params::to_vec(pred), &t, n, Loss::L2)
    }

    fn picture(
        pred: &Tensor<4>,
        truth: &Truth,
        c: usize,
        count: usize,
    ) -> Vec<(String, Vec<Image>)> {
        let [h, w] = truth.hw();
        let p = params::to_vec(pred);
        let per = 3 * h * w;
        let predicted =
            (0..count).map(|b| rgb(&p[b * per..(b + 1) * per], h, w, |x| (x + 1.0) / 2.0));
        vec![
            ("truth".into(), truth.pictures(c, 0, count)),
            ("predicted".into(), predicted.collect()),
        ]
    }
}
