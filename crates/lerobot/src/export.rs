//! `manirep data export lerobot`: a store as a LeRobot v3 dataset.
//!
//! Cameras (`image_<camera>` arrays) become AV1 videos, as LeRobot records them, or PNG images
//! inside the Parquet files (lossless, `ImageStorage::Png`); every other array becomes a
//! numeric feature. Data files are cut at LeRobot's 100 MB and video files at 200 MB, between
//! episodes. The dataset is built at `<out>.partial` and renamed when complete; a failed export
//! removes it, and one killed leaves only `<out>.partial`, which the next export replaces.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use arrow_array::builder::{BinaryBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array, Int64Array,
    ListArray, RecordBatch, StringArray, StructArray, UInt8Array,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, Fields, Schema};
use manirep_data::keys::{self, CameraArray};
use manirep_data::store::{ArrayData, DType, EpisodeStore, Values};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{Map, Value, json};

use crate::info::*;
use crate::names::feature_of_store_key;
use crate::stats::{self, Leaf, Stats};
use crate::video::{self, VideoWriter};

/// How camera frames are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageStorage {
    /// One AV1 video per camera (LeRobot's default; lossy).
    Video,
    /// PNG images in the Parquet data files (lossless).
    Png,
}

#[derive(Clone, Debug)]
pub struct ExportOptions {
    pub images: ImageStorage,
    /// Frames per second; the store's `fps` attribute when absent.
    pub fps: Option<f64>,
    /// The task string of every episode of a store without `tasks`; the store's `task`.
    pub task: Option<String>,
    pub robot_type: Option<String>,
    /// Only these store keys (`action` is always exported); every key when `None`.
    pub keys: Option<Vec<String>>,
}

#[derive(Debug)]
pub struct ExportSummary {
    pub episodes: usize,
    pub frames: usize,
    /// (store key, LeRobot feature).
    pub features: Vec<(String, String)>,
}

/// One exported array.
struct Column {
    key: String,
    feature: String,
    /// LeRobot dtype: "float32", ..., "bool", "video", "image".
    dtype: String,
    shape: Vec<usize>,
}

impl Column {
    fn is_visual(&self) -> bool {
        self.dtype == "video" || self.dtype == "image"
    }
}

/// The store keys LeRobot's default columns are made from.
const TIMESTAMP: &str = "timestamp";
const TASK_INDEX: &str = "task_index";

pub fn export(
    store_path: &Path,
    out: &Path,
    opts: &ExportOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ExportSummary> {
    if out.exists() {
        bail!("{}: exists; choose a new --out", out.display());
    }
    let store = EpisodeStore::open(store_path)?;
    let fps = match opts
        .fps
        .or_else(|| store.attrs().get("fps").and_then(Value::as_f64))
    {
        Some(f) if f > 0.0 => f,
        Some(f) => bail!("--fps {f} is not positive"),
        None => bail!(
            "{}: the store does not record its frame rate; pass --fps (PushT 10, robosuite 20)",
            store_path.display()
        ),
    };
    let columns = columns(&store, opts)?;
    let (tasks, task_of_frame) = tasks(&store, opts)?;
    let partial = PathBuf::from(format!("{}.partial", out.display()));
    if partial.exists() {
        std::fs::remove_dir_all(&partial)
            .with_context(|| format!("{}: cannot remove", partial.display()))?;
    }
    std::fs::create_dir_all(&partial)
        .with_context(|| format!("{}: cannot create", partial.display()))?;
    let written = write_dataset(
        &store,
        &partial,
        &columns,
        fps,
        &tasks,
        &task_of_frame,
        progress,
    )
    .and_then(|writer| writer.finish(&tasks, opts, store_path));
    if let Err(e) = written {
        // Nothing half-written stays behind.
        let _ = std::fs::remove_dir_all(&partial);
        return Err(e);
    }
    let frames = store.num_frames();
    let total = store.num_episodes();
    std::fs::rename(&partial, out)
        .with_context(|| format!("moving {} to {}", partial.display(), out.display()))?;
    Ok(ExportSummary {
        episodes: total,
        frames,
        features: columns.into_iter().map(|c| (c.key, c.feature)).collect(),
    })
}

/// Every episode of `store` into the dataset at `partial`; returns the writer to finish.
fn write_dataset(
    store: &EpisodeStore,
    partial: &Path,
    columns: &[Column],
    fps: f64,
    tasks: &[String],
    task_of_frame: &TaskOfFrame,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<DatasetWriter> {
    let mut writer = DatasetWriter::new(partial, columns, fps)?;
    let total = store.num_episodes();
    for e in 0..total {
        let frames = store.episode_range(e);
        let mut arrays = BTreeMap::new();
        for c in columns {
            let a = store.read(&c.key, frames.clone())?;
            // Only floats can be non-finite; images and integers are not converted to look.
            let bad = match &a.values {
                Values::F32(v) => v.iter().position(|x| !x.is_finite()),
                Values::F64(v) => v.iter().position(|x| !x.is_finite()),
                _ => None,
            };
            if let Some(i) = bad {
                let per = a.frame_shape().iter().product::<usize>().max(1);
                bail!(
                    "{}: '{}' is not finite at frame {} of episode {e}",
                    store.path().display(),
                    c.key,
                    i / per
                );
            }
            arrays.insert(c.key.clone(), a);
        }
        let timestamps = match store.key(TIMESTAMP) {
            Some(_) => store.read(TIMESTAMP, frames.clone())?.values.to_f32(),
            None => (0..frames.len()).map(|t| (t as f64 / fps) as f32).collect(),
        };
        let task_index = task_of_frame(store, frames.clone())?;
        writer
            .episode(e, &arrays, &timestamps, &task_index, tasks)
            .with_context(|| format!("episode {e}"))?;
        progress(e + 1, total);
    }
    Ok(writer)
}

/// The exported arrays: every key but the ones the default columns come from.
fn columns(store: &EpisodeStore, opts: &ExportOptions) -> Result<Vec<Column>> {
    if let Some(k) = opts.keys.iter().flatten().find(|k| store.key(k).is_none()) {
        bail!("{}: no key '{k}' to export", store.path().display());
    }
    let chosen = |k: &str| {
        opts.keys
            .as_ref()
            .is_none_or(|w| k == keys::ACTION || w.iter().any(|x| x == k))
    };
    let lerobot = store.attrs().get("lerobot");
    let imported = lerobot
        .and_then(|l| l.get("keys"))
        .and_then(Value::as_object);
    let features = lerobot.and_then(|l| l.get("features"));
    let mut out = Vec::new();
    for k in store.keys() {
        if k.name == TIMESTAMP || k.name == TASK_INDEX || !chosen(&k.name) {
            continue;
        }
        let shape = k.frame_shape().to_vec();
        let camera = CameraArray::parse(&k.name).is_some_and(|(a, _)| a == CameraArray::Image)
            && k.dtype == DType::U8
            && shape.len() == 3
            && shape[2] == 3;
        let feature = imported
            .and_then(|m| m.get(&k.name))
            .and_then(Value::as_str)
            .map_or_else(|| feature_of_store_key(&k.name), str::to_string);
        let original = features
            .and_then(|f| f.get(&feature))
            .and_then(|f| f.get("dtype"))
            .and_then(Value::as_str);
        let dtype = if camera {
            match opts.images {
                ImageStorage::Video => "video",
                ImageStorage::Png => "image",
            }
            .to_string()
        } else if original == Some("bool") && k.dtype == DType::U8 {
            "bool".to_string()
        } else {
            k.dtype.name().to_string()
        };
        let shape = if shape.is_empty() { vec![1] } else { shape };
        out.push(Column {
            key: k.name,
            feature,
            dtype,
            shape,
        });
    }
    if !out.iter().any(|c| c.key == keys::ACTION) {
        bail!("{}: no 'action' array to export", store.path().display());
    }
    Ok(out)
}

type TaskOfFrame = Box<dyn Fn(&EpisodeStore, std::ops::Range<usize>) -> Result<Vec<i64>>>;

/// The task strings, and how to find each frame's task index: an imported store's
/// `task_index` and `tasks`, else one task for every frame.
fn tasks(store: &EpisodeStore, opts: &ExportOptions) -> Result<(Vec<String>, TaskOfFrame)> {
    let stored: Option<Vec<String>> = store
        .attrs()
        .get("tasks")
        .and_then(|t| serde_json::from_value(t.clone()).ok());
    if let (Some(tasks), Some(_), None) = (stored, store.key(TASK_INDEX), &opts.task) {
        let n = tasks.len() as i64;
        let f: TaskOfFrame = Box::new(move |s, frames| {
            let v = s.read(TASK_INDEX, frames)?.values;
            let Values::I64(v) = v else {
                bail!("{}: task_index is not int64", s.path().display())
            };
            if let Some(bad) = v.iter().find(|&&t| t < 0 || t >= n) {
                bail!("{}: task_index {bad} has no task", s.path().display());
            }
            Ok(v)
        });
        return Ok((tasks, f));
    }
    let task = opts
        .task
        .clone()
        .or_else(|| {
            store
                .attrs()
                .get("task")
                .and_then(Value::as_str)
                .map(String::from)
        })
        .unwrap_or_else(|| "manirep demonstrations".to_string());
    Ok((vec![task], Box::new(|_, frames| Ok(vec![0; frames.len()]))))
}

/// The files of the dataset being written.
struct DatasetWriter {
    root: PathBuf,
    columns: Vec<Column>,
    fps: f64,
    schema: Arc<Schema>,
    data: Option<(ArrowWriter<File>, (i64, i64))>,
    next_data_file: (i64, i64),
    videos: BTreeMap<String, OpenVideo>,
    episodes: Vec<EpisodeRow>,
    /// The whole dataset's statistics, per feature.
    stats: BTreeMap<String, Stats>,
    frames: usize,
}

struct OpenVideo {
    writer: Option<VideoWriter>,
    file: (i64, i64),
    /// Frames already in the current file.
    frames: usize,
}

struct EpisodeRow {
    length: usize,
    tasks: Vec<String>,
    data: (i64, i64),
    from: usize,
    /// Per video key: (chunk, file, from_timestamp, to_timestamp).
    videos: Vec<(i64, i64, f64, f64)>,
    /// This episode's statistics, per feature (its `stats/<feature>/<name>` columns).
    stats: BTreeMap<String, Value>,
}

/// One integer of an episode's row.
type RowField = dyn Fn(&EpisodeRow) -> i64;

/// The next (chunk, file) of LeRobot's numbering.
fn next_file((chunk, file): (i64, i64)) -> (i64, i64) {
    if file + 1 == CHUNKS_SIZE as i64 {
        (chunk + 1, 0)
    } else {
        (chunk, file + 1)
    }
}

impl DatasetWriter {
    fn new(root: &Path, columns: &[Column], fps: f64) -> Result<DatasetWriter> {
        let mut fields = Vec::new();
        let mut videos = BTreeMap::new();
        for c in columns {
            if c.dtype == "video" {
                videos.insert(
                    c.feature.clone(),
                    OpenVideo {
                        writer: None,
                        file: (0, 0),
                        frames: 0,
                    },
                );
            } else {
                fields.push(Field::new(&c.feature, arrow_type(c), false));
            }
        }
        for (name, dtype) in DEFAULT_FEATURES {
            let t = if dtype == "float32" {
                DataType::Float32
            } else {
                DataType::Int64
            };
            fields.push(Field::new(name, t, false));
        }
        let hf = json!({ "info": { "features": hf_features(columns) } });
        let schema = Schema::new(fields).with_metadata(
            [("huggingface".to_string(), hf.to_string())]
                .into_iter()
                .collect::<std::collections::HashMap<_, _>>(),
        );
        Ok(DatasetWriter {
            root: root.to_path_buf(),
            columns: columns.iter().map(clone_column).collect(),
            fps,
            schema: Arc::new(schema),
            data: None,
            next_data_file: (0, 0),
            videos,
            episodes: Vec::new(),
            stats: empty_stats(columns),
            frames: 0,
        })
    }

    fn episode(
        &mut self,
        e: usize,
        arrays: &BTreeMap<String, ArrayData>,
        timestamps: &[f32],
        task_index: &[i64],
        tasks: &[String],
    ) -> Result<()> {
        let len = timestamps.len();
        let data = self.data_file()?;
        let mut video_spans = Vec::new();
        let mut batch_columns: Vec<ArrayRef> = Vec::new();
        let mut episode_stats = empty_stats(&self.columns);
        for c in &self.columns {
            let a = &arrays[&c.key];
            let stats = episode_stats.get_mut(&c.feature).expect("one per column");
            if c.is_visual() {
                let Values::U8(px) = &a.values else {
                    unreachable!("cameras are uint8")
                };
                stats.add_pixels(px, len);
            } else {
                stats.add_numbers(&a.values.to_f64());
            }
            match c.dtype.as_str() {
                "video" => {
                    let v = self.videos.get_mut(&c.feature).expect("one per video");
                    video_spans.push(write_video(
                        &self.root, &c.feature, c, v, a, timestamps, self.fps,
                    )?);
                }
                "image" => batch_columns.push(png_column(a, c)?),
                _ => batch_columns.push(numeric_column(a, c)),
            }
        }
        let from = self.frames;
        let defaults: [Vec<f64>; 5] = [
            timestamps.iter().map(|&t| t as f64).collect(),
            (0..len).map(|t| t as f64).collect(),
            vec![e as f64; len],
            (from..from + len).map(|i| i as f64).collect(),
            task_index.iter().map(|&t| t as f64).collect(),
        ];
        for ((name, _), values) in DEFAULT_FEATURES.iter().zip(&defaults) {
            episode_stats
                .get_mut(*name)
                .expect("defaults")
                .add_numbers(values);
        }
        let mut stats = BTreeMap::new();
        for (feature, mut s) in episode_stats {
            self.stats
                .get_mut(&feature)
                .expect("same features")
                .absorb(&s);
            stats.insert(feature, s.summarise());
        }
        batch_columns.push(Arc::new(Float32Array::from(timestamps.to_vec())));
        batch_columns.push(Arc::new(Int64Array::from_iter_values(0..len as i64)));
        batch_columns.push(Arc::new(Int64Array::from(vec![e as i64; len])));
        batch_columns.push(Arc::new(Int64Array::from_iter_values(
            from as i64..(from + len) as i64,
        )));
        batch_columns.push(Arc::new(Int64Array::from(task_index.to_vec())));
        let batch = RecordBatch::try_new(self.schema.clone(), batch_columns)
            .context("assembling the episode's rows")?;
        let (w, _) = self.data.as_mut().expect("opened by data_file");
        w.write(&batch).context("writing Parquet")?;
        let mut episode_tasks: Vec<String> = Vec::new();
        for &t in task_index {
            let name = &tasks[t as usize];
            if !episode_tasks.contains(name) {
                episode_tasks.push(name.clone());
            }
        }
        self.episodes.push(EpisodeRow {
            length: len,
            tasks: episode_tasks,
            data,
            from,
            videos: video_spans,
            stats,
        });
        self.frames += len;
        Ok(())
    }

    /// The data file this episode goes into: the current one, or the next once it holds
    /// LeRobot's 100 MB.
    fn data_file(&mut self) -> Result<(i64, i64)> {
        if let Some((w, file)) = &self.data {
            if w.bytes_written() + w.in_progress_size() < DATA_FILE_MB * (1 << 20) {
                return Ok(*file);
            }
            let (w, _) = self.data.take().expect("checked");
            w.close().context("closing a Parquet data file")?;
        }
        let file = self.next_data_file;
        self.next_data_file = next_file(file);
        let path = self
            .root
            .join(fill(DEFAULT_DATA_PATH, None, file.0, file.1));
        std::fs::create_dir_all(path.parent().expect("has a chunk directory"))?;
        let f =
            File::create(&path).with_context(|| format!("{}: cannot create", path.display()))?;
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .build();
        let w = ArrowWriter::try_new(f, self.schema.clone(), Some(props))?;
        self.data = Some((w, file));
        Ok(file)
    }

    fn finish(mut self, tasks: &[String], opts: &ExportOptions, store: &Path) -> Result<()> {
        if let Some((w, _)) = self.data.take() {
            w.close().context("closing a Parquet data file")?;
        }
        for v in self.videos.values_mut() {
            if let Some(w) = v.writer.take() {
                w.finish()?;
            }
        }
        self.write_episodes()?;
        write_tasks(&self.root, tasks)?;
        let stats: Map<String, Value> = self
            .stats
            .iter_mut()
            .map(|(k, s)| (k.clone(), s.summarise()))
            .collect();
        write_json(&self.root.join(STATS_PATH), &Value::Object(stats))?;
        let info = self.info(tasks.len(), opts, store);
        write_json(&self.root.join(INFO_PATH), &info)
    }

    fn info(&self, total_tasks: usize, opts: &ExportOptions, store: &Path) -> Value {
        let mut features = Map::new();
        for c in &self.columns {
            let mut f = json!({ "dtype": c.dtype, "shape": c.shape, "names": names_of(c) });
            if c.dtype == "video" {
                f["info"] = json!({
                    "video.height": c.shape[0],
                    "video.width": c.shape[1],
                    "video.codec": video::CODEC,
                    "video.pix_fmt": video::PIX_FMT,
                    "video.is_depth_map": false,
                    "video.fps": self.fps,
                    "video.channels": 3,
                    "has_audio": false,
                });
            }
            features.insert(c.feature.clone(), f);
        }
        for (name, dtype) in DEFAULT_FEATURES {
            features.insert(
                name.into(),
                json!({ "dtype": dtype, "shape": [1], "names": null }),
            );
        }
        let fps = if self.fps.fract() == 0.0 {
            json!(self.fps as i64)
        } else {
            json!(self.fps)
        };
        let keys: Map<String, Value> = self
            .columns
            .iter()
            .map(|c| (c.feature.clone(), Value::from(c.key.as_str())))
            .collect();
        json!({
            "codebase_version": CODEBASE_VERSION,
            "robot_type": opts.robot_type,
            "total_episodes": self.episodes.len(),
            "total_frames": self.frames,
            "total_tasks": total_tasks,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "fps": fps,
            "splits": { "train": format!("0:{}", self.episodes.len()) },
            "data_path": DEFAULT_DATA_PATH,
            "video_path": if self.videos.is_empty() { Value::Null } else { DEFAULT_VIDEO_PATH.into() },
            "features": features,
            "manirep": { "store": store.display().to_string(), "keys": keys },
        })
    }

    /// `meta/episodes/chunk-000/file-000.parquet`: one row per episode.
    fn write_episodes(&self) -> Result<()> {
        let rows = &self.episodes;
        let int = |f: &dyn Fn(&EpisodeRow) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from_iter_values(rows.iter().map(f)))
        };
        let mut fields = vec![Field::new("episode_index", DataType::Int64, false)];
        let mut cols: Vec<ArrayRef> =
            vec![Arc::new(Int64Array::from_iter_values(0..rows.len() as i64))];
        let item = Arc::new(Field::new("element", DataType::Utf8, true));
        let values = StringArray::from_iter_values(rows.iter().flat_map(|r| r.tasks.iter()));
        let offsets = OffsetBuffer::from_lengths(rows.iter().map(|r| r.tasks.len()));
        fields.push(Field::new("tasks", DataType::List(item.clone()), false));
        cols.push(Arc::new(ListArray::new(
            item,
            offsets,
            Arc::new(values),
            None,
        )));
        let plain: [(&str, &RowField); 5] = [
            ("length", &|r| r.length as i64),
            ("data/chunk_index", &|r| r.data.0),
            ("data/file_index", &|r| r.data.1),
            ("dataset_from_index", &|r| r.from as i64),
            ("dataset_to_index", &|r| (r.from + r.length) as i64),
        ];
        for (name, f) in plain {
            fields.push(Field::new(name, DataType::Int64, false));
            cols.push(int(f));
        }
        for (i, key) in self.videos.keys().enumerate() {
            for (what, k) in [("chunk_index", 0), ("file_index", 1)] {
                fields.push(Field::new(
                    format!("videos/{key}/{what}"),
                    DataType::Int64,
                    false,
                ));
                cols.push(int(&|r| if k == 0 { r.videos[i].0 } else { r.videos[i].1 }));
            }
            for (what, k) in [("from_timestamp", 0), ("to_timestamp", 1)] {
                fields.push(Field::new(
                    format!("videos/{key}/{what}"),
                    DataType::Float64,
                    false,
                ));
                let v = rows
                    .iter()
                    .map(|r| if k == 0 { r.videos[i].2 } else { r.videos[i].3 });
                cols.push(Arc::new(Float64Array::from_iter_values(v)));
            }
        }
        for feature in stats_order(&self.columns) {
            for stat in stats::names() {
                let values: Vec<&Value> = rows.iter().map(|r| &r.stats[&feature][stat]).collect();
                let col = nested_lists(values);
                let name = format!("stats/{feature}/{stat}");
                fields.push(Field::new(name, col.data_type().clone(), false));
                cols.push(col);
            }
        }
        for name in ["meta/episodes/chunk_index", "meta/episodes/file_index"] {
            fields.push(Field::new(name, DataType::Int64, false));
            cols.push(int(&|_| 0));
        }
        let path = self.root.join(fill(EPISODES_PATH, None, 0, 0));
        write_parquet(&path, Arc::new(Schema::new(fields)), cols)
    }
}

/// Empty statistics of every exported feature and of LeRobot's default columns.
fn empty_stats(columns: &[Column]) -> BTreeMap<String, Stats> {
    let mut stats = BTreeMap::new();
    for c in columns {
        let s = if c.is_visual() {
            Stats::pixels()
        } else {
            Stats::numbers(c.shape.iter().product(), Leaf::of(&c.dtype))
        };
        stats.insert(c.feature.clone(), s);
    }
    for (name, dtype) in DEFAULT_FEATURES {
        stats.insert(name.to_string(), Stats::numbers(1, Leaf::of(dtype)));
    }
    stats
}

/// The features with statistics in LeRobot's order: the exported ones, then the defaults.
fn stats_order(columns: &[Column]) -> Vec<String> {
    let exported = columns.iter().map(|c| c.feature.clone());
    exported
        .chain(DEFAULT_FEATURES.iter().map(|(name, _)| name.to_string()))
        .collect()
}

/// An Arrow column of `values`, one row each: JSON lists nested as deep as the first row's,
/// of numbers (Float64; Int64 for integers, as the counts are) or booleans.
fn nested_lists(values: Vec<&Value>) -> ArrayRef {
    if let Some(Value::Array(_)) = values.first() {
        let lists: Vec<&Vec<Value>> = values
            .iter()
            .map(|v| v.as_array().expect("rows of one shape"))
            .collect();
        let offsets = OffsetBuffer::from_lengths(lists.iter().map(|l| l.len()));
        let child = nested_lists(lists.iter().flat_map(|l| l.iter()).collect());
        let item = Arc::new(Field::new("element", child.data_type().clone(), true));
        return Arc::new(ListArray::new(item, offsets, child, None));
    }
    match values.first() {
        Some(Value::Bool(_)) => Arc::new(BooleanArray::from(
            values
                .iter()
                .map(|v| v.as_bool().expect("booleans"))
                .collect::<Vec<bool>>(),
        )),
        Some(Value::Number(n)) if !n.is_f64() => Arc::new(Int64Array::from_iter_values(
            values.iter().map(|v| v.as_i64().expect("integers")),
        )),
        _ => Arc::new(Float64Array::from_iter_values(
            values.iter().map(|v| v.as_f64().expect("numbers")),
        )),
    }
}

fn clone_column(c: &Column) -> Column {
    Column {
        key: c.key.clone(),
        feature: c.feature.clone(),
        dtype: c.dtype.clone(),
        shape: c.shape.clone(),
    }
}

/// The frames of one episode of one camera into its video file; the span it occupies.
fn write_video(
    root: &Path,
    feature: &str,
    c: &Column,
    v: &mut OpenVideo,
    a: &ArrayData,
    timestamps: &[f32],
    fps: f64,
) -> Result<(i64, i64, f64, f64)> {
    for (t, &ts) in timestamps.iter().enumerate() {
        if (ts as f64 - t as f64 / fps).abs() > 1e-4 {
            bail!(
                "frame {t} has timestamp {ts} s, not {t}/{fps}: a video holds evenly spaced frames; \
                 export the cameras as images (--images)"
            );
        }
    }
    if v.writer
        .as_ref()
        .is_some_and(|w| w.bytes() >= (VIDEO_FILE_MB << 20) as u64)
    {
        v.writer.take().expect("checked").finish()?;
        v.file = next_file(v.file);
        v.frames = 0;
    }
    if v.writer.is_none() {
        let path = root.join(fill(DEFAULT_VIDEO_PATH, Some(feature), v.file.0, v.file.1));
        v.writer = Some(VideoWriter::create(&path, c.shape[0], c.shape[1], fps)?);
    }
    let w = v.writer.as_mut().expect("opened above");
    let Values::U8(px) = &a.values else {
        unreachable!("cameras are uint8")
    };
    let frame = c.shape.iter().product::<usize>();
    for f in px.chunks_exact(frame) {
        w.push(f)?;
    }
    let from = v.frames as f64 / fps;
    v.frames += timestamps.len();
    Ok((v.file.0, v.file.1, from, v.frames as f64 / fps))
}

/// The Arrow type of a column: a number per frame, fixed-size lists (nested for more
/// dimensions), or the `datasets` image struct.
fn arrow_type(c: &Column) -> DataType {
    if c.dtype == "image" {
        return DataType::Struct(image_fields());
    }
    let mut t = leaf_type(&c.dtype);
    if c.shape == [1] {
        return t;
    }
    for &n in c.shape.iter().rev() {
        t = DataType::FixedSizeList(Arc::new(Field::new("element", t, false)), n as i32);
    }
    t
}

fn leaf_type(dtype: &str) -> DataType {
    match dtype {
        "bool" => DataType::Boolean,
        "uint8" => DataType::UInt8,
        "int32" => DataType::Int32,
        "int64" => DataType::Int64,
        "float64" => DataType::Float64,
        _ => DataType::Float32,
    }
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

fn numeric_column(a: &ArrayData, c: &Column) -> ArrayRef {
    let mut arr: ArrayRef = match (&a.values, c.dtype.as_str()) {
        (Values::U8(v), "bool") => Arc::new(BooleanArray::from(
            v.iter().map(|&x| x != 0).collect::<Vec<_>>(),
        )),
        (Values::U8(v), _) => Arc::new(UInt8Array::from(v.clone())),
        (Values::F32(v), _) => Arc::new(Float32Array::from(v.clone())),
        (Values::I32(v), _) => Arc::new(Int32Array::from(v.clone())),
        (Values::I64(v), _) => Arc::new(Int64Array::from(v.clone())),
        (Values::F64(v), _) => Arc::new(Float64Array::from(v.clone())),
    };
    if c.shape == [1] {
        return arr;
    }
    for &n in c.shape.iter().rev() {
        let field = Arc::new(Field::new("element", arr.data_type().clone(), false));
        arr = Arc::new(FixedSizeListArray::new(field, n as i32, arr, None));
    }
    arr
}

fn png_column(a: &ArrayData, c: &Column) -> Result<ArrayRef> {
    let (h, w) = (c.shape[0], c.shape[1]);
    let Values::U8(px) = &a.values else {
        unreachable!("cameras are uint8")
    };
    let mut bytes = BinaryBuilder::new();
    let mut paths = StringBuilder::new();
    for (t, frame) in px.chunks_exact(h * w * 3).enumerate() {
        let mut png = Vec::new();
        image::codecs::png::PngEncoder::new(&mut png)
            .write_image(frame, w as u32, h as u32, image::ExtendedColorType::Rgb8)
            .context("encoding a PNG")?;
        bytes.append_value(&png);
        paths.append_value(format!("frame-{t:06}.png"));
    }
    let s = StructArray::new(
        image_fields(),
        vec![Arc::new(bytes.finish()), Arc::new(paths.finish())],
        None,
    );
    Ok(Arc::new(s))
}

use image::ImageEncoder as _;

/// The `datasets` feature types (the Parquet files' `huggingface` metadata).
fn hf_features(columns: &[Column]) -> Value {
    let mut m = Map::new();
    for c in columns.iter().filter(|c| c.dtype != "video") {
        let value = |d: &str| json!({ "dtype": d, "_type": "Value" });
        let f = match c.shape.len() {
            _ if c.dtype == "image" => json!({ "_type": "Image" }),
            1 if c.shape == [1] => value(&c.dtype),
            1 => json!({ "feature": value(&c.dtype), "length": c.shape[0], "_type": "List" }),
            n => json!({ "shape": c.shape, "dtype": c.dtype, "_type": format!("Array{n}D") }),
        };
        m.insert(c.feature.clone(), f);
    }
    for (name, dtype) in DEFAULT_FEATURES {
        m.insert(name.into(), json!({ "dtype": dtype, "_type": "Value" }));
    }
    Value::Object(m)
}

fn names_of(c: &Column) -> Value {
    if c.is_visual() {
        json!(["height", "width", "channels"])
    } else {
        Value::Null
    }
}

/// `meta/tasks.parquet` as pandas writes a DataFrame indexed by the task strings.
fn write_tasks(root: &Path, tasks: &[String]) -> Result<()> {
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{ "name": null, "field_name": null, "pandas_type": "unicode",
                              "numpy_type": "object", "metadata": { "encoding": "UTF-8" } }],
        "columns": [
            { "name": "task_index", "field_name": "task_index", "pandas_type": "int64",
              "numpy_type": "int64", "metadata": null },
            { "name": null, "field_name": "__index_level_0__", "pandas_type": "unicode",
              "numpy_type": "object", "metadata": null }
        ],
        "attributes": {},
        "creator": { "library": "manirep", "version": env!("CARGO_PKG_VERSION") },
        "pandas_version": "2.0.0"
    });
    let schema = Schema::new(vec![
        Field::new("task_index", DataType::Int64, false),
        Field::new("__index_level_0__", DataType::Utf8, false),
    ])
    .with_metadata(
        [("pandas".to_string(), pandas.to_string())]
            .into_iter()
            .collect::<std::collections::HashMap<_, _>>(),
    );
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
        Arc::new(StringArray::from_iter_values(tasks)),
    ];
    write_parquet(&root.join(TASKS_PATH), Arc::new(schema), cols)
}

fn write_parquet(path: &Path, schema: Arc<Schema>, cols: Vec<ArrayRef>) -> Result<()> {
    std::fs::create_dir_all(path.parent().expect("inside the dataset"))?;
    let batch = RecordBatch::try_new(schema.clone(), cols)
        .with_context(|| format!("{}: assembling rows", path.display()))?;
    let f = File::create(path).with_context(|| format!("{}: cannot create", path.display()))?;
    let mut w = ArrowWriter::try_new(f, schema, None)?;
    w.write(&batch)?;
    w.close()?;
    Ok(())
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    std::fs::create_dir_all(path.parent().expect("inside the dataset"))?;
    std::fs::write(path, serde_json::to_string_pretty(v)? + "\n")
        .with_context(|| format!("{}: cannot write", path.display()))
}
