//! Policy classes: the interface the one trainer, the validation signals and the evaluator use,
//! and the registry that maps `policy.kind` to a class.
//!
//! A class is a burn module implementing [`PolicyNet`]: it is built from the run's
//! configuration and the data's widths, owns an observation encoder (which the auxiliary
//! decoders of joint training read), turns per-frame features into a training loss, and turns
//! them into a normalised action chunk at inference. Everything else (batches, AdamW, EMA,
//! checkpoints, receding-horizon execution, rollouts, studies) is shared. Adding a class is a
//! module implementing the trait plus one line in [`policy_classes!`]'s invocation below.

use crate::config::RunConfig;
use crate::model::Dims;
use crate::objective::AuxHeads;
use manirep_data::loader::Batch;
use manirep_nn::burn::module::Module;
use manirep_nn::obs::ObsEncoder;
use manirep_nn::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A policy network: what a class implements.
pub trait PolicyNet: Module + Sized + Send + Sync + 'static {
    /// Whether `policy.inference` (the sampler) applies to this class.
    const SAMPLES: bool;

    /// The network to train: the policy with the auxiliary decoders of `cfg.aux` (if any).
    /// The caller draws its initial values (`manirep_nn::backend::seeded_module`).
    fn build(cfg: &RunConfig, dims: Dims, device: &Device) -> Self;

    /// The network without training-only parts, to receive a checkpoint's weights.
    fn build_for_inference(cfg: &RunConfig, dims: Dims, device: &Device) -> Self;

    /// The per-camera encoders plus low-dim state.
    fn encoder(&self) -> &ObsEncoder;

    /// The auxiliary decoders of joint training, when the network has them.
    fn aux_heads(&self) -> Option<&AuxHeads>;

    /// The action objective of `batch` given its per-frame features (B * To, F); random
    /// draws (noise, diffusion steps) come from `rng`, the step's own.
    fn action_loss(
        &self,
        feats: Tensor<2>,
        batch: &Batch,
        cfg: &RunConfig,
        dims: Dims,
        rng: &mut ChaCha8Rng,
    ) -> Tensor<1>;

    /// The action objective on held-out windows, every random draw fixed: `first` is the
    /// index of the batch's first window in the validation set, `rng` a constant-seeded
    /// stream shared by the whole set.
    fn held_out_loss(
        &self,
        feats: Tensor<2>,
        batch: &Batch,
        first: usize,
        cfg: &RunConfig,
        dims: Dims,
        rng: &mut ChaCha8Rng,
    ) -> Tensor<1>;

    /// A normalised action chunk (B, T, action) for the per-frame features (B * To, F); its
    /// first action belongs to window position [`PolicyNet::chunk_start`].
    fn act(
        &self,
        feats: Tensor<2>,
        batch: usize,
        cfg: &RunConfig,
        dims: Dims,
        rng: &mut ChaCha8Rng,
    ) -> Tensor<3>;

    /// The window position of the first action [`PolicyNet::act`] returns (0: the chunk
    /// spans the whole window, as Diffusion Policy's does).
    fn chunk_start(cfg: &RunConfig) -> usize;

    /// The class's own consistency checks of a configuration (its section, its needs of the
    /// shared ones), beyond those every class shares.
    fn check_config(_cfg: &RunConfig) -> Result<(), String> {
        Ok(())
    }

    /// Per-frame features (B * To, F) of per-camera images (B * To, 3, h, w) and low-dim
    /// state (B * To, S).
    fn features(&self, images: Vec<Tensor<4>>, low_dim: Tensor<2>) -> Tensor<2> {
        self.encoder().forward(images, low_dim)
    }
}

/// Something generic over the policy class, run for the class a configuration names
/// ([`PolicyKind::visit`]).
pub trait ClassVisitor {
    /// What the visit returns.
    type Output;
    /// Run for class `M`.
    fn visit<M: PolicyNet>(self) -> Self::Output;
}

/// Declares the policy classes: `Variant = "config-name" => Type`, the default first.
macro_rules! policy_classes {
    ($first:ident = $first_name:literal => $first_ty:ty $(, $v:ident = $name:literal => $ty:ty)* $(,)?) => {
        /// A policy class, as `policy.kind` names it.
        #[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
        pub enum PolicyKind {
            #[doc = concat!("`", $first_name, "`")]
            #[default]
            #[serde(rename = $first_name)]
            $first,
            $(
                #[doc = concat!("`", $name, "`")]
                #[serde(rename = $name)]
                $v,
            )*
        }

        impl PolicyKind {
            /// Every class, the default first.
            pub const ALL: &[PolicyKind] = &[Self::$first $(, Self::$v)*];

            /// The name configs use.
            pub fn name(self) -> &'static str {
                match self {
                    Self::$first => $first_name,
                    $(Self::$v => $name,)*
                }
            }

            /// Whether `policy.inference` (the sampler) applies to this class.
            pub fn samples(self) -> bool {
                match self {
                    Self::$first => <$first_ty as PolicyNet>::SAMPLES,
                    $(Self::$v => <$ty as PolicyNet>::SAMPLES,)*
                }
            }

            /// Run `visitor` for this class.
            pub fn visit<V: ClassVisitor>(self, visitor: V) -> V::Output {
                match self {
                    Self::$first => visitor.visit::<$first_ty>(),
                    $(Self::$v => visitor.visit::<$ty>(),)*
                }
            }
        }
    };
}

policy_classes! {
    Diffusion = "diffusion" => crate::model::DiffusionModel,
    BcMlp = "bc-mlp" => crate::bc_mlp::BcMlpModel,
}

impl PolicyKind {
    /// Whether this is the default class (configs leave `policy.kind` out for it).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// This class's checks of `cfg` ([`PolicyNet::check_config`]).
    pub fn check_config(self, cfg: &RunConfig) -> Result<(), String> {
        self.visit(CheckConfig(cfg))
    }
}

struct CheckConfig<'a>(&'a RunConfig);

impl ClassVisitor for CheckConfig<'_> {
    type Output = Result<(), String>;
    fn visit<M: PolicyNet>(self) -> Self::Output {
        M::check_config(self.0)
    }
}
