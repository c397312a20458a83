//! Linear keypoint probes (seed 003 §5.1): how well a linear map from a frozen scene embedding
//! recovers the positions and rotations of the agent, the object and the goal, from the
//! simulator's state, scored by the validation loss (the seed correlates its log with policy
//! success).
//!
//! Targets are standardised with the training frames' statistics, so a score is the fraction
//! of the target's variance the probe leaves unexplained on held-out episodes (1: no better
//! than predicting the mean). A target that is constant over the training frames (PushT's goal,
//! fixed in every episode) carries no information about the encoder and is reported as such.
//! Rotations are probed as (cos, sin) of a planar angle, or a quaternion.

use crate::embedding::read_embeddings;
use crate::frozen::{self, HeadConfig, Rows, Standardizer, pick, read_f32, split_frames};
use anyhow::{Result, bail};
use manirep_data::keys::CameraArray;
use manirep_data::store::EpisodeStore;
use manirep_nn::Device;
use serde::Serialize;

/// One probe target: a name and its values per frame.
pub struct Target {
    /// `agent`, `object`, `object_rotation`, `goal`.
    pub name: &'static str,
    /// (frames, width).
    pub values: Vec<f32>,
    /// Values per frame.
    pub width: usize,
}

/// A target named `name` of `width` values per frame.
fn target(name: &'static str, values: Vec<f32>, width: usize) -> Target {
    Target {
        name,
        values,
        width,
    }
}

/// Columns `cols` of (n, width) values.
fn columns(values: &[f32], width: usize, cols: std::ops::Range<usize>) -> Vec<f32> {
    values
        .chunks_exact(width)
        .flat_map(|r| r[cols.clone()].iter().copied())
        .collect()
}

/// The simulator-state targets of a store's task: PushT (`agent_pos`, `block_pose`, its goal
/// fixed), pick-and-place (its `state`: gripper 0..2, block position 3..5 and angle 5, target
/// 7..9) and MetaWorld (its 39-value observation: hand 0..3, object position 4..7 and
/// quaternion 7..11, goal 36..39).
pub fn targets(store: &EpisodeStore) -> Result<Vec<Target>> {
    let task = store
        .attrs()
        .get("task")
        .and_then(|t| t.as_str())
        .unwrap_or_default()
        .to_string();
    let family = task.split(':').next().unwrap_or_default();
    match family {
        "pusht" => {
            let (agent, aw) = read_f32(store, "agent_pos")?;
            let (block, bw) = read_f32(store, "block_pose")?;
            let angle: Vec<f32> = block
                .chunks_exact(bw)
                .flat_map(|r| [r[2].cos(), r[2].sin()])
                .collect();
            Ok(vec![
                target("agent", columns(&agent, aw, 0..2), 2),
                target("object", columns(&block, bw, 0..2), 2),
                target("object_rotation", angle, 2),
            ])
        }
        "pickplace" => {
            let (s, w) = read_f32(store, "state")?;
            if w < 9 {
                bail!(
                    "store {}: pick-and-place 'state' has {w} values per frame, expected 10",
                    store.path().display()
                );
            }
            let angle: Vec<f32> = s
                .chunks_exact(w)
                .flat_map(|r| [r[5].cos(), r[5].sin()])
                .collect();
            Ok(vec![
                target("agent", columns(&s, w, 0..2), 2),
                target("object", columns(&s, w, 3..5), 2),
                target("object_rotation", angle, 2),
                target("goal", columns(&s, w, 7..9), 2),
            ])
        }
        "metaworld" => {
            let (s, w) = read_f32(store, "state")?;
            if w < 39 {
                bail!(
                    "store {}: MetaWorld 'state' has {w} values per frame, expected 39",
                    store.path().display()
                );
            }
            Ok(vec![
                target("agent", columns(&s, w, 0..3), 3),
                target("object", columns(&s, w, 4..7), 3),
                target("object_rotation", columns(&s, w, 7..11), 4),
                target("goal", columns(&s, w, 36..39), 3),
            ])
        }
        other => bail!(
            "store {}: keypoint probes know PushT's, pick-and-place's and MetaWorld's state layouts, not task '{other}'",
            store.path().display()
        ),
    }
}

/// One target's probe score.
#[derive(Clone, Debug, Serialize)]
pub struct ProbeScore {
    /// The target.
    pub target: String,
    /// Validation MSE of the standardised target (None: constant over the training frames).
    pub val_loss: Option<f64>,
    /// Its natural log, the seed's axis.
    pub log_val_loss: Option<f64>,
    /// The last training loss.
    pub train_loss: Option<f64>,
}

/// Linear probes of every target of the store from the cached embeddings of camera `camera`
/// by encoder `encoder_id`, on the episode split of `val_ratio` and `cfg.seed`.
pub fn keypoint_probes(
    store: &EpisodeStore,
    encoder_id: &str,
    camera: &str,
    val_ratio: f64,
    cfg: &HeadConfig,
    device: &Device,
) -> Result<Vec<ProbeScore>> {
    let (x, din) = read_embeddings(store, encoder_id, &CameraArray::Image.key(camera))?;
    let (tf, vf) = split_frames(store, val_ratio, cfg.seed, None);
    if vf.is_empty() {
        bail!(
            "store {}: a probe needs at least two episodes (one held out)",
            store.path().display()
        );
    }
    let (mut tx, mut vx) = (pick(&x, din, &tf), pick(&x, din, &vf));
    let input_std = Standardizer::fit(&tx, din);
    input_std.apply(&mut tx);
    input_std.apply(&mut vx);
    targets(store)?
        .into_iter()
        .map(|t| {
            let (mut ty, mut vy) = (pick(&t.values, t.width, &tf), pick(&t.values, t.width, &vf));
            let std = Standardizer::fit(&ty, t.width);
            let spread = ty.chunks_exact(t.width).fold(0.0f32, |m, r| {
                r.iter()
                    .zip(&std.mean)
                    .map(|(v, mu)| (v - mu).abs())
                    .fold(m, f32::max)
            });
            if spread < 1e-6 {
                return Ok(ProbeScore {
                    target: t.name.into(),
                    val_loss: None,
                    log_val_loss: None,
                    train_loss: None,
                });
            }
            std.apply(&mut ty);
            std.apply(&mut vy);
            let train = Rows {
                x: tx.clone(),
                y: ty,
            };
            let val = Rows {
                x: vx.clone(),
                y: vy,
            };
            let (_, curve) = frozen::fit(&train, &val, [din, t.width], cfg, device)?;
            let last = curve.last().expect("a curve point");
            Ok(ProbeScore {
                target: t.name.into(),
                val_loss: Some(last.val_loss),
                log_val_loss: Some(last.val_loss.ln()),
                train_loss: Some(last.train_loss),
            })
        })
        .collect()
}
