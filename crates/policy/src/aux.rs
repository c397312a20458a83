//! Auxiliary-task joint training (seed 000): decoders on the policy's own per-camera encoder
//! latents, their losses (Table III), the joint objective L = w * L_aux + L_action, and the
//! cosine between the two objectives' gradients on the shared encoders.
//!
//! How the encoder sees the frames: exactly as the policy does. A training window holds To
//! observations; every frame goes through the camera's encoder once, and the same latents feed
//! the U-Net's condition and the decoders. Image, mask and keypoints are decoded from the
//! current observation's latent (frame To - 1); optical flow from the current latent and its
//! change since the previous frame, [z_t, z_t - z_{t-1}] (or the pair [z_{t-1}, z_t] with
//! `aux.flow_input = "pair"`), predicting the flow at frame t - 1 towards frame t (so flow
//! needs To >= 2, and costs no extra encoder pass).

use crate::RunConfig;
use crate::class::PolicyNet;
use crate::config::{AuxConfig, AuxTask, AuxWeighting, FlowInput};
use crate::model::{Dims, batch_inputs, step_rng};
use manirep_data::Image;
use manirep_data::keys::camera_name;
use manirep_data::loader::{AuxBatch, Batch};
use manirep_nn::burn;
use manirep_nn::burn::module::Module;
use manirep_nn::decoders::{
    KeypointDecoder, KeypointDecoderConfig, MapDecoder, MapDecoderConfig, UncertaintyWeights,
    bce_with_logits, masked_mse, mse, stages_to,
};
use manirep_nn::params::{self, Named};
use manirep_nn::{Device, Tensor, TensorData};
use std::collections::BTreeMap;

/// Decoders of every auxiliary task, one per camera.
#[derive(Module, Debug)]
pub struct AuxHeads {
    image: Vec<MapDecoder>,
    mask: Vec<MapDecoder>,
    keypoints: Vec<KeypointDecoder>,
    flow: Vec<MapDecoder>,
    /// Learnable log-variances when the losses are uncertainty-weighted (empty otherwise).
    uncertainty: Vec<UncertaintyWeights>,
}

/// The decoders' source grid for a crop: the encoder's feature-map grid, the crop divided by
/// the trunk's stride and rounded up (ResNet-18: 32x, seed 000's 3 x 3 at 84 x 84; the
/// cpu-small trunk: 8x, 5 x 5 at 40 x 40).
pub fn decoder_grid(crop: [usize; 2], downsampling: usize) -> [usize; 2] {
    [
        crop[0].div_ceil(downsampling),
        crop[1].div_ceil(downsampling),
    ]
}

impl AuxHeads {
    /// Decoders for `cfg.tasks`, reading per-camera latents of width `latent` of an encoder
    /// whose trunk downsamples by `downsampling`, predicting `crop`-sized maps.
    pub fn new(
        cfg: &AuxConfig,
        latent: usize,
        downsampling: usize,
        cameras: usize,
        crop: [usize; 2],
        device: &Device,
    ) -> Self {
        let grid = decoder_grid(crop, downsampling);
        let map = |latent: usize| MapDecoderConfig {
            latent,
            channels: cfg.decoder_channels,
            stages: cfg.decoder_stages.unwrap_or_else(|| stages_to(grid, crop)),
            min_channels: cfg.decoder_min_channels,
            grid,
            upsample: Default::default(),
            group_norm: cfg.decoder_group_norm,
        };
        let has = |t| cfg.tasks.contains(&t);
        let per_camera = |on: bool, f: &dyn Fn() -> MapDecoder| {
            if on {
                (0..cameras).map(|_| f()).collect()
            } else {
                Vec::new()
            }
        };
        let image = per_camera(has(AuxTask::Image), &|| map(latent).init(3, device));
        let mask = per_camera(has(AuxTask::Mask), &|| map(latent).init(1, device));
        let keypoints = if has(AuxTask::Keypoints) {
            let k = KeypointDecoderConfig {
                latent,
                hidden: [128, 64],
            };
            (0..cameras).map(|_| k.init(device)).collect()
        } else {
            Vec::new()
        };
        let flow = per_camera(has(AuxTask::Flow), &|| map(2 * latent).init(2, device));
        let uncertainty = match cfg.weighting {
            AuxWeighting::Uncertainty => vec![UncertaintyWeights::new(cfg.tasks.len(), device)],
            AuxWeighting::Sum => Vec::new(),
        };
        Self {
            image,
            mask,
            keypoints,
            flow,
            uncertainty,
        }
    }
}

/// One batch's auxiliary losses.
pub struct AuxLosses {
    /// Per task (in `cfg.tasks` order), the mean over cameras.
    pub tasks: Vec<(AuxTask, Tensor<1>)>,
    /// L_aux: their sum, or the uncertainty-weighted combination.
    pub total: Tensor<1>,
}

/// Per-camera decoder outputs for one batch (for pictures).
pub struct AuxOutputs {
    /// Per camera, (B, 3, h, w) in [-1, 1] space.
    pub image: Vec<Tensor<4>>,
    /// Per camera, (B, 1, h, w) mask logits.
    pub mask: Vec<Tensor<4>>,
    /// Per camera, (B, 4, 2) keypoints in [-1, 1] crop coordinates.
    pub keypoints: Vec<Tensor<3>>,
    /// Per camera, (B, 2, h, w) flow in pixels.
    pub flow: Vec<Tensor<4>>,
}

/// The current (`back = 0`) or previous (`back = 1`) observation's latent of camera `c`:
/// (B, latent) out of the per-frame features (B * To, cameras * latent + low_dim).
fn latent(
    feats: &Tensor<2>,
    c: usize,
    width: usize,
    b: usize,
    to: usize,
    back: usize,
) -> Tensor<2> {
    let n = feats.dims()[0];
    feats
        .clone()
        .slice([0..n, c * width..(c + 1) * width])
        .reshape([b, to, width])
        .slice([0..b, to - 1 - back..to - back, 0..width])
        .reshape([b, width])
}

fn planar(values: &[f32], shape: [usize; 4], device: &Device) -> Tensor<4> {
    Tensor::from_data(TensorData::new(values.to_vec(), shape), device)
}

fn target<'a>(field: &'a Option<Vec<f32>>, what: &str, c: usize) -> &'a [f32] {
    field.as_deref().unwrap_or_else(|| {
        panic!(
            "batch lacks {what} targets for camera {c} (the loader is built from the same config)"
        )
    })
}

/// Run every decoder on the batch's latents.
pub fn decode(
    heads: &AuxHeads,
    flow_input: FlowInput,
    feats: &Tensor<2>,
    width: usize,
    b: usize,
    to: usize,
    hw: [usize; 2],
) -> AuxOutputs {
    let cur = |c| latent(feats, c, width, b, to, 0);
    AuxOutputs {
        image: heads
            .image
            .iter()
            .enumerate()
            .map(|(c, d)| d.forward(cur(c), hw))
            .collect(),
        mask: heads
            .mask
            .iter()
            .enumerate()
            .map(|(c, d)| d.forward(cur(c), hw))
            .collect(),
        keypoints: heads
            .keypoints
            .iter()
            .enumerate()
            .map(|(c, d)| d.forward(cur(c)))
            .collect(),
        flow: heads
            .flow
            .iter()
            .enumerate()
            .map(|(c, d)| {
                let (prev, now) = (latent(feats, c, width, b, to, 1), cur(c));
                let input = match flow_input {
                    FlowInput::Pair => Tensor::cat(vec![prev, now], 1),
                    FlowInput::Delta => Tensor::cat(vec![now.clone(), now - prev], 1),
                };
                d.forward(input, hw)
            })
            .collect(),
    }
}

/// The auxiliary losses of one batch. `images` are the encoder's inputs (B * To, 3, h, w) in
/// [0, 1] per camera, `feats` the per-frame features.
#[allow(clippy::too_many_arguments)]
pub fn aux_losses(
    heads: &AuxHeads,
    cfg: &AuxConfig,
    feats: &Tensor<2>,
    images: &[Tensor<4>],
    batch: &Batch,
    width: usize,
    to: usize,
    device: &Device,
) -> AuxLosses {
    let b = batch.size;
    let [_, _, h, w] = images[0].dims();
    let mut out = decode(heads, cfg.flow_input, feats, width, b, to, [h, w]);
    let targets: &[AuxBatch] = &batch.aux;
    let mean = |v: Vec<Tensor<1>>| {
        let k = v.len() as f32;
        v.into_iter()
            .reduce(|a, x| a + x)
            .expect("at least one camera")
            / k
    };
    let mut tasks = Vec::new();
    for &task in &cfg.tasks {
        let per_camera: Vec<Tensor<1>> = match task {
            AuxTask::Image => std::mem::take(&mut out.image)
                .into_iter()
                .zip(images)
                .map(|(pred, img)| {
                    let cur = img.clone().reshape([b, to, 3, h, w]).slice([
                        0..b,
                        to - 1..to,
                        0..3,
                        0..h,
                        0..w,
                    ]);
                    // The seed reconstructs images normalised to [-1, 1].
                    mse(pred, cur.reshape([b, 3, h, w]) * 2.0 - 1.0)
                })
                .collect(),
            AuxTask::Mask => std::mem::take(&mut out.mask)
                .into_iter()
                .enumerate()
                .map(|(c, logits)| {
                    let t = planar(target(&targets[c].mask, "mask", c), [b, 1, h, w], device);
                    bce_with_logits(logits, t)
                })
                .collect(),
            AuxTask::Keypoints => std::mem::take(&mut out.keypoints)
                .into_iter()
                .enumerate()
                .map(|(c, pred)| {
                    let t = Tensor::<3>::from_data(
                        TensorData::new(
                            target(&targets[c].keypoints, "keypoint", c).to_vec(),
                            [b, 4, 2],
                        ),
                        device,
                    );
                    let valid = Tensor::<2>::from_data(
                        TensorData::new(
                            target(&targets[c].keypoints_valid, "keypoint validity", c).to_vec(),
                            [b, 4],
                        ),
                        device,
                    );
                    masked_mse(pred, t, valid)
                })
                .collect(),
            AuxTask::Flow => std::mem::take(&mut out.flow)
                .into_iter()
                .enumerate()
                .map(|(c, pred)| {
                    let t = planar(target(&targets[c].flow, "flow", c), [b, 2, h, w], device);
                    mse(pred, t)
                })
                .collect(),
        };
        tasks.push((task, mean(per_camera)));
    }
    let losses: Vec<Tensor<1>> = tasks.iter().map(|(_, l)| l.clone()).collect();
    let total = match heads.uncertainty.first() {
        Some(u) => u.combine(losses),
        None => losses
            .into_iter()
            .reduce(|a, x| a + x)
            .expect("at least one task"),
    };
    AuxLosses { tasks, total }
}

/// Cosine similarity and norms of two gradients over the parameters they share (by path).
pub fn gradient_cosine(a: &[Named], b: &[Named]) -> (f64, f64, f64) {
    let values = |g: &[Named]| -> BTreeMap<String, Vec<f32>> {
        g.iter()
            .map(|n| (n.path.clone(), params::to_vec(&n.value)))
            .collect()
    };
    let (va, vb) = (values(a), values(b));
    let sq = |v: &BTreeMap<String, Vec<f32>>| {
        v.values()
            .flatten()
            .map(|&x| x as f64 * x as f64)
            .sum::<f64>()
            .sqrt()
    };
    let dot: f64 = va
        .iter()
        .filter_map(|(path, x)| vb.get(path).map(|y| (x, y)))
        .map(|(x, y)| {
            x.iter()
                .zip(y)
                .map(|(&p, &q)| p as f64 * q as f64)
                .sum::<f64>()
        })
        .sum();
    let (na, nb) = (sq(&va), sq(&vb));
    let cos = if na > 0.0 && nb > 0.0 {
        dot / (na * nb)
    } else {
        0.0
    };
    (cos, na, nb)
}

/// A training step's objective and its parts.
pub struct JointLoss {
    /// L_total = w * L_aux + L_action (L_action alone without auxiliary tasks).
    pub total: Tensor<1>,
    /// L_action's value.
    pub action: f64,
    /// Each auxiliary task's loss value (unweighted).
    pub aux: Vec<(AuxTask, f64)>,
    /// w * L_aux (none without auxiliary tasks).
    pub weighted_aux: Option<Tensor<1>>,
    /// L_action.
    pub action_tensor: Tensor<1>,
}

/// Everything one training step's passes read: the model as it is before the step, and the
/// step's batch. Every pass draws the diffusion noise from the step's own RNG, so recomputing a
/// step gives the same numbers.
pub struct StepPass<'a, M> {
    /// The model before the step.
    pub model: &'a M,
    /// The run's configuration.
    pub cfg: &'a RunConfig,
    /// The step's batch.
    pub batch: &'a Batch,
    /// Network widths.
    pub dims: Dims,
    /// The training device.
    pub device: &'a Device,
}

fn on_encoders(n: &Named) -> bool {
    n.path.starts_with("obs_encoder.")
}

/// (cosine, |grad L_action|, |grad w L_aux|) restricted to the encoders' parameters.
fn encoder_cosine(ga: &[Named], gx: &[Named]) -> (f64, f64, f64) {
    let enc = |g: &[Named]| {
        g.iter()
            .filter(|n| on_encoders(n))
            .cloned()
            .collect::<Vec<_>>()
    };
    gradient_cosine(&enc(ga), &enc(gx))
}

impl<M: PolicyNet> StepPass<'_, M> {
    /// L_total = w * L_aux + L_action of the batch.
    pub fn loss(&self) -> JointLoss {
        let (model, p) = (self.model, &self.cfg.policy);
        let mut rng = step_rng(self.cfg.train.seed, self.batch.step);
        let (images, low_dim) = batch_inputs(self.batch, self.dims, self.device);
        let mut feats = model.features(images.clone(), low_dim);
        if p.encoder.frozen {
            feats = feats.detach();
        }
        let action = model.action_loss(feats.clone(), self.batch, self.cfg, self.dims, &mut rng);
        let action_v = action.clone().into_scalar::<f32>() as f64;
        let Some(heads) = model.aux_heads() else {
            return JointLoss {
                total: action.clone(),
                action: action_v,
                aux: Vec::new(),
                weighted_aux: None,
                action_tensor: action,
            };
        };
        let l = aux_losses(
            heads,
            &self.cfg.aux,
            &feats,
            &images,
            self.batch,
            p.encoder.out_dim,
            p.n_obs_steps,
            self.device,
        );
        let aux = l
            .tasks
            .iter()
            .map(|(t, v)| (*t, v.clone().into_scalar::<f32>() as f64))
            .collect();
        let weighted = l.total * self.cfg.aux.weight as f32;
        JointLoss {
            total: weighted.clone() + action.clone(),
            action: action_v,
            aux,
            weighted_aux: Some(weighted),
            action_tensor: action,
        }
    }

    /// Full-model gradients of L_action (from the forward pass `first`) and of w * L_aux
    /// (from a second pass: a backward pass frees its graph).
    fn separate_gradients(&self, first: JointLoss) -> (Vec<Named>, Vec<Named>) {
        let ga = params::collect_grads(self.model, &first.action_tensor.backward());
        let gx = match self.loss().weighted_aux {
            Some(w) => params::collect_grads(self.model, &w.backward()),
            None => Vec::new(),
        };
        (ga, gx)
    }

    /// The interference measurement, from passes of its own (the step itself is not touched):
    /// (cosine, |grad L_action|, |grad w L_aux|) on the encoders.
    pub fn interference(&self) -> (f64, f64, f64) {
        let (ga, gx) = self.separate_gradients(self.loss());
        encoder_cosine(&ga, &gx)
    }

    /// PCGrad on the encoders: the gradients of L_action (from the step's forward pass
    /// `first`) and of w * L_aux (a second pass), the auxiliary one projected off the action
    /// one on the encoder parameters when they conflict, then added. Also returns the
    /// interference measurement before projection.
    pub fn pcgrad(&self, first: JointLoss) -> (Vec<Named>, (f64, f64, f64)) {
        let (ga, gx) = self.separate_gradients(first);
        let (cos, na, nx) = encoder_cosine(&ga, &gx);
        // g_x <- g_x - (g_x . g_a / |g_a|^2) g_a on the encoders, when g_x . g_a < 0.
        let coef = if cos < 0.0 && na > 0.0 {
            (cos * nx / na) as f32
        } else {
            0.0
        };
        let index: BTreeMap<String, usize> = ga
            .iter()
            .enumerate()
            .map(|(i, n)| (n.path.clone(), i))
            .collect();
        let mut sum = ga;
        for mut x in gx {
            match index.get(&x.path) {
                Some(&i) => {
                    if coef != 0.0 && on_encoders(&x) {
                        x.value = x.value - sum[i].value.clone() * coef;
                    }
                    sum[i].value = sum[i].value.clone() + x.value;
                }
                // Parameters only the auxiliary loss reaches: the decoders.
                None => sum.push(x),
            }
        }
        (sum, (cos, na, nx))
    }
}

/// One planar (C, h, w) slice of a (B, C, h, w) buffer.
fn plane(values: &[f32], k: usize, c: usize, hw: usize) -> &[f32] {
    &values[(k * c) * hw..(k * c + c) * hw]
}

/// An RGB picture from planar values mapped to 0..255 by `f`.
fn picture(h: usize, w: usize, mut f: impl FnMut(usize) -> [u8; 3]) -> Image {
    Image {
        height: h,
        width: w,
        data: (0..h * w).flat_map(&mut f).collect(),
    }
}

fn to_byte(x: f32) -> u8 {
    (x.clamp(0.0, 1.0) * 255.0).round() as u8
}

fn rgb(planar: &[f32], h: usize, w: usize, unit: impl Fn(f32) -> f32) -> Image {
    let hw = h * w;
    picture(h, w, |i| {
        [0, 1, 2].map(|c| to_byte(unit(planar[c * hw + i])))
    })
}

fn gray(values: &[f32], h: usize, w: usize) -> Image {
    picture(h, w, |i| [to_byte(values[i]); 3])
}

fn flow_picture(planar: &[f32], h: usize, w: usize, max: f32) -> Image {
    let hw = h * w;
    picture(h, w, |i| {
        manirep_viz::flow_color(planar[i], planar[hw + i], max)
    })
}

/// Crosses at keypoints given in [-1, 1] crop coordinates (only the valid ones).
fn with_keypoints(mut img: Image, pts: &[f32], valid: &[f32], color: [u8; 3]) -> Image {
    let (h, w) = (img.height as isize, img.width as isize);
    for k in 0..4 {
        if valid[k] < 0.5 {
            continue;
        }
        let u = ((pts[2 * k] + 1.0) / 2.0 * w as f32) as isize;
        let v = ((pts[2 * k + 1] + 1.0) / 2.0 * h as f32) as isize;
        for d in -2..=2isize {
            for (x, y) in [(u + d, v), (u, v + d)] {
                if (0..w).contains(&x) && (0..h).contains(&y) {
                    let i = (y * w + x) as usize * 3;
                    img.data[i..i + 3].copy_from_slice(&color);
                }
            }
        }
    }
    img
}

/// What a checkpoint shows of its auxiliary decoders on the held-out `batch`: ground truth
/// versus prediction for each task on its first `count` windows, one PNG per task and camera
/// in `dir` (`step_<step>_<task>_<camera>.png`), and every task's [`HeldOutScore`] over the
/// whole batch in `step_<step>_scores.json` (also returned).
#[allow(clippy::too_many_arguments)]
pub fn write_checkpoint_report<M: PolicyNet>(
    model: &M,
    cfg: &RunConfig,
    batch: &Batch,
    dims: Dims,
    cameras: &[String],
    count: usize,
    dir: &std::path::Path,
    step: usize,
    device: &Device,
) -> anyhow::Result<Vec<HeldOutScore>> {
    let Some(heads) = model.aux_heads() else {
        return Ok(Vec::new());
    };
    let (images, low_dim) = batch_inputs(batch, dims, device);
    let feats = model.features(images, low_dim);
    let to = cfg.policy.n_obs_steps;
    let (h, w) = (batch.images[0].height, batch.images[0].width);
    let out = decode(
        heads,
        cfg.aux.flow_input,
        &feats,
        cfg.policy.encoder.out_dim,
        batch.size,
        to,
        [h, w],
    );
    let values =
        |t: &Tensor<4>| params::to_vec(&t.clone().reshape([t.dims().iter().product::<usize>()]));
    let hw = h * w;
    let k = count.min(batch.size);
    std::fs::create_dir_all(dir)?;
    let mut scores = Vec::new();
    for (c, cam) in cameras.iter().enumerate() {
        let frames = &batch.images[c].data;
        let frame =
            |b: usize, t: usize| &frames[((b * to + t) * 3) * hw..((b * to + t) * 3 + 3) * hw];
        let input = |b| rgb(frame(b, to - 1), h, w, |x| x);
        let inputs: Vec<Image> = (0..k).map(input).collect();
        for &task in &cfg.aux.tasks {
            let rows: Vec<(String, Vec<Image>)> = match task {
                AuxTask::Image => {
                    let p = values(&out.image[c]);
                    let pred = (0..k)
                        .map(|b| rgb(plane(&p, b, 3, hw), h, w, |x| (x + 1.0) / 2.0))
                        .collect();
                    vec![("truth".into(), inputs.clone()), ("predicted".into(), pred)]
                }
                AuxTask::Mask => {
                    let p = values(&out.mask[c]);
                    let t = batch.aux[c].mask.as_deref().unwrap_or(&[]);
                    let sig = |x: f32| 1.0 / (1.0 + (-x).exp());
                    let pred = (0..k)
                        .map(|b| {
                            gray(
                                &plane(&p, b, 1, hw)
                                    .iter()
                                    .map(|&x| sig(x))
                                    .collect::<Vec<_>>(),
                                h,
                                w,
                            )
                        })
                        .collect();
                    let truth = (0..k).map(|b| gray(plane(t, b, 1, hw), h, w)).collect();
                    vec![
                        ("input".into(), inputs.clone()),
                        ("truth".into(), truth),
                        ("predicted".into(), pred),
                    ]
                }
                AuxTask::Keypoints => {
                    let n = out.keypoints[c].dims().iter().product::<usize>();
                    let p = params::to_vec(&out.keypoints[c].clone().reshape([n]));
                    let a = &batch.aux[c];
                    let (t, v) = (
                        a.keypoints.as_deref().unwrap_or(&[]),
                        a.keypoints_valid.as_deref().unwrap_or(&[]),
                    );
                    let truth = (0..k)
                        .map(|b| {
                            with_keypoints(
                                input(b),
                                &t[b * 8..b * 8 + 8],
                                &v[b * 4..b * 4 + 4],
                                [0, 200, 0],
                            )
                        })
                        .collect();
                    let pred = (0..k)
                        .map(|b| {
                            with_keypoints(
                                input(b),
                                &p[b * 8..b * 8 + 8],
                                &v[b * 4..b * 4 + 4],
                                [230, 0, 0],
                            )
                        })
                        .collect();
                    vec![("truth".into(), truth), ("predicted".into(), pred)]
                }
                AuxTask::Flow => {
                    let p = values(&out.flow[c]);
                    let t = batch.aux[c].flow.as_deref().unwrap_or(&[]);
                    let max = t.chunks(1).fold(0.0f32, |m, x| m.max(x[0].abs())).max(1e-3);
                    let prev = (0..k).map(|b| rgb(frame(b, to - 2), h, w, |x| x)).collect();
                    let truth = (0..k)
                        .map(|b| flow_picture(plane(t, b, 2, hw), h, w, max))
                        .collect();
                    let pred = (0..k)
                        .map(|b| flow_picture(plane(&p, b, 2, hw), h, w, max))
                        .collect();
                    vec![
                        ("frame t-1".into(), prev),
                        ("frame t".into(), inputs.clone()),
                        (format!("truth |f|<={max:.1}px"), truth),
                        ("predicted".into(), pred),
                    ]
                }
            };
            let (loss, constant) = task_score(task, c, &out, batch, to);
            let skill = 1.0 - loss / constant.max(f64::MIN_POSITIVE);
            let title = format!(
                "step {step}  {}  camera {cam}  held-out skill {skill:+.2} ({} windows)",
                task.name(),
                batch.size
            );
            scores.push(HeldOutScore {
                task: task.name().into(),
                camera: cam.clone(),
                loss,
                constant,
                skill,
            });
            let canvas = manirep_viz::grid(&title, &rows, 3);
            let path = dir.join(format!(
                "step_{step:08}_{}_{}.png",
                task.name(),
                camera_name(cam)
            ));
            manirep_viz::write_png(&path, &canvas)?;
        }
    }
    let json = serde_json::to_string_pretty(&scores)?;
    crate::checkpoint::write_atomic(
        &dir.join(format!("step_{step:08}_scores.json")),
        json.as_bytes(),
    )?;
    Ok(scores)
}

/// One auxiliary task's held-out score on one camera: the decoder's loss (Table III's, as in
/// training) beside the loss of the best constant prediction on the same windows, the targets'
/// per-position mean over the batch. `skill = 1 - loss / constant` is above 0 only where the
/// decoder reads its input: one that has learned the dataset's prior alone (a mean image, the
/// usual mask, keypoints on the average spot, zero flow) scores about 0.
#[derive(Clone, Debug, serde::Serialize)]
pub struct HeldOutScore {
    pub task: String,
    pub camera: String,
    pub loss: f64,
    pub constant: f64,
    pub skill: f64,
}

#[derive(Clone, Copy)]
enum Loss {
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
fn held_out(pred: &[f32], target: &[f32], weight: &[f32], n: usize, loss: Loss) -> (f64, f64) {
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

/// Held-out loss and constant-prediction loss of `task` on camera `c` over the whole batch.
fn task_score(task: AuxTask, c: usize, out: &AuxOutputs, batch: &Batch, to: usize) -> (f64, f64) {
    let values =
        |t: Tensor<4>| params::to_vec(&t.clone().reshape([t.dims().iter().product::<usize>()]));
    let n = batch.size;
    // Image reconstruction has no auxiliary targets of its own (the batch may hold none).
    let a = || &batch.aux[c];
    let ones = |len: usize| vec![1.0f32; len];
    match task {
        AuxTask::Image => {
            let img = &batch.images[c];
            let per = 3 * img.height * img.width;
            // The current frame of each window, in the decoder's [-1, 1].
            let t: Vec<f32> = (0..n)
                .flat_map(|b| &img.data[(b * to + to - 1) * per..(b * to + to) * per])
                .map(|&x| x * 2.0 - 1.0)
                .collect();
            let p = values(out.image[c].clone());
            held_out(&p, &t, &ones(t.len()), n, Loss::L2)
        }
        AuxTask::Mask => {
            let t = target(&a().mask, "mask", c);
            held_out(
                &values(out.mask[c].clone()),
                t,
                &ones(t.len()),
                n,
                Loss::Bce,
            )
        }
        AuxTask::Keypoints => {
            let t = target(&a().keypoints, "keypoint", c);
            let valid = target(&a().keypoints_valid, "keypoint validity", c);
            let w: Vec<f32> = valid.iter().flat_map(|&v| [v, v]).collect();
            let k = &out.keypoints[c];
            let p = params::to_vec(&k.clone().reshape([k.dims().iter().product::<usize>()]));
            held_out(&p, t, &w, n, Loss::L2)
        }
        AuxTask::Flow => {
            let t = target(&a().flow, "flow", c);
            held_out(&values(out.flow[c].clone()), t, &ones(t.len()), n, Loss::L2)
        }
    }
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
