//! `manirep view`: one episode in rerun — every camera's frames, instance ids (as a
//! segmentation image with the task's object names and colours), active-object masks, optical
//! flow (colour-coded), keypoints, and the action and state vectors as scalar plots — on a
//! `frame` timeline, saved as an `.rrd` file or streamed to a running viewer. The episode is a
//! stored one, or a live rollout of a checkpoint (or of the task's expert).
//!
//! manirep lays the episode out as rerun entities here and rerun's own Python SDK
//! (`rerun-sdk`, pinned in the worker environment) writes them
//! (`manirep_worker.rerun_log`): the recording is rerun's format by rerun's code, without the
//! Rust SDK's several hundred crates in every build.

use anyhow::{Context, Result, bail};
use manirep_data::keys::{self, CameraArray};
use manirep_data::store::{Episode, Values};
use std::path::{Path, PathBuf};

/// Where the episode comes from.
pub enum Source<'a> {
    /// Stored episode `episode` of `store`.
    Stored { store: &'a Path, episode: usize },
    /// A rollout on `task`'s scenario `seed`: of `checkpoint`'s policy, or of the expert.
    Live {
        task: &'a str,
        seed: u64,
        checkpoint: Option<&'a Path>,
    },
}

/// Where the recording goes.
pub enum Sink {
    /// An `.rrd` file.
    File(PathBuf),
    /// A viewer listening at this gRPC URL (`rerun` started alone listens at
    /// `rerun+http://127.0.0.1:9876/proxy`).
    Viewer(String),
}

/// Log the episode; returns what was logged: (entities, frames).
pub fn view(source: Source, sink: &Sink) -> Result<(usize, usize)> {
    let (episode, info, name) = match source {
        Source::Stored { store, episode } => stored(store, episode)?,
        Source::Live {
            task,
            seed,
            checkpoint,
        } => live(task, seed, checkpoint)?,
    };
    let dir = tempfile::tempdir().context("creating a temporary directory")?;
    let entities = write_entities(dir.path(), &episode, &info)?;
    let (names, _) = crate::film::names_and_active(&info);
    let classes: Vec<serde_json::Value> = std::iter::once((0u8, "background".to_string()))
        .chain(names)
        .map(|(id, name)| serde_json::json!([id, name, manirep_viz::id_color(id)]))
        .collect();
    // An .rrd is written beside its name and renamed when complete, so that an interrupted
    // view leaves no truncated recording under the name.
    let (file, url) = match sink {
        Sink::File(path) => {
            if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            }
            let tmp = path.with_extension(format!("rrd.tmp{}", std::process::id()));
            (Some((tmp, path)), None)
        }
        Sink::Viewer(url) => (None, Some(url.as_str())),
    };
    let manifest = serde_json::json!({
        "recording": name,
        "frames": episode.num_frames(),
        "classes": classes,
        "entities": entities,
        "out": file.as_ref().map(|(tmp, _)| tmp),
        "connect": url,
    });
    std::fs::write(dir.path().join("manifest.json"), manifest.to_string())?;
    let reply = manirep_bridge::python::run_module(
        "rerun_log",
        dir.path(),
        "logging to rerun",
        " (the worker environment needs rerun-sdk 0.36.3: rerun `manirep setup robosuite`)",
    )
    .map_err(anyhow::Error::msg);
    let reply = match (reply, &file) {
        (Ok(r), Some((tmp, path))) => {
            std::fs::rename(tmp, path)
                .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
            r
        }
        (Ok(r), None) => r,
        (Err(e), _) => {
            if let Some((tmp, _)) = &file {
                let _ = std::fs::remove_file(tmp);
            }
            return Err(e);
        }
    };
    #[derive(serde::Deserialize)]
    struct Logged {
        entities: usize,
        frames: usize,
    }
    let logged: Logged = serde_json::from_slice(&reply).context("reading rerun_log's reply")?;
    Ok((logged.entities, logged.frames))
}

fn stored(path: &Path, episode: usize) -> Result<(Episode, serde_json::Value, String)> {
    let (store, info) = crate::film::open_episode(path, episode)?;
    let name = format!("{} episode {episode}", path.display());
    Ok((store.read_episode(episode)?, info, name))
}

fn live(
    task: &str,
    seed: u64,
    checkpoint: Option<&Path>,
) -> Result<(Episode, serde_json::Value, String)> {
    let mut env = manirep_bridge::make(task).map_err(anyhow::Error::msg)?;
    let (episode, success) = match checkpoint {
        None => manirep_eval::record_episode(env.as_mut(), seed)?,
        Some(ckpt) => {
            let device = manirep_nn::backend::device(manirep_nn::backend::DeviceKind::Cpu)
                .map_err(anyhow::Error::msg)?;
            let policy = manirep_policy::load_policy(
                ckpt,
                true,
                manirep_policy::Inference::AS_TRAINED,
                &device,
            )?;
            let mut runner =
                manirep_policy::runner::Runner::for_cameras(policy, &env.spec().cameras)?;
            manirep_eval::record_rollout(env.as_mut(), &mut runner, seed)?
        }
    };
    let who = checkpoint.map_or("expert".to_string(), |c| c.display().to_string());
    let name = format!(
        "{task} seed {seed}, {who} ({})",
        if success { "success" } else { "no success" }
    );
    Ok((episode, env.describe(), name))
}

/// The cameras of an episode: the names of its `image_<camera>` arrays.
fn cameras(ep: &Episode) -> Vec<String> {
    ep.arrays
        .keys()
        .filter_map(|k| match CameraArray::parse(k) {
            Some((CameraArray::Image, c)) => Some(c.to_string()),
            _ => None,
        })
        .collect()
}

/// One entity for the worker: its path, how rerun shows it, and its frames in a raw file
/// (`shape` is the whole array's, frames first).
#[derive(serde::Serialize)]
struct Entity {
    path: String,
    kind: &'static str,
    file: String,
    dtype: &'static str,
    shape: Vec<usize>,
}

/// Write every entity's frames into `dir`; returns the entities.
fn write_entities(dir: &Path, ep: &Episode, info: &serde_json::Value) -> Result<Vec<Entity>> {
    let cams = cameras(ep);
    if cams.is_empty() {
        bail!("the episode has no image_<camera> arrays");
    }
    let (_, active) = crate::film::names_and_active(info);
    let mut out = Vec::new();
    let mut put =
        |path: String, kind: &'static str, shape: Vec<usize>, values: Values| -> Result<()> {
            let file = format!("{}.raw", out.len());
            let (dtype, bytes): (&'static str, Vec<u8>) = match values {
                Values::U8(v) => ("uint8", v),
                other => (
                    "float32",
                    other
                        .to_f32()
                        .iter()
                        .flat_map(|x| x.to_le_bytes())
                        .collect(),
                ),
            };
            std::fs::write(dir.join(&file), bytes)?;
            out.push(Entity {
                path,
                kind,
                file,
                dtype,
                shape,
            });
            Ok(())
        };
    let n = ep.num_frames();
    for cam in &cams {
        let base = format!("/cameras/{cam}");
        let image = &ep.arrays[&CameraArray::Image.key(cam)];
        let shape = image.frame_shape().to_vec();
        if shape.len() != 3 || shape[2] != 3 {
            bail!("image_{cam}: frames of shape {shape:?}, expected (H, W, 3)");
        }
        let (h, w) = (shape[0], shape[1]);
        let rgb = match &image.values {
            Values::U8(v) => v.clone(),
            other => other
                .to_f32()
                .iter()
                .map(|x| x.clamp(0.0, 255.0) as u8)
                .collect(),
        };
        put(
            format!("{base}/rgb"),
            "rgb",
            vec![n, h, w, 3],
            Values::U8(rgb),
        )?;
        let ids = match ep.arrays.get(&CameraArray::Ids.key(cam)).map(|a| &a.values) {
            Some(Values::U8(v)) => Some(v.clone()),
            _ => None,
        };
        if let Some(ids) = &ids {
            put(
                format!("{base}/ids"),
                "segmentation",
                vec![n, h, w],
                Values::U8(ids.clone()),
            )?;
        }
        // The stored mask, else the active objects' pixels of the ids.
        let mask: Option<Vec<u8>> = match ep.arrays.get(&CameraArray::Mask.key(cam)) {
            Some(a) => Some(
                a.values
                    .to_f32()
                    .iter()
                    .map(|&m| u8::from(m > 0.5) * 255)
                    .collect(),
            ),
            None if !active.is_empty() => ids.as_ref().map(|v| {
                v.iter()
                    .map(|i| u8::from(active.contains(i)) * 255)
                    .collect()
            }),
            None => None,
        };
        if let Some(mask) = mask {
            put(
                format!("{base}/mask"),
                "gray",
                vec![n, h, w],
                Values::U8(mask),
            )?;
        }
        if let Some(flow) = ep.arrays.get(&CameraArray::Flow.key(cam)) {
            let f = flow.values.to_f32();
            let mut rgb = Vec::with_capacity(n * h * w * 3);
            for frame in f.chunks(h * w * 2) {
                // Colour-coded as in the filmstrips, scaled by the frame's largest motion.
                let max = frame
                    .chunks(2)
                    .map(|d| d[0].hypot(d[1]))
                    .fold(1e-6f32, f32::max);
                for d in frame.chunks(2) {
                    rgb.extend(manirep_viz::flow_color(d[0], d[1], max));
                }
            }
            put(
                format!("{base}/flow"),
                "rgb",
                vec![n, h, w, 3],
                Values::U8(rgb),
            )?;
        }
        if let Some(kp) = ep.arrays.get(&CameraArray::Keypoints.key(cam)) {
            let k = kp.frame_shape().first().copied().unwrap_or(0);
            let mut xy = kp.values.to_f32();
            if let Some(valid) = ep.arrays.get(&CameraArray::KeypointsValid.key(cam)) {
                // Keypoints a frame does not show are NaN: the worker leaves them out.
                for (i, v) in valid.values.to_f32().iter().enumerate() {
                    if *v < 0.5 {
                        xy[2 * i] = f32::NAN;
                        xy[2 * i + 1] = f32::NAN;
                    }
                }
            }
            put(
                format!("{base}/keypoints"),
                "points",
                vec![n, k, 2],
                Values::F32(xy),
            )?;
        }
    }
    for key in [keys::ACTION, keys::STATE, keys::AGENT_POS] {
        if let Some(a) = ep.arrays.get(key) {
            let d: usize = a.frame_shape().iter().product();
            put(
                format!("/{key}"),
                "scalars",
                vec![n, d],
                Values::F32(a.values.to_f32()),
            )?;
        }
    }
    Ok(out)
}
