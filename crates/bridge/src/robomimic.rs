//! robomimic HDF5 datasets (REFERENCE.md §5), read by a worker with h5py and converted to
//! manirep episodes with the keys `manirep demos` writes for the robosuite tasks, so that an
//! imported dataset trains, replays and annotates like a generated one.

use crate::protocol::{Array, DType, Message};
use crate::worker::{Worker, WorkerSpec};
use manirep_data::keys::{self, CameraArray};
use manirep_data::store::{ArrayData, Episode, Values};
use serde::Deserialize;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Proprioception in the robosuite tasks' `agent_pos` order.
pub const LOW_DIM: [&str; 3] = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"];

/// One observation key of the first demonstration.
#[derive(Clone, Debug, Deserialize)]
pub struct ObsKey {
    pub shape: Vec<usize>,
    pub dtype: String,
}

/// What a robomimic file holds.
#[derive(Clone, Debug, Deserialize)]
pub struct RobomimicInfo {
    /// Demonstration groups in numeric order (demo_0, demo_1, ..., demo_10).
    pub demos: Vec<String>,
    pub lengths: Vec<usize>,
    /// `data.attrs["env_args"]`: env_name, env_kwargs, ...
    pub env_args: Option<Value>,
    pub obs: BTreeMap<String, ObsKey>,
    /// `mask/<filter>`: demonstration names.
    pub filters: BTreeMap<String, Vec<String>>,
}

impl RobomimicInfo {
    /// robosuite's environment name (`env_args.env_name`).
    pub fn env_name(&self) -> Option<&str> {
        self.env_args.as_ref()?.get("env_name")?.as_str()
    }

    /// Camera observations (`<camera>_image`), by camera name.
    pub fn cameras(&self) -> Vec<String> {
        self.obs
            .keys()
            .filter_map(|k| k.strip_suffix("_image").map(str::to_string))
            .collect()
    }

    /// The manirep task that makes the same environment, where there is one. robomimic's Can
    /// is single-object PickPlaceCan, not seed 000's cluttered one, so it maps to none.
    pub fn task(&self) -> Option<&'static str> {
        match self.env_name()? {
            "NutAssemblySquare" => Some("robosuite:square"),
            _ => None,
        }
    }

    /// Per filter, the episode indices (in this file's demonstration order) it lists.
    pub fn filter_episodes(&self) -> BTreeMap<String, Vec<usize>> {
        let index: BTreeMap<&str, usize> = self
            .demos
            .iter()
            .enumerate()
            .map(|(i, d)| (d.as_str(), i))
            .collect();
        self.filters
            .iter()
            .map(|(f, names)| {
                let ids = names
                    .iter()
                    .filter_map(|n| index.get(n.as_str()).copied())
                    .collect();
                (f.clone(), ids)
            })
            .collect()
    }
}

/// An open robomimic file, read through a worker process.
pub struct RobomimicFile {
    worker: Worker,
    path: String,
    pub info: RobomimicInfo,
}

const TIMEOUT: Duration = Duration::from_secs(600);

impl RobomimicFile {
    /// Opens `path` with the robosuite environment's interpreter (which has h5py).
    pub fn open(path: &Path) -> Result<Self, String> {
        Self::open_on(path, crate::python::robosuite_python()?)
    }

    /// Opens `path` with a given interpreter.
    pub fn open_on(path: &Path, python: PathBuf) -> Result<Self, String> {
        if !path.is_file() {
            return Err(format!("{}: no such file", path.display()));
        }
        let spec = WorkerSpec {
            python,
            env: Vec::new(),
            start_timeout: Duration::from_secs(60),
        };
        let mut worker = Worker::spawn(&spec).map_err(|e| e.to_string())?;
        let path = std::fs::canonicalize(path)
            .map_err(|e| format!("{}: {e}", path.display()))?
            .to_string_lossy()
            .into_owned();
        let reply = worker
            .command("robomimic_info", json!({ "path": path }), TIMEOUT)
            .map_err(worker_message)?;
        let info = reply
            .get("info")
            .cloned()
            .ok_or_else(|| format!("{path}: the worker sent no file description"))?;
        let info: RobomimicInfo =
            serde_json::from_value(info).map_err(|e| format!("{path}: {e}"))?;
        if let Some(key) = LOW_DIM.iter().find(|k| !info.obs.contains_key(**k)) {
            return Err(format!(
                "{path}: data/{}/obs/{key} is missing (agent_pos is {})",
                info.demos[0],
                LOW_DIM.join(" + ")
            ));
        }
        Ok(Self { worker, path, info })
    }

    /// Demonstration `i` as a manirep episode: `image_<camera>` (rows flipped top-down when
    /// `flip`, as robosuite renders bottom-up), `agent_pos` (eef position, quaternion,
    /// gripper qpos), `action`, `reward`, `done`, `sim_state` (MuJoCo's flattened state plus
    /// the step index, as the worker's set_state takes it) and every other observation as
    /// `obs_<key>`.
    pub fn episode(&mut self, i: usize, flip: bool) -> Result<Episode, String> {
        let demo = self.info.demos[i].clone();
        let keys: Vec<String> = self.info.obs.keys().cloned().collect();
        let request = json!({ "path": self.path, "demo": demo, "obs": keys });
        let reply = self
            .worker
            .command("robomimic_read", request, TIMEOUT)
            .map_err(worker_message)?;
        convert(&reply, &self.path, &demo, self.info.lengths[i], flip)
    }

    pub fn close(self) {
        self.worker.close();
    }
}

fn worker_message(e: crate::WorkerError) -> String {
    // The worker's own message names the file and the dataset path; its traceback is noise.
    match e {
        crate::WorkerError::Remote { error, .. } => error,
        other => other.to_string(),
    }
}

fn convert(
    reply: &Message,
    path: &str,
    demo: &str,
    len: usize,
    flip: bool,
) -> Result<Episode, String> {
    let get = |key: &str| -> Result<&Array, String> {
        let a = reply
            .array(key)
            .ok_or_else(|| format!("{path}: data/{demo}/{key} is missing"))?;
        if a.shape.first() != Some(&len) {
            return Err(format!(
                "{path}: data/{demo}/{key} has shape {:?}, expected {len} steps",
                a.shape
            ));
        }
        Ok(a)
    };
    let f32s = |a: &Array| -> Vec<f32> { a.to_f64_lossy().iter().map(|&v| v as f32).collect() };
    let width = |a: &Array| a.shape[1..].iter().product::<usize>();
    let mut ep = Episode::new();
    let action = get("actions")?;
    ep.insert(
        keys::ACTION,
        ArrayData::new(vec![len, width(action)], Values::F32(f32s(action))),
    );
    for (key, name) in [("rewards", "reward"), ("dones", "done")] {
        let a = get(key)?;
        ep.insert(name, ArrayData::new(vec![len, 1], Values::F32(f32s(a))));
    }
    let states = get("states")?;
    let w = width(states);
    let flat = states.to_f64_lossy();
    let sim: Vec<f64> = (0..len)
        .flat_map(|t| flat[t * w..(t + 1) * w].iter().copied().chain([t as f64]))
        .collect();
    ep.insert(
        keys::SIM_STATE,
        ArrayData::new(vec![len, w + 1], Values::F64(sim)),
    );
    let mut agent = vec![Vec::new(); len];
    for key in LOW_DIM {
        let a = get(&format!("obs/{key}"))?;
        let (v, w) = (f32s(a), width(a));
        for (t, row) in agent.iter_mut().enumerate() {
            row.extend_from_slice(&v[t * w..(t + 1) * w]);
        }
    }
    let agent_w = agent[0].len();
    ep.insert(
        keys::AGENT_POS,
        ArrayData::new(vec![len, agent_w], Values::F32(agent.concat())),
    );
    for (name, _) in &reply.arrays {
        let Some(key) = name.strip_prefix("obs/") else {
            continue;
        };
        if LOW_DIM.contains(&key) {
            continue;
        }
        let a = get(name)?;
        if let Some(camera) = key.strip_suffix("_image") {
            ep.insert(
                CameraArray::Image.key(camera),
                image(a, flip, path, demo, key)?,
            );
        } else {
            let shape = [vec![len], a.shape[1..].to_vec()].concat();
            ep.insert(
                format!("obs_{key}"),
                ArrayData::new(shape, Values::F32(f32s(a))),
            );
        }
    }
    Ok(ep)
}

/// (T, H, W, 3) uint8 frames, rows flipped when `flip`.
fn image(a: &Array, flip: bool, path: &str, demo: &str, key: &str) -> Result<ArrayData, String> {
    if a.dtype != DType::U8 || a.shape.len() != 4 || a.shape[3] != 3 {
        return Err(format!(
            "{path}: data/{demo}/obs/{key} is {} {:?}, expected uint8 (T, H, W, 3)",
            a.dtype.name(),
            a.shape
        ));
    }
    let (t, h, row) = (a.shape[0], a.shape[1], a.shape[2] * 3);
    let mut bytes = a.bytes.clone();
    if flip {
        for f in 0..t {
            let frame = &a.bytes[f * h * row..(f + 1) * h * row];
            for y in 0..h {
                let dst = f * h * row + y * row;
                bytes[dst..dst + row].copy_from_slice(&frame[(h - 1 - y) * row..(h - y) * row]);
            }
        }
    }
    Ok(ArrayData::new(a.shape.clone(), Values::U8(bytes)))
}
