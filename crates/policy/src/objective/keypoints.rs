//! Keypoint prediction: the episode's (up to) four gripper-transition keypoints from the
//! current frame, L2 on the valid ones in [-1, 1] crop coordinates (Algorithm 2's keypoints).

use super::picture::with_keypoints;
use super::score::{Loss, held_out};
use super::{HeadSpec, Latents, Objective, Truth};
use crate::config::AuxConfig;
use manirep_data::Image;
use manirep_data::ground_truth::GroundTruth;
use manirep_nn::decoders::{KeypointDecoder, KeypointDecoderConfig, masked_mse};
use manirep_nn::params;
use manirep_nn::{Device, Tensor};

pub struct KeypointPrediction;

const POINTS: usize = 4;

fn validity<'a>(truth: &'a Truth, c: usize) -> &'a [f32] {
    truth
        .of(c, GroundTruth::Keypoints)
        .valid
        .as_deref()
        .expect("points carry their validity")
}

impl Objective for KeypointPrediction {
    const NAME: &'static str = "keypoints";
    const TITLE: &'static str = "Keypoint Prediction";
    const GROUND_TRUTH: Option<GroundTruth> = Some(GroundTruth::Keypoints);
    const RELATIVE_COST: usize = 0;
    type Head = KeypointDecoder;
    /// (B, 4, 2) in [-1, 1] crop coordinates.
    type Prediction = Tensor<3>;

    fn head(spec: &HeadSpec, device: &Device) -> KeypointDecoder {
        KeypointDecoderConfig {
            latent: spec.latent,
            hidden: [128, 64],
        }
        .init(device)
    }

    fn predict(head: &KeypointDecoder, _: &AuxConfig, latents: &Latents, c: usize) -> Tensor<3> {
        head.forward(latents.frame(c, 0))
    }

    fn loss(pred: Tensor<3>, truth: &Truth, c: usize) -> Tensor<1> {
        let b = truth.batch.size;
        let t = truth.tensor(&truth.of(c, GroundTruth::Keypoints).values, [b, POINTS, 2]);
        masked_mse(pred, t, truth.tensor(validity(truth, c), [b, POINTS]))
    }

    fn held_out(pred: &Tensor<3>, truth: &Truth, c: usize) -> (f64, f64) {
        let t = &truth.of(c, GroundTruth::Keypoints).values;
        let w: Vec<f32> = validity(truth, c).iter().flat_map(|&v| [v, v]).collect();
        held_out(&params::to_vec(pred), t, &w, truth.batch.size, Loss::L2)
    }

    fn picture(
        pred: &Tensor<3>,
        truth: &Truth,
        c: usize,
        count: usize,
    ) -> Vec<(String, Vec<Image>)> {
        let p = params::to_vec(pred);
        let (t, v) = (
            &truth.of(c, GroundTruth::Keypoints).values,
            validity(truth, c),
        );
        let marked = |pts: &[f32], color| {
            let frames = truth.pictures(c, 0, count).into_iter().enumerate();
            frames
                .map(|(b, frame)| {
                    let (k, k2) = (b * POINTS, b * POINTS * 2);
                    with_keypoints(frame, &pts[k2..k2 + 2 * POINTS], &v[k..k + POINTS], color)
                })
                .collect()
        };
        vec![
            ("truth".into(), marked(t, [0, 200, 0])),
            ("predicted".into(), marked(&p, [230, 0, 0])),
        ]
    }
}
