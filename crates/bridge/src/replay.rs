//! Ground truth by replay (seed 000, Algorithm 1 on robosuite): every stored frame's simulator
//! state (`sim_state`, recorded by `manirep demos`) is restored in a worker and rendered with
//! instance segmentation, giving `ids_<camera>` (uint8 instance ids) beside the images. The
//! store's own annotation (`manirep annotate --aux mask`) then builds active-object masks from
//! them and `task_info.active_ids`, as for native tasks. Keypoints (Algorithm 2) need each
//! frame's camera matrices, `camera_<camera>`, replayed the same way.

use crate::{RemoteEnv, remote_config};
use manirep_data::keys::{CameraArray, SIM_STATE as STATE_KEY};
use manirep_data::store::{ArrayData, DType, EpisodeStore, StoreWriter, Values};
use std::path::Path;

/// Whether the store at `path` was recorded from a worker task with replayable states.
pub fn replayable(store: &EpisodeStore) -> Option<String> {
    let task = store.attrs().get("task")?.as_str()?.to_string();
    (crate::is_remote(&task) && store.key(STATE_KEY).is_some()).then_some(task)
}

/// The store at `path` and a worker of the task that recorded it.
fn open_replay(path: &Path) -> Result<(EpisodeStore, RemoteEnv), String> {
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let store = EpisodeStore::open(path).map_err(|e| err(&e))?;
    let task = replayable(&store).ok_or_else(|| {
        err(&format!(
            "has no '{STATE_KEY}' key of a worker task to replay (record it with `manirep demos --task robosuite:...`)"
        ))
    })?;
    let env = RemoteEnv::start(remote_config(&task)?).map_err(|e| err(&e))?;
    Ok((store, env))
}

/// Episode `e`'s simulator states, one row per frame.
fn episode_states(store: &EpisodeStore, e: usize) -> Result<(Vec<f64>, usize), String> {
    let states = store
        .read(STATE_KEY, store.episode_range(e))
        .map_err(|x| x.to_string())?;
    let width = states.shape.get(1).copied().unwrap_or(0).max(1);
    match states.values {
        Values::F64(v) => Ok((v, width)),
        other => Err(format!("'{STATE_KEY}' is {}, not float64", other.dtype())),
    }
}

/// The `kind` array of each camera, less the keys the store has unless `replace`.
fn keys_to_write(
    store: &EpisodeStore,
    cameras: &[String],
    kind: CameraArray,
    replace: bool,
) -> Vec<String> {
    cameras
        .iter()
        .map(|c| kind.key(c))
        .filter(|k| replace || store.key(k).is_none())
        .collect()
}

/// Writes `camera_<camera>` for every camera of the store's task: each frame's 3 x 4
/// projection `K [R | t]` (float64) at its restored state, the per-frame camera model
/// Algorithm 2 projects keypoints through (the eye-in-hand camera moves with the arm).
/// Keys that exist are kept unless `replace`; returns the keys written.
pub fn camera_projections(
    path: &Path,
    replace: bool,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<Vec<String>, String> {
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let (store, mut env) = open_replay(path)?;
    let cameras = manirep_sim::Env::spec(&env).cameras.clone();
    let wanted = keys_to_write(&store, &cameras, CameraArray::Projection, replace);
    if wanted.is_empty() {
        return Ok(wanted);
    }
    // 96 bytes per frame and camera: all of it fits in memory, and each key is one add.
    let mut values: Vec<Vec<f64>> = vec![Vec::new(); cameras.len()];
    let episodes = store.num_episodes();
    for e in 0..episodes {
        let (states, width) = episode_states(&store, e).map_err(|x| err(&x))?;
        for state in states.chunks_exact(width) {
            env.set_state(state, false).map_err(|x| err(&x))?;
            for (c, cam) in env.cameras().map_err(|x| err(&x))?.iter().enumerate() {
                values[c].extend(cam.projection().iter().flatten());
            }
        }
        progress("camera matrices", e + 1, episodes);
    }
    let mut writer = StoreWriter::open_append(path).map_err(|e| err(&e))?;
    let n = store.num_frames();
    for (cam, v) in cameras.iter().zip(values) {
        let key = CameraArray::Projection.key(cam);
        if !wanted.contains(&key) {
            continue;
        }
        let data = ArrayData::new(vec![n, 3, 4], Values::F64(v));
        if replace && store.key(&key).is_some() {
            writer.replace_array(&key, &data)
        } else {
            writer.add_array(&key, &data)
        }
        .map_err(|x| err(&x))?;
    }
    Ok(wanted)
}

/// What one camera's replayed episode gives, from its frames' states (one row each).
type EpisodePass<'a> = dyn FnMut(&mut RemoteEnv, &str, &[&[f64]]) -> Result<Values, String> + 'a;

/// Writes the `kind` array of every camera of the store's task, `dtype` and `[h, w, tail..]`
/// per frame, from `episode` run on each episode's states; keys that exist are kept unless
/// `replace`. One camera per pass, streamed episode by episode: each key is one crash-safe
/// add and memory stays at one episode. Returns the keys written.
fn per_camera_pass(
    path: &Path,
    kind: CameraArray,
    dtype: DType,
    tail: &[usize],
    replace: bool,
    progress: &mut dyn FnMut(&str, usize, usize),
    episode: &mut EpisodePass,
) -> Result<Vec<String>, String> {
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let (store, mut env) = open_replay(path)?;
    let cameras = manirep_sim::Env::spec(&env).cameras.clone();
    let (h, w) = manirep_sim::Env::spec(&env).image_size;
    let wanted = keys_to_write(&store, &cameras, kind, replace);
    if wanted.is_empty() {
        return Ok(wanted);
    }
    let mut writer = StoreWriter::open_append(path).map_err(|e| err(&e))?;
    let episodes = store.num_episodes();
    for key in &wanted {
        let cam = key.strip_prefix(kind.prefix()).expect("prefixed");
        let mut new = writer
            .begin_array(key, dtype, &[&[h, w][..], tail].concat(), replace)
            .map_err(|x| err(&x))?;
        for e in 0..episodes {
            let (states, width) = episode_states(&store, e).map_err(|x| err(&x))?;
            let rows: Vec<&[f64]> = states.chunks_exact(width).collect();
            let values = episode(&mut env, cam, &rows).map_err(|x| err(&x))?;
            new.write(&values).map_err(|x| err(&x))?;
            progress(key, e + 1, episodes);
        }
        new.finish().map_err(|x| err(&x))?;
    }
    Ok(wanted)
}

/// Writes `flow_<camera>` for every camera: exact rigid flow from each frame's state to the
/// next one's ([`RemoteEnv::rigid_flow`]), zeros at each episode's last frame, as the native
/// tasks store it. Keys that exist are kept unless `replace`; returns the keys written.
pub fn exact_flow(
    path: &Path,
    replace: bool,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<Vec<String>, String> {
    per_camera_pass(
        path,
        CameraArray::Flow,
        DType::F32,
        &[2],
        replace,
        progress,
        &mut |env, cam, rows| {
            let (h, w) = manirep_sim::Env::spec(env).image_size;
            let mut buf = Vec::with_capacity(rows.len() * h * w * 2);
            for pair in rows.windows(2) {
                buf.extend(
                    env.rigid_flow(pair[0], pair[1], cam)
                        .map_err(|e| e.to_string())?,
                );
            }
            buf.resize(rows.len() * h * w * 2, 0.0);
            Ok(Values::F32(buf))
        },
    )
}

/// Writes `ids_<camera>` for every camera of the store's task by replaying its states; keys
/// that exist are kept unless `replace`. Returns the keys written. `progress(key, episodes
/// done, episodes)` reports as it goes.
pub fn instance_ids(
    path: &Path,
    replace: bool,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<Vec<String>, String> {
    per_camera_pass(
        path,
        CameraArray::Ids,
        DType::U8,
        &[],
        replace,
        progress,
        &mut |env, cam, rows| ids_of_states(env, cam, rows).map(Values::U8),
    )
}

/// Camera `cam`'s instance ids (H x W uint8 per state, frames concatenated) at each of the
/// simulator states `rows`, restored and rendered with segmentation in `env`.
pub fn ids_of_states(env: &mut RemoteEnv, cam: &str, rows: &[&[f64]]) -> Result<Vec<u8>, String> {
    let (h, w) = manirep_sim::Env::spec(env).image_size;
    let mut buf = Vec::with_capacity(rows.len() * h * w);
    for state in rows {
        env.set_state(state, false).map_err(|e| e.to_string())?;
        let reply = env.render(&[cam], true, false).map_err(|e| e.to_string())?;
        let ids = reply
            .array(&format!("segmentation/{cam}"))
            .and_then(|a| a.to_i32())
            .filter(|v| v.len() == h * w)
            .ok_or_else(|| format!("the worker sent no {h} x {w} segmentation for {cam}"))?;
        buf.extend(ids.iter().map(|&id| u8::try_from(id).unwrap_or(u8::MAX)));
    }
    Ok(buf)
}
