//! Rollouts: a [`Policy`] in an [`Env`], one episode per seeded scenario, in parallel threads;
//! per-episode results to `results.jsonl`; scripted-expert demonstrations into an episode store.
//!
//! Owns: the loop between environments and policies. Must not know: how either works inside.

use anyhow::{Context, Result};
use manirep_data::Observation;
use manirep_data::store::{ArrayData, Episode, StoreWriter, Values};
use manirep_policy::Policy;
use manirep_sim::Env;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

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
    /// Privileged state after every step (the first entry is the initial state).
    pub trajectory: Vec<Vec<f32>>,
}

/// Run one episode of `policy` in `env` on scenario `seed`.
pub fn rollout(env: &mut dyn Env, policy: &mut dyn Policy, seed: u64) -> EpisodeResult {
    let mut obs = env.reset(seed);
    policy.reset(seed);
    let mut result = EpisodeResult {
        seed,
        max_reward: 0.0,
        success: false,
        length: 0,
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
        if step.done {
            break;
        }
    }
    result
}

/// Evaluate on every seed, `threads` episodes at a time; results come back in seed order.
pub fn evaluate<E, P>(
    make_env: E,
    make_policy: P,
    seeds: &[u64],
    threads: usize,
) -> Vec<EpisodeResult>
where
    E: Fn() -> Box<dyn Env> + Sync,
    P: Fn() -> Box<dyn Policy> + Sync,
{
    let next = AtomicUsize::new(0);
    let out = Mutex::new(vec![None; seeds.len()]);
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, seeds.len().max(1)) {
            s.spawn(|| {
                let mut env = make_env();
                let mut policy = make_policy();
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

/// Write one JSON object per episode.
pub fn write_results(path: &Path, results: &[EpisodeResult]) -> Result<()> {
    let mut text = String::new();
    for r in results {
        text.push_str(&serde_json::to_string(r)?);
        text.push('\n');
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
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

/// Collect `episodes` successful expert demonstrations into `writer`, trying seeds from
/// `seed` upward; returns (kept, tried). Each frame holds the observation before the action.
pub fn collect_demos(
    env: &mut dyn Env,
    writer: &mut StoreWriter,
    episodes: usize,
    seed: u64,
    max_tries: usize,
) -> Result<(usize, usize)> {
    let (mut kept, mut tried) = (0, 0);
    let cams = env.spec().cameras.clone();
    while kept < episodes && tried < max_tries {
        let s = seed + tried as u64;
        tried += 1;
        let mut obs = env.reset(s);
        let (mut frames, mut actions, mut states) = (Vec::new(), Vec::new(), Vec::new());
        let mut success = false;
        for _ in 0..env.spec().max_steps {
            let a = env.expert_action();
            states.push(env.state());
            let step = env.step(&a);
            frames.push(obs);
            actions.push(a);
            obs = step.obs;
            if step.success {
                success = true;
            }
            if step.done {
                break;
            }
        }
        if !success {
            continue;
        }
        let mut ep = Episode::new();
        for (c, name) in cams.iter().enumerate() {
            ep.insert(name.clone(), to_frames(&frames, c));
        }
        let low: Vec<Vec<f32>> = frames.iter().map(|o| o.low_dim.clone()).collect();
        ep.insert("agent_pos", rows(&low));
        ep.insert("action", rows(&actions));
        ep.insert("state", rows(&states));
        writer.append_episode(&ep)?;
        kept += 1;
    }
    Ok((kept, tried))
}
