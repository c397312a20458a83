//! Checkpoints: one safetensors file of tensors (model, EMA model, Adam moments) and a JSON
//! sidecar (configuration, normalisers, step, optimiser counters). Both are written to a
//! temporary file and renamed, and `latest.json` is switched last, so a crash at any moment
//! leaves the previous checkpoint intact and loadable.

use crate::config::RunConfig;
use crate::model::Dims;
use crate::optim::AdamState;
use anyhow::{Context, Result, bail};
use manirep_data::MinMax;
use manirep_nn::Device;
use manirep_nn::burn::module::Module;
use manirep_nn::params;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Sidecar format version.
pub const FORMAT: u32 = 1;

/// Normalisers fitted on the training set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizers {
    /// Low-dim observation (absent when the policy has none).
    pub low_dim: Option<MinMax>,
    /// Actions.
    pub action: MinMax,
}

/// Everything in a checkpoint except the tensors.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Sidecar {
    /// Sidecar format.
    pub format: u32,
    /// manirep version that wrote it.
    pub manirep_version: String,
    /// Completed optimisation steps.
    pub step: usize,
    /// Resolved run configuration.
    pub config: RunConfig,
    /// Widths the network was built for.
    pub dims: Dims,
    /// Normalisers.
    pub normalizers: Normalizers,
    /// Adam step counter.
    pub adam_t: u64,
    /// Tensor file name (next to the sidecar).
    pub tensors: String,
    /// Parameters in the model.
    pub num_params: usize,
    /// Episodes of the store it trained on (after `data.max_train_episodes`); empty in
    /// checkpoints that predate the record.
    #[serde(default)]
    pub train_episodes: Vec<usize>,
    /// Episodes held out for validation.
    #[serde(default)]
    pub val_episodes: Vec<usize>,
}

/// Tensors by name: (shape, values).
pub type TensorMap = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

/// Write `bytes` to `path` atomically (temp file in the same directory, fsync, rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    {
        let mut f =
            std::fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// Add a module's parameters to `out` under `prefix/`.
pub fn add_module<M: Module>(out: &mut TensorMap, prefix: &str, module: &M) {
    for p in params::collect(module) {
        out.insert(
            format!("{prefix}/{}", p.path),
            (p.shape, params::to_vec(&p.value)),
        );
    }
}

/// Add Adam moments under `adam_m/` and `adam_v/`.
pub fn add_adam(out: &mut TensorMap, adam: &AdamState) {
    for (prefix, map) in [("adam_m", &adam.m), ("adam_v", &adam.v)] {
        for (path, t) in map {
            out.insert(
                format!("{prefix}/{path}"),
                (vec![t.dims()[0]], params::to_vec(t)),
            );
        }
    }
}

/// Serialise tensors to safetensors bytes.
pub fn to_safetensors(tensors: &TensorMap) -> Result<Vec<u8>> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(k, (shape, v))| {
            (
                k.clone(),
                shape.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            )
        })
        .collect();
    let views: Vec<(String, TensorView<'_>)> = bytes
        .iter()
        .map(|(k, s, b)| Ok((k.clone(), TensorView::new(Dtype::F32, s.clone(), b)?)))
        .collect::<Result<_, safetensors::SafeTensorError>>()?;
    Ok(safetensors::tensor::serialize(views, None)?)
}

/// Read a safetensors file of f32 tensors.
pub fn read_safetensors(path: &Path) -> Result<TensorMap> {
    let bytes = std::fs::read(path).with_context(|| format!("checkpoint {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .with_context(|| format!("checkpoint {}: not a safetensors file", path.display()))?;
    let mut out = TensorMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            bail!(
                "checkpoint {}: tensor '{name}' is {:?}, expected F32",
                path.display(),
                view.dtype()
            );
        }
        let v = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        out.insert(name, (view.shape().to_vec(), v));
    }
    Ok(out)
}

/// Load `prefix/…` tensors into a module; every parameter must be present with its shape.
pub fn load_module<M: Module>(
    module: M,
    tensors: &TensorMap,
    prefix: &str,
    device: &Device,
    origin: &Path,
) -> Result<M> {
    let mut missing = None;
    let module = params::replace(module, |path, current| {
        let key = format!("{prefix}/{path}");
        match tensors.get(&key) {
            Some((_, v)) if v.len() == current.dims()[0] => params::from_vec(v.clone(), device),
            _ => {
                missing.get_or_insert(key);
                current
            }
        }
    });
    match missing {
        Some(key) => bail!(
            "checkpoint {}: tensor '{key}' is missing or has the wrong size",
            origin.display()
        ),
        None => Ok(module),
    }
}

/// Load Adam moments.
pub fn load_adam(tensors: &TensorMap, t: u64, device: &Device) -> AdamState {
    let mut adam = AdamState {
        t,
        m: HashMap::new(),
        v: HashMap::new(),
    };
    for (name, (_, v)) in tensors {
        if let Some(path) = name.strip_prefix("adam_m/") {
            adam.m
                .insert(path.to_string(), params::from_vec(v.clone(), device));
        } else if let Some(path) = name.strip_prefix("adam_v/") {
            adam.v
                .insert(path.to_string(), params::from_vec(v.clone(), device));
        }
    }
    adam
}

/// Pointer to the newest complete checkpoint of a run.
#[derive(Serialize, Deserialize)]
struct Latest {
    step: usize,
    sidecar: String,
}

/// Write a checkpoint for `sidecar.step` into `dir` and make it the latest.
pub fn save(dir: &Path, sidecar: &mut Sidecar, tensors: &TensorMap) -> Result<PathBuf> {
    let stem = format!("step_{:08}", sidecar.step);
    sidecar.tensors = format!("{stem}.safetensors");
    write_atomic(&dir.join(&sidecar.tensors), &to_safetensors(tensors)?)?;
    let side = dir.join(format!("{stem}.json"));
    write_atomic(&side, serde_json::to_string_pretty(sidecar)?.as_bytes())?;
    let latest = Latest {
        step: sidecar.step,
        sidecar: format!("{stem}.json"),
    };
    write_atomic(
        &dir.join("latest.json"),
        serde_json::to_string(&latest)?.as_bytes(),
    )?;
    Ok(side)
}

/// Read a sidecar.
pub fn read_sidecar(path: &Path) -> Result<Sidecar> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("checkpoint {}", path.display()))?;
    let s: Sidecar = serde_json::from_str(&text)
        .with_context(|| format!("checkpoint {}: unreadable sidecar", path.display()))?;
    if s.format != FORMAT {
        bail!(
            "checkpoint {}: format {} is not supported (expected {FORMAT})",
            path.display(),
            s.format
        );
    }
    Ok(s)
}

/// The sidecar of the latest checkpoint in `dir`, if any.
pub fn latest(dir: &Path) -> Result<Option<PathBuf>> {
    let p = dir.join("latest.json");
    if !p.exists() {
        return Ok(None);
    }
    let l: Latest = serde_json::from_str(&std::fs::read_to_string(&p)?)
        .with_context(|| format!("checkpoint pointer {}", p.display()))?;
    Ok(Some(dir.join(l.sidecar)))
}

/// Resolve a user's checkpoint argument: a sidecar `.json`, a `.safetensors` file, a
/// `latest.json` pointer, or a run or checkpoint directory (its latest).
pub fn resolve(arg: &Path) -> Result<PathBuf> {
    if arg.file_name().is_some_and(|n| n == "latest.json")
        && let Some(dir) = arg.parent()
        && let Some(p) = latest(dir)?
    {
        return Ok(p);
    }
    if arg.is_dir() {
        for dir in [arg.join("checkpoints"), arg.to_path_buf()] {
            if let Some(p) = latest(&dir)? {
                return Ok(p);
            }
        }
        bail!(
            "checkpoint {}: no latest.json here or in checkpoints/",
            arg.display()
        );
    }
    if arg.extension().is_some_and(|e| e == "safetensors") {
        return Ok(arg.with_extension("json"));
    }
    if !arg.exists() {
        bail!("checkpoint {}: no such file", arg.display());
    }
    Ok(arg.to_path_buf())
}
