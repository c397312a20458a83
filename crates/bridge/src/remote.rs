//! [`RemoteEnv`]: the [`Env`] trait over a worker process. It remembers what it did since the
//! episode began (the reset seed, restored states, actions), so that when the worker dies or
//! hangs it starts a new one and replays the episode, without rendering, up to where it was:
//! the simulators it drives are deterministic given the same inputs.

use crate::protocol::{Array, Message};
use crate::worker::{Worker, WorkerError, WorkerSpec};
use manirep_data::Observation;
use manirep_data::observation::Image;
use manirep_data::store::ArrayData;
use manirep_sim::{Env, EnvSpec, FailureMode, Step};
use serde_json::{Value, json};
use std::time::Duration;

/// How to run one remote task.
#[derive(Clone, Debug)]
pub struct RemoteConfig {
    /// The task name the worker knows (e.g. `robosuite:square`).
    pub task: String,
    /// Task options passed to the worker's `make`.
    pub options: Value,
    pub worker: WorkerSpec,
    /// Limit for `make` (imports and model compilation).
    pub make_timeout: Duration,
    /// Limit for every other request.
    pub step_timeout: Duration,
    /// Worker restarts allowed over the environment's life before giving up.
    pub max_restarts: usize,
}

/// A pinhole camera of a remote task (OpenCV axes, pixel coordinates of top-down images).
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub name: String,
    /// World to camera, 3 x 4.
    pub world_to_cam: [[f64; 4]; 3],
    /// Intrinsics, 3 x 3.
    pub intrinsics: [[f64; 3]; 3],
}

impl Camera {
    /// The 3 x 4 projection `K [R | t]`: world points to homogeneous pixel coordinates.
    pub fn projection(&self) -> [[f64; 4]; 3] {
        let k = &self.intrinsics;
        std::array::from_fn(|i| {
            std::array::from_fn(|j| (0..3).map(|m| k[i][m] * self.world_to_cam[m][j]).sum())
        })
    }
}

/// What happened since the episode began, to replay on a fresh worker. The expert's queries
/// are replayed too: a scripted expert may keep memory between them.
#[derive(Clone, Debug)]
enum Event {
    Reset(u64),
    SetState(Vec<f64>),
    Step(Vec<f32>),
    Expert,
}

/// An environment living in a worker process.
pub struct RemoteEnv {
    config: RemoteConfig,
    worker: Worker,
    spec: EnvSpec,
    describe: Value,
    history: Vec<Event>,
    /// Arrays of the latest observation reply (privileged state, extras).
    last: Message,
    restarts: usize,
}

impl RemoteEnv {
    /// Starts a worker and makes the task in it.
    pub fn start(config: RemoteConfig) -> Result<RemoteEnv, WorkerError> {
        let (worker, spec, describe) = Self::launch(&config)?;
        Ok(RemoteEnv {
            config,
            worker,
            spec,
            describe,
            history: Vec::new(),
            last: Message::default(),
            restarts: 0,
        })
    }

    fn launch(config: &RemoteConfig) -> Result<(Worker, EnvSpec, Value), WorkerError> {
        let mut worker = Worker::spawn(&config.worker)?;
        let reply = worker.command(
            "make",
            json!({"task": config.task, "options": config.options}),
            config.make_timeout,
        )?;
        let spec_json = reply.get("spec").cloned().unwrap_or(Value::Null);
        let describe = spec_json.get("describe").cloned().unwrap_or(Value::Null);
        let spec = parse_spec(&spec_json).map_err(|detail| WorkerError::Protocol {
            cmd: "make".into(),
            detail,
        })?;
        Ok((worker, spec, describe))
    }

    /// How many times the worker has been restarted.
    pub fn restarts(&self) -> usize {
        self.restarts
    }

    /// The worker's hello message (versions).
    pub fn hello(&self) -> &Message {
        &self.worker.hello
    }

    /// Sends `request`; if the worker dies or hangs, starts another, replays the episode and
    /// sends it again, up to the restart budget.
    fn request(&mut self, request: &Message) -> Result<Message, WorkerError> {
        loop {
            match self.worker.call(request, self.config.step_timeout) {
                Err(e) if e.is_fatal() && self.restarts < self.config.max_restarts => {
                    self.restarts += 1;
                    eprintln!(
                        "{}: {e}\nrestarting the worker ({} of {})",
                        self.config.task, self.restarts, self.config.max_restarts
                    );
                    self.restore()?;
                }
                other => return other,
            }
        }
    }

    /// A fresh worker brought to where the old one was.
    fn restore(&mut self) -> Result<(), WorkerError> {
        let (worker, _, _) = Self::launch(&self.config)?;
        self.worker = worker;
        for event in self.history.clone() {
            let msg = match event {
                Event::Reset(seed) => Message::command("reset", json!({"seed": seed})),
                Event::SetState(s) => Message::command("set_state", json!({"render": false}))
                    .with_array("state", Array::from_f64(vec![s.len()], &s)),
                Event::Step(a) => Message::command("step", json!({"render": false}))
                    .with_array("action", Array::from_f32(vec![a.len()], &a)),
                Event::Expert => Message::command("expert", json!({})),
            };
            self.worker.call(&msg, self.config.step_timeout)?;
        }
        Ok(())
    }

    /// Resets to the scenario of `seed`.
    pub fn try_reset(&mut self, seed: u64) -> Result<Observation, WorkerError> {
        self.history.clear();
        let reply = self.request(&Message::command("reset", json!({"seed": seed})))?;
        self.history.push(Event::Reset(seed));
        self.observation(reply, "reset")
    }

    /// One step; `render: false` skips the cameras (the observation's images are then black).
    pub fn try_step(&mut self, action: &[f32], render: bool) -> Result<Step, WorkerError> {
        if action.len() != self.spec.action_dim {
            return Err(WorkerError::Remote {
                cmd: "step".into(),
                error: format!(
                    "action has {} values, {} takes {}",
                    action.len(),
                    self.spec.task,
                    self.spec.action_dim
                ),
                traceback: String::new(),
            });
        }
        let msg = Message::command("step", json!({"render": render}))
            .with_array("action", Array::from_f32(vec![action.len()], action));
        let reply = self.request(&msg)?;
        self.history.push(Event::Step(action.to_vec()));
        let flag = |k: &str| reply.get(k).and_then(|v| v.as_bool()).unwrap_or(false);
        let (success, done) = (flag("success"), flag("done"));
        let reward = reply.get("reward").and_then(|v| v.as_f64()).unwrap_or(0.0) as f32;
        let obs = self.observation(reply, "step")?;
        Ok(Step {
            obs,
            reward,
            success,
            done,
        })
    }

    /// The full simulator state (MuJoCo's flattened state for robosuite), for replay.
    pub fn get_state(&mut self) -> Result<Vec<f64>, WorkerError> {
        let reply = self.request(&Message::command("get_state", json!({})))?;
        let state = reply.array("state").and_then(Array::to_f64);
        state.ok_or_else(|| missing("get_state", "f64 array 'state'"))
    }

    /// Restores a state from [`RemoteEnv::get_state`] and observes it (`render: false` skips
    /// the cameras).
    pub fn set_state(&mut self, state: &[f64], render: bool) -> Result<Observation, WorkerError> {
        let msg = Message::command("set_state", json!({"render": render}))
            .with_array("state", Array::from_f64(vec![state.len()], state));
        let reply = self.request(&msg)?;
        self.history.push(Event::SetState(state.to_vec()));
        self.observation(reply, "set_state")
    }

    /// Renders the cameras (all when `cameras` is empty) with optional instance segmentation
    /// (`segmentation/<camera>`, i32) and depth (`depth/<camera>`, f32, metres).
    pub fn render(
        &mut self,
        cameras: &[&str],
        segmentation: bool,
        depth: bool,
    ) -> Result<Message, WorkerError> {
        let cams: Vec<&str> = if cameras.is_empty() {
            self.spec.cameras.iter().map(String::as_str).collect()
        } else {
            cameras.to_vec()
        };
        self.request(&Message::command(
            "render",
            json!({"cameras": cams, "segmentation": segmentation, "depth": depth}),
        ))
    }

    /// `intrinsics/<camera>` (3 x 3) and `extrinsics/<camera>` (4 x 4, camera pose in the
    /// world) for every camera, f64.
    pub fn camera_matrices(&mut self) -> Result<Message, WorkerError> {
        let cams = self.spec.cameras.clone();
        self.request(&Message::command(
            "camera_matrices",
            json!({"cameras": cams}),
        ))
    }

    /// Every camera as [`manirep_data::annotate::project`] takes it: (name, world-to-camera
    /// 3 x 4, intrinsics 3 x 3).
    pub fn cameras(&mut self) -> Result<Vec<Camera>, WorkerError> {
        let reply = self.camera_matrices()?;
        let mut out = Vec::new();
        for cam in self.spec.cameras.clone() {
            let get = |k: &str| {
                reply
                    .array(&format!("{k}/{cam}"))
                    .and_then(Array::to_f64)
                    .ok_or_else(|| missing("camera_matrices", &format!("f64 array '{k}/{cam}'")))
            };
            let (pose, k) = (get("extrinsics")?, get("intrinsics")?);
            if pose.len() != 16 || k.len() != 9 {
                return Err(missing(
                    "camera_matrices",
                    "4 x 4 extrinsics and 3 x 3 intrinsics",
                ));
            }
            // Invert the camera's pose in the world: [R^T | -R^T t].
            let r = |i: usize, j: usize| pose[i * 4 + j];
            let world_to_cam: [[f64; 4]; 3] = std::array::from_fn(|i| {
                let t = -(0..3).map(|j| r(j, i) * r(j, 3)).sum::<f64>();
                [r(0, i), r(1, i), r(2, i), t]
            });
            let intrinsics = [[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]];
            out.push(Camera {
                name: cam,
                world_to_cam,
                intrinsics,
            });
        }
        Ok(out)
    }

    /// A task-specific query (for example `active_ids`).
    pub fn call(&mut self, name: &str, args: Value) -> Result<Message, WorkerError> {
        self.request(&Message::command(
            "call",
            json!({"name": name, "args": args}),
        ))
    }

    /// Exact optical flow of `camera` from simulator state `from` to `to` (the next frame):
    /// (H, W, 2) pixels, top-down. Each pixel's surface point moves with the geom under it
    /// (depth and element segmentation at `from`, geom poses at both); pixels on no geom are
    /// static points. Leaves the simulator at `to`.
    pub fn rigid_flow(
        &mut self,
        from: &[f64],
        to: &[f64],
        camera: &str,
    ) -> Result<Vec<f32>, WorkerError> {
        let msg = Message::command(
            "call",
            json!({"name": "flow", "args": {"cameras": [camera]}}),
        )
        .with_array("from", Array::from_f64(vec![from.len()], from))
        .with_array("to", Array::from_f64(vec![to.len()], to));
        let reply = self.request(&msg)?;
        self.history.push(Event::SetState(to.to_vec()));
        let (h, w) = self.spec.image_size;
        reply
            .array(&format!("flow/{camera}"))
            .and_then(Array::to_f32)
            .filter(|v| v.len() == h * w * 2)
            .ok_or_else(|| missing("call flow", &format!("f32 flow/{camera} of {h} x {w} x 2")))
    }

    /// The scripted expert's next action.
    pub fn try_expert_action(&mut self) -> Result<Vec<f32>, WorkerError> {
        let reply = self.request(&Message::command("expert", json!({})))?;
        self.history.push(Event::Expert);
        let action = reply
            .array("action")
            .map(|a| a.to_f64_lossy().into_iter().map(|v| v as f32).collect());
        action.ok_or_else(|| missing("expert", "array 'action'"))
    }

    fn observation(&mut self, reply: Message, cmd: &str) -> Result<Observation, WorkerError> {
        let (h, w) = self.spec.image_size;
        let mut images = Vec::with_capacity(self.spec.cameras.len());
        for cam in &self.spec.cameras {
            let image = match reply.array(&format!("image/{cam}")) {
                Some(a) if a.shape == [h, w, 3] && a.dtype == crate::protocol::DType::U8 => Image {
                    height: h,
                    width: w,
                    data: a.bytes.clone(),
                },
                Some(a) => {
                    return Err(WorkerError::Protocol {
                        cmd: cmd.into(),
                        detail: format!(
                            "image/{cam} is {} {:?}, the task's images are u8 [{h}, {w}, 3]",
                            a.dtype.name(),
                            a.shape
                        ),
                    });
                }
                // Not rendered (render: false).
                None => Image::new(h, w),
            };
            images.push(image);
        }
        let low_dim = match reply.array("low_dim") {
            Some(a) if a.len() == self.spec.low_dim => {
                a.to_f64_lossy().into_iter().map(|v| v as f32).collect()
            }
            Some(a) => {
                return Err(WorkerError::Protocol {
                    cmd: cmd.into(),
                    detail: format!(
                        "low_dim has {} values, the task's spec says {}",
                        a.len(),
                        self.spec.low_dim
                    ),
                });
            }
            None => return Err(missing(cmd, "array 'low_dim'")),
        };
        self.last = reply;
        Ok(Observation {
            images,
            low_dim,
            goal: Vec::new(),
        })
    }

    fn fail(&self, e: WorkerError) -> ! {
        panic!("{}: {e}", self.config.task)
    }
}

fn missing(cmd: &str, what: &str) -> WorkerError {
    WorkerError::Protocol {
        cmd: cmd.into(),
        detail: format!("reply has no {what}"),
    }
}

fn parse_spec(v: &Value) -> Result<EnvSpec, String> {
    let floats = |k: &str| -> Result<Vec<f32>, String> {
        v[k].as_array()
            .and_then(|a| a.iter().map(|x| x.as_f64().map(|x| x as f32)).collect())
            .ok_or_else(|| format!("spec.{k} is not a list of numbers"))
    };
    let size = |k: &str| {
        v[k].as_u64()
            .map(|x| x as usize)
            .ok_or_else(|| format!("spec.{k} is not a size"))
    };
    let cameras = v["cameras"]
        .as_array()
        .and_then(|a| a.iter().map(|c| c.as_str().map(String::from)).collect())
        .ok_or("spec.cameras is not a list of names")?;
    let image = v["image_size"]
        .as_array()
        .filter(|a| a.len() == 2)
        .and_then(|a| Some((a[0].as_u64()? as usize, a[1].as_u64()? as usize)))
        .ok_or("spec.image_size is not [height, width]")?;
    Ok(EnvSpec {
        task: v["task"]
            .as_str()
            .ok_or("spec.task is not a name")?
            .to_string(),
        cameras,
        image_size: image,
        low_dim: size("low_dim")?,
        action_dim: size("action_dim")?,
        action_low: floats("action_low")?,
        action_high: floats("action_high")?,
        max_steps: size("max_steps")?,
    })
}

impl Env for RemoteEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> Observation {
        self.try_reset(seed).unwrap_or_else(|e| self.fail(e))
    }

    fn step(&mut self, action: &[f32]) -> Step {
        self.try_step(action, true).unwrap_or_else(|e| self.fail(e))
    }

    /// The task's privileged vector (object and end-effector poses) of the latest observation.
    fn state(&self) -> Vec<f32> {
        self.last
            .array("privileged")
            .map(|a| a.to_f64_lossy().into_iter().map(|v| v as f32).collect())
            .unwrap_or_default()
    }

    fn expert_action(&mut self) -> Vec<f32> {
        self.try_expert_action().unwrap_or_else(|e| self.fail(e))
    }

    /// Whatever the worker sent under `extra/<key>` with the latest observation.
    fn frame_extras(&mut self) -> Vec<(String, ArrayData)> {
        self.last
            .arrays
            .iter()
            .filter_map(|(name, a)| Some((name.strip_prefix("extra/")?.to_string(), a.to_store())))
            .collect()
    }

    fn classify_failure(&self, trajectory: &[Vec<f32>]) -> FailureMode {
        crate::failure::classify(&self.spec.task, &self.describe, trajectory)
    }

    fn describe(&self) -> Value {
        self.describe.clone()
    }
}
