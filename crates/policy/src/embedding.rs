//! The embedding cache: every frame of a store encoded once per encoder, kept in the store
//! beside the frames, for every frozen-encoder policy and probe to read.
//!
//! The embeddings of frame array `image_<camera>` (or `goal_<camera>`) by the encoder with
//! identity `<id>` (its card's `id`, a hash of its weights) are the f32 array
//! `embed_<id>_<camera>` (`embed_<id>_goal_<camera>`), (frames, embedding_dim); the store's
//! `embeddings` attribute maps each id to the encoder's name and card. A goal array repeats one
//! frame per episode, so it is encoded once per episode and the embedding repeated.
//!
//! Encoding is resumable: finished batches are appended (and synced) to a hidden staging file
//! in the store (`.embed_<id>_<camera>.partial`), a rerun continues after its last whole frame,
//! and only a complete array is committed as a key; a key already in the store is skipped.

use crate::train::progress_bar;
use crate::zoo::Encoder;
use anyhow::{Context, Result, bail};
use manirep_data::keys::{CameraArray, camera_name};
use manirep_data::store::{ArrayData, EpisodeStore, StoreWriter, Values};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Frames encoded per forward pass.
pub const BATCH: usize = 32;

/// The embedding key of frame array `frames_key` (`image_top` -> `embed_<id>_top`,
/// `goal_top` -> `embed_<id>_goal_top`) for the encoder with identity `id`.
pub fn embedding_key(id: &str, frames_key: &str) -> String {
    format!("embed_{id}_{}", camera_name(frames_key))
}

/// What one array's encoding did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Encoded {
    /// The embedding key.
    pub key: String,
    /// Frames encoded by this call (0: the key was already in the store).
    pub encoded: usize,
}

/// Encode the frame arrays of `cameras` (default: every `image_*` and `goal_*` array) of the
/// store at `store` with `encoder`.
pub fn embed_store(
    store: &Path,
    encoder: &Encoder,
    cameras: Option<&[String]>,
    show_progress: bool,
) -> Result<Vec<Encoded>> {
    let reader = EpisodeStore::open(store)?;
    let frame_keys: Vec<String> = reader
        .keys()
        .into_iter()
        .map(|k| k.name)
        .filter(|k| CameraArray::Image.matches(k) || CameraArray::Goal.matches(k))
        .filter(|k| {
            let cam = CameraArray::parse(k).map_or("", |(_, c)| c);
            cameras.is_none_or(|cs| cs.iter().any(|c| c == cam))
        })
        .collect();
    if let Some(cs) = cameras
        && let Some(missing) = cs
            .iter()
            .find(|c| !frame_keys.iter().any(|k| k.ends_with(&format!("_{c}"))))
    {
        bail!("store {}: no frames of camera '{missing}'", store.display());
    }
    let mut out = Vec::new();
    for frames_key in frame_keys {
        out.push(embed_array(&reader, encoder, &frames_key, show_progress)?);
    }
    Ok(out)
}

fn partial_path(store: &Path, key: &str) -> PathBuf {
    store.join(format!(".{key}.partial"))
}

/// Frames already in the staging file (a torn final frame is cut off).
fn resume(path: &Path, dim: usize) -> Result<(std::fs::File, usize)> {
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .append(true)
        .create(true)
        .open(path)
        .with_context(|| format!("embedding staging file {}", path.display()))?;
    let bytes = f.metadata()?.len() as usize;
    let done = bytes / (4 * dim);
    f.set_len((done * 4 * dim) as u64)?;
    f.seek(SeekFrom::End(0))?;
    Ok((f, done))
}

fn embed_array(
    reader: &EpisodeStore,
    encoder: &Encoder,
    frames_key: &str,
    show_progress: bool,
) -> Result<Encoded> {
    let store = reader.path();
    let key = embedding_key(&encoder.card.id, frames_key);
    if reader.key(&key).is_some() {
        return Ok(Encoded { key, encoded: 0 });
    }
    let info = reader.key(frames_key).expect("listed key");
    let &[n, h, w, 3] = info.shape.as_slice() else {
        bail!(
            "store {}: '{frames_key}' is not RGB frames (shape {:?})",
            store.display(),
            info.shape
        );
    };
    let dim = encoder.card.embedding_dim;
    let staging = partial_path(store, &key);
    let (mut file, start) = resume(&staging, dim)?;
    let goal = CameraArray::Goal.matches(frames_key);
    let bar = progress_bar(show_progress, n, start, &format!("frames {frames_key}"));
    let mut f = start;
    while f < n {
        let end = batch_end(reader, f, n, goal);
        let embedded = if goal {
            // One frame per episode, repeated over its frames.
            let e = encode(reader, encoder, frames_key, f..f + 1, [h, w])?;
            e.iter().cycle().take((end - f) * dim).copied().collect()
        } else {
            encode(reader, encoder, frames_key, f..end, [h, w])?
        };
        if let Some(bad) = embedded.iter().position(|v| !v.is_finite()) {
            bail!(
                "encoder '{}' gives a non-finite embedding for frame {} of '{frames_key}'",
                encoder.card.name,
                f + bad / dim
            );
        }
        let bytes: Vec<u8> = embedded.iter().flat_map(|v| v.to_le_bytes()).collect();
        file.write_all(&bytes)?;
        file.sync_data()?;
        f = end;
        if let Some(b) = &bar {
            b.set_position(f as u64);
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    commit(store, encoder, &key, &staging, [n, dim])?;
    Ok(Encoded {
        key,
        encoded: n - start,
    })
}

/// The end of the batch starting at frame `f`: BATCH frames, or the rest of the episode for
/// a goal array.
fn batch_end(reader: &EpisodeStore, f: usize, n: usize, goal: bool) -> usize {
    if goal {
        let ends = reader.episode_ends();
        ends.iter().copied().find(|&e| e > f).unwrap_or(n)
    } else {
        (f + BATCH).min(n)
    }
}

/// Embeddings of frames `range` of `key` (HWC u8).
fn encode(
    reader: &EpisodeStore,
    encoder: &Encoder,
    key: &str,
    range: std::ops::Range<usize>,
    [h, w]: [usize; 2],
) -> Result<Vec<f32>> {
    let b = range.len();
    let data = reader.read(key, range)?;
    let Values::U8(px) = data.values else {
        bail!(
            "store {}: '{key}' is not u8 frames",
            reader.path().display()
        );
    };
    let mut planar = Vec::with_capacity(px.len());
    for frame in px.chunks_exact(h * w * 3) {
        manirep_data::loader::crop_to_planar(frame, w, 0, 0, h, w, &mut planar);
    }
    encoder.embed(&planar, b, h, w)
}

/// Add the staged embeddings as `key` and record the encoder in the store's attributes.
fn commit(
    store: &Path,
    encoder: &Encoder,
    key: &str,
    staging: &Path,
    [n, dim]: [usize; 2],
) -> Result<()> {
    let mut bytes = Vec::new();
    std::fs::File::open(staging)?.read_to_end(&mut bytes)?;
    let values: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    if values.len() != n * dim {
        bail!(
            "embedding staging file {}: {} values, expected {}",
            staging.display(),
            values.len(),
            n * dim
        );
    }
    let mut writer = StoreWriter::open_append(store)?;
    writer.add_array(key, &ArrayData::new(vec![n, dim], Values::F32(values)))?;
    let mut known = writer
        .attrs()
        .get("embeddings")
        .and_then(|v| v.as_object().cloned())
        .unwrap_or_default();
    known.insert(
        encoder.card.id.clone(),
        serde_json::to_value(&encoder.card)?,
    );
    writer.set_attr("embeddings", serde_json::Value::Object(known))?;
    drop(writer);
    std::fs::remove_file(staging).with_context(|| format!("removing {}", staging.display()))?;
    Ok(())
}

/// The cached embeddings (frames, dim) of frame array `frames_key` by the encoder `id`.
pub fn read_embeddings(
    store: &EpisodeStore,
    id: &str,
    frames_key: &str,
) -> Result<(Vec<f32>, usize)> {
    let key = embedding_key(id, frames_key);
    let info = store.key(&key).with_context(|| {
        format!(
            "store {}: no embeddings '{key}' (run `manirep encoder embed` first)",
            store.path().display()
        )
    })?;
    let data = store.read(&key, 0..store.num_frames())?;
    match (data.values, info.shape.as_slice()) {
        (Values::F32(v), &[_, dim]) => Ok((v, dim)),
        _ => bail!(
            "store {}: '{key}' is not (frames, dim) f32",
            store.path().display()
        ),
    }
}
