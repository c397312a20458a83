//! Optical flow estimation: the flow from the previous observation to the current one, in
//! crop pixels, L2. Decoded from the current latent and its change since the previous frame,
//! [z_t, z_t - z_{t-1}] (or the pair [z_{t-1}, z_t] with `aux.flow_input = "pair"`), so it
//! needs two observations per window and costs no extra encoder pass.

use super::picture::flow_picture;
use super::score::{Loss, held_out_every};
use super::{HeadSpec, Latents, Objective, Truth};
use crate::config::{AuxConfig, FlowInput};
use manirep_data::Image;
use manirep_data::ground_truth::GroundTruth;
use manirep_nn::decoders::{MapDecoder, mse};
use manirep_nn::params;
use manirep_nn::{Device, Tensor};

pub struct OpticalFlow;

impl Objective for OpticalFlow {
    const NAME: &'static str = "flow";
    const TITLE: &'static str = "Optical Flow Estimation";
    const GROUND_TRUTH: Option<GroundTruth> = Some(GroundTruth::Flow);
    const RELATIVE_COST: usize = 2;
    const MIN_OBS_STEPS: usize = 2;
    type Head = MapDecoder;
    /// (B, 2, h, w), pixels.
    type Prediction = Tensor<4>;

    fn head(spec: &HeadSpec, device: &Device) -> MapDecoder {
        spec.map_decoder(2 * spec.latent).init(2, device)
    }

    fn predict(head: &MapDecoder, cfg: &AuxConfig, latents: &Latents, c: usize) -> Tensor<4> {
        let (prev, now) = (latents.frame(c, 1), latents.frame(c, 0));
        let input = match cfg.flow_input {
            FlowInput::Pair => Tensor::cat(vec![prev, now], 1),
            FlowInput::Delta => Tensor::cat(vec![now.clone(), now - prev], 1),
        };
        head.forward(input, latents.hw)
    }

    fn loss(pred: Tensor<4>, truth: &Truth, c: usize) -> Tensor<1> {
        let (b, [h, w]) = (truth.batch.size, truth.hw());
        mse(
            pred,
            truth.tensor(&truth.of(c, GroundTruth::Flow).values, [b, 2, h, w]),
        )
    }

    fn held_out(pred: &Tensor<4>, truth: &Truth, c: usize) -> (f64, f64) {
        let t = &truth.of(c, GroundTruth::Flow).values;
        held_out_every(&params::to_vec(pred), t, truth.batch.size, Loss::L2)
    }

    fn picture(
        pred: &Tensor<4>,
        truth: &Truth,
        c: usize,
        count: usize,
    ) -> Vec<(String, Vec<Image>)> {
        let [h, w] = truth.hw();
        let per = 2 * h * w;
        let p = params::to_vec(pred);
        let t = &truth.of(c, GroundTruth::Flow).values;
        let max = t.iter().fold(0.0f32, |m, x| m.max(x.abs())).max(1e-3);
        let field = |v: &[f32]| {
            (0..count)
                .map(|b| flow_picture(&v[b * per..(b + 1) * per], h, w, max))
                .collect()
        };
        vec![
            ("frame t-1".into(), truth.pictures(c, 1, count)),
            ("frame t".into(), truth.pictures(c, 0, count)),
            (format!("truth |f|<={max:.1}px"), field(t)),
            ("predicted".into(), field(&p)),
        ]
    }
}
