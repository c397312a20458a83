//! Ground truth by replay (seed 000, Algorithm 1 on robosuite): every stored frame's simulator
//! state (`sim_state`, recorded by `manirep demos`) is restored in a worker and rendered with
//! instance segmentation, giving `ids_<camera>` (uint8 instance ids) beside the images. The
//! store's own annotation (`manirep annotate --aux mask`) then builds active-object masks from
//! them and `task_info.active_ids`, as for native tasks.

use crate::{RemoteEnv, remote_config};
use manirep_data::store::{DType, EpisodeStore, StoreWriter, Values};
use std::path::Path;

/// The key holding each frame's full simulator state.
pub const STATE_KEY: &str = "sim_state";

/// Whether the store at `path` was recorded from a worker task with replayable states.
pub fn replayable(store: &EpisodeStore) -> Option<String> {
    let task = store.attrs().get("task")?.as_str()?.to_string();
    (crate::is_remote(&task) && store.key(STATE_KEY).is_some()).then_some(task)
}

/// Writes `ids_<camera>` for every camera of the store's task by replaying its states; keys
/// that exist are kept unless `replace`. Returns the keys written. `progress(key, episodes
/// done, episodes)` reports as it goes.
pub fn instance_ids(
    path: &Path,
    replace: bool,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<Vec<String>, String> {
    let err = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let store = EpisodeStore::open(path).map_err(|e| err(&e))?;
    let task = replayable(&store).ok_or_else(|| {
        err(&format!(
            "has no '{STATE_KEY}' key of a worker task to replay (record it with `manirep demos --task robosuite:...`)"
        ))
    })?;
    let mut env = RemoteEnv::start(remote_config(&task)?).map_err(|e| err(&e))?;
    let cameras = manirep_sim::Env::spec(&env).cameras.clone();
    let (h, w) = manirep_sim::Env::spec(&env).image_size;
    let wanted: Vec<String> = cameras
        .iter()
        .map(|c| format!("ids_{c}"))
        .filter(|k| replace || store.key(k).is_none())
        .collect();
    if wanted.is_empty() {
        return Ok(wanted);
    }
    let mut writer = StoreWriter::open_append(path).map_err(|e| err(&e))?;
    let episodes = store.num_episodes();
    // One camera per pass, streamed episode by episode: each key is one crash-safe add and
    // memory stays at one episode.
    for key in &wanted {
        let cam = key.strip_prefix("ids_").expect("ids_ prefix");
        let mut new = writer
            .begin_array(key, DType::U8, &[h, w], replace)
            .map_err(|x| err(&x))?;
        for e in 0..episodes {
            let states = store
                .read(STATE_KEY, store.episode_range(e))
                .map_err(|x| err(&x))?;
            let Values::F64(values) = states.values else {
                return Err(err(&format!(
                    "'{STATE_KEY}' is {}, not float64",
                    states.values.dtype()
                )));
            };
            let width = states.shape.get(1).copied().unwrap_or(0).max(1);
            let mut buf = Vec::with_capacity(values.len() / width * h * w);
            for state in values.chunks_exact(width) {
                env.set_state(state, false).map_err(|x| err(&x))?;
                let reply = env.render(&[cam], true, false).map_err(|x| err(&x))?;
                let ids = reply
                    .array(&format!("segmentation/{cam}"))
                    .and_then(|a| a.to_i32())
                    .filter(|v| v.len() == h * w)
                    .ok_or_else(|| {
                        err(&format!(
                            "the worker sent no {h} x {w} segmentation for {cam}"
                        ))
                    })?;
                buf.extend(ids.iter().map(|&id| u8::try_from(id).unwrap_or(u8::MAX)));
            }
            new.write(&Values::U8(buf)).map_err(|x| err(&x))?;
            progress(key, e + 1, episodes);
        }
        new.finish().map_err(|x| err(&x))?;
    }
    Ok(wanted)
}
