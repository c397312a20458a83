//! Ego4D's hand-object interaction benchmark (FHO) into a manirep store, for seed 001's
//! fine-tuning on the data it was designed for, by users who hold it.
//!
//! Each clip of the state change / PNR file (`fho_oscc-pnr_*.json`: `clips[]` with
//! `video_uid`, `parent_start_frame`, `parent_end_frame`, `state_change`, `parent_pnr_frame`)
//! becomes an episode of `frames` frames sampled evenly from its span of the video
//! `<videos>/<video_uid>.mp4`, decoded by OpenCV's FFmpeg build in the worker's Python
//! (`manirep_worker.video_frames`), shorter side resized to `size` and centre-cropped. The PNR
//! frame becomes a 1 in `state_change` at the nearest sampled frame. The state change object
//! detection file (`fho_scod_*.json`: `clips[]` with `video_uid` and `pre_frame`, `pnr_frame`,
//! `post_frame`, each `{frame_number, bbox: [{object_type, bbox: {x, y, width, height}}]}`)
//! gives the boxes: each annotated frame's `object_of_change` and the hand (left or right)
//! whose box centre is nearest it go to the nearest sampled frame of a clip that spans it.
//! The keys are those `manirep annotate --aux tfd` writes for a simulated store, for camera
//! `ego`, so `manirep finetune` reads either.
//!
//! The store is written an episode at a time: a rerun with the same files and settings
//! appends the clips it lacks.

use manirep_data::keys::CameraArray;
use manirep_data::store::{ArrayData, Episode, EpisodeStore, StoreWriter, Values};
use serde::Deserialize;
use serde_json::{Value, json};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The camera name of an imported store.
pub const CAMERA: &str = "ego";

/// How clips become episodes.
#[derive(Clone, Debug, PartialEq)]
pub struct Ego4dOptions {
    /// Frames sampled per clip.
    pub frames: usize,
    /// Side of the square frames stored.
    pub size: usize,
    /// At most this many clips (in file order).
    pub limit: Option<usize>,
}

impl Default for Ego4dOptions {
    fn default() -> Self {
        Self {
            frames: 16,
            size: 96,
            limit: None,
        }
    }
}

#[derive(Deserialize)]
struct OsccFile {
    clips: Vec<OsccClip>,
}

#[derive(Deserialize)]
struct OsccClip {
    video_uid: String,
    parent_start_frame: u64,
    parent_end_frame: u64,
    #[serde(default)]
    state_change: Option<bool>,
    #[serde(default)]
    parent_pnr_frame: Option<u64>,
}

#[derive(Deserialize)]
struct ScodFile {
    clips: Vec<ScodClip>,
}

#[derive(Deserialize)]
struct ScodClip {
    video_uid: String,
    #[serde(default)]
    pre_frame: Option<ScodFrame>,
    #[serde(default)]
    pnr_frame: Option<ScodFrame>,
    #[serde(default)]
    post_frame: Option<ScodFrame>,
}

#[derive(Deserialize)]
struct ScodFrame {
    frame_number: u64,
    #[serde(default)]
    bbox: Vec<ScodBox>,
}

#[derive(Deserialize)]
struct ScodBox {
    object_type: String,
    bbox: PixelBox,
}

#[derive(Clone, Copy, Deserialize)]
struct PixelBox {
    x: f64,
    y: f64,
    width: f64,
    height: f64,
}

/// An annotated frame's hand and object boxes, in source pixels.
#[derive(Clone, Copy)]
struct Boxes {
    frame: u64,
    hand: Option<PixelBox>,
    object: Option<PixelBox>,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
}

/// The hand nearest the object of change (either hand when there is no object).
fn boxes_of(frame: &ScodFrame) -> Boxes {
    let find = |t: &str| {
        frame
            .bbox
            .iter()
            .find(|b| b.object_type == t)
            .map(|b| b.bbox)
    };
    let object = find("object_of_change");
    let centre = |b: &PixelBox| (b.x + b.width / 2.0, b.y + b.height / 2.0);
    let hands: Vec<PixelBox> = frame
        .bbox
        .iter()
        .filter(|b| b.object_type == "left_hand" || b.object_type == "right_hand")
        .map(|b| b.bbox)
        .collect();
    let hand = match object {
        Some(o) => {
            let (ox, oy) = centre(&o);
            let dist = |h: &PixelBox| {
                let (x, y) = centre(h);
                (x - ox).powi(2) + (y - oy).powi(2)
            };
            hands.into_iter().min_by(|a, b| dist(a).total_cmp(&dist(b)))
        }
        None => hands.first().copied(),
    };
    Boxes {
        frame: frame.frame_number,
        hand,
        object,
    }
}

/// Frame indices of a span sampled evenly, both ends included.
pub fn sample_frames(start: u64, end: u64, n: usize) -> Vec<u64> {
    if n == 1 || end <= start {
        return vec![start; n];
    }
    let span = (end - start) as f64;
    (0..n)
        .map(|i| start + (i as f64 * span / (n - 1) as f64).round() as u64)
        .collect()
}

/// The index of the sampled frame nearest `frame` (the first of a tie).
fn nearest(sampled: &[u64], frame: u64) -> usize {
    (0..sampled.len())
        .min_by_key(|&i| sampled[i].abs_diff(frame))
        .expect("frames > 0")
}

/// A source-pixel box in the stored frame's normalised (cx, cy, w, h): the shorter side scaled
/// to `size`, the centre `size` x `size` kept; `None` when nothing of it is left.
pub fn normalise_box(b: [f64; 4], [width, height]: [f64; 2], size: f64) -> Option<[f32; 4]> {
    let scale = size / width.min(height);
    let (rw, rh) = (
        (width * scale).round().max(size),
        (height * scale).round().max(size),
    );
    let (sx, sy) = (rw / width, rh / height);
    let (ox, oy) = (((rw - size) / 2.0).floor(), ((rh - size) / 2.0).floor());
    let [x, y, w, h] = b;
    let x0 = (x * sx - ox).clamp(0.0, size);
    let y0 = (y * sy - oy).clamp(0.0, size);
    let x1 = ((x + w) * sx - ox).clamp(0.0, size);
    let y1 = ((y + h) * sy - oy).clamp(0.0, size);
    (x1 > x0 && y1 > y0).then(|| {
        [
            ((x0 + x1) / 2.0 / size) as f32,
            ((y0 + y1) / 2.0 / size) as f32,
            ((x1 - x0) / size) as f32,
            ((y1 - y0) / size) as f32,
        ]
    })
}

/// What the worker reports of a video.
#[derive(Deserialize)]
struct VideoInfo {
    width: f64,
    height: f64,
}

/// Frames `idx` of `video`, (N, size, size, 3) RGB, and the source's (width, height).
fn decode(video: &Path, idx: &[u64], size: usize) -> Result<(Vec<u8>, [f64; 2]), String> {
    let dir = tempfile::tempdir().map_err(|e| format!("creating a temporary directory: {e}"))?;
    let out = dir.path().join("frames.u8");
    let req = json!({"video": video, "frames": idx, "size": size, "out": out});
    let req_path = dir.path().join("request.json");
    std::fs::write(&req_path, req.to_string()).map_err(|e| e.to_string())?;
    let what = format!("decoding {}", video.display());
    let stdout = crate::python::run_module("video_frames", &req_path, &what, "")?;
    let info: VideoInfo = serde_json::from_slice(&stdout).map_err(|e| format!("{what}: {e}"))?;
    let px = std::fs::read(&out).map_err(|e| e.to_string())?;
    if px.len() != idx.len() * size * size * 3 {
        return Err(format!(
            "decoding {}: {} bytes for {} frames",
            video.display(),
            px.len(),
            idx.len()
        ));
    }
    Ok((px, [info.width, info.height]))
}

/// Import the clips of `oscc` (and the boxes of `scod`) with videos from `videos` into the
/// store `out`; returns the clips imported now and the store's episodes.
pub fn import(
    oscc: &Path,
    scod: Option<&Path>,
    videos: &Path,
    out: &Path,
    opts: &Ego4dOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(usize, usize), String> {
    if opts.frames < 2 || opts.size < 8 {
        return Err("ego4d import: --frames must be at least 2 and --size at least 8".into());
    }
    let clips: OsccFile = read_json(oscc)?;
    let mut annotated: HashMap<String, Vec<Boxes>> = HashMap::new();
    if let Some(s) = scod {
        let file: ScodFile = read_json(s)?;
        for c in file.clips {
            for f in [c.pre_frame, c.pnr_frame, c.post_frame]
                .into_iter()
                .flatten()
            {
                annotated
                    .entry(c.video_uid.clone())
                    .or_default()
                    .push(boxes_of(&f));
            }
        }
    }
    let source = json!({
        "oscc": oscc.display().to_string(),
        "scod": scod.map(|p| p.display().to_string()),
        "frames": opts.frames,
        "size": opts.size,
    });
    let mut writer = open_store(out, &source, opts.size)?;
    let done = EpisodeStore::open(out)
        .map_err(|e| e.to_string())?
        .num_episodes();
    let total = opts
        .limit
        .map_or(clips.clips.len(), |l| l.min(clips.clips.len()));
    for (i, clip) in clips.clips.iter().enumerate().take(total).skip(done) {
        let video: PathBuf = videos.join(format!("{}.mp4", clip.video_uid));
        if !video.is_file() {
            return Err(format!(
                "{}: clip {i} needs video {}, which is missing",
                oscc.display(),
                video.display()
            ));
        }
        if clip.parent_end_frame < clip.parent_start_frame {
            return Err(format!(
                "{}: clip {i} ends (frame {}) before it starts ({})",
                oscc.display(),
                clip.parent_end_frame,
                clip.parent_start_frame
            ));
        }
        let sampled = sample_frames(clip.parent_start_frame, clip.parent_end_frame, opts.frames);
        let (px, wh) = decode(&video, &sampled, opts.size)?;
        writer
            .append_episode(&episode(
                clip,
                &sampled,
                px,
                wh,
                annotated.get(&clip.video_uid),
                opts,
            ))
            .map_err(|e| e.to_string())?;
        progress(i + 1, total);
    }
    Ok((total.saturating_sub(done), total.max(done)))
}

/// A new store with the import's description, or the existing one when it was made by the
/// same import (a different one is an error naming it).
fn open_store(out: &Path, source: &Value, size: usize) -> Result<StoreWriter, String> {
    if out.exists() {
        let store = EpisodeStore::open(out).map_err(|e| e.to_string())?;
        let was = store.attrs().get("task_info").and_then(|t| t.get("source"));
        if was != Some(source) {
            return Err(format!(
                "{}: exists and was not made by this import ({}); choose another --out",
                out.display(),
                was.map_or("no source".into(), Value::to_string)
            ));
        }
        return StoreWriter::open_append(out).map_err(|e| e.to_string());
    }
    let info = json!({
        "task": "ego4d",
        "cameras": {CAMERA: {"width": size, "height": size}},
        "source": source,
    });
    let mut attrs = serde_json::Map::new();
    attrs.insert("task".into(), json!("ego4d"));
    attrs.insert("task_info".into(), info);
    StoreWriter::create(out, attrs).map_err(|e| e.to_string())
}

fn episode(
    clip: &OsccClip,
    sampled: &[u64],
    px: Vec<u8>,
    wh: [f64; 2],
    annotated: Option<&Vec<Boxes>>,
    opts: &Ego4dOptions,
) -> Episode {
    let (n, s) = (sampled.len(), opts.size);
    let mut flags = vec![0u8; n];
    if let (Some(true), Some(pnr)) = (clip.state_change, clip.parent_pnr_frame) {
        flags[nearest(sampled, pnr)] = 1;
    }
    let (mut boxes, mut valid) = (vec![0f32; n * 8], vec![0f32; n * 2]);
    let spacing = (clip.parent_end_frame - clip.parent_start_frame) as f64 / (n - 1) as f64;
    let inside = |f: u64| f >= clip.parent_start_frame && f <= clip.parent_end_frame;
    for b in annotated.into_iter().flatten().filter(|b| inside(b.frame)) {
        let k = nearest(sampled, b.frame);
        if sampled[k].abs_diff(b.frame) as f64 > spacing / 2.0 + 0.5 {
            continue;
        }
        for (row, pb) in [b.hand, b.object].into_iter().enumerate() {
            let Some(pb) = pb else { continue };
            if let Some(nb) = normalise_box([pb.x, pb.y, pb.width, pb.height], wh, s as f64) {
                boxes[(k * 2 + row) * 4..(k * 2 + row + 1) * 4].copy_from_slice(&nb);
                valid[k * 2 + row] = 1.0;
            }
        }
    }
    Episode::new()
        .with(
            CameraArray::Image.key(CAMERA),
            ArrayData::new(vec![n, s, s, 3], Values::U8(px)),
        )
        .with(
            manirep_data::annotate::STATE_CHANGE,
            ArrayData::new(vec![n, 1], Values::U8(flags)),
        )
        .with(
            CameraArray::Boxes.key(CAMERA),
            ArrayData::new(vec![n, 2, 4], Values::F32(boxes)),
        )
        .with(
            CameraArray::BoxesValid.key(CAMERA),
            ArrayData::new(vec![n, 2], Values::F32(valid)),
        )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spans_are_sampled_evenly_with_both_ends() {
        assert_eq!(sample_frames(0, 30, 4), vec![0, 10, 20, 30]);
        assert_eq!(sample_frames(5, 12, 3), vec![5, 9, 12]);
        assert_eq!(nearest(&[0, 10, 20, 30], 14), 1);
        assert_eq!(nearest(&[0, 10, 20, 30], 15), 1);
    }

    #[test]
    fn boxes_follow_the_resize_and_the_centre_crop() {
        // 200 x 100 to 50: scaled by 0.5 to 100 x 50, 25 columns cut on each side.
        let b = normalise_box([60.0, 20.0, 40.0, 60.0], [200.0, 100.0], 50.0).unwrap();
        let want = [
            (5.0 + 25.0) / 2.0 / 50.0,
            (10.0 + 40.0) / 2.0 / 50.0,
            20.0 / 50.0,
            30.0 / 50.0,
        ];
        for (x, y) in b.iter().zip(want) {
            assert!((x - y).abs() < 1e-6, "{b:?}");
        }
        // Entirely in the cut margin: nothing left.
        assert_eq!(
            normalise_box([0.0, 0.0, 40.0, 40.0], [200.0, 100.0], 50.0),
            None
        );
    }
}
