//! Action modality of the expert data seen through an encoder (seed 003, Appendix F,
//! Algorithm 1): cluster the frames' embeddings (UMAP to `dims` dimensions with `neighbors`
//! neighbours, then HDBSCAN; or OPTICS on the embeddings), cluster each state cluster's
//! actions again, and count the action clusters per state cluster. The clustering runs in the
//! worker's Python (umap-learn, scikit-learn), on files this module writes.

use anyhow::{Context, Result, bail};
use manirep_data::keys::{ACTION, CameraArray};
use manirep_data::store::EpisodeStore;
use manirep_policy::embedding::read_embeddings;
use manirep_policy::frozen::read_f32;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// How the states and actions are clustered.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModalityConfig {
    /// `umap-hdbscan` (the seed's Table 10) or `optics` (its Table 11, no reduction).
    pub method: String,
    /// Frames analysed: evenly spaced over the store (UMAP and OPTICS are quadratic-ish).
    pub frames: usize,
    /// UMAP's output dimension.
    pub dims: usize,
    /// UMAP's neighbours.
    pub neighbors: usize,
    /// Smallest state cluster (HDBSCAN's `min_cluster_size`, OPTICS' `min_samples`).
    pub state_min_size: usize,
    /// Smallest action cluster.
    pub action_min_size: usize,
    /// UMAP's seed.
    pub seed: u64,
}

impl Default for ModalityConfig {
    fn default() -> Self {
        Self {
            method: "umap-hdbscan".into(),
            frames: 4000,
            dims: 3,
            neighbors: 16,
            state_min_size: 40,
            action_min_size: 10,
            seed: 0,
        }
    }
}

/// What the clustering found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Modality {
    /// The method.
    pub method: String,
    /// Frames analysed.
    pub frames: usize,
    /// State clusters found.
    pub state_clusters: usize,
    /// Fraction of frames HDBSCAN / OPTICS left unclustered.
    pub noise_fraction: f64,
    /// Silhouette of the state clusters (in the reduced space; None with fewer than two).
    pub silhouette: Option<f64>,
    /// Action clusters (modes) of each state cluster.
    pub modes_per_cluster: Vec<usize>,
    /// Their mean: the encoder's modality (None without state clusters).
    pub mean_modes: Option<f64>,
}

fn write_f32(path: &Path, v: &[f32]) -> Result<()> {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// The modality of `store`'s actions over camera `camera`'s embeddings by encoder `id`.
pub fn modality(
    store: &EpisodeStore,
    id: &str,
    camera: &str,
    cfg: &ModalityConfig,
) -> Result<Modality> {
    let (x, dx) = read_embeddings(store, id, &CameraArray::Image.key(camera))?;
    let (a, da) = read_f32(store, ACTION)?;
    let n = store.num_frames();
    let rows = cfg.frames.min(n);
    if rows < 2 * cfg.state_min_size {
        bail!(
            "store {}: {rows} frames, fewer than two state clusters of {} need",
            store.path().display(),
            cfg.state_min_size
        );
    }
    let idx: Vec<usize> = (0..rows).map(|i| i * n / rows).collect();
    let take = |v: &[f32], d: usize| -> Vec<f32> {
        idx.iter()
            .flat_map(|&i| v[i * d..(i + 1) * d].iter().copied())
            .collect()
    };
    let dir = tempfile::tempdir().context("creating a temporary directory")?;
    write_f32(&dir.path().join("states.f32"), &take(&x, dx))?;
    write_f32(&dir.path().join("actions.f32"), &take(&a, da))?;
    let mut meta = serde_json::to_value(cfg)?;
    meta["rows"] = rows.into();
    meta["state_dim"] = dx.into();
    meta["action_dim"] = da.into();
    std::fs::write(dir.path().join("meta.json"), meta.to_string())?;
    let stdout = manirep_bridge::python::run_module(
        "modality",
        dir.path(),
        "modality clustering",
        " (umap-learn and scikit-learn come with `manirep setup robosuite`)",
    )
    .map_err(anyhow::Error::msg)?;
    serde_json::from_slice(&stdout).context("reading the clustering's result")
}
