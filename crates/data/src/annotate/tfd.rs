//! Labels of seed 001's three perceptual tasks, from a store's episodes instead of Ego4D's
//! annotations: the gripper's (PushT: the agent's contact) transitions of Algorithm 2 are the
//! object's state changes and their frames the points of no return; the instance ids give the
//! boxes of the hand (gripper / agent) and of the object of change in every frame.
//!
//! [`annotate_tfd`] writes `state_change` (N, 1) u8, 1 at each transition frame, and per
//! camera with instance ids `boxes_<cam>` (N, 2, 4) f32 and `boxes_valid_<cam>` (N, 2) f32
//! (row 0 the hand, row 1 the object). [`ClipLabel::of`] turns a clip of an episode into the
//! tasks' labels.

use super::store::{Columns, GripperSource, task_info};
use super::*;

/// Box classes, in the order of the `boxes_<cam>` rows.
pub const HAND: usize = 0;
pub const OBJECT: usize = 1;

/// The tight box of the pixels of an image (h, w) whose id is in `wanted`, normalised
/// `(cx, cy, w, h)` with pixel `(i, j)` covering `[j, j + 1) x [i, i + 1)`; `None` when no
/// pixel has one of those ids.
pub fn bounding_box(ids: &[u8], h: usize, w: usize, wanted: &[u8]) -> Option<[f32; 4]> {
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for (k, id) in ids.iter().enumerate() {
        if wanted.contains(id) {
            let (i, j) = (k / w, k % w);
            (x0, y0, x1, y1) = (x0.min(j), y0.min(i), x1.max(j + 1), y1.max(i + 1));
        }
    }
    (x0 != usize::MAX).then(|| {
        let (fw, fh) = (w as f32, h as f32);
        [
            (x0 + x1) as f32 / 2.0 / fw,
            (y0 + y1) as f32 / 2.0 / fh,
            (x1 - x0) as f32 / fw,
            (y1 - y0) as f32 / fh,
        ]
    })
}

/// A clip's labels: frames `start, start + stride, ...` (`frames` of them) of an episode
/// whose state changes happen at episode frames `transitions`.
#[derive(Clone, Debug, PartialEq)]
pub struct ClipLabel {
    /// Whether a state change happens inside the clip (OSCC).
    pub changed: bool,
    /// The PNR distribution over the clip's frames: one-hot at the clip frame nearest the
    /// first transition inside the clip, uniform 1 / T without one.
    pub pnr: Vec<f32>,
    /// The key frame (index in the clip) whose boxes SCOD predicts: the PNR frame, or the
    /// middle frame of a clip without a change (the frame pre-selection of seed 001 §3.1).
    pub key: usize,
}

impl ClipLabel {
    pub fn of(transitions: &[usize], start: usize, frames: usize, stride: usize) -> Self {
        let end = start + (frames - 1) * stride;
        match transitions.iter().find(|&&t| t >= start && t <= end) {
            Some(&t) => {
                let key = ((t - start) as f64 / stride as f64).round() as usize;
                let mut pnr = vec![0.0; frames];
                pnr[key.min(frames - 1)] = 1.0;
                ClipLabel {
                    changed: true,
                    pnr,
                    key: key.min(frames - 1),
                }
            }
            None => ClipLabel {
                changed: false,
                pnr: vec![1.0 / frames as f32; frames],
                key: frames / 2,
            },
        }
    }
}

/// Which instance ids are the hand and which the object of change: `task_info.tfd`
/// (`{"hand_ids": [..], "object_ids": [..]}`) where the task gives them; else by name from
/// `task_info.ids` (`[[id, name], ..]`: the agent / palm / fingers / gripper are the hand, the
/// active ids that are not a goal or target the object) or `task_info.instances` (robosuite:
/// id = index + 1).
pub fn hand_and_object_ids(info: &Value) -> Result<(Vec<u8>, Vec<u8>), String> {
    let ids = |v: Option<&Value>| -> Option<Vec<u8>> {
        v?.as_array()?
            .iter()
            .map(|x| x.as_u64().and_then(|x| u8::try_from(x).ok()))
            .collect()
    };
    if let Some(t) = info.get("tfd") {
        return match (ids(t.get("hand_ids")), ids(t.get("object_ids"))) {
            (Some(h), Some(o)) if !h.is_empty() && !o.is_empty() => Ok((h, o)),
            _ => Err("task_info.tfd needs non-empty hand_ids and object_ids".into()),
        };
    }
    let named: Vec<(u8, String)> = if let Some(pairs) = info.get("ids").and_then(Value::as_array) {
        pairs
            .iter()
            .filter_map(|p| {
                let id = u8::try_from(p.get(0)?.as_u64()?).ok()?;
                Some((id, p.get(1)?.as_str()?.to_lowercase()))
            })
            .collect()
    } else if let Some(names) = info.get("instances").and_then(Value::as_array) {
        names
            .iter()
            .enumerate()
            .filter_map(|(i, n)| Some((u8::try_from(i + 1).ok()?, n.as_str()?.to_lowercase())))
            .collect()
    } else {
        return Err(
            "task_info has no tfd, ids or instances to tell the hand and the object".into(),
        );
    };
    let is = |name: &str, words: &[&str]| words.iter().any(|w| name.contains(w));
    let hand: Vec<u8> = named
        .iter()
        .filter(|(_, n)| is(n, &["agent", "palm", "finger", "gripper", "robot", "hand"]))
        .map(|(i, _)| *i)
        .collect();
    let active = ids(info.get("active_ids")).unwrap_or_default();
    let object: Vec<u8> = active
        .iter()
        .copied()
        .filter(|a| {
            named
                .iter()
                .find(|(i, _)| i == a)
                .is_some_and(|(_, n)| !is(n, &["goal", "target", "visual", "peg"]))
        })
        .collect();
    match (hand.is_empty(), object.is_empty()) {
        (false, false) => Ok((hand, object)),
        (true, _) => Err("no instance named like a hand (agent, palm, finger, gripper, robot); give task_info.tfd.hand_ids".into()),
        (_, true) => Err("no active id that is not a goal or target; give task_info.tfd.object_ids".into()),
    }
}

/// What [`annotate_tfd`] wrote.
#[derive(Clone, Debug, Default)]
pub struct TfdReport {
    pub written: Vec<KeyInfo>,
    /// State changes per episode.
    pub changes_per_episode: Vec<usize>,
    /// Per camera: the share of frames whose hand / object box exists.
    pub visible: Vec<(String, [f64; 2])>,
}

impl fmt::Display for TfdReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for k in &self.written {
            writeln!(f, "wrote {} {} {:?}", k.name, k.dtype, k.shape)?;
        }
        let c = &self.changes_per_episode;
        write!(
            f,
            "tfd: {} state changes in {} episodes ({} with none)",
            c.iter().sum::<usize>(),
            c.len(),
            c.iter().filter(|&&n| n == 0).count()
        )?;
        for (cam, [h, o]) in &self.visible {
            write!(
                f,
                "\n{cam}: hand visible in {:.0} % of frames, object in {:.0} %",
                100.0 * h,
                100.0 * o
            )?;
        }
        Ok(())
    }
}

/// The key of the per-frame state-change flags.
pub const STATE_CHANGE: &str = "state_change";

/// Every episode's state-change frames (Algorithm 2's transitions of the gripper trace, the
/// store's `task_info.keypoints` or PushT's contact flag), episode-relative.
pub fn transitions(
    store: &EpisodeStore,
    epsilon: Option<f64>,
) -> Result<Vec<Vec<usize>>, StoreError> {
    let info = task_info(store);
    let gripper = GripperSource::from_task_info(&info);
    let epsilon = epsilon.or(gripper.epsilon).unwrap_or(CONTACT_EPSILON);
    (0..store.num_episodes())
        .map(|e| {
            let trace = trace(store, &gripper.trace, store.episode_range(e))?;
            Ok(transition_indices(&trace, epsilon))
        })
        .collect()
}

/// Every episode's state-change frames as the store records them (`state_change`, written by
/// [`annotate_tfd`] or an import), else [`transitions`] of its gripper trace.
pub fn stored_transitions(store: &EpisodeStore) -> Result<Vec<Vec<usize>>, StoreError> {
    if store.key(STATE_CHANGE).is_none() {
        return transitions(store, None);
    }
    let Values::U8(flags) = store.read(STATE_CHANGE, 0..store.num_frames())?.values else {
        return transitions(store, None);
    };
    Ok((0..store.num_episodes())
        .map(|e| {
            let r = store.episode_range(e);
            (0..r.len()).filter(|&t| flags[r.start + t] != 0).collect()
        })
        .collect())
}

fn trace(
    store: &EpisodeStore,
    c: &Columns,
    r: std::ops::Range<usize>,
) -> Result<Vec<[f64; 2]>, StoreError> {
    Ok(c.read(store, r)?
        .iter()
        .map(|q| [q[0], *q.last().expect("1 or 2 columns")])
        .collect())
}

/// Adds seed 001's labels to the store at `path` (see the module doc); keys that exist are
/// an error unless `replace`.
pub fn annotate_tfd(
    path: &Path,
    epsilon: Option<f64>,
    replace: bool,
) -> Result<TfdReport, AnnotateError> {
    let mut writer = StoreWriter::open_append(path)?;
    let store = EpisodeStore::open(path)?;
    let invalid = |msg: String| AnnotateError::Invalid {
        path: path.to_path_buf(),
        msg,
    };
    if store.num_episodes() == 0 {
        return Err(invalid(
            "has no episodes to annotate (annotate after collecting)".into(),
        ));
    }
    let info = task_info(&store);
    let (hand, object) = hand_and_object_ids(&info).map_err(&invalid)?;
    let cams: Vec<String> = store
        .keys()
        .iter()
        .filter_map(|k| match CameraArray::parse(&k.name) {
            Some((CameraArray::Ids, cam)) if k.dtype == DType::U8 && k.frame_shape().len() == 2 => {
                Some(cam.to_string())
            }
            _ => None,
        })
        .collect();
    if cams.is_empty() {
        return Err(invalid(
            "has no uint8 (H, W) ids_<camera> key to take boxes from".into(),
        ));
    }
    let mut keys = vec![STATE_CHANGE.to_string()];
    for c in &cams {
        keys.push(CameraArray::Boxes.key(c));
        keys.push(CameraArray::BoxesValid.key(c));
    }
    let existing: Vec<&String> = keys.iter().filter(|k| store.key(k).is_some()).collect();
    if !existing.is_empty() && !replace {
        return Err(invalid(format!(
            "already has {} (ask to replace to overwrite)",
            existing
                .iter()
                .map(|s| s.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    let mut report = TfdReport::default();
    let changes = transitions(&store, epsilon)?;
    let mut flags = writer.begin_array(STATE_CHANGE, DType::U8, &[1], replace)?;
    for (e, t) in changes.iter().enumerate() {
        let mut f = vec![0u8; store.episode_range(e).len()];
        for &i in t {
            f[i] = 1;
        }
        flags.write(&Values::U8(f))?;
    }
    report.written.push(flags.finish()?);
    report.changes_per_episode = changes.iter().map(Vec::len).collect();
    for cam in &cams {
        let ids_key = CameraArray::Ids.key(cam);
        let shape = store.key(&ids_key).expect("listed").frame_shape().to_vec();
        let (h, w) = (shape[0], shape[1]);
        let (mut boxes, mut valid) = (Vec::new(), Vec::new());
        for e in 0..store.num_episodes() {
            let Values::U8(ids) = store.read(&ids_key, store.episode_range(e))?.values else {
                unreachable!("checked uint8")
            };
            for frame in ids.chunks_exact(h * w) {
                for wanted in [&hand, &object] {
                    let b = bounding_box(frame, h, w, wanted);
                    boxes.extend(b.unwrap_or([0.0; 4]));
                    valid.push(f32::from(u8::from(b.is_some())));
                }
            }
        }
        let n = valid.len() as f64 / 2.0;
        let share = |k: usize| {
            valid
                .iter()
                .skip(k)
                .step_by(2)
                .map(|&v| f64::from(v))
                .sum::<f64>()
                / n
        };
        report
            .visible
            .push((cam.clone(), [share(HAND), share(OBJECT)]));
        let mut b =
            writer.begin_array(&CameraArray::Boxes.key(cam), DType::F32, &[2, 4], replace)?;
        b.write(&Values::F32(boxes))?;
        report.written.push(b.finish()?);
        let mut v =
            writer.begin_array(&CameraArray::BoxesValid.key(cam), DType::F32, &[2], replace)?;
        v.write(&Values::F32(valid))?;
        report.written.push(v.finish()?);
    }
    let mut annotations = store
        .attrs()
        .get(ANNOTATIONS_ATTR)
        .and_then(Value::as_object)
        .cloned()
        .unwrap_or_default();
    let record = json!({
        "task": "tfd", "hand_ids": hand, "object_ids": object,
        "method": "state changes: Algorithm 2's gripper transitions; boxes: tight boxes of the instance ids",
    });
    for k in &keys {
        annotations.insert(k.clone(), record.clone());
    }
    writer.set_attr(ANNOTATIONS_ATTR, Value::Object(annotations))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxes_are_tight_and_normalised() {
        // 4 x 6 image, id 7 at rows 1-2, columns 2-4.
        let mut ids = vec![0u8; 24];
        for i in 1..3 {
            for j in 2..5 {
                ids[i * 6 + j] = 7;
            }
        }
        let b = bounding_box(&ids, 4, 6, &[7]).unwrap();
        let want = [3.5 / 6.0, 2.0 / 4.0, 3.0 / 6.0, 2.0 / 4.0];
        for (x, y) in b.iter().zip(want) {
            assert!((x - y).abs() < 1e-6, "{b:?}");
        }
        assert_eq!(bounding_box(&ids, 4, 6, &[3]), None);
    }

    #[test]
    fn clips_label_the_first_transition_inside_them() {
        // Transitions at frames 10 and 30; clips of 8 frames, stride 2.
        let t = [10, 30];
        let c = ClipLabel::of(&t, 4, 8, 2); // frames 4, 6, ..., 18
        assert!(c.changed);
        assert_eq!(c.key, 3);
        assert_eq!(c.pnr.iter().position(|&p| p == 1.0), Some(3));
        assert_eq!(c.pnr.iter().sum::<f32>(), 1.0);
        // Frames 12..26: none.
        let n = ClipLabel::of(&t, 12, 8, 2);
        assert!(!n.changed);
        assert_eq!(n.key, 4);
        assert!(n.pnr.iter().all(|&p| (p - 0.125).abs() < 1e-7));
        // A transition between two clip frames goes to the nearer one (11 -> frame 10 at
        // index 3 from start 4 with stride 2: (11 - 4) / 2 = 3.5 rounds to 4).
        assert_eq!(ClipLabel::of(&[11], 4, 8, 2).key, 4);
        // The last frame is inside, one past it is not.
        assert!(ClipLabel::of(&[18], 4, 8, 2).changed);
        assert!(!ClipLabel::of(&[19], 4, 8, 2).changed);
    }

    #[test]
    fn pusht_and_pickplace_name_their_hand_and_object() {
        let pusht = json!({"ids": [[1, "walls"], [2, "goal"], [3, "block"], [4, "agent"]], "active_ids": [3, 2]});
        assert_eq!(hand_and_object_ids(&pusht).unwrap(), (vec![4], vec![3]));
        let pick = json!({"ids": [[2, "target"], [3, "block"], [4, "palm"], [5, "left finger"], [6, "right finger"]], "active_ids": [3, 2]});
        assert_eq!(
            hand_and_object_ids(&pick).unwrap(),
            (vec![4, 5, 6], vec![3])
        );
        let robosuite =
            json!({"instances": ["robot0", "gripper0", "Can", "VisualCan"], "active_ids": [3, 4]});
        assert_eq!(
            hand_and_object_ids(&robosuite).unwrap(),
            (vec![1, 2], vec![3])
        );
        let given = json!({"tfd": {"hand_ids": [9], "object_ids": [8]}, "ids": []});
        assert_eq!(hand_and_object_ids(&given).unwrap(), (vec![9], vec![8]));
        assert!(hand_and_object_ids(&json!({"ids": [[3, "block"]], "active_ids": [3]})).is_err());
    }
}
