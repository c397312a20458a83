//! Joint training with representation objectives (the auxiliary-task paper): the joint
//! objective L = w * L_aux + L_action (L_action times `aux.action_weight`: 0 pretrains the
//! encoder by the tasks alone) on the policy's own per-camera encoder latents, the
//! cosine between the two objectives' gradients on the shared encoders, PCGrad, and what a
//! checkpoint shows of its heads. The objectives themselves are in [`crate::objective`].
//!
//! How the encoder sees the frames: exactly as the policy does. A training window holds To
//! observations; every frame goes through the camera's encoder once, and the same latents feed
//! the action head and the objectives' heads.

use crate::RunConfig;
use crate::class::PolicyNet;
use crate::config::AuxConfig;
use crate::model::{Dims, batch_inputs, step_rng};
use crate::objective::score::HeldOutScore;
use crate::objective::{self, AuxHeads, AuxTask, Latents, Truth};
use manirep_data::keys::camera_name;
use manirep_data::loader::Batch;
use manirep_nn::params::{self, Named};
use manirep_nn::{Device, Tensor, TensorData};
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// One batch's auxiliary losses.
pub struct AuxLosses {
    /// Per task (in `cfg.tasks` order), the mean over cameras.
    pub tasks: Vec<(AuxTask, Tensor<1>)>,
    /// L_aux: their sum, or the uncertainty-weighted combination.
    pub total: Tensor<1>,
}

/// The auxiliary losses of one batch. `images` are the encoder's inputs (B * To, 3, h, w) in
/// [0, 1] per camera, `feats` the per-frame features, `second` those of [`second_view`] when an
/// objective reads it.
#[allow(clippy::too_many_arguments)]
pub fn aux_losses(
    heads: &AuxHeads,
    cfg: &AuxConfig,
    feats: &Tensor<2>,
    second: Option<&Tensor<2>>,
    images: &[Tensor<4>],
    batch: &Batch,
    width: usize,
    to: usize,
    device: &Device,
) -> AuxLosses {
    let [_, _, h, w] = images[0].dims();
    let latents = Latents {
        feats,
        second,
        width,
        batch: batch.size,
        to,
        hw: [h, w],
    };
    let truth = Truth {
        batch,
        images,
        to,
        device,
    };
    let tasks = objective::losses(heads, cfg, &latents, &truth);
    let losses: Vec<Tensor<1>> = tasks.iter().map(|(_, l)| l.clone()).collect();
    let total = match heads.uncertainty() {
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

/// Separates the input masks' random stream from the step's other draws.
const MASK_STREAM: u64 = 0x4D41_534B;
/// Separates the second view's random stream from the step's other draws.
const VIEW_STREAM: u64 = 0x5649_4557;

/// Whether an objective of `cfg` reads a second view of the frames.
fn needs_second_view(cfg: &AuxConfig) -> bool {
    cfg.tasks.iter().any(|t| t.second_view())
}

/// Largest shift of the second view, pixels.
const MAX_SHIFT: i64 = 4;

/// A second view of every frame of `batch` for instance contrast: shifted by up to
/// [`MAX_SHIFT`] pixels each way (edges repeated, as a random crop with replicate padding),
/// brightness and contrast each scaled by a factor in [0.8, 1.2], per frame.
pub fn second_view(batch: &Batch, device: &Device, rng: &mut ChaCha8Rng) -> Vec<Tensor<4>> {
    use rand::Rng;
    batch
        .images
        .iter()
        .map(|ib| {
            let (h, w) = (ib.height, ib.width);
            let mut out = Vec::with_capacity(ib.data.len());
            for f in 0..ib.n {
                let dy = rng.random_range(-MAX_SHIFT..=MAX_SHIFT);
                let dx = rng.random_range(-MAX_SHIFT..=MAX_SHIFT);
                let brightness: f32 = rng.random_range(0.8..1.2);
                let contrast: f32 = rng.random_range(0.8..1.2);
                let frame = &ib.data[f * 3 * h * w..(f + 1) * 3 * h * w];
                let mean = frame.iter().sum::<f32>() / frame.len() as f32;
                for c in 0..3 {
                    for y in 0..h as i64 {
                        let sy = (y + dy).clamp(0, h as i64 - 1) as usize;
                        for x in 0..w as i64 {
                            let sx = (x + dx).clamp(0, w as i64 - 1) as usize;
                            let v = frame[c * h * w + sy * w + sx];
                            out.push((((v - mean) * contrast + mean) * brightness).clamp(0.0, 1.0));
                        }
                    }
                }
            }
            Tensor::<4>::from_data(TensorData::new(out, [ib.n, 3, h, w]), device)
        })
        .collect()
}

/// Zero a random `ratio` of each frame's `patch` x `patch` cells (the same cells in every
/// channel), MAE-style: images (N, 3, h, w) per camera.
pub fn mask_patches(
    images: &[Tensor<4>],
    ratio: f64,
    patch: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Tensor<4>> {
    images
        .iter()
        .map(|img| {
            let [n, c, h, w] = img.dims();
            let (gh, gw) = (h.div_ceil(patch), w.div_ceil(patch));
            let masked = ((gh * gw) as f64 * ratio).round() as usize;
            let mut keep = Vec::with_capacity(n * c * h * w);
            for _ in 0..n {
                let mut cells: Vec<usize> = (0..gh * gw).collect();
                cells.shuffle(rng);
                let mut hidden = vec![false; gh * gw];
                for &cell in &cells[..masked] {
                    hidden[cell] = true;
                }
                let plane: Vec<f32> = (0..h * w)
                    .map(|i| {
                        if hidden[(i / w / patch) * gw + (i % w) / patch] {
                            0.0
                        } else {
                            1.0
                        }
                    })
                    .collect();
                for _ in 0..c {
                    keep.extend_from_slice(&plane);
                }
            }
            img.clone() * Tensor::<4>::from_data(TensorData::new(keep, [n, c, h, w]), &img.device())
        })
        .collect()
}

impl<M: PolicyNet> StepPass<'_, M> {
    /// L_total = w * L_aux + L_action of the batch.
    pub fn loss(&self) -> JointLoss {
        let (model, p) = (self.model, &self.cfg.policy);
        let mut rng = step_rng(self.cfg.train.seed, self.batch.step);
        let (images, low_dim) = batch_inputs(self.batch, self.dims, self.device);
        let a = &self.cfg.aux;
        let inputs = if a.mask_input > 0.0 {
            let mut rng = step_rng(self.cfg.train.seed ^ MASK_STREAM, self.batch.step);
            mask_patches(&images, a.mask_input, a.mask_patch, &mut rng)
        } else {
            images.clone()
        };
        let mut feats = model.features(inputs, low_dim);
        if p.encoder.frozen {
            feats = feats.detach();
        }
        // Pretraining by the tasks alone skips the action head's passes: its loss would be
        // weighted 0 and its gradients never applied.
        let action = if self.cfg.aux.action_weight == 0.0 {
            Tensor::<1>::zeros([1], self.device)
        } else {
            model.action_loss(feats.clone(), self.batch, self.cfg, self.dims, &mut rng)
        };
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
        let second = needs_second_view(&self.cfg.aux).then(|| {
            let mut rng = step_rng(self.cfg.train.seed ^ VIEW_STREAM, self.batch.step);
            let (_, low_dim) = batch_inputs(self.batch, self.dims, self.device);
            let f = model.features(second_view(self.batch, self.device, &mut rng), low_dim);
            if p.encoder.frozen { f.detach() } else { f }
        });
        let l = aux_losses(
            heads,
            &self.cfg.aux,
            &feats,
            second.as_ref(),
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
        let action_part = action.clone() * self.cfg.aux.action_weight as f32;
        JointLoss {
            total: weighted.clone() + action_part,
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

/// What a checkpoint shows of its objectives' heads on the held-out `batch`: ground truth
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
    let feats = model.features(images.clone(), low_dim.clone());
    let second = needs_second_view(&cfg.aux).then(|| {
        let mut rng = step_rng(cfg.train.seed ^ VIEW_STREAM, step);
        model.features(second_view(batch, device, &mut rng), low_dim)
    });
    let to = cfg.policy.n_obs_steps;
    let hw = [batch.images[0].height, batch.images[0].width];
    let latents = Latents {
        feats: &feats,
        second: second.as_ref(),
        width: cfg.policy.encoder.out_dim,
        batch: batch.size,
        to,
        hw,
    };
    let truth = Truth {
        batch,
        images: &images,
        to,
        device,
    };
    let count = count.min(batch.size);
    std::fs::create_dir_all(dir)?;
    let mut scores = Vec::new();
    for (c, cam) in cameras.iter().enumerate() {
        for &task in &cfg.aux.tasks {
            let shown = objective::show(task, heads, &cfg.aux, &latents, &truth, c, count);
            let skill = 1.0 - shown.loss / shown.constant.max(f64::MIN_POSITIVE);
            let title = format!(
                "step {step}  {}  camera {cam}  held-out skill {skill:+.2} ({} windows)",
                task.name(),
                batch.size
            );
            scores.push(HeldOutScore {
                task: task.name().into(),
                camera: cam.clone(),
                loss: shown.loss,
                constant: shown.constant,
                skill,
            });
            let canvas = manirep_viz::grid(&title, &shown.rows, 3);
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

#[cfg(test)]
mod mask_tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn masks_hide_whole_cells_in_every_channel() {
        let device = Device::flex();
        let ones = Tensor::<4>::ones([2, 3, 16, 24], &device);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let out = params::to_vec(&mask_patches(&[ones], 0.75, 8, &mut rng)[0]);
        // 2 x 3 cells of 8 x 8 per frame; round(0.75 * 6) = 5 hidden.
        for f in 0..2 {
            let plane = |c: usize| &out[(f * 3 + c) * 16 * 24..(f * 3 + c + 1) * 16 * 24];
            assert_eq!(plane(0), plane(2), "every channel hides the same cells");
            let hidden: Vec<bool> = (0..6)
                .map(|cell| plane(0)[(cell / 3) * 8 * 24 + (cell % 3) * 8] == 0.0)
                .collect();
            assert_eq!(hidden.iter().filter(|&&h| h).count(), 5);
            for (i, &v) in plane(1).iter().enumerate() {
                let cell = (i / 24 / 8) * 3 + (i % 24) / 8;
                assert_eq!(v == 0.0, hidden[cell], "pixel {i} follows its cell");
            }
        }
        let again = params::to_vec(
            &mask_patches(
                &[Tensor::<4>::ones([2, 3, 16, 24], &device)],
                0.75,
                8,
                &mut ChaCha8Rng::seed_from_u64(5),
            )[0],
        );
        assert_eq!(out, again, "the same stream masks the same cells");
    }

    #[test]
    fn the_second_view_shifts_and_rescales_within_bounds() {
        use manirep_data::loader::ImageBatch;
        // One 12 x 12 frame, dark left half, bright right half: the edge at column 6.
        let (h, w) = (12, 12);
        let data: Vec<f32> = (0..3 * h * w)
            .map(|i| if i % w < 6 { 0.2 } else { 0.7 })
            .collect();
        let batch = Batch {
            step: 0,
            size: 1,
            indices: vec![0],
            crop_offsets: vec![vec![(0, 0)]],
            images: vec![ImageBatch {
                n: 1,
                height: h,
                width: w,
                data,
            }],
            low_dim: vec![],
            actions: vec![],
            aux: vec![],
        };
        for seed in 0..20 {
            let v = params::to_vec(
                &second_view(
                    &batch,
                    &Device::flex(),
                    &mut ChaCha8Rng::seed_from_u64(seed),
                )[0],
            );
            let row = &v[..w];
            let edge = (1..w).find(|&x| row[x] > row[x - 1] + 0.1).unwrap_or(0);
            assert!(
                (2..=10).contains(&edge),
                "seed {seed}: edge at {edge}, a shift beyond 4: {row:?}"
            );
            assert!(row[0] < row[w - 1] && v.iter().all(|&x| (0.0..=1.0).contains(&x)));
        }
    }
}
