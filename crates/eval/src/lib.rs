//! Rollouts: a [`Policy`] in an [`Env`], one episode per seeded scenario, in parallel threads;
//! per-episode results to `results.jsonl`; scripted-expert demonstrations into an episode store.
//!
//! Owns: the loop between environments and policies. Must not know: how either works inside.

use anyhow::{Context, Result};
use manirep_data::keys::{self, CameraArray};
use manirep_data::store::{ArrayData, Episode, StoreWriter, Values};
use manirep_data::{Image, Observation};
use manirep_policy::runner::Runner;
use manirep_policy::{ChunkPolicy, Policy};
use manirep_sim::{Env, EnvSpec, FailureMode};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// The outcome of one evaluation episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Scenario seed.
    pub seed: u64,
    /// Highest reward reached.
    pub max_reward: f32,
    /// Task solved.
    pub success: bool,
    /// Steps taken.
    pub length: usize,
    /// Why the episode failed (None when it succeeded), from the task's classifier.
    #[serde(default)]
    pub failure: Option<FailureMode>,
    /// Privileged state after every step (the first entry is the initial state).
    pub trajectory: Vec<Vec<f32>>,
}

/// Whether a task's episodes carry goal frames: the worker suites' descriptions say
/// `"goal_images": true` (`docs/SUITES.md`).
pub fn has_goal_images(env: &dyn Env) -> bool {
    env.describe()["goal_images"] == serde_json::Value::Bool(true)
}

/// Whether a task has a scripted expert: every task but those whose description says
/// `"expert": false` (Adroit's, until one is trained).
pub fn has_expert(env: &dyn Env) -> bool {
    env.describe()["expert"] != serde_json::Value::Bool(false)
}

/// The goal frames of scenario `seed`: one image per camera of the state the expert's episode
/// on that scenario ends in (its last observation), and whether the expert succeeded.
pub fn goal_frames(env: &mut dyn Env, seed: u64) -> (Vec<Image>, bool) {
    let mut obs = env.reset(seed);
    let mut success = false;
    for _ in 0..env.spec().max_steps {
        let a = env.expert_action();
        let step = env.step(&a);
        obs = step.obs;
        success |= step.success;
        if step.done {
            break;
        }
    }
    (obs.images, success)
}

/// Run one episode of `policy` in `env` on scenario `seed`; a goal-conditioned policy sees the
/// scenario's goal frames ([`goal_frames`]) with every observation, where the task has them.
pub fn rollout(env: &mut dyn Env, policy: &mut dyn Policy, seed: u64) -> EpisodeResult {
    let goal = if policy.wants_goal() && has_goal_images(env) {
        goal_frames(env, seed).0
    } else {
        Vec::new()
    };
    let mut obs = env.reset(seed);
    obs.goal.clone_from(&goal);
    policy.reset(seed);
    let mut result = EpisodeResult {
        seed,
        max_reward: 0.0,
        success: false,
        length: 0,
        failure: None,
        trajectory: vec![env.state()],
    };
    for _ in 0..env.spec().max_steps {
        let action = policy.act(&obs);
        let step = env.step(&action);
        result.length += 1;
        result.max_reward = result.max_reward.max(step.reward);
        result.success |= step.success;
        result.trajectory.push(env.state());
        obs = step.obs;
        obs.goal.clone_from(&goal);
        if step.done {
            break;
        }
    }
    if !result.success {
        result.failure = Some(env.classify_failure(&result.trajectory));
    }
    result
}

/// Evaluate on every seed, `threads` episodes at a time (each thread its own environment and
/// the policy `make_policy` builds for its spec); results come back in seed order.
pub fn evaluate<E, P>(
    make_env: E,
    make_policy: P,
    seeds: &[u64],
    threads: usize,
) -> Vec<EpisodeResult>
where
    E: Fn() -> Box<dyn Env> + Sync,
    P: Fn(&EnvSpec) -> Box<dyn Policy> + Sync,
{
    let next = AtomicUsize::new(0);
    let out = Mutex::new(vec![None; seeds.len()]);
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, seeds.len().max(1)) {
            s.spawn(|| {
                let mut env = make_env();
                let mut policy = make_policy(env.spec());
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= seeds.len() {
                        break;
                    }
                    let r = rollout(env.as_mut(), policy.as_mut(), seeds[i]);
                    out.lock().expect("no panics while holding")[i] = Some(r);
                }
            });
        }
    });
    out.into_inner()
        .expect("threads joined")
        .into_iter()
        .map(|r| r.expect("every seed ran"))
        .collect()
}

/// Roll a trained policy out on task `task` (native or in workers) for every scenario seed,
/// `threads` episodes at a time (each thread its own environment and action queue, all
/// sharing the one network).
pub fn evaluate_trained(
    policy: Arc<dyn ChunkPolicy>,
    task: &str,
    seeds: &[u64],
    threads: usize,
) -> Result<Vec<EpisodeResult>> {
    manirep_bridge::check_task(task).map_err(anyhow::Error::msg)?;
    // A native task's cameras are checked here, before any thread starts (a worker task's
    // environment is a process, started once per thread below).
    if !manirep_bridge::is_remote(task) {
        let env = manirep_bridge::make(task).map_err(anyhow::Error::msg)?;
        Runner::for_cameras(policy.clone(), &env.spec().cameras)?;
    }
    let make_env = || manirep_bridge::make(task).unwrap_or_else(|e| panic!("{e}"));
    let make_policy = |spec: &EnvSpec| {
        let runner = Runner::for_cameras(policy.clone(), &spec.cameras)
            .unwrap_or_else(|e| panic!("{task}: {e}"));
        Box::new(runner) as Box<dyn Policy>
    };
    Ok(evaluate(make_env, make_policy, seeds, threads))
}

/// Write one JSON object per episode, atomically: a reader (or a resumed study) sees all the
/// episodes or none.
pub fn write_results(path: &Path, results: &[EpisodeResult]) -> Result<()> {
    let mut text = String::new();
    for r in results {
        text.push_str(&serde_json::to_string(r)?);
        text.push('\n');
    }
    manirep_policy::checkpoint::write_atomic(path, text.as_bytes())
}

/// Read a `results.jsonl` written by [`write_results`].
pub fn read_results(path: &Path) -> Result<Vec<EpisodeResult>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| {
                format!(
                    "{}: line {} is not an episode result",
                    path.display(),
                    i + 1
                )
            })
        })
        .collect()
}

/// Summary over episodes: (success rate, mean max reward).
pub fn summarize(results: &[EpisodeResult]) -> (f64, f64) {
    let n = results.len().max(1) as f64;
    let s = results.iter().filter(|r| r.success).count() as f64 / n;
    let m = results.iter().map(|r| r.max_reward as f64).sum::<f64>() / n;
    (s, m)
}

fn to_frames(obs: &[Observation], cam: usize) -> ArrayData {
    let img = &obs[0].images[cam];
    let data: Vec<u8> = obs
        .iter()
        .flat_map(|o| o.images[cam].data.iter().copied())
        .collect();
    ArrayData::new(vec![obs.len(), img.height, img.width, 3], Values::U8(data))
}

fn rows(v: &[Vec<f32>]) -> ArrayData {
    let w = v.first().map_or(0, |r| r.len());
    ArrayData::new(
        vec![v.len(), w],
        Values::F32(v.iter().flatten().copied().collect()),
    )
}

/// Per-key frames of ground truth, stacked along a new time axis at the end.
#[derive(Default)]
struct Extras {
    keys: Vec<String>,
    frames: Vec<Vec<ArrayData>>,
}

impl Extras {
    fn push(&mut self, t: usize, arrays: Vec<(String, ArrayData)>) {
        for (key, a) in arrays {
            let k = match self.keys.iter().position(|x| *x == key) {
                Some(k) => k,
                None => {
                    self.keys.push(key);
                    self.frames.push(Vec::new());
                    self.keys.len() - 1
                }
            };
            assert_eq!(
                self.frames[k].len(),
                t,
                "ground truth '{}' skipped a frame",
                self.keys[k]
            );
            self.frames[k].push(a);
        }
    }

    fn stacked(self) -> Result<Vec<(String, ArrayData)>> {
        self.keys
            .into_iter()
            .zip(self.frames)
            .map(|(key, frames)| {
                let stacked = ArrayData::stack(&frames)
                    .map_err(|e| anyhow::anyhow!("stacking ground truth '{key}': {e}"))?;
                Ok((key, stacked))
            })
            .collect()
    }
}

/// Run the expert on scenario `seed` and record the episode, with whether it succeeded. Each
/// frame holds the observation before the action, the task's ground truth of that frame, and
/// the ground truth of the step that follows it (optical flow to the next frame). Images are
/// stored as `image_<camera>`; where the task has goal images, the episode's last observation
/// (the state the expert ends in) as `goal_<camera>` on every frame.
pub fn record_episode(env: &mut dyn Env, seed: u64) -> Result<(Episode, bool)> {
    record(env, seed, &mut |env, _| env.expert_action())
}

/// [`record_episode`] with `policy` acting instead of the expert (and seeing the scenario's
/// goal frames where it wants them, as in [`rollout`]): a trained policy's episode with
/// every array a demonstration has.
pub fn record_rollout(
    env: &mut dyn Env,
    policy: &mut dyn Policy,
    seed: u64,
) -> Result<(Episode, bool)> {
    let goal = if policy.wants_goal() && has_goal_images(env) {
        goal_frames(env, seed).0
    } else {
        Vec::new()
    };
    policy.reset(seed);
    record(env, seed, &mut |_, obs| {
        let mut seen = obs.clone();
        seen.goal.clone_from(&goal);
        policy.act(&seen)
    })
}

/// One episode from scenario `seed`, each action from `act` (given the environment and the
/// observation), recorded with its frames, state and the environment's extras.
fn record(
    env: &mut dyn Env,
    seed: u64,
    act: &mut dyn FnMut(&mut dyn Env, &Observation) -> Vec<f32>,
) -> Result<(Episode, bool)> {
    let cams = env.spec().cameras.clone();
    let mut obs = env.reset(seed);
    let (mut frames, mut actions, mut states) = (Vec::new(), Vec::new(), Vec::new());
    let mut extras = Extras::default();
    let mut success = false;
    for t in 0..env.spec().max_steps {
        let a = act(env, &obs);
        states.push(env.state());
        let mut truth = env.frame_extras();
        let step = env.step(&a);
        truth.extend(env.step_extras());
        extras.push(t, truth);
        frames.push(obs);
        actions.push(a);
        obs = step.obs;
        success |= step.success;
        if step.done {
            break;
        }
    }
    let mut ep = Episode::new();
    for (c, name) in cams.iter().enumerate() {
        ep.insert(CameraArray::Image.key(name), to_frames(&frames, c));
    }
    if has_goal_images(env) {
        let last = vec![obs; frames.len()];
        for (c, name) in cams.iter().enumerate() {
            ep.insert(CameraArray::Goal.key(name), to_frames(&last, c));
        }
    }
    let low: Vec<Vec<f32>> = frames.iter().map(|o| o.low_dim.clone()).collect();
    ep.insert(keys::AGENT_POS, rows(&low));
    ep.insert(keys::ACTION, rows(&actions));
    ep.insert(keys::STATE, rows(&states));
    for (key, a) in extras.stacked()? {
        ep.insert(key, a);
    }
    Ok((ep, success))
}

/// The expert's episode on scenario `seed` if it succeeded (see [`record_episode`]).
pub fn demo_episode(env: &mut dyn Env, seed: u64) -> Result<Option<Episode>> {
    let (ep, success) = record_episode(env, seed)?;
    Ok(success.then_some(ep))
}

/// Where a collection stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Collected {
    /// Successful episodes appended.
    pub kept: usize,
    /// Scenarios tried.
    pub tried: usize,
    /// The first seed not yet tried (the place to resume from).
    pub next_seed: u64,
}

/// Collect up to `episodes` successful expert demonstrations into `writer` from scenarios
/// `seed, seed + 1, ...` (at most `max_tries`), `threads` episodes at a time. Episodes are
/// appended in seed order whatever the thread count, so the store is the same on every
/// machine; after each scenario the writer's `next_seed` attribute records where to resume.
pub fn collect_demos<E>(
    make_env: E,
    writer: &mut StoreWriter,
    episodes: usize,
    seed: u64,
    max_tries: usize,
    threads: usize,
    mut progress: impl FnMut(Collected),
) -> Result<Collected>
where
    E: Fn() -> Box<dyn Env> + Sync,
{
    let next = AtomicUsize::new(0);
    let stop = std::sync::atomic::AtomicBool::new(false);
    let mut done = Collected {
        kept: 0,
        tried: 0,
        next_seed: seed,
    };
    if episodes == 0 {
        return Ok(done);
    }
    std::thread::scope(|s| -> Result<()> {
        let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<Option<Episode>>)>();
        for _ in 0..threads.clamp(1, max_tries.max(1)) {
            let tx = tx.clone();
            let (next, stop, make_env) = (&next, &stop, &make_env);
            s.spawn(move || {
                let mut env = make_env();
                while !stop.load(Ordering::Relaxed) {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= max_tries {
                        break;
                    }
                    let ep = demo_episode(env.as_mut(), seed + i as u64);
                    if tx.send((i, ep)).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let result = (|| {
            let mut pending = std::collections::BTreeMap::new();
            for (i, ep) in rx.iter() {
                pending.insert(i, ep);
                while let Some(ep) = pending.remove(&done.tried) {
                    if let Some(ep) = ep? {
                        writer.append_episode(&ep)?;
                        done.kept += 1;
                    }
                    done.tried += 1;
                    done.next_seed = seed + done.tried as u64;
                    writer.set_attr("next_seed", done.next_seed.into())?;
                    progress(done);
                    if done.kept == episodes {
                        return Ok(());
                    }
                }
            }
            Ok(())
        })();
        // Stop the workers (on success or error) and let the scope join them.
        stop.store(true, Ordering::Relaxed);
        drop(rx);
        result
    })?;
    Ok(done)
}
