//! `manirep render`: a filmstrip PNG of one episode, live from a task's expert or from a
//! store, with optional instance-id, active-object mask and optical-flow rows.

use anyhow::{Context, Result, bail};
use manirep_data::Image;
use manirep_data::keys::CameraArray;
use manirep_data::store::{ArrayData, Episode, EpisodeStore, Values};
use manirep_viz::{FilmFrame, FilmOptions, filmstrip, write_png};
use std::path::Path;

/// Which extra rows to draw.
#[derive(Clone, Copy, Debug, Default)]
pub struct Overlays {
    /// Instance ids, tinted per object.
    pub ids: bool,
    /// The active-object mask (the task's active ids).
    pub mask: bool,
    /// Optical flow to the next frame.
    pub flow: bool,
}

impl Overlays {
    /// Parse a comma-separated list of `ids`, `mask`, `flow`.
    pub fn parse(list: &str) -> Result<Self> {
        let mut o = Self::default();
        for t in list.split(',').map(str::trim).filter(|t| !t.is_empty()) {
            match t {
                "ids" => o.ids = true,
                "mask" => o.mask = true,
                "flow" => o.flow = true,
                _ => bail!("--overlay: unknown overlay '{t}' (ids, mask, flow)"),
            }
        }
        Ok(o)
    }
}

/// One camera's frames of an episode and whatever ground truth came with them.
struct Reel {
    images: Vec<Image>,
    ids: Option<Vec<Vec<u8>>>,
    flow: Option<Vec<Vec<f32>>>,
    id_names: Vec<(u8, String)>,
    active: Vec<u8>,
}

/// The task's instance ids with their names, and its active (manipulated) ids, from its
/// description.
pub(crate) fn names_and_active(info: &serde_json::Value) -> (Vec<(u8, String)>, Vec<u8>) {
    let names = info["ids"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|p| Some((p[0].as_u64()? as u8, p[1].as_str()?.to_string())))
                .collect()
        })
        .unwrap_or_default();
    let active = info["active_ids"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_u64().map(|x| x as u8))
                .collect()
        })
        .unwrap_or_default();
    (names, active)
}

/// Run the task's expert on `seed` and keep one camera's frames (`camera`, or the task's
/// first). A worker task's instance ids, which only its renderer knows, are rendered by
/// restoring each recorded simulator state when `ids` asks for them, as `annotate` does.
fn live_reel(task: &str, seed: u64, camera: Option<&str>, ids: bool) -> Result<(Reel, String)> {
    if !manirep_bridge::is_remote(task) {
        let mut env = manirep_sim::make(task).map_err(anyhow::Error::msg)?;
        let camera = pick_camera(&env.spec().cameras, camera)?;
        let (episode, _) = manirep_eval::record_episode(env.as_mut(), seed)?;
        let reel = reel(episode, &camera, &env.describe(), &format!("task {task}"))?;
        return Ok((reel, camera));
    }
    let config = manirep_bridge::remote_config(task).map_err(anyhow::Error::msg)?;
    let mut env = manirep_bridge::RemoteEnv::start(config)
        .map_err(|e| anyhow::anyhow!("task '{task}': {e}"))?;
    let camera = pick_camera(&manirep_sim::Env::spec(&env).cameras, camera)?;
    let (mut episode, _) = manirep_eval::record_episode(&mut env, seed)?;
    let ids_key = CameraArray::Ids.key(&camera);
    if ids && !episode.arrays.contains_key(&ids_key) {
        let states = episode
            .arrays
            .get(manirep_data::keys::SIM_STATE)
            .with_context(|| format!("task {task}: the worker recorded no simulator states"))?;
        let width = states.frame_shape().iter().product::<usize>().max(1);
        let Values::F64(values) = &states.values else {
            bail!(
                "task {task}: simulator states are {}, not float64",
                states.dtype()
            );
        };
        let rows: Vec<&[f64]> = values.chunks_exact(width).collect();
        let (h, w) = manirep_sim::Env::spec(&env).image_size;
        let v = manirep_bridge::replay::ids_of_states(&mut env, &camera, &rows)
            .map_err(|e| anyhow::anyhow!("task {task}: rendering instance ids: {e}"))?;
        episode.insert(
            ids_key,
            ArrayData::new(vec![rows.len(), h, w], Values::U8(v)),
        );
    }
    let info = manirep_sim::Env::describe(&env);
    Ok((
        reel(episode, &camera, &info, &format!("task {task}"))?,
        camera,
    ))
}

/// `wanted`, checked against `cameras`, or the first of them.
fn pick_camera(cameras: &[String], wanted: Option<&str>) -> Result<String> {
    match wanted {
        Some(c) if cameras.iter().any(|x| x == c) => Ok(c.to_string()),
        Some(c) => bail!(
            "--camera: no camera '{c}' (cameras: {})",
            cameras.join(", ")
        ),
        None => cameras
            .first()
            .cloned()
            .context("--camera: the task has no cameras"),
    }
}

/// The store at `path`, checked to hold episode `episode`, and its task's description.
pub(crate) fn open_episode(
    path: &Path,
    episode: usize,
) -> Result<(EpisodeStore, serde_json::Value)> {
    let store = EpisodeStore::open(path)?;
    if episode >= store.num_episodes() {
        bail!(
            "{}: --episode {episode} does not exist (the store has {} episodes)",
            path.display(),
            store.num_episodes()
        );
    }
    let info = store.attrs().get("task_info").cloned().unwrap_or_default();
    Ok((store, info))
}

/// Camera `camera`'s frames of stored episode `episode`.
fn stored_reel(path: &Path, episode: usize, camera: Option<&str>) -> Result<(Reel, String)> {
    let (store, info) = open_episode(path, episode)?;
    let cameras: Vec<String> = store
        .keys()
        .iter()
        .filter_map(|k| k.name.strip_prefix(CameraArray::Image.prefix()))
        .map(str::to_string)
        .collect();
    let camera = match camera {
        Some(c) => c.to_string(),
        None => pick_camera(&cameras, None)
            .with_context(|| format!("{}: no image_<camera> keys", path.display()))?,
    };
    let reel = reel(
        store.read_episode(episode)?,
        &camera,
        &info,
        &path.display().to_string(),
    )?;
    Ok((reel, camera))
}

/// One camera's frames, ids and flow out of an episode's arrays (`origin` names it in errors).
fn reel(mut ep: Episode, camera: &str, info: &serde_json::Value, origin: &str) -> Result<Reel> {
    let image_key = [CameraArray::Image.key(camera), camera.to_string()]
        .into_iter()
        .find(|k| ep.arrays.contains_key(k))
        .with_context(|| {
            format!("{origin}: no images for camera '{camera}' (keys image_{camera} or {camera})")
        })?;
    let images = ep.arrays.remove(&image_key).expect("found above");
    let frame = images.frame_shape().to_vec();
    if frame.len() != 3 || frame[2] != 3 {
        bail!("{origin}: key '{image_key}' has frames of shape {frame:?}, expected (H, W, 3)");
    }
    let (h, w) = (frame[0], frame[1]);
    let bytes: Vec<u8> = match images.values {
        Values::U8(v) => v,
        // The reference stores images as float32 0..255.
        other => other
            .to_f32()
            .iter()
            .map(|&x| x.clamp(0.0, 255.0) as u8)
            .collect(),
    };
    let frames = bytes
        .chunks(h * w * 3)
        .map(|c| Image {
            height: h,
            width: w,
            data: c.to_vec(),
        })
        .collect();
    let mut per_frame = |key: &str, len: usize| -> Result<Option<Values>> {
        let Some(a) = ep.arrays.remove(key) else {
            return Ok(None);
        };
        if a.frame_shape().iter().product::<usize>() != len {
            bail!(
                "{origin}: key '{key}' has frames of shape {:?}, which do not match {h} x {w} images",
                a.frame_shape()
            );
        }
        Ok(Some(a.values))
    };
    let ids = match per_frame(&CameraArray::Ids.key(camera), h * w)? {
        Some(Values::U8(v)) => Some(v.chunks(h * w).map(<[u8]>::to_vec).collect()),
        _ => None,
    };
    let flow = match per_frame(&CameraArray::Flow.key(camera), h * w * 2)? {
        Some(Values::F32(v)) => Some(v.chunks(h * w * 2).map(<[f32]>::to_vec).collect()),
        _ => None,
    };
    let (id_names, active) = names_and_active(info);
    Ok(Reel {
        images: frames,
        ids,
        flow,
        id_names,
        active,
    })
}

/// Where the episode comes from.
pub enum Source<'a> {
    /// A task's expert on a seed.
    Live { task: &'a str, seed: u64 },
    /// A stored episode.
    Stored { store: &'a Path, episode: usize },
}

/// Write a filmstrip of `frames` frames spread evenly over the episode.
pub fn render(
    source: Source,
    camera: Option<&str>,
    frames: usize,
    overlays: Overlays,
    out: &Path,
) -> Result<()> {
    let ids = overlays.ids || overlays.mask;
    let ((reel, camera), origin) = match source {
        Source::Live { task, seed } => (
            live_reel(task, seed, camera, ids)?,
            format!("{task}  seed {seed}"),
        ),
        Source::Stored { store, episode } => (
            stored_reel(store, episode, camera)?,
            format!("{}  episode {episode}", store.display()),
        ),
    };
    let title = format!("{origin}  camera {camera}");
    let n = reel.images.len();
    if (overlays.ids || overlays.mask) && reel.ids.is_none() {
        bail!("--overlay ids/mask: this episode has no instance ids for camera '{camera}'");
    }
    if overlays.flow && reel.flow.is_none() {
        bail!("--overlay flow: this episode has no optical flow for camera '{camera}'");
    }
    let count = frames.clamp(1, n);
    let picks: Vec<usize> = (0..count)
        .map(|k| {
            if count == 1 {
                0
            } else {
                k * (n - 1) / (count - 1)
            }
        })
        .collect();
    let masks: Vec<Vec<u8>> = match (&reel.ids, overlays.mask && !overlays.ids) {
        (Some(ids), true) => picks
            .iter()
            .map(|&t| {
                ids[t]
                    .iter()
                    .map(|i| reel.active.contains(i) as u8)
                    .collect()
            })
            .collect(),
        _ => Vec::new(),
    };
    let film: Vec<FilmFrame> = picks
        .iter()
        .enumerate()
        .map(|(k, &t)| FilmFrame {
            rgb: &reel.images[t],
            ids: reel
                .ids
                .as_ref()
                .filter(|_| overlays.ids)
                .map(|v| v[t].as_slice()),
            mask: masks.get(k).map(Vec::as_slice),
            flow: reel
                .flow
                .as_ref()
                .filter(|_| overlays.flow)
                .map(|v| v[t].as_slice()),
            label: format!("t={t}"),
        })
        .collect();
    let opts = FilmOptions {
        title,
        id_names: reel.id_names.clone(),
        ..FilmOptions::default()
    };
    write_png(out, &filmstrip(&film, &opts))?;
    println!("{}: {count} of {n} frames", out.display());
    Ok(())
}
