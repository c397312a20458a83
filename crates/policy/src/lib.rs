//! Diffusion Policy: noise schedulers, the policy network and its loss, AdamW, EMA,
//! checkpoints, the trainer and the [`Policy`] trait that evaluators call.
//!
//! Owns: everything from a batch of host buffers to a trained, checkpointed policy, and from
//! an observation history to an action chunk.
//! Must not know: file formats of episode stores (it asks `manirep-data`), environments or
//! studies.

pub mod aux;
pub mod bc_mlp;
pub mod checkpoint;
pub mod class;
pub mod config;
pub mod draws;
pub mod embedding;
pub mod finetune;
pub mod frozen;
pub mod frozen_policy;
pub mod iql;
pub mod model;
pub mod objective;
pub mod optim;
pub mod probe;
pub mod recon_probe;
pub mod runner;
pub mod scheduler;
pub mod train;
pub mod validation;
pub mod zoo;

pub use class::{PolicyKind, PolicyNet};
pub use config::RunConfig;
pub use runner::{ChunkPolicy, DiffusionPolicy, Inference, LoadedPolicy, Policy, load_policy};
