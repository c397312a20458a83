//! Data of manirep: the episode store, observations, the sequence sampler, min-max normalisers,
//! the prefetching batch loader, the ground truth of representation objectives and the annotations that write it.
//!
//! Owns: everything between files on disk and a batch of plain `f32` buffers.
//! Must not know: models, tensors, schedulers or environments. The sampler knows nothing of
//! models; the loader hands out host buffers that the policy turns into tensors.

pub mod annotate;
pub mod ground_truth;
pub mod image_metrics;
pub mod keys;
pub mod loader;
pub mod normalizer;
pub mod observation;
pub mod sampler;
pub mod store;

pub use normalizer::MinMax;

/// Any message on one line, its whitespace runs (newlines of parsers and of zarrs included)
/// collapsed to single spaces: what every error manirep prints is made of.
pub fn one_line(text: impl std::fmt::Display) -> String {
    text.to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}
pub use observation::{Image, Observation};
