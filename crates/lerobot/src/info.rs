//! `meta/info.json`: the dataset's frame rate, features and file-path templates.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// The format version this crate writes (it reads v2.0, v2.1 and v3).
pub const CODEBASE_VERSION: &str = "v3.0";
/// LeRobot's defaults for a new dataset (`lerobot.datasets.utils`).
pub const DEFAULT_DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const DEFAULT_VIDEO_PATH: &str =
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
pub const EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const TASKS_PATH: &str = "meta/tasks.parquet";
/// Format v2.x: one line per episode (`episode_index`, `tasks`, `length`) and per task.
pub const EPISODES_JSONL_PATH: &str = "meta/episodes.jsonl";
pub const TASKS_JSONL_PATH: &str = "meta/tasks.jsonl";
pub const INFO_PATH: &str = "meta/info.json";
pub const STATS_PATH: &str = "meta/stats.json";
pub const CHUNKS_SIZE: usize = 1000;
pub const DATA_FILE_MB: usize = 100;
pub const VIDEO_FILE_MB: usize = 200;

/// The per-frame columns every LeRobot dataset has, besides its own features.
pub const DEFAULT_FEATURES: [(&str, &str); 5] = [
    ("timestamp", "float32"),
    ("frame_index", "int64"),
    ("episode_index", "int64"),
    ("index", "int64"),
    ("task_index", "int64"),
];

/// One feature of `info.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    /// "float32", "float64", "int64", "int32", "bool", "image", "video", ...
    pub dtype: String,
    /// Per-frame shape; (H, W, 3) for images and videos.
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: Value,
    /// Codec facts of a video feature (`video.codec`, `video.pix_fmt`, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<Value>,
}

impl Feature {
    pub fn is_visual(&self) -> bool {
        self.dtype == "image" || self.dtype == "video"
    }
}

/// `meta/info.json`; fields this crate does not use are kept in `rest`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: usize,
    pub total_frames: usize,
    #[serde(default)]
    pub total_tasks: usize,
    #[serde(default = "default_chunks_size")]
    pub chunks_size: usize,
    pub fps: f64,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    /// In the file's order (serde_json keeps it).
    pub features: Map<String, Value>,
    #[serde(flatten)]
    pub rest: Map<String, Value>,
}

fn default_chunks_size() -> usize {
    CHUNKS_SIZE
}

impl Info {
    /// Reads and checks `DIR/meta/info.json`: a v2.0, v2.1 or v3 dataset whose features parse.
    pub fn load(dir: &Path) -> Result<Info> {
        let path = dir.join(INFO_PATH);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: cannot read (not a LeRobot dataset?)", path.display()))?;
        let value: Value = serde_json::from_str(&text)
            .with_context(|| format!("{}: not valid JSON", path.display()))?;
        let version = value
            .get("codebase_version")
            .and_then(Value::as_str)
            .unwrap_or("none");
        if !(version.starts_with("v3.") || version == "v2.0" || version == "v2.1") {
            bail!(
                "{}: codebase_version {version}; manirep reads LeRobot v2.0, v2.1 and v3 datasets \
                 (convert an older one with lerobot's conversion scripts first)",
                path.display()
            );
        }
        let info: Info = serde_json::from_value(value)
            .with_context(|| format!("{}: not a LeRobot info.json", path.display()))?;
        for key in info.features.keys() {
            info.feature(key)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        }
        if info.fps.is_nan() || info.fps <= 0.0 {
            bail!("{}: fps {} is not positive", path.display(), info.fps);
        }
        Ok(info)
    }

    /// Format v2.x: a file per episode (data and each video), episodes and tasks listed in
    /// JSON lines, each episode's video starting at timestamp 0.
    pub fn per_episode_files(&self) -> bool {
        self.codebase_version.starts_with("v2.")
    }

    /// The feature `key`, parsed.
    pub fn feature(&self, key: &str) -> Result<Feature> {
        let v = self
            .features
            .get(key)
            .with_context(|| format!("no feature '{key}'"))?;
        serde_json::from_value(v.clone()).with_context(|| format!("feature '{key}' is malformed"))
    }

    /// Every feature but the default ones (timestamp, indices), in the file's order.
    pub fn own_features(&self) -> Vec<(String, Feature)> {
        self.features
            .keys()
            .filter(|k| !DEFAULT_FEATURES.iter().any(|(d, _)| d == k))
            .map(|k| (k.clone(), self.feature(k).expect("checked by load")))
            .collect()
    }

    pub fn data_file(&self, dir: &Path, chunk: i64, file: i64) -> PathBuf {
        dir.join(fill(&self.data_path, None, chunk, file))
    }

    pub fn video_file(&self, dir: &Path, key: &str, chunk: i64, file: i64) -> Result<PathBuf> {
        let template = self.video_path.as_deref().with_context(|| {
            format!("feature '{key}' is a video but info.json has no video_path")
        })?;
        Ok(dir.join(fill(template, Some(key), chunk, file)))
    }
}

/// A LeRobot path template (Python `str.format` with `{chunk_index:03d}`, `{file_index:03d}`,
/// `{video_key}`; v2.x's `{episode_chunk:03d}` and `{episode_index:06d}` are the chunk and
/// the file) filled in.
pub fn fill(template: &str, video_key: Option<&str>, chunk: i64, file: i64) -> String {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            break;
        };
        let field = &rest[open + 1..open + close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let width: usize = spec
            .trim_start_matches('0')
            .trim_end_matches('d')
            .parse()
            .unwrap_or(0);
        match name {
            "chunk_index" | "episode_chunk" => out.push_str(&format!("{chunk:0width$}")),
            "file_index" | "episode_index" => out.push_str(&format!("{file:0width$}")),
            "video_key" => out.push_str(video_key.unwrap_or("")),
            _ => out.push_str(&rest[open..=open + close]),
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_like_python_format() {
        assert_eq!(
            fill(DEFAULT_DATA_PATH, None, 0, 12),
            "data/chunk-000/file-012.parquet"
        );
        assert_eq!(
            fill(DEFAULT_VIDEO_PATH, Some("observation.images.top"), 3, 1),
            "videos/observation.images.top/chunk-003/file-001.mp4"
        );
        assert_eq!(fill("a/{chunk_index}/b", None, 7, 0), "a/7/b");
        assert_eq!(
            fill(
                "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
                Some("observation.image"),
                1,
                1042
            ),
            "videos/chunk-001/observation.image/episode_001042.mp4"
        );
    }
}
