//! From cell directories to `results.jsonl` (one row per evaluated checkpoint) and to the
//! per-(setting, method, demonstrations) summaries the tables and plots show.

use crate::cell::{CellDir, CellPlan};
use crate::spec::{IntervalKind, StudySpec};
use crate::stats::{self, Convention, Group};
use anyhow::{Result, bail};
use manirep_eval::EpisodeResult;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One evaluated checkpoint (a line of `results.jsonl`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointRow {
    /// Setting name.
    pub setting: String,
    /// Method name.
    pub method: String,
    /// Demonstrations trained on.
    pub demos: usize,
    /// Training seed.
    pub seed: u64,
    /// Checkpoint step.
    pub step: usize,
    /// The cell finished (only finished cells enter the tables).
    pub cell_done: bool,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
    /// successes / episodes.
    pub success_rate: f64,
    /// Mean over episodes of the highest reward reached (PushT: coverage / 0.95, capped at 1).
    pub mean_max_reward: f64,
    /// Failed episodes per failure mode.
    pub failures: BTreeMap<String, usize>,
    /// Scenario seeds, in order.
    pub scenario_seeds: Vec<u64>,
    /// Success per scenario.
    pub scenario_success: Vec<bool>,
    /// Highest reward per scenario.
    pub scenario_reward: Vec<f32>,
}

impl CheckpointRow {
    fn new(plan: &CellPlan, step: usize, done: bool, eps: &[EpisodeResult]) -> Self {
        let successes = eps.iter().filter(|e| e.success).count();
        let n = eps.len().max(1) as f64;
        let mut failures = BTreeMap::new();
        for e in eps.iter().filter(|e| !e.success) {
            let name = e.failure.map_or("unclassified", |f| f.name());
            *failures.entry(name.to_string()).or_insert(0) += 1;
        }
        Self {
            setting: plan.setting.clone(),
            method: plan.method.clone(),
            demos: plan.demos,
            seed: plan.seed,
            step,
            cell_done: done,
            episodes: eps.len(),
            successes,
            success_rate: successes as f64 / n,
            mean_max_reward: eps.iter().map(|e| e.max_reward as f64).sum::<f64>() / n,
            failures,
            scenario_seeds: eps.iter().map(|e| e.seed).collect(),
            scenario_success: eps.iter().map(|e| e.success).collect(),
            scenario_reward: eps.iter().map(|e| e.max_reward).collect(),
        }
    }
}

/// The directory of a cell.
pub fn cell_dir(out: &Path, plan: &CellPlan) -> PathBuf {
    out.join("cells").join(plan.id())
}

/// Every evaluated checkpoint of every cell of the study, in grid order. Rows come from the
/// cells' own files, so rerunning a study never duplicates them.
pub fn collect(out: &Path, plans: &[CellPlan]) -> Result<Vec<CheckpointRow>> {
    let mut rows = Vec::new();
    for plan in plans {
        let cell = CellDir(cell_dir(out, plan));
        if !cell.read_plan()?.is_some_and(|p| plan.same_experiment(&p)) {
            continue;
        }
        let done = cell.read_done()?.is_some();
        for (step, eps) in cell.evaluations()? {
            let seeds = plan.scenario_seeds();
            let got: Vec<u64> = eps.iter().map(|e| e.seed).collect();
            if got != seeds {
                bail!(
                    "{}: scenarios {:?}.. differ from the protocol's {:?}..",
                    cell.eval(step).display(),
                    &got[..got.len().min(3)],
                    &seeds[..seeds.len().min(3)]
                );
            }
            rows.push(CheckpointRow::new(plan, step, done, &eps));
        }
    }
    Ok(rows)
}

/// The metric a summary is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Metric {
    /// Success rate.
    Success,
    /// Mean max reward.
    Reward,
}

/// A rate with its interval and, for non-baseline methods, the difference from the baseline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// Point value.
    pub value: f64,
    /// Interval.
    pub lo: f64,
    /// Interval.
    pub hi: f64,
    /// Difference from the baseline (paired bootstrap), when this is not the baseline.
    pub vs_baseline: Option<stats::Difference>,
}

/// Summary of one (setting, method, demonstrations) over its finished seeds.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    /// Setting name.
    pub setting: String,
    /// Method name.
    pub method: String,
    /// Demonstrations.
    pub demos: usize,
    /// Finished training seeds included.
    pub seeds: usize,
    /// Checkpoints per seed.
    pub checkpoints: usize,
    /// Scenarios per checkpoint.
    pub scenarios: usize,
    /// (metric, convention) -> estimate.
    pub values: BTreeMap<(Metric, ConventionKey), Estimate>,
    /// Failed episodes per mode over all included checkpoints and seeds.
    pub failures: BTreeMap<String, usize>,
    /// Episodes counted in `failures`' denominator.
    pub episodes: usize,
}

/// A sortable stand-in for [`Convention`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum ConventionKey {
    /// Mean of the last K checkpoints.
    Mean,
    /// Max of the last K checkpoints.
    Max,
}

impl ConventionKey {
    fn convention(self) -> Convention {
        match self {
            ConventionKey::Mean => Convention::MeanOfLast,
            ConventionKey::Max => Convention::MaxOfLast,
        }
    }
}

/// The group of one metric: `[seed][checkpoint][scenario]` over the finished cells.
fn group(rows: &[&CheckpointRow], metric: Metric) -> Group {
    let mut by_seed: BTreeMap<u64, Vec<&CheckpointRow>> = BTreeMap::new();
    for r in rows {
        by_seed.entry(r.seed).or_default().push(r);
    }
    by_seed
        .into_values()
        .map(|mut ckpts| {
            ckpts.sort_by_key(|r| r.step);
            ckpts
                .into_iter()
                .map(|r| match metric {
                    Metric::Success => r.scenario_success.iter().map(|&s| s as u8 as f64).collect(),
                    Metric::Reward => r.scenario_reward.iter().map(|&x| x as f64).collect(),
                })
                .collect()
        })
        .collect()
}

/// A stable number from a string (seeds the bootstrap of each table entry).
fn hash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

/// The baseline method: the first method without auxiliary tasks, else the first one.
pub fn baseline(spec: &StudySpec) -> String {
    spec.methods
        .iter()
        .find(|m| {
            spec.run_config(&spec.settings[0], m, spec.demos[0], spec.seeds[0])
                .is_ok_and(|c| c.aux.tasks.is_empty())
        })
        .unwrap_or(&spec.methods[0])
        .name
        .clone()
}

/// The untrained policy of one setting: its initial weights (step 0 of the baseline cells that
/// evaluated them, one per training seed) on the study's scenarios.
#[derive(Clone, Debug, PartialEq)]
pub struct Untrained {
    /// Setting name.
    pub setting: String,
    /// Training seeds whose initial weights were evaluated.
    pub seeds: usize,
    /// Success rate and mean max reward, with intervals over seeds and scenarios.
    pub values: BTreeMap<Metric, Estimate>,
}

/// The untrained policy of every setting whose cells evaluated one (`eval.untrained`).
pub fn untrained(spec: &StudySpec, rows: &[CheckpointRow]) -> Vec<Untrained> {
    let st = &spec.stats;
    spec.settings
        .iter()
        .filter_map(|s| {
            let mine: Vec<&CheckpointRow> = rows
                .iter()
                .filter(|r| r.cell_done && r.step == 0 && r.setting == s.name)
                .collect();
            if mine.is_empty() {
                return None;
            }
            let values = [Metric::Success, Metric::Reward]
                .into_iter()
                .map(|metric| {
                    let g = group(&mine, metric);
                    let conv = Convention::MeanOfLast;
                    let key = format!("{}/untrained/{metric:?}", s.name);
                    let (lo, hi) =
                        stats::bootstrap(&g, conv, st.resamples, st.confidence, hash(&key));
                    let value = stats::estimate(&g, conv);
                    let e = Estimate {
                        value,
                        lo,
                        hi,
                        vs_baseline: None,
                    };
                    (metric, e)
                })
                .collect();
            Some(Untrained {
                setting: s.name.clone(),
                seeds: mine.len(),
                values,
            })
        })
        .collect()
}

/// Summaries of every (setting, method, demonstrations) with at least one finished seed.
pub fn summarize(spec: &StudySpec, rows: &[CheckpointRow]) -> Result<Vec<Summary>> {
    let base = baseline(spec);
    let st = &spec.stats;
    // Step 0 is the untrained policy ([`untrained`]), not one of the cell's checkpoints.
    let pick = |setting: &str, method: &str, demos: usize| -> Vec<&CheckpointRow> {
        rows.iter()
            .filter(|r| {
                r.cell_done
                    && r.step > 0
                    && r.setting == setting
                    && r.method == method
                    && r.demos == demos
            })
            .collect()
    };
    let mut out = Vec::new();
    for s in &spec.settings {
        for m in &spec.methods {
            for &k in &spec.demos {
                let mine = pick(&s.name, &m.name, k);
                if mine.is_empty() {
                    continue;
                }
                let base_rows = pick(&s.name, &base, k);
                let mut values = BTreeMap::new();
                for metric in [Metric::Success, Metric::Reward] {
                    let g = group(&mine, metric);
                    stats::check(&g)
                        .map_err(|e| anyhow::anyhow!("{}/{}/demos-{k}: {e}", s.name, m.name))?;
                    // The baseline comparison uses the seeds both have finished.
                    let b = group(&base_rows, metric);
                    for ck in [ConventionKey::Mean, ConventionKey::Max] {
                        let conv = ck.convention();
                        let key = format!("{}/{}/{k}/{metric:?}/{ck:?}", s.name, m.name);
                        let value = stats::estimate(&g, conv);
                        let (lo, hi) = match (st.interval, metric) {
                            (IntervalKind::Wilson, Metric::Success) => {
                                stats::wilson_group(&g, conv, st.confidence)
                            }
                            _ => {
                                stats::bootstrap(&g, conv, st.resamples, st.confidence, hash(&key))
                            }
                        };
                        let vs_baseline = (m.name != base && b.len() == g.len() && !b.is_empty())
                            .then(|| {
                                stats::difference(
                                    &g,
                                    &b,
                                    conv,
                                    st.resamples,
                                    st.confidence,
                                    hash(&key),
                                )
                                .ok()
                            })
                            .flatten();
                        values.insert(
                            (metric, ck),
                            Estimate {
                                value,
                                lo,
                                hi,
                                vs_baseline,
                            },
                        );
                    }
                }
                let mut failures = BTreeMap::new();
                for r in &mine {
                    for (f, n) in &r.failures {
                        *failures.entry(f.clone()).or_insert(0) += n;
                    }
                }
                let seeds = group(&mine, Metric::Success);
                out.push(Summary {
                    setting: s.name.clone(),
                    method: m.name.clone(),
                    demos: k,
                    seeds: seeds.len(),
                    checkpoints: seeds.iter().map(|c| c.len()).min().unwrap_or(0),
                    scenarios: seeds[0][0].len(),
                    values,
                    failures,
                    episodes: mine.iter().map(|r| r.episodes).sum(),
                });
            }
        }
    }
    Ok(out)
}
