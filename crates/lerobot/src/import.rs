//! `manirep data import lerobot`: every episode of a LeRobot v3 dataset into a new store.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use manirep_data::store::{ArrayData, DType, Episode, StoreWriter, Values};
use serde_json::{Map, Value, json};

use crate::info::{
    EPISODES_JSONL_PATH, EPISODES_PATH, Feature, Info, TASKS_JSONL_PATH, TASKS_PATH, fill,
};
use crate::names::store_key_of_feature;
use crate::table::{Table, store_dtype};
use crate::video::VideoReader;

/// LeRobot's tolerance between a frame's timestamp and the video frame shown for it.
const TOLERANCE_S: f64 = 1e-4;

/// How an import names what it stores.
#[derive(Clone, Debug, Default)]
pub struct ImportOptions {
    /// (camera feature, camera name): `observation.image` stored as `image_top` with
    /// ("observation.image", "top"), for a policy that a task with camera `top` evaluates.
    pub cameras: Vec<(String, String)>,
}

impl ImportOptions {
    /// The store key of camera feature `feature`: `image_<name>` where `cameras` renames it,
    /// else the one [`store_key_of_feature`] gives.
    pub fn camera_key(&self, feature: &str) -> String {
        match self.cameras.iter().find(|(f, _)| f == feature) {
            Some((_, camera)) => {
                store_key_of_feature(&format!("observation.images.{camera}"), true)
            }
            None => store_key_of_feature(feature, true),
        }
    }

    /// Refuse a rename of anything but one of the `cameras` (feature names).
    pub(crate) fn check_renames(&self, cameras: &[&str]) -> Result<()> {
        match self
            .cameras
            .iter()
            .find(|(f, _)| !cameras.contains(&f.as_str()))
        {
            Some((name, _)) => bail!(
                "--camera {name}=...: no camera feature '{name}' (cameras: {})",
                cameras.join(", ")
            ),
            None => Ok(()),
        }
    }
}

/// What an import wrote.
#[derive(Debug)]
pub struct ImportSummary {
    pub episodes: usize,
    pub frames: usize,
    pub cameras: Vec<String>,
    /// (LeRobot feature, store key), in info.json's order.
    pub keys: Vec<(String, String)>,
}

/// One row of `meta/episodes`.
struct EpisodeMeta {
    index: i64,
    from: i64,
    to: i64,
    data: (i64, i64),
    /// Per video feature: (chunk, file, from_timestamp).
    videos: BTreeMap<String, (i64, i64, f64)>,
}

/// Imports the dataset in `dir` into a new store at `out`. The store is built at
/// `<out>.partial` and renamed when complete; a killed import resumes from it.
/// `progress(done, total)` is called after each episode.
pub fn import(
    dir: &Path,
    out: &Path,
    opts: &ImportOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ImportSummary> {
    if out.exists() {
        bail!("{}: exists; choose a new --out", out.display());
    }
    let info = Info::load(dir)?;
    let features = info.own_features();
    let keys = store_keys(&features, opts)?;
    let (episodes, tasks) = if info.per_episode_files() {
        (
            read_episodes_v2(dir, &info, &features)?,
            read_tasks_v2(dir)?,
        )
    } else {
        (read_episodes(dir, &info, &features)?, read_tasks(dir)?)
    };
    let partial = PathBuf::from(format!("{}.partial", out.display()));
    let mut writer = open_writer(dir, &partial, &info, &features, &keys, &tasks)?;
    let mut data: Option<DataFile> = None;
    let mut videos: HashMap<String, (PathBuf, VideoReader)> = HashMap::new();
    for (i, ep) in episodes.iter().enumerate().skip(writer.num_episodes()) {
        let path = info.data_file(dir, ep.data.0, ep.data.1);
        if data.as_ref().is_none_or(|d| d.table.path != path) {
            data = Some(DataFile::read(&path)?);
        }
        let file = data.as_ref().expect("read above");
        let episode = read_episode(dir, &info, &features, &keys, ep, file, &mut videos)
            .with_context(|| format!("episode {}", ep.index))?;
        writer.append_episode(&episode)?;
        progress(i + 1, episodes.len());
    }
    drop(videos);
    drop(writer);
    std::fs::rename(&partial, out)
        .with_context(|| format!("moving {} to {}", partial.display(), out.display()))?;
    Ok(ImportSummary {
        episodes: episodes.len(),
        frames: episodes.iter().map(|e| (e.to - e.from) as usize).sum(),
        cameras: cameras(&features, &keys),
        keys: features.iter().map(|(k, _)| k.clone()).zip(keys).collect(),
    })
}

/// The camera names of the stored images.
fn cameras(features: &[(String, Feature)], keys: &[String]) -> Vec<String> {
    features
        .iter()
        .zip(keys)
        .filter(|((_, f), _)| f.is_visual())
        .map(|(_, k)| manirep_data::keys::camera_name(k).to_string())
        .collect()
}

/// The store key of every feature; two features must not meet in one key.
fn store_keys(features: &[(String, Feature)], opts: &ImportOptions) -> Result<Vec<String>> {
    let cameras: Vec<&str> = features
        .iter()
        .filter(|(_, f)| f.is_visual())
        .map(|(n, _)| n.as_str())
        .collect();
    opts.check_renames(&cameras)?;
    // The keys LeRobot's own columns are stored under.
    let mut seen: HashMap<String, &str> =
        [("timestamp", "timestamp"), ("task_index", "task_index")]
            .into_iter()
            .map(|(k, f)| (k.to_string(), f))
            .collect();
    let mut out = Vec::new();
    for (name, f) in features {
        if !f.is_visual() && store_dtype(&f.dtype).is_none() {
            bail!(
                "feature '{name}': dtype '{}' has no store equivalent (numbers, bool, image, video)",
                f.dtype
            );
        }
        if f.is_visual() && (f.shape.len() != 3 || f.shape[2] != 3) {
            bail!(
                "feature '{name}': shape {:?}, expected (height, width, 3)",
                f.shape
            );
        }
        let key = if f.is_visual() {
            opts.camera_key(name)
        } else {
            store_key_of_feature(name, false)
        };
        if let Some(other) = seen.insert(key.clone(), name) {
            bail!("features '{other}' and '{name}' would both be stored as '{key}'");
        }
        out.push(key);
    }
    Ok(out)
}

fn open_writer(
    dir: &Path,
    partial: &Path,
    info: &Info,
    features: &[(String, Feature)],
    keys: &[String],
    tasks: &[String],
) -> Result<StoreWriter> {
    let source = json!({
        "format": "lerobot",
        "dir": std::fs::canonicalize(dir)?.display().to_string(),
        "codebase_version": info.codebase_version,
        "total_episodes": info.total_episodes,
        "total_frames": info.total_frames,
        "keys": keys,
    });
    if partial.join("zarr.json").exists() {
        let w = StoreWriter::open_append(partial)?;
        if w.attrs().get("source") != Some(&source) {
            bail!(
                "{}: a partial import of another dataset; remove it or choose a new --out",
                partial.display()
            );
        }
        return Ok(w);
    }
    let key_map: Map<String, Value> = keys
        .iter()
        .zip(features)
        .map(|(k, (name, _))| (k.clone(), Value::from(name.as_str())))
        .collect();
    let mut attrs = Map::new();
    attrs.insert("source".into(), source);
    attrs.insert("fps".into(), json!(info.fps));
    attrs.insert("cameras".into(), json!(cameras(features, keys)));
    attrs.insert("tasks".into(), json!(tasks));
    attrs.insert(
        "lerobot".into(),
        json!({
            "keys": key_map,
            "features": info.features,
            "robot_type": info.robot_type,
        }),
    );
    attrs.insert(
        "writer".into(),
        format!("manirep {}", env!("CARGO_PKG_VERSION")).into(),
    );
    Ok(StoreWriter::create(partial, attrs)?)
}

/// Every `meta/episodes/chunk-*/file-*.parquet` row, by episode index.
fn read_episodes(
    dir: &Path,
    info: &Info,
    features: &[(String, Feature)],
) -> Result<Vec<EpisodeMeta>> {
    let root = dir.join("meta/episodes");
    let files = parquet_files(&root)?;
    if files.is_empty() {
        bail!(
            "{}: no episode metadata (expected {})",
            root.display(),
            fill(EPISODES_PATH, None, 0, 0)
        );
    }
    let video_keys: Vec<&String> = features
        .iter()
        .filter(|(_, f)| f.dtype == "video")
        .map(|(k, _)| k)
        .collect();
    let mut out = Vec::new();
    for path in files {
        let t = Table::read(&path)?;
        let col = |name: &str| t.i64s(name);
        let (index, from, to) = (
            col("episode_index")?,
            col("dataset_from_index")?,
            col("dataset_to_index")?,
        );
        let (chunk, file) = (col("data/chunk_index")?, col("data/file_index")?);
        let mut spans = BTreeMap::new();
        for k in &video_keys {
            let c = col(&format!("videos/{k}/chunk_index"))?;
            let f = col(&format!("videos/{k}/file_index"))?;
            let ts = t.f64s(&format!("videos/{k}/from_timestamp"))?;
            spans.insert(k.to_string(), (c, f, ts));
        }
        for r in 0..t.num_rows() {
            out.push(EpisodeMeta {
                index: index[r],
                from: from[r],
                to: to[r],
                data: (chunk[r], file[r]),
                videos: spans
                    .iter()
                    .map(|(k, (c, f, ts))| (k.clone(), (c[r], f[r], ts[r])))
                    .collect(),
            });
        }
    }
    check_episodes(out, info, &root)
}

/// Episodes in index order, each listed once, as many as info.json says.
fn check_episodes(
    mut out: Vec<EpisodeMeta>,
    info: &Info,
    origin: &Path,
) -> Result<Vec<EpisodeMeta>> {
    out.sort_by_key(|e| e.index);
    for pair in out.windows(2) {
        if pair[0].index == pair[1].index {
            bail!(
                "{}: episode {} is listed twice",
                origin.display(),
                pair[0].index
            );
        }
    }
    if out.len() != info.total_episodes {
        bail!(
            "{}: {} episodes, info.json's total_episodes is {}",
            origin.display(),
            out.len(),
            info.total_episodes
        );
    }
    Ok(out)
}

/// Format v2.x's `meta/episodes.jsonl`: episode e's frames follow those of the episodes
/// before it; its data and videos are file e of chunk e / chunks_size, each video from 0 s.
fn read_episodes_v2(
    dir: &Path,
    info: &Info,
    features: &[(String, Feature)],
) -> Result<Vec<EpisodeMeta>> {
    let path = dir.join(EPISODES_JSONL_PATH);
    let mut listed = Vec::new();
    for (n, line) in json_lines(&path)?.into_iter().enumerate() {
        let field = |k: &str| {
            line.get(k)
                .and_then(Value::as_i64)
                .with_context(|| format!("{}: line {}: no integer '{k}'", path.display(), n + 1))
        };
        let (index, length) = (field("episode_index")?, field("length")?);
        if index < 0 || length < 0 {
            bail!(
                "{}: line {}: negative episode_index or length",
                path.display(),
                n + 1
            );
        }
        listed.push((index, length));
    }
    listed.sort();
    let chunk = |e: i64| e / info.chunks_size.max(1) as i64;
    let mut from = 0;
    let mut out = Vec::with_capacity(listed.len());
    for (index, length) in listed {
        out.push(EpisodeMeta {
            index,
            from,
            to: from + length,
            data: (chunk(index), index),
            videos: features
                .iter()
                .filter(|(_, f)| f.dtype == "video")
                .map(|(k, _)| (k.clone(), (chunk(index), index, 0.0)))
                .collect(),
        });
        from += length;
    }
    check_episodes(out, info, &path)
}

/// The objects of a JSON-lines file, blank lines skipped.
fn json_lines(path: &Path) -> Result<Vec<Map<String, Value>>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(n, l)| {
            serde_json::from_str::<Map<String, Value>>(l)
                .with_context(|| format!("{}: line {}: not a JSON object", path.display(), n + 1))
        })
        .collect()
}

/// Format v2.x's `meta/tasks.jsonl`: the task strings in task_index order.
fn read_tasks_v2(dir: &Path) -> Result<Vec<String>> {
    let path = dir.join(TASKS_JSONL_PATH);
    let mut tasks = Vec::new();
    for (n, line) in json_lines(&path)?.into_iter().enumerate() {
        let index = line.get("task_index").and_then(Value::as_u64);
        let task = line.get("task").and_then(Value::as_str);
        let (Some(index), Some(task)) = (index, task) else {
            bail!(
                "{}: line {}: needs 'task_index' and 'task'",
                path.display(),
                n + 1
            );
        };
        tasks.push((index as usize, task.to_string()));
    }
    tasks.sort();
    for (i, (index, _)) in tasks.iter().enumerate() {
        if *index != i {
            bail!("{}: no task {i}", path.display());
        }
    }
    Ok(tasks.into_iter().map(|(_, t)| t).collect())
}

/// The Parquet files under `root/<chunk>/`, in path order.
fn parquet_files(root: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let Ok(chunks) = std::fs::read_dir(root) else {
        return Ok(out);
    };
    for chunk in chunks.flatten().map(|e| e.path()).filter(|p| p.is_dir()) {
        for f in std::fs::read_dir(&chunk)?.flatten().map(|e| e.path()) {
            if f.extension().is_some_and(|x| x == "parquet") {
                out.push(f);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// `meta/tasks.parquet`: the task strings in task_index order.
fn read_tasks(dir: &Path) -> Result<Vec<String>> {
    let path = dir.join(TASKS_PATH);
    let t = Table::read(&path)?;
    let index = t.i64s("task_index")?;
    let names = t.first_string_column()?;
    let mut tasks = vec![None; index.len()];
    for (i, name) in index.into_iter().zip(names) {
        let slot = usize::try_from(i)
            .ok()
            .and_then(|i| tasks.get_mut(i))
            .with_context(|| format!("{}: task_index {i} out of range", path.display()))?;
        *slot = Some(name);
    }
    tasks
        .into_iter()
        .enumerate()
        .map(|(i, t)| t.with_context(|| format!("{}: no task {i}", path.display())))
        .collect()
}

/// A data file and the columns that place its rows.
struct DataFile {
    table: Table,
    row_of_index: HashMap<i64, usize>,
    episode: Vec<i64>,
    frame: Vec<i64>,
    timestamp: Vec<f64>,
}

impl DataFile {
    fn read(path: &Path) -> Result<DataFile> {
        let table = Table::read(path)?;
        let index = table.i64s("index")?;
        let row_of_index = index.iter().enumerate().map(|(r, &i)| (i, r)).collect();
        Ok(DataFile {
            episode: table.i64s("episode_index")?,
            frame: table.i64s("frame_index")?,
            timestamp: table.f64s("timestamp")?,
            row_of_index,
            table,
        })
    }

    /// The rows of global frames `from..to`, checked to be episode `episode`'s frames 0, 1, ...
    fn rows(&self, from: i64, to: i64, episode: i64) -> Result<Vec<usize>> {
        let path = self.table.path.display();
        (from..to)
            .map(|i| {
                let r = *self
                    .row_of_index
                    .get(&i)
                    .with_context(|| format!("{path}: no row with index {i}"))?;
                if self.episode[r] != episode || self.frame[r] != i - from {
                    bail!(
                        "{path}: row {r} (index {i}) is frame {} of episode {}, expected frame {} of episode {episode}",
                        self.frame[r],
                        self.episode[r],
                        i - from
                    );
                }
                Ok(r)
            })
            .collect()
    }
}

fn read_episode(
    dir: &Path,
    info: &Info,
    features: &[(String, Feature)],
    keys: &[String],
    ep: &EpisodeMeta,
    file: &DataFile,
    videos: &mut HashMap<String, (PathBuf, VideoReader)>,
) -> Result<Episode> {
    let rows = file.rows(ep.from, ep.to, ep.index)?;
    let len = rows.len();
    let mut out = Episode::new();
    let t = &file.table;
    for ((name, f), key) in features.iter().zip(keys) {
        let mut shape = vec![len];
        shape.extend(&f.shape);
        let values = match f.dtype.as_str() {
            "image" => Values::U8(decode_images(t, name, &rows, f, dir)?),
            "video" => Values::U8(video_frames(dir, info, name, f, ep, &rows, file, videos)?),
            dtype => {
                let dt = store_dtype(dtype).expect("checked by store_keys");
                t.numbers(name, &rows, f.shape.iter().product(), dt)?
            }
        };
        out.insert(key.as_str(), ArrayData::new(shape, values));
    }
    let ts: Vec<f32> = rows.iter().map(|&r| file.timestamp[r] as f32).collect();
    out.insert("timestamp", ArrayData::new(vec![len, 1], Values::F32(ts)));
    out.insert(
        "task_index",
        ArrayData::new(vec![len, 1], t.numbers("task_index", &rows, 1, DType::I64)?),
    );
    Ok(out)
}

fn decode_images(
    t: &Table,
    name: &str,
    rows: &[usize],
    f: &Feature,
    dir: &Path,
) -> Result<Vec<u8>> {
    let (h, w) = (f.shape[0], f.shape[1]);
    let mut out = Vec::with_capacity(rows.len() * h * w * 3);
    for (bytes, &row) in t.image_bytes(name, rows, dir)?.into_iter().zip(rows) {
        let img = image::load_from_memory(&bytes)
            .with_context(|| {
                format!(
                    "{}: column '{name}' row {row}: not a decodable image",
                    t.path.display()
                )
            })?
            .to_rgb8();
        if (img.height() as usize, img.width() as usize) != (h, w) {
            bail!(
                "{}: column '{name}' row {row}: image of {}x{}, info.json says {w}x{h}",
                t.path.display(),
                img.width(),
                img.height()
            );
        }
        out.extend_from_slice(img.as_raw());
    }
    Ok(out)
}

#[allow(clippy::too_many_arguments)]
fn video_frames(
    dir: &Path,
    info: &Info,
    name: &str,
    f: &Feature,
    ep: &EpisodeMeta,
    rows: &[usize],
    file: &DataFile,
    videos: &mut HashMap<String, (PathBuf, VideoReader)>,
) -> Result<Vec<u8>> {
    let (chunk, index, start) = ep.videos[name];
    let path = info.video_file(dir, name, chunk, index)?;
    if videos.get(name).is_none_or(|(p, _)| *p != path) {
        let reader = VideoReader::open(&path, f.shape[0], f.shape[1])?;
        videos.insert(name.to_string(), (path.clone(), reader));
    }
    let reader = &mut videos.get_mut(name).expect("opened above").1;
    let mut out = Vec::with_capacity(rows.len() * f.shape.iter().product::<usize>());
    for &r in rows {
        out.extend(reader.frame_at(start + file.timestamp[r], TOLERANCE_S)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn numbers(shape: usize) -> Feature {
        serde_json::from_value(json!({ "dtype": "float32", "shape": [shape] })).unwrap()
    }

    #[test]
    fn two_features_never_share_a_key() {
        let f = |name: &str| (name.to_string(), numbers(2));
        let e = store_keys(
            &[f("observation.velocity"), f("velocity")],
            &ImportOptions::default(),
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "features 'observation.velocity' and 'velocity' would both be stored as 'velocity'"
        );
        let e = store_keys(&[f("observation.timestamp")], &ImportOptions::default()).unwrap_err();
        assert!(
            e.to_string()
                .contains("'timestamp' and 'observation.timestamp'"),
            "{e}"
        );
        assert_eq!(
            store_keys(
                &[f("observation.state"), f("action")],
                &ImportOptions::default()
            )
            .unwrap(),
            ["agent_pos", "action"]
        );
    }
}
