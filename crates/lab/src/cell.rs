//! One cell of a study: train (resuming whatever a killed run left), then evaluate the last K
//! checkpoints on the study's scenarios. Everything a cell does lands in its own directory:
//!
//! ```text
//! cells/<setting>/<method>/demos-<k>/seed-<s>/
//!   plan.json              what the cell is (written by the study before it starts)
//!   run/                   the training run: config.toml, metrics.jsonl, checkpoints/, aux/
//!   eval/step_<N>.jsonl    one evaluated checkpoint: an episode per line (atomic); step 0
//!                          is the untrained policy, where the plan asks for it
//!   done.json              written last: the cell is complete
//!   failed.json            the error of the last attempt, if it failed
//!   log.txt                the cell's output
//! ```

use crate::spec::EvalSpec;
use anyhow::{Context, Result, bail};
use manirep_eval::{EpisodeResult, evaluate_trained, read_results, write_results};
use manirep_policy::checkpoint::write_atomic;
use manirep_policy::train::{TrainOptions, train};
use manirep_policy::{RunConfig, load_policy};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Everything needed to run a cell, as the study resolved it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellPlan {
    /// Setting name.
    pub setting: String,
    /// Method name.
    pub method: String,
    /// Demonstrations trained on (the store's first k).
    pub demos: usize,
    /// Training seed.
    pub seed: u64,
    /// Config preset or file.
    pub config: String,
    /// Overrides, in order.
    pub set: Vec<String>,
    /// Demonstration store.
    pub store: PathBuf,
    /// Task evaluated on.
    pub task: String,
    /// Evaluation protocol.
    pub eval: EvalSpec,
    /// Threads for training and evaluation episodes.
    pub threads: usize,
    /// Evaluate the initial weights too (checkpoint step 0: the untrained policy).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub untrained: bool,
}

impl CellPlan {
    /// `setting/method/demos-k/seed-s`.
    pub fn id(&self) -> String {
        format!(
            "{}/{}/demos-{}/seed-{}",
            self.setting, self.method, self.demos, self.seed
        )
    }

    /// The resolved training configuration.
    pub fn run_config(&self) -> Result<RunConfig> {
        let mut cfg = RunConfig::load(&self.config, &self.set).map_err(anyhow::Error::msg)?;
        cfg.data.store = self.store.clone();
        Ok(cfg)
    }

    /// Whether `written` (a cell's `plan.json`) is this plan's experiment: equal but for the
    /// threads it ran with (the local runner's share of the cores, or a Slurm task's
    /// `--cpus-per-task`), and for a store the study collected itself,
    /// `<study>/stores/<setting>.zarr` in both, in a study directory that has moved since
    /// (copied off a cluster, renamed).
    pub fn same_experiment(&self, written: &CellPlan) -> bool {
        let own = |p: &Path| {
            p.parent()
                .and_then(Path::file_name)
                .is_some_and(|d| d == "stores")
        };
        let moved = own(&self.store)
            && own(&written.store)
            && self.store.file_name() == written.store.file_name();
        let store = if moved {
            self.store.clone()
        } else {
            written.store.clone()
        };
        *self
            == CellPlan {
                store,
                threads: self.threads,
                ..written.clone()
            }
    }

    /// The scenario seeds every checkpoint is evaluated on.
    pub fn scenario_seeds(&self) -> Vec<u64> {
        (0..self.eval.scenarios as u64)
            .map(|i| self.eval.first_seed + i)
            .collect()
    }
}

/// What a finished cell reports (`done.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellDone {
    /// Training steps.
    pub steps: usize,
    /// Median over the run's metrics rows of their mean step time (ms), across resumptions.
    pub median_step_ms: f64,
    /// Wall seconds spent training and evaluating in the process that finished the cell.
    pub train_seconds: f64,
    /// Wall seconds evaluating.
    pub eval_seconds: f64,
    /// Checkpoint steps evaluated.
    pub evaluated: Vec<usize>,
    /// Parameters of the model.
    pub num_params: usize,
}

/// Files of a cell directory.
pub struct CellDir(pub PathBuf);

impl CellDir {
    /// `plan.json`.
    pub fn plan(&self) -> PathBuf {
        self.0.join("plan.json")
    }
    /// The training run directory.
    pub fn run(&self) -> PathBuf {
        self.0.join("run")
    }
    /// The evaluation file of checkpoint `step`.
    pub fn eval(&self, step: usize) -> PathBuf {
        self.0.join("eval").join(format!("step_{step:08}.jsonl"))
    }
    /// `done.json`.
    pub fn done(&self) -> PathBuf {
        self.0.join("done.json")
    }
    /// `failed.json`.
    pub fn failed(&self) -> PathBuf {
        self.0.join("failed.json")
    }
    /// `log.txt`.
    pub fn log(&self) -> PathBuf {
        self.0.join("log.txt")
    }

    /// The plan stored in the cell, if any.
    pub fn read_plan(&self) -> Result<Option<CellPlan>> {
        read_json_opt(&self.plan())
    }

    /// The completion record, if the cell finished.
    pub fn read_done(&self) -> Result<Option<CellDone>> {
        read_json_opt(&self.done())
    }

    /// Evaluated checkpoints: (step, episodes) in step order.
    pub fn evaluations(&self) -> Result<Vec<(usize, Vec<EpisodeResult>)>> {
        let dir = self.0.join("eval");
        let mut out = Vec::new();
        for step in steps_in(&dir, ".jsonl")? {
            out.push((step, read_results(&self.eval(step))?));
        }
        Ok(out)
    }
}

/// Read JSON at `path` if the file exists.
pub fn read_json_opt<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Option<T>> {
    if !path.exists() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v =
        serde_json::from_str(&text).with_context(|| format!("{}: unreadable", path.display()))?;
    Ok(Some(v))
}

/// Write `value` as pretty JSON, atomically.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    write_atomic(path, serde_json::to_string_pretty(value)?.as_bytes())
}

/// Steps N of the files `step_<N><suffix>` in `dir`, ascending (none if `dir` is absent).
fn steps_in(dir: &Path, suffix: &str) -> Result<Vec<usize>> {
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let mut steps = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let name = entry?.file_name().to_string_lossy().into_owned();
        if let Some(n) = name
            .strip_prefix("step_")
            .and_then(|r| r.strip_suffix(suffix))
            .and_then(|n| n.parse().ok())
        {
            steps.push(n);
        }
    }
    steps.sort_unstable();
    Ok(steps)
}

/// The last `k` checkpoint steps of a run (the initial weights, step 0, never count).
pub fn last_checkpoints(run: &Path, k: usize) -> Result<Vec<usize>> {
    let mut steps = steps_in(&run.join("checkpoints"), ".json")?;
    steps.retain(|&s| s > 0);
    Ok(steps[steps.len().saturating_sub(k)..].to_vec())
}

/// Run the cell in `dir` (its `plan.json` already written) to completion in this process:
/// train or resume, evaluate every of the last K checkpoints not yet evaluated, write
/// `done.json`. `log` receives one line per stage.
pub fn run(dir: &Path, log: &mut dyn FnMut(&str)) -> Result<CellDone> {
    let cell = CellDir(dir.to_path_buf());
    let plan = cell
        .read_plan()?
        .with_context(|| format!("{}: no plan.json", dir.display()))?;
    let cfg = plan.run_config()?;
    let run_dir = cell.run();
    let resume = manirep_policy::checkpoint::latest(&run_dir.join("checkpoints"))?.is_some();
    log(&format!(
        "{}: {} {} steps on the first {} demonstrations of {}",
        plan.id(),
        if resume { "resuming" } else { "training" },
        cfg.train.steps,
        plan.demos,
        plan.store.display()
    ));
    let started = Instant::now();
    let opts = TrainOptions {
        out_dir: run_dir.clone(),
        resume,
        progress: false,
        stop_after: None,
        checkpoint_initial: plan.untrained,
    };
    let summary = train(&cfg, &opts).context("training")?;
    let train_seconds = started.elapsed().as_secs_f64();
    let steps = last_checkpoints(&run_dir, plan.eval.last_checkpoints)?;
    if steps.len() < plan.eval.last_checkpoints {
        bail!(
            "the run has {} checkpoints, the protocol evaluates the last {}",
            steps.len(),
            plan.eval.last_checkpoints
        );
    }
    let started = Instant::now();
    let device = manirep_nn::backend::device(manirep_nn::backend::DeviceKind::Cpu)
        .map_err(anyhow::Error::msg)?;
    let seeds = plan.scenario_seeds();
    let untrained = plan.untrained.then_some(0);
    for &step in untrained.iter().chain(&steps) {
        let path = cell.eval(step);
        if path.exists() {
            continue;
        }
        let sidecar = run_dir
            .join("checkpoints")
            .join(format!("step_{step:08}.json"));
        // The study's sampler applies to the classes that sample (not to a BC head).
        let sampler = plan
            .eval
            .sampler
            .as_deref()
            .filter(|_| cfg.policy.kind.samples())
            .map(|s| s.parse().map_err(anyhow::Error::msg))
            .transpose()?;
        let inference = manirep_policy::Inference {
            sampler,
            action_steps: None,
        };
        let policy = load_policy(&sidecar, true, inference, &device)?;
        let results = evaluate_trained(policy, &plan.task, &seeds, plan.threads)?;
        let (s, r) = manirep_eval::summarize(&results);
        log(&format!(
            "{}: checkpoint {step}: success {s:.3}, mean max reward {r:.3} over {} scenarios",
            plan.id(),
            results.len()
        ));
        write_results(&path, &results)?;
    }
    let step_ms: Vec<f64> = manirep_policy::train::metrics(&run_dir)?
        .iter()
        .map(|r| r.step_ms)
        .collect();
    let done = CellDone {
        steps: summary.steps,
        median_step_ms: manirep_policy::train::median(step_ms),
        train_seconds,
        eval_seconds: started.elapsed().as_secs_f64(),
        evaluated: untrained.into_iter().chain(steps).collect(),
        num_params: summary.num_params,
    };
    write_json(&cell.done(), &done)?;
    Ok(done)
}
