//! Annotating a store: which ground truth a store can have, planned per camera, written as new keys.

use super::*;

/// A store's `task_info` attribute (null when absent).
pub(super) fn task_info(store: &EpisodeStore) -> Value {
    store
        .attrs()
        .get("task_info")
        .cloned()
        .unwrap_or(Value::Null)
}

/// Settings of [`annotate_store_with`].
#[derive(Clone, Debug, PartialEq)]
pub struct AnnotateOptions {
    /// Algorithm 2's threshold on the gripper trace; `None` takes the store's
    /// `task_info.keypoints.epsilon`, else [`CONTACT_EPSILON`].
    pub epsilon: Option<f64>,
    /// Overwrite keys the store already has (exact simulator flow is never overwritten).
    pub replace: bool,
    /// [`patch_features`] radius for estimated flow.
    pub flow_radius: usize,
    /// [`global_matching_flow`] temperature for estimated flow.
    pub flow_temperature: f32,
    /// Threads for estimated flow (frame pairs in parallel); 0 = all available.
    pub threads: usize,
}

impl Default for AnnotateOptions {
    fn default() -> Self {
        Self {
            epsilon: None,
            replace: false,
            flow_radius: DEFAULT_FLOW_RADIUS,
            flow_temperature: DEFAULT_FLOW_TEMPERATURE,
            threads: 0,
        }
    }
}

/// Patch radius of estimated flow: the better of 1 and 2 in
/// `cargo run -p manirep-sim --example flow_epe` (PushT 48 x 48, against exact flow).
pub const DEFAULT_FLOW_RADIUS: usize = 2;
/// Temperature of estimated flow, from the same measurement: with unit-norm patch features
/// the correlations span only `+-1 / sqrt(d)`, so the paper's temperature 1 leaves the
/// softmax almost uniform (EPE about 15-19 px there); 0.001 is near the best of those
/// tried, and lower changes little.
pub const DEFAULT_FLOW_TEMPERATURE: f32 = 0.001;

/// A key [`annotate_store`] did not write, and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Skipped {
    pub key: String,
    pub reason: String,
}

/// What [`annotate_store`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AnnotateReport {
    /// Keys written, with their full shapes (frames first).
    pub written: Vec<KeyInfo>,
    /// Keys not written (for instance exact flow already present).
    pub skipped: Vec<Skipped>,
    /// Keypoints found per episode (Algorithm 2's transition count; at most four are kept),
    /// when keypoints were asked for.
    pub keypoints_per_episode: Option<Vec<usize>>,
}

impl fmt::Display for AnnotateReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for k in &self.written {
            writeln!(f, "wrote {} {} {:?}", k.name, k.dtype, k.shape)?;
        }
        for s in &self.skipped {
            writeln!(f, "skipped {}: {}", s.key, s.reason)?;
        }
        if let Some(counts) = &self.keypoints_per_episode {
            let total: usize = counts.iter().sum();
            let with = counts.iter().filter(|&&c| c > 0).count();
            let over = counts.iter().filter(|&&c| c > 4).count();
            write!(
                f,
                "keypoints: {total} transitions in {} episodes ({with} with at least one, {over} with more than 4, of which the first 4 are kept)",
                counts.len()
            )?;
        }
        Ok(())
    }
}

/// Errors of [`annotate_store`]: the store's, or a one-line reason the store cannot be
/// annotated as asked.
#[derive(Debug, thiserror::Error)]
pub enum AnnotateError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("store {}: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
}

/// Root attribute recording how each annotated key was made (a JSON object per key).
pub const ANNOTATIONS_ATTR: &str = "annotations";

/// Columns `from..to` of a store key's per-frame vector.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Columns {
    pub(super) key: String,
    pub(super) from: usize,
    pub(super) to: usize,
}

impl Columns {
    pub(super) fn parse(v: &Value) -> Option<Columns> {
        let key = v.get("key")?.as_str()?.to_string();
        let cols = v.get("columns")?.as_array()?;
        let col = |i: usize| cols.get(i)?.as_u64().map(|x| x as usize);
        let (from, to) = (col(0)?, col(1)?);
        (from < to).then_some(Columns { key, from, to })
    }

    pub(super) fn describe(&self) -> String {
        format!("{}[{}..{}]", self.key, self.from, self.to)
    }

    /// The columns of every frame in `range`, checked against the key's width.
    pub(super) fn read(
        &self,
        store: &EpisodeStore,
        range: std::ops::Range<usize>,
    ) -> Result<Vec<Vec<f64>>, StoreError> {
        let (shape, v) = store.read_f32(&self.key, range)?;
        let width = shape[1..].iter().product::<usize>().max(1);
        Ok(v.chunks_exact(width)
            .map(|row| {
                row[self.from..self.to]
                    .iter()
                    .map(|&x| f64::from(x))
                    .collect()
            })
            .collect())
    }
}

/// Where Algorithm 2 reads the gripper: `task_info.keypoints` (`trace` and `position`, each
/// `{"key", "columns": [from, to]}`, and `epsilon`), as the robosuite worker describes its
/// tasks; without it PushT's: the contact flag `agent_contact` (used as `(c, c)`) and the
/// agent's position `agent_pos` at height 0.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct GripperSource {
    /// One column (used twice) or two (Algorithm 2's (q1, q2)).
    pub(super) trace: Columns,
    /// Two columns (height 0) or three.
    pub(super) position: Columns,
    pub(super) epsilon: Option<f64>,
}

impl GripperSource {
    pub(super) fn from_task_info(info: &Value) -> GripperSource {
        let k = info.get("keypoints");
        let cols = |name: &str| k.and_then(|k| k.get(name)).and_then(Columns::parse);
        let pusht = |key: &str, to| Columns {
            key: key.into(),
            from: 0,
            to,
        };
        GripperSource {
            trace: cols("trace").unwrap_or_else(|| pusht("agent_contact", 1)),
            position: cols("position").unwrap_or_else(|| pusht(keys::AGENT_POS, 2)),
            epsilon: k.and_then(|k| k.get("epsilon")).and_then(Value::as_f64),
        }
    }
}

/// How a camera maps the floor to pixels.
#[derive(Clone, Debug, PartialEq)]
pub(super) enum CameraModel {
    /// One world -> pixel matrix for every frame.
    Fixed([[f64; 3]; 3]),
    /// A pinhole camera whose 3 x 4 projection `K [R | t]` is stored per frame in a key
    /// (`camera_<cam>`, written by replaying the simulator states).
    PerFrame { key: String },
    /// Centred on the agent in every frame.
    FollowsAgent {
        span: f64,
        width: usize,
        height: usize,
    },
    /// No model in the store.
    Unknown,
}

pub(super) fn parse_matrix(v: &Value) -> Option<[[f64; 3]; 3]> {
    let rows = v.as_array().filter(|r| r.len() == 3)?;
    let mut m = [[0.0; 3]; 3];
    for (mr, r) in m.iter_mut().zip(rows) {
        let r = r.as_array().filter(|r| r.len() == 3)?;
        for (x, v) in mr.iter_mut().zip(r) {
            *x = v.as_f64()?;
        }
    }
    Some(m)
}

pub(super) fn parse_camera(name: &str, v: &Value) -> CameraModel {
    if let Some(m) = v.get("world_to_pixel").and_then(parse_matrix) {
        return CameraModel::Fixed(m);
    }
    if v.get("model").and_then(Value::as_str) == Some("pinhole") {
        return CameraModel::PerFrame {
            key: CameraArray::Projection.key(name),
        };
    }
    let num = |k: &str| v.get(k).and_then(Value::as_f64);
    match (
        v.get("follows").and_then(Value::as_str),
        num("span"),
        num("width"),
        num("height"),
    ) {
        (Some("agent"), Some(span), Some(width), Some(height))
            if span > 0.0 && width >= 1.0 && height >= 1.0 =>
        {
            CameraModel::FollowsAgent {
                span,
                width: width as usize,
                height: height as usize,
            }
        }
        _ => CameraModel::Unknown,
    }
}

pub(super) enum Job {
    Mask { cam: String },
    Keypoints { cam: String, model: CameraModel },
    Flow { cam: String, h: usize, w: usize },
}

impl Job {
    pub(super) fn keys(&self) -> Vec<String> {
        match self {
            Job::Mask { cam } => vec![CameraArray::Mask.key(cam)],
            Job::Keypoints { cam, .. } => {
                vec![
                    CameraArray::Keypoints.key(cam),
                    CameraArray::KeypointsValid.key(cam),
                ]
            }
            Job::Flow { cam, .. } => vec![CameraArray::Flow.key(cam)],
        }
    }
}

/// [`annotate_store_with`] with default flow settings and no progress reports.
pub fn annotate_store(
    path: &Path,
    kinds: &[GroundTruth],
    epsilon: f64,
    replace: bool,
) -> Result<AnnotateReport, AnnotateError> {
    let opts = AnnotateOptions {
        epsilon: Some(epsilon),
        replace,
        ..AnnotateOptions::default()
    };
    annotate_store_with(path, kinds, &opts, &mut |_, _, _| {})
}

/// Adds auxiliary ground truth to the manirep store at `path`, for every camera of its
/// `task_info.cameras` attribute (as `manirep demos` writes it):
///
/// - [`GroundTruth::Mask`]: `mask_<cam>` from `ids_<cam>` and `task_info.active_ids`.
/// - [`GroundTruth::Keypoints`]: per episode, [`transition_indices`] on the gripper trace (PushT:
///   `(agent_contact, agent_contact)`; robosuite: `robot0_gripper_qpos`, columns 7..9 of
///   `agent_pos`, as `task_info.keypoints` says); the keypoints are the gripper's positions
///   at those frames (PushT: the agent's `(x, y, 0)`; robosuite: the end effector),
///   projected with [`project`] through the camera of each frame: the fixed
///   `world_to_pixel` camera (via [`orthographic`]) gives the same target for every frame
///   of the episode; an agent-following camera (`"follows": "agent"`, with its `span`) is
///   rebuilt per frame by [`world_to_pixel`] around that frame's position; a pinhole camera
///   (`"model": "pinhole"`) uses the frame's 3 x 4 projection in `camera_<cam>` (written by
///   replaying the simulator states). Cameras with none of these are skipped.
/// - [`GroundTruth::Flow`]: nothing where `flow_<cam>` exists and was not written by this function
///   (exact simulator flow); else [`global_matching_flow`] of [`patch_features`] of frames
///   `t` and `t + 1` of `image_<cam>`, zeros at each episode's last frame.
///
/// Every key to be written is checked first: if any exists and `replace` is not asked,
/// nothing is written. Each key is added crash-safely (see [`crate::store`]) and recorded
/// in the root attribute [`ANNOTATIONS_ATTR`]. `progress(key, episodes done, episodes)` is
/// called as work proceeds.
pub fn annotate_store_with(
    path: &Path,
    kinds: &[GroundTruth],
    opts: &AnnotateOptions,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<AnnotateReport, AnnotateError> {
    // The writer first: it holds the lock and truncates an unfinished append.
    let mut writer = StoreWriter::open_append(path)?;
    let a = Annotation::read(path, opts)?;
    let mut report = AnnotateReport::default();
    let mut jobs = Vec::new();
    let mut active = Vec::new();
    for kind in kinds.iter().copied().collect::<BTreeSet<GroundTruth>>() {
        match kind {
            GroundTruth::Mask => {
                let (j, ids) = a.plan_masks(&mut report)?;
                jobs.extend(j);
                active = ids;
            }
            GroundTruth::Keypoints => jobs.extend(a.plan_keypoints(&mut report)?),
            GroundTruth::Flow => jobs.extend(a.plan_flow(&mut report)?),
        }
    }
    let existing: Vec<String> = jobs
        .iter()
        .flat_map(Job::keys)
        .filter(|k| a.store.key(k).is_some())
        .collect();
    if !existing.is_empty() && !opts.replace {
        return Err(a.invalid(format!(
            "already has {} (ask to replace to overwrite)",
            existing.join(", ")
        )));
    }
    let mut annotations = a.annotations.clone();
    for job in &jobs {
        let (written, records) = match job {
            Job::Mask { cam } => a.write_mask(&mut writer, cam, &active, progress)?,
            Job::Keypoints { cam, model } => {
                a.write_keypoints(&mut writer, cam, model, &mut report, progress)?
            }
            Job::Flow { cam, h, w } => a.write_flow(&mut writer, cam, (*h, *w), progress)?,
        };
        report.written.extend(written);
        annotations.extend(records);
        writer.set_attr(ANNOTATIONS_ATTR, Value::Object(annotations.clone()))?;
    }
    Ok(report)
}

/// Keys one job wrote and their annotation records.
type Written = (Vec<KeyInfo>, Vec<(String, Value)>);

/// What planning and writing an annotation read: the store and its task description.
struct Annotation<'a> {
    path: &'a Path,
    opts: &'a AnnotateOptions,
    store: EpisodeStore,
    info: Value,
    cameras: Vec<(String, CameraModel)>,
    annotations: Map<String, Value>,
    gripper: GripperSource,
    epsilon: f64,
}

fn skip(report: &mut AnnotateReport, key: String, reason: String) {
    report.skipped.push(Skipped { key, reason });
}

impl<'a> Annotation<'a> {
    fn read(path: &'a Path, opts: &'a AnnotateOptions) -> Result<Self, AnnotateError> {
        let invalid = |msg: String| AnnotateError::Invalid {
            path: path.to_path_buf(),
            msg,
        };
        let store = EpisodeStore::open(path)?;
        if store.num_episodes() == 0 {
            return Err(invalid(
                "has no episodes to annotate (annotate after collecting)".into(),
            ));
        }
        let info = task_info(&store);
        let cameras = match info.get("cameras").and_then(Value::as_object) {
            Some(c) if !c.is_empty() => c
                .iter()
                .map(|(name, v)| (name.clone(), parse_camera(name, v)))
                .collect(),
            _ => {
                return Err(invalid(
                    "has no task_info.cameras attribute (as `manirep demos` writes), so its cameras are unknown".into(),
                ));
            }
        };
        let annotations = store
            .attrs()
            .get(ANNOTATIONS_ATTR)
            .and_then(Value::as_object)
            .cloned()
            .unwrap_or_default();
        let gripper = GripperSource::from_task_info(&info);
        let epsilon = opts.epsilon.or(gripper.epsilon).unwrap_or(CONTACT_EPSILON);
        Ok(Self {
            path,
            opts,
            store,
            info,
            cameras,
            annotations,
            gripper,
            epsilon,
        })
    }

    fn invalid(&self, msg: String) -> AnnotateError {
        AnnotateError::Invalid {
            path: self.path.to_path_buf(),
            msg,
        }
    }

    /// A mask job per camera with instance ids, and the task's active ids.
    fn plan_masks(
        &self,
        report: &mut AnnotateReport,
    ) -> Result<(Vec<Job>, Vec<u8>), AnnotateError> {
        let (store, info) = (&self.store, &self.info);
        let mut jobs = Vec::new();
        let active: Vec<u8> = info
            .get("active_ids")
            .and_then(Value::as_array)
            .and_then(|a| {
                a.iter()
                    .map(|v| v.as_u64().and_then(|x| u8::try_from(x).ok()))
                    .collect::<Option<Vec<u8>>>()
            })
            .ok_or_else(|| {
                self.invalid(
                    "has no task_info.active_ids (a list of instance ids 0-255), needed for masks"
                        .into(),
                )
            })?;
        for (cam, _) in &self.cameras {
            let ids = CameraArray::Ids.key(cam);
            match store.key(&ids) {
                Some(k) if k.dtype == DType::U8 && k.frame_shape().len() == 2 => {
                    jobs.push(Job::Mask { cam: cam.clone() });
                }
                Some(k) => {
                    return Err(self.invalid(format!(
                        "key '{ids}' is {} {:?} per frame; masks need uint8 (H, W) instance ids",
                        k.dtype,
                        k.frame_shape()
                    )));
                }
                None => skip(
                    report,
                    CameraArray::Mask.key(cam),
                    format!("no key '{ids}'"),
                ),
            }
        }
        Ok((jobs, active))
    }

    /// A keypoint job per camera with a camera model, once the gripper trace is checked.
    fn plan_keypoints(&self, report: &mut AnnotateReport) -> Result<Vec<Job>, AnnotateError> {
        let (store, gripper) = (&self.store, &self.gripper);
        let mut jobs = Vec::new();
        let width = |c: &Columns, what: &str| -> Result<usize, AnnotateError> {
            let k = store
                .key(&c.key)
                .ok_or_else(|| self.invalid(format!("has no key '{}' ({what})", c.key)))?;
            let w = k.frame_shape().iter().product::<usize>().max(1);
            if c.to > w {
                return Err(self.invalid(format!(
                    "key '{}' has {w} values per frame; {what} reads columns {}..{}",
                    c.key, c.from, c.to
                )));
            }
            Ok(c.to - c.from)
        };
        let t = width(
            &gripper.trace,
            "the gripper/contact trace Algorithm 2 finds keypoints in",
        )?;
        let p = width(
            &gripper.position,
            "the gripper position keypoints are taken at",
        )?;
        if t > 2 || !(2..=3).contains(&p) {
            return Err(self.invalid(format!(
                "Algorithm 2 needs a trace of 1 or 2 values and a position of 2 or 3; task_info gives {} and {}",
                gripper.trace.describe(),
                gripper.position.describe()
            )));
        }
        for (cam, model) in &self.cameras {
            let missing = match model {
                CameraModel::Unknown => Some("no camera model in task_info (neither world_to_pixel, pinhole nor follows agent with span)".to_string()),
                CameraModel::PerFrame { key } if store.key(key).is_none() => Some(format!(
                    "no per-frame camera matrices '{key}' (replay the simulator states: `manirep annotate` does for worker tasks)"
                )),
                _ => None,
            };
            match missing {
                Some(reason) => skip(report, CameraArray::Keypoints.key(cam), reason),
                None => jobs.push(Job::Keypoints {
                    cam: cam.clone(),
                    model: model.clone(),
                }),
            }
        }
        Ok(jobs)
    }

    /// A flow job per camera with images and without exact flow.
    fn plan_flow(&self, report: &mut AnnotateReport) -> Result<Vec<Job>, AnnotateError> {
        let store = &self.store;
        let mut jobs = Vec::new();
        for (cam, _) in &self.cameras {
            let key = CameraArray::Flow.key(cam);
            let estimated = self
                .annotations
                .get(&key)
                .and_then(|a| a.get("method"))
                .and_then(Value::as_str)
                == Some("global_matching");
            if store.key(&key).is_some() && !estimated {
                skip(report, key, "exists (exact simulator flow is kept)".into());
                continue;
            }
            let image = CameraArray::Image.key(cam);
            match store.key(&image) {
                Some(k)
                    if k.dtype == DType::U8
                        && k.frame_shape().len() == 3
                        && k.frame_shape()[2] == 3 =>
                {
                    jobs.push(Job::Flow {
                        cam: cam.clone(),
                        h: k.frame_shape()[0],
                        w: k.frame_shape()[1],
                    });
                }
                Some(k) => {
                    return Err(self.invalid(format!(
                        "key '{image}' is {} {:?} per frame; flow needs uint8 (H, W, 3) images",
                        k.dtype,
                        k.frame_shape()
                    )));
                }
                None => skip(report, key, format!("no key '{image}'")),
            }
        }
        Ok(jobs)
    }

    /// `mask_<cam>` from `ids_<cam>` and the active ids (Algorithm 1).
    fn write_mask(
        &self,
        writer: &mut StoreWriter,
        cam: &str,
        active: &[u8],
        progress: &mut dyn FnMut(&str, usize, usize),
    ) -> Result<Written, AnnotateError> {
        let (store, opts, episodes) = (&self.store, self.opts, self.store.num_episodes());
        let key = CameraArray::Mask.key(cam);
        let ids = CameraArray::Ids.key(cam);
        let shape = store.key(&ids).expect("planned").frame_shape().to_vec();
        let mut new = writer.begin_array(&key, DType::U8, &shape, opts.replace)?;
        for e in 0..episodes {
            let a = store.read(&ids, store.episode_range(e))?;
            let Values::U8(v) = a.values else {
                unreachable!("checked uint8")
            };
            new.write(&Values::U8(active_mask(&v, active)))?;
            progress(&key, e + 1, episodes);
        }
        let record = json!({
            "task": "mask", "from": ids, "active_ids": active,
            "method": "active ids (the auxiliary-task paper's Algorithm 1)",
        });
        Ok((vec![new.finish()?], vec![(key, record)]))
    }

    /// `keypoints_<cam>` and `keypoints_valid_<cam>` (Algorithm 2).
    fn write_keypoints(
        &self,
        writer: &mut StoreWriter,
        cam: &str,
        model: &CameraModel,
        report: &mut AnnotateReport,
        progress: &mut dyn FnMut(&str, usize, usize),
    ) -> Result<Written, AnnotateError> {
        let (store, opts, episodes) = (&self.store, self.opts, self.store.num_episodes());
        let (gripper, epsilon) = (&self.gripper, self.epsilon);
        let key = CameraArray::Keypoints.key(cam);
        let valid_key = CameraArray::KeypointsValid.key(cam);
        let n = store.num_frames();
        let (mut kp, mut valid) = (Vec::with_capacity(n * 8), Vec::with_capacity(n * 4));
        let mut counts = Vec::with_capacity(episodes);
        for e in 0..episodes {
            let r = store.episode_range(e);
            let trace: Vec<[f64; 2]> = gripper
                .trace
                .read(store, r.clone())?
                .iter()
                .map(|q| [q[0], *q.last().expect("1 or 2 columns")])
                .collect();
            let pos = gripper.position.read(store, r.clone())?;
            let idx = transition_indices(&trace, epsilon);
            counts.push(idx.len());
            let points: Vec<[f64; 3]> = idx
                .iter()
                .take(4)
                .map(|&k| [pos[k][0], pos[k][1], pos[k].get(2).copied().unwrap_or(0.0)])
                .collect();
            let per_frame = match model {
                CameraModel::PerFrame { key } => match store.read(key, r.clone())?.values {
                    Values::F64(v) if v.len() == r.len() * 12 => Some(v),
                    _ => {
                        return Err(self.invalid(format!(
                            "key '{key}' must hold one float64 3 x 4 projection per frame"
                        )));
                    }
                },
                _ => None,
            };
            for (t, here) in pos.iter().enumerate() {
                let (ext, k) = match model {
                    CameraModel::Fixed(m) => orthographic(*m),
                    CameraModel::FollowsAgent {
                        span,
                        width,
                        height,
                    } => orthographic(world_to_pixel([here[0], here[1]], *span, *width, *height)),
                    CameraModel::PerFrame { .. } => {
                        let m = &per_frame.as_ref().expect("read above")[t * 12..t * 12 + 12];
                        let p: [[f64; 4]; 3] =
                            std::array::from_fn(|i| std::array::from_fn(|j| m[i * 4 + j]));
                        (p, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
                    }
                    CameraModel::Unknown => unreachable!("not planned"),
                };
                let (target, mask) = keypoint_target(&project(&points, &ext, &k));
                kp.extend_from_slice(&target);
                valid.extend_from_slice(&mask);
            }
            progress(&key, e + 1, episodes);
        }
        report.keypoints_per_episode = Some(counts);
        let put = |w: &mut StoreWriter, key: &str, shape: Vec<usize>, v: Vec<f32>| {
            let data = crate::store::ArrayData::new(shape, Values::F32(v));
            if opts.replace {
                w.replace_array(key, &data)
            } else {
                w.add_array(key, &data)
            }
        };
        let a = put(writer, &key, vec![n, 4, 2], kp)?;
        let b = put(writer, &valid_key, vec![n, 4], valid)?;
        let camera = match model {
            CameraModel::Fixed(m) => json!({"world_to_pixel": m}),
            CameraModel::FollowsAgent { span, .. } => {
                json!({"follows": "agent", "span": span, "center": gripper.position.key})
            }
            CameraModel::PerFrame { key } => json!({"projection_per_frame": key}),
            CameraModel::Unknown => Value::Null,
        };
        let record = json!({
            "task": "keypoints", "method": "gripper transitions (the auxiliary-task paper's Algorithm 2)",
            "trace": gripper.trace.describe(), "epsilon": epsilon,
            "points": format!("{} at the transition frames (height 0 if 2-D), first 4", gripper.position.describe()),
            "camera": camera, "valid": valid_key,
        });
        let valid_record = json!({"task": "keypoints", "validity_of": key});
        Ok((vec![a, b], vec![(key, record), (valid_key, valid_record)]))
    }

    /// `flow_<cam>` by global matching of consecutive frames.
    fn write_flow(
        &self,
        writer: &mut StoreWriter,
        cam: &str,
        (h, w): (usize, usize),
        progress: &mut dyn FnMut(&str, usize, usize),
    ) -> Result<Written, AnnotateError> {
        let (store, opts, episodes) = (&self.store, self.opts, self.store.num_episodes());
        let key = CameraArray::Flow.key(cam);
        let image = CameraArray::Image.key(cam);
        let mut new = writer.begin_array(&key, DType::F32, &[h, w, 2], opts.replace)?;
        for e in 0..episodes {
            let a = store.read(&image, store.episode_range(e))?;
            let Values::U8(v) = a.values else {
                unreachable!("checked uint8")
            };
            let flows = episode_flow(&v, h, w, opts);
            new.write(&Values::F32(flows))?;
            progress(&key, e + 1, episodes);
        }
        let record = json!({
            "task": "flow", "method": "global_matching", "from": image,
            "features": "patch_features", "patch_radius": opts.flow_radius,
            "temperature": opts.flow_temperature,
            "note": "the auxiliary-task paper's eqs. (1)-(4); frame t to t + 1, zeros at each episode's last frame",
        });
        Ok((vec![new.finish()?], vec![(key, record)]))
    }
}

/// Global-matching flow of every frame of one episode (`images` = T frames of (h, w, 3)),
/// frame pairs spread over threads; zeros for the last frame.
pub(super) fn episode_flow(images: &[u8], h: usize, w: usize, opts: &AnnotateOptions) -> Vec<f32> {
    let frame = h * w * 3;
    let t = images.len() / frame.max(1);
    let mut out = vec![0.0f32; t * h * w * 2];
    if t < 2 || h * w == 0 {
        return out;
    }
    let threads = match opts.threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    }
    .clamp(1, t - 1);
    let per = (t - 1).div_ceil(threads);
    std::thread::scope(|s| {
        for (c, chunk) in out.chunks_mut(per * h * w * 2).enumerate() {
            s.spawn(move || {
                let first = c * per;
                let mut next: Option<Vec<f32>> = None;
                for (i, flow) in chunk.chunks_exact_mut(h * w * 2).enumerate() {
                    let f = first + i;
                    if f + 1 >= t {
                        break;
                    }
                    let feats = |k: usize| {
                        patch_features(&images[k * frame..(k + 1) * frame], h, w, opts.flow_radius)
                    };
                    let (f1, d) = match next.take() {
                        Some(f1) => (f1, 3 * (2 * opts.flow_radius + 1).pow(2)),
                        None => feats(f),
                    };
                    let (f2, _) = feats(f + 1);
                    flow.copy_from_slice(&global_matching_flow(
                        &f1,
                        &f2,
                        h,
                        w,
                        d,
                        opts.flow_temperature,
                    ));
                    next = Some(f2);
                }
            });
        }
    });
    out
}
