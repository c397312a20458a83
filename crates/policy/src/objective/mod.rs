//! Representation objectives: what joint training decodes from the policy's per-camera encoder
//! latents besides the actions. An objective owns its ground-truth kind, its head, its loss,
//! its held-out score against the best constant prediction and its picture; the joint loss,
//! the loader, `annotate`, a study's preparation and the checkpoint report reach every one of
//! them through [`Objective`] and the registry (`objectives!` below).
//!
//! Adding one: a module here implementing [`Objective`] and a line in `objectives!`. One that
//! needs ground truth the store does not have yet also needs its kind in
//! `manirep_data::ground_truth` (how the store holds it and how a batch's crops cut it) and
//! the annotation that writes it.

pub mod contrast;
pub mod flow;
pub mod image;
pub mod instance_contrastive;
pub mod keypoints;
pub mod mask;
pub mod picture;
pub mod score;
pub mod time_contrastive;

use crate::config::{AuxConfig, AuxWeighting};
use manirep_data::Image;
use manirep_data::ground_truth::{GroundTruth, TruthBatch};
use manirep_data::loader::Batch;
use manirep_nn::burn;
use manirep_nn::burn::module::Module;
use manirep_nn::decoders::{MapDecoderConfig, UncertaintyWeights, stages_to};
use manirep_nn::{Device, Tensor, TensorData};
use std::fmt;
use std::str::FromStr;

/// One representation objective.
pub trait Objective {
    /// Its name in configs, metrics, file names and on the command line.
    const NAME: &'static str;
    /// Its name in reports (the auxiliary-task paper's Table III).
    const TITLE: &'static str;
    /// The ground truth it reads from the store (none: it needs only the frames).
    const GROUND_TRUTH: Option<GroundTruth>;
    /// Its training cost in baseline steps, for ordering a study's cells (`manirep bench aux`:
    /// a map decoder about doubles a cpu-small step, an MLP head costs nothing).
    const RELATIVE_COST: usize;
    /// Observations per window its head reads (flow reads the previous one too).
    const MIN_OBS_STEPS: usize = 1;
    /// Whether it reads the latents of a second, augmented view of every frame
    /// ([`Latents::second`]; instance contrast).
    const SECOND_VIEW: bool = false;
    /// Its head on one camera's latents.
    type Head: Module;
    /// What the head predicts for a batch.
    type Prediction;

    /// A fresh head.
    fn head(spec: &HeadSpec, device: &Device) -> Self::Head;
    /// The head's prediction for camera `c`.
    fn predict(head: &Self::Head, cfg: &AuxConfig, latents: &Latents, c: usize)
    -> Self::Prediction;
    /// The training loss (a scalar) of camera `c`.
    fn loss(pred: Self::Prediction, truth: &Truth, c: usize) -> Tensor<1>;
    /// The held-out loss of camera `c` over the whole batch, and that of the best constant
    /// prediction on the same windows ([`score::held_out`]).
    fn held_out(pred: &Self::Prediction, truth: &Truth, c: usize) -> (f64, f64);
    /// Labelled rows of pictures (ground truth beside prediction) for the first `count`
    /// windows of camera `c`.
    fn picture(
        pred: &Self::Prediction,
        truth: &Truth,
        c: usize,
        count: usize,
    ) -> Vec<(String, Vec<Image>)>;
}

/// What a head is built from: the objectives' settings, the encoder's latent width and
/// feature-map grid, and the crop the maps are predicted at.
pub struct HeadSpec<'a> {
    pub cfg: &'a AuxConfig,
    pub latent: usize,
    pub grid: [usize; 2],
    pub crop: [usize; 2],
}

impl HeadSpec<'_> {
    /// A map decoder reading `latent` values, from the encoder's grid up to the crop.
    pub fn map_decoder(&self, latent: usize) -> MapDecoderConfig {
        let cfg = self.cfg;
        MapDecoderConfig {
            latent,
            channels: cfg.decoder_channels,
            stages: cfg
                .decoder_stages
                .unwrap_or_else(|| stages_to(self.grid, self.crop)),
            min_channels: cfg.decoder_min_channels,
            grid: self.grid,
            upsample: Default::default(),
            group_norm: cfg.decoder_group_norm,
        }
    }
}

/// The decoders' source grid for a crop: the encoder's feature-map grid, the crop divided by
/// the trunk's stride and rounded up (ResNet-18: 32x, the auxiliary-task paper's 3 x 3 at
/// 84 x 84; the cpu-small trunk: 8x, 5 x 5 at 40 x 40).
pub fn decoder_grid(crop: [usize; 2], downsampling: usize) -> [usize; 2] {
    [
        crop[0].div_ceil(downsampling),
        crop[1].div_ceil(downsampling),
    ]
}

/// The encoders' per-frame features of one batch, (B * To, cameras * width + low_dim), read by
/// camera and frame.
pub struct Latents<'a> {
    pub feats: &'a Tensor<2>,
    /// The features of a second, augmented view of the same frames, when an objective of the
    /// run reads one.
    pub second: Option<&'a Tensor<2>>,
    pub width: usize,
    pub batch: usize,
    pub to: usize,
    /// The crop the maps are predicted at, (h, w).
    pub hw: [usize; 2],
}

impl Latents<'_> {
    /// Camera `c`'s latent of the current observation (`back = 0`) or of one before it, (B,
    /// width).
    pub fn frame(&self, c: usize, back: usize) -> Tensor<2> {
        self.frame_of(self.feats, c, back)
    }

    /// Camera `c`'s latent of the second view (see [`Objective::SECOND_VIEW`]).
    pub fn second_frame(&self, c: usize, back: usize) -> Tensor<2> {
        let second = self
            .second
            .expect("an objective with SECOND_VIEW gets the second view");
        self.frame_of(second, c, back)
    }

    fn frame_of(&self, feats: &Tensor<2>, c: usize, back: usize) -> Tensor<2> {
        let (n, w, b, to) = (feats.dims()[0], self.width, self.batch, self.to);
        feats
            .clone()
            .slice([0..n, c * w..(c + 1) * w])
            .reshape([b, to, w])
            .slice([0..b, to - 1 - back..to - back, 0..w])
            .reshape([b, w])
    }
}

/// What the heads are scored against: the batch (its ground truth and host frames) and the
/// encoders' input frames, (B * To, 3, h, w) in [0, 1] per camera.
pub struct Truth<'a> {
    pub batch: &'a Batch,
    pub images: &'a [Tensor<4>],
    pub to: usize,
    pub device: &'a Device,
}

impl Truth<'_> {
    /// The crop size, (h, w).
    pub fn hw(&self) -> [usize; 2] {
        let img = &self.batch.images[0];
        [img.height, img.width]
    }

    /// Camera `c`'s ground truth of `kind` (the loader is built from the same config, so a
    /// missing one is a bug, not bad input).
    pub fn of(&self, c: usize, kind: GroundTruth) -> &TruthBatch {
        self.batch.aux[c].get(&kind).unwrap_or_else(|| {
            panic!("batch lacks {kind} targets for camera {c} (the loader is built from the same config)")
        })
    }

    /// Camera `c`'s host frame `t` of window `b`, planar (3, h, w) in [0, 1].
    pub fn frame(&self, c: usize, b: usize, t: usize) -> &[f32] {
        let [h, w] = self.hw();
        let per = 3 * h * w;
        let i = b * self.to + t;
        &self.batch.images[c].data[i * per..(i + 1) * per]
    }

    /// Pictures of camera `c`'s current frame (`back = 0`) or of one before it, for the first
    /// `count` windows.
    pub fn pictures(&self, c: usize, back: usize, count: usize) -> Vec<Image> {
        let [h, w] = self.hw();
        (0..count)
            .map(|b| picture::rgb(self.frame(c, b, self.to - 1 - back), h, w, |x| x))
            .collect()
    }

    /// A tensor of `shape` on the training device from host values.
    pub fn tensor<const D: usize>(&self, values: &[f32], shape: [usize; D]) -> Tensor<D> {
        Tensor::from_data(TensorData::new(values.to_vec(), shape), self.device)
    }
}

/// An operation over one objective, given its type: how a caller reaches the objective an
/// [`AuxTask`] names.
pub trait ObjectiveVisitor {
    type Output;
    fn visit<O: Registered>(self) -> Self::Output;
}

/// An objective in the registry: its name and where [`AuxHeads`] keeps its heads.
pub trait Registered: Objective {
    const TASK: AuxTask;
    fn heads(all: &AuxHeads) -> &[Self::Head];
}

macro_rules! objectives {
    ($($field:ident: $variant:ident => $ty:ty),+ $(,)?) => {
        /// A representation objective, by name: `aux.tasks`, `manirep annotate --aux` and a
        /// study's methods name these.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub enum AuxTask {
            $($variant),+
        }

        impl AuxTask {
            /// Every objective, in the order their heads are built and losses reported.
            pub const ALL: &'static [AuxTask] = &[$(AuxTask::$variant),+];

            /// Run `v` on the objective this names.
            pub fn visit<V: ObjectiveVisitor>(self, v: V) -> V::Output {
                match self {
                    $(AuxTask::$variant => v.visit::<$ty>()),+
                }
            }
        }

        /// The heads of every objective a run trains, one per camera.
        #[derive(Module, Debug)]
        pub struct AuxHeads {
            $($field: Vec<<$ty as Objective>::Head>,)+
            /// Learnable log-variances when the losses are uncertainty-weighted (empty
            /// otherwise).
            uncertainty: Vec<UncertaintyWeights>,
        }

        impl AuxHeads {
            /// Heads for `spec.cfg.tasks` on `cameras` cameras.
            pub fn new(spec: &HeadSpec, cameras: usize, device: &Device) -> Self {
                let tasks = &spec.cfg.tasks;
                Self {
                    $($field: if tasks.contains(&AuxTask::$variant) {
                        (0..cameras).map(|_| <$ty>::head(spec, device)).collect()
                    } else {
                        Vec::new()
                    },)+
                    uncertainty: match spec.cfg.weighting {
                        AuxWeighting::Uncertainty => {
                            vec![UncertaintyWeights::new(tasks.len(), device)]
                        }
                        AuxWeighting::Sum => Vec::new(),
                    },
                }
            }
        }

        $(impl Registered for $ty {
            const TASK: AuxTask = AuxTask::$variant;
            fn heads(all: &AuxHeads) -> &[Self::Head] {
                &all.$field
            }
        })+
    };
}

objectives! {
    image: Image => image::ImageReconstruction,
    mask: Mask => mask::MaskExtraction,
    keypoints: Keypoints => keypoints::KeypointPrediction,
    flow: Flow => flow::OpticalFlow,
    time_contrastive: TimeContrastive => time_contrastive::TimeContrastive,
    contrastive: Contrastive => instance_contrastive::InstanceContrastive,
}

impl AuxHeads {
    /// The uncertainty weights, when the losses are combined by them.
    pub fn uncertainty(&self) -> Option<&UncertaintyWeights> {
        self.uncertainty.first()
    }
}

/// An objective's constants, read through the visitor.
struct Facts;

impl ObjectiveVisitor for Facts {
    type Output = (
        &'static str,
        &'static str,
        Option<GroundTruth>,
        usize,
        usize,
        bool,
    );
    fn visit<O: Registered>(self) -> Self::Output {
        (
            O::NAME,
            O::TITLE,
            O::GROUND_TRUTH,
            O::RELATIVE_COST,
            O::MIN_OBS_STEPS,
            O::SECOND_VIEW,
        )
    }
}

impl AuxTask {
    /// The lowercase name used in configs, metrics and on the command line.
    pub fn name(self) -> &'static str {
        self.visit(Facts).0
    }

    /// The name reports use.
    pub fn title(self) -> &'static str {
        self.visit(Facts).1
    }

    /// The ground truth it reads from the store, if any.
    pub fn ground_truth(self) -> Option<GroundTruth> {
        self.visit(Facts).2
    }

    /// Its training cost in baseline steps.
    pub fn relative_cost(self) -> usize {
        self.visit(Facts).3
    }

    /// Observations per window it needs.
    pub fn min_obs_steps(self) -> usize {
        self.visit(Facts).4
    }

    /// Whether it reads a second, augmented view of every frame.
    pub fn second_view(self) -> bool {
        self.visit(Facts).5
    }

    /// Every objective's name, for messages.
    pub fn names() -> String {
        AuxTask::ALL
            .iter()
            .map(|t| t.name())
            .collect::<Vec<_>>()
            .join(", ")
    }
}

impl fmt::Display for AuxTask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for AuxTask {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        AuxTask::ALL
            .iter()
            .copied()
            .find(|t| t.name() == s)
            .ok_or_else(|| {
                format!(
                    "unknown auxiliary task '{s}' (expected one of {})",
                    AuxTask::names()
                )
            })
    }
}

impl serde::Serialize for AuxTask {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> serde::Deserialize<'de> for AuxTask {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Camera `c`'s loss of objective `O`, averaged over the cameras in [`losses`].
struct CameraLosses<'a> {
    heads: &'a AuxHeads,
    cfg: &'a AuxConfig,
    latents: &'a Latents<'a>,
    truth: &'a Truth<'a>,
}

impl ObjectiveVisitor for CameraLosses<'_> {
    type Output = Tensor<1>;
    fn visit<O: Registered>(self) -> Tensor<1> {
        let heads = O::heads(self.heads);
        let k = heads.len() as f32;
        heads
            .iter()
            .enumerate()
            .map(|(c, h)| O::loss(O::predict(h, self.cfg, self.latents, c), self.truth, c))
            .reduce(|a, x| a + x)
            .expect("at least one camera")
            / k
    }
}

/// Each of `cfg.tasks`' losses (mean over cameras), in `cfg.tasks` order. The heads run in
/// registry order whatever the config's order, so the gradients on the shared encoders add up
/// in one order.
pub fn losses(
    heads: &AuxHeads,
    cfg: &AuxConfig,
    latents: &Latents,
    truth: &Truth,
) -> Vec<(AuxTask, Tensor<1>)> {
    let mut by_registry: Vec<(AuxTask, Tensor<1>)> = AuxTask::ALL
        .iter()
        .filter(|t| cfg.tasks.contains(t))
        .map(|&t| {
            let l = t.visit(CameraLosses {
                heads,
                cfg,
                latents,
                truth,
            });
            (t, l)
        })
        .collect();
    cfg.tasks
        .iter()
        .map(|t| {
            let i = by_registry
                .iter()
                .position(|(u, _)| u == t)
                .expect("built above");
            by_registry.swap_remove(i)
        })
        .collect()
}

/// One objective on one camera of a held-out batch: its pictures and its score.
pub struct Shown {
    pub rows: Vec<(String, Vec<Image>)>,
    pub loss: f64,
    pub constant: f64,
}

struct Show<'a> {
    heads: &'a AuxHeads,
    cfg: &'a AuxConfig,
    latents: &'a Latents<'a>,
    truth: &'a Truth<'a>,
    camera: usize,
    count: usize,
}

impl ObjectiveVisitor for Show<'_> {
    type Output = Shown;
    fn visit<O: Registered>(self) -> Shown {
        let c = self.camera;
        let pred = O::predict(&O::heads(self.heads)[c], self.cfg, self.latents, c);
        let (loss, constant) = O::held_out(&pred, self.truth, c);
        Shown {
            rows: O::picture(&pred, self.truth, c, self.count),
            loss,
            constant,
        }
    }
}

/// Objective `task` on `camera`: pictures of its first `count` windows and its held-out score.
pub fn show(
    task: AuxTask,
    heads: &AuxHeads,
    cfg: &AuxConfig,
    latents: &Latents,
    truth: &Truth,
    camera: usize,
    count: usize,
) -> Shown {
    task.visit(Show {
        heads,
        cfg,
        latents,
        truth,
        camera,
        count,
    })
}
