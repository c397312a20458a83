//! Studies on a Slurm cluster: the grid's unfinished cells as one job array (a cell per task,
//! each task running `manirep study-cell` on the cell's directory), after a job that collects
//! and annotates the demonstration stores where they are incomplete, and before a job that
//! writes the report. Everything lives in the study directory, which the cluster's nodes must
//! see at the same path (a shared filesystem):
//!
//! ```text
//! slurm/
//!   jobs.json            every submission: job ids and the cell of each array task
//!   cells-<k>.txt        submission k's cell directories, one per array task
//!   array-<k>.sh, prepare-<k>.sh, report-<k>.sh   the batch scripts
//!   logs/                Slurm's output files (each cell still logs to its own log.txt)
//! ```
//!
//! Submitting is idempotent like the local runner: finished cells are skipped, and so are
//! cells whose task is still queued or running (`squeue`); a cell whose task failed or was
//! killed is submitted again and resumes from its last checkpoint.

use crate::cell::{CellDir, CellPlan, read_json_opt, write_json};
use crate::schedule::{self, Lock, plans, start_cell, unfinished};
use crate::spec::StudySpec;
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// How the jobs are submitted.
#[derive(Clone, Debug)]
pub struct SlurmOptions {
    /// The manirep executable the tasks run (at this path on every node).
    pub exe: PathBuf,
    /// `--partition`.
    pub partition: Option<String>,
    /// `--time` of each task (and of the store-preparation job).
    pub time: Option<String>,
    /// `--cpus-per-task`: also each cell's thread count.
    pub cpus_per_task: usize,
    /// `--mem` of each task.
    pub mem: Option<String>,
    /// `--gres` of each cell's task, e.g. `gpu:1` for cells on `--device cuda`.
    pub gres: Option<String>,
    /// More `sbatch` arguments, passed as given (`--account=...`, `--qos=...`).
    pub extra: Vec<String>,
}

/// One `manirep study --executor slurm` that submitted something.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Submission {
    /// The job array's id.
    pub array: String,
    /// The store-preparation job, when one was needed.
    pub prepare: Option<String>,
    /// The report job.
    pub report: String,
    /// Cell id of each array task, by task index.
    pub cells: Vec<String>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Jobs {
    submissions: Vec<Submission>,
}

fn jobs_path(out: &Path) -> PathBuf {
    out.join("slurm").join("jobs.json")
}

fn read_jobs(out: &Path) -> Result<Jobs> {
    Ok(read_json_opt(&jobs_path(out))?.unwrap_or_default())
}

/// What one submission did.
#[derive(Clone, Debug, PartialEq)]
pub struct Submitted {
    /// Cells in the grid.
    pub cells: usize,
    /// Cells finished before.
    pub finished: usize,
    /// Unfinished cells left alone because their task is queued or running.
    pub queued: usize,
    /// What was submitted now (none when every unfinished cell is queued).
    pub submission: Option<Submission>,
}

/// Submit the study's unfinished cells that are not queued or running already.
pub fn submit(spec: &StudySpec, out: &Path, opts: &SlurmOptions) -> Result<Submitted> {
    let logs = out.join("slurm").join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let out = std::path::absolute(out)?;
    let _lock = Lock::take(&out)?;
    write_json(&out.join("study.json"), spec)?;
    let all = plans(spec, &out, opts.cpus_per_task);
    let (pending, finished) = unfinished(&out, &all)?;
    let active = active_cells(&out)?;
    let mut todo: Vec<CellPlan> = pending
        .into_iter()
        .filter(|p| !active.contains_key(&p.id()))
        .collect();
    let mut done = Submitted {
        cells: all.len(),
        finished,
        queued: active.len(),
        submission: None,
    };
    if todo.is_empty() {
        return Ok(done);
    }
    if todo.len() > 1000 {
        bail!(
            "{} cells to submit: more than Slurm's default MaxArraySize allows in one array; submit fewer (split the study) or raise MaxArraySize and resubmit",
            todo.len()
        );
    }
    todo.sort_by_cached_key(|p| std::cmp::Reverse(schedule::relative_cost(p)));
    let mut jobs = read_jobs(&out)?;
    let k = jobs.submissions.len();
    let dir = out.join("slurm");
    let mut list = String::new();
    for p in &todo {
        list.push_str(&start_cell(&out, p)?.0.display().to_string());
        list.push('\n');
    }
    let cells_file = dir.join(format!("cells-{k}.txt"));
    std::fs::write(&cells_file, list)
        .with_context(|| format!("writing {}", cells_file.display()))?;
    let name = format!("manirep-{}", spec.name);
    let exe = quote(&opts.exe);
    let prepare = if schedule::stores_ready(spec, &out, &todo)? {
        None
    } else {
        let script = dir.join(format!("prepare-{k}.sh"));
        let body = format!(
            "export RAYON_NUM_THREADS=${{SLURM_CPUS_PER_TASK:-1}} OMP_NUM_THREADS=${{SLURM_CPUS_PER_TASK:-1}}\nexec {exe} study-prepare {}\n",
            quote(&out)
        );
        let mut args = common_args(opts, &format!("{name}-prepare"));
        args.push(format!(
            "--output={}",
            logs.join("prepare-%j.txt").display()
        ));
        Some(sbatch(&script, &body, &args)?)
    };
    let script = dir.join(format!("array-{k}.sh"));
    let body = format!(
        "cell=$(sed -n \"$((SLURM_ARRAY_TASK_ID + 1))p\" {list})\n\
         [ -d \"$cell\" ] || {{ echo \"no cell directory on line $((SLURM_ARRAY_TASK_ID + 1)) of {list}\" >&2; exit 1; }}\n\
         export RAYON_NUM_THREADS=${{SLURM_CPUS_PER_TASK:-1}} OMP_NUM_THREADS=${{SLURM_CPUS_PER_TASK:-1}}\n\
         echo \"--- slurm task ${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}} on $(hostname) ---\" >> \"$cell/log.txt\"\n\
         exec {exe} study-cell --record-failure \"$cell\" >> \"$cell/log.txt\" 2>&1\n",
        list = quote(&cells_file),
    );
    let mut args = common_args(opts, &name);
    args.push(format!("--array=0-{}", todo.len() - 1));
    args.push(format!("--output={}", logs.join("%A_%a.txt").display()));
    if let Some(g) = &opts.gres {
        args.push(format!("--gres={g}"));
    }
    if let Some(p) = &prepare {
        args.push(format!("--dependency=afterok:{p}"));
        args.push("--kill-on-invalid-dep=yes".into());
    }
    let array = sbatch(&script, &body, &args)?;
    let script = dir.join(format!("report-{k}.sh"));
    let body = format!("exec {exe} report {}\n", quote(&out));
    let mut args: Vec<String> = vec![
        format!("--job-name={name}-report"),
        "--cpus-per-task=1".into(),
    ];
    args.extend(opts.partition.iter().map(|p| format!("--partition={p}")));
    args.extend(opts.extra.iter().cloned());
    args.push(format!("--output={}", logs.join("report-%j.txt").display()));
    args.push(format!("--dependency=afterany:{array}"));
    let report = sbatch(&script, &body, &args)?;
    let submission = Submission {
        array,
        prepare,
        report,
        cells: todo.iter().map(CellPlan::id).collect(),
    };
    jobs.submissions.push(submission.clone());
    write_json(&jobs_path(&out), &jobs)?;
    done.submission = Some(submission);
    Ok(done)
}

/// The `sbatch` arguments of the cell and preparation jobs.
fn common_args(opts: &SlurmOptions, name: &str) -> Vec<String> {
    let mut a = vec![
        format!("--job-name={name}"),
        format!("--cpus-per-task={}", opts.cpus_per_task.max(1)),
    ];
    a.extend(opts.partition.iter().map(|p| format!("--partition={p}")));
    a.extend(opts.time.iter().map(|t| format!("--time={t}")));
    a.extend(opts.mem.iter().map(|m| format!("--mem={m}")));
    a.extend(opts.extra.iter().cloned());
    a
}

/// Write `body` as a batch script at `path` and submit it; returns the job id.
fn sbatch(path: &Path, body: &str, args: &[String]) -> Result<String> {
    std::fs::write(path, format!("#!/bin/bash\nset -u\n{body}"))
        .with_context(|| format!("writing {}", path.display()))?;
    let out = Command::new("sbatch")
        .arg("--parsable")
        .args(args)
        .arg(path)
        .output()
        .context("running sbatch (is Slurm's client installed and on PATH?)")?;
    if !out.status.success() {
        bail!(
            "sbatch {}: {}",
            path.display(),
            manirep_data::one_line(String::from_utf8_lossy(&out.stderr))
        );
    }
    // `--parsable` prints `id` or `id;cluster`.
    let text = String::from_utf8_lossy(&out.stdout);
    let id = text
        .trim()
        .split(';')
        .next()
        .unwrap_or_default()
        .to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        bail!(
            "sbatch {}: no job id in its output {text:?}",
            path.display()
        );
    }
    Ok(id)
}

/// `path` single-quoted for bash.
fn quote(path: &Path) -> String {
    format!("'{}'", path.display().to_string().replace('\'', r"'\''"))
}

/// The cells of the study in `out` whose Slurm task is queued or running now, each with
/// `<array>_<task> <STATE>`; empty for a study never submitted to Slurm.
pub fn active_cells(out: &Path) -> Result<BTreeMap<String, String>> {
    let jobs = read_jobs(out)?;
    if jobs.submissions.is_empty() {
        return Ok(BTreeMap::new());
    }
    let queue = squeue().with_context(|| {
        format!(
            "{}: the study has Slurm jobs ({}); asking Slurm which are still queued",
            out.display(),
            jobs_path(out).display()
        )
    })?;
    let mut active = BTreeMap::new();
    for s in &jobs.submissions {
        for (i, cell) in s.cells.iter().enumerate() {
            if let Some(state) = queue.get(&(s.array.clone(), i.to_string())) {
                active.insert(cell.clone(), format!("{}_{i} {state}", s.array));
            }
        }
    }
    Ok(active)
}

/// This user's queued and running jobs: (array job id, task index) -> state. None on a
/// machine without Slurm (a study directory copied off its cluster): nothing is queued here.
fn squeue() -> Result<BTreeMap<(String, String), String>> {
    let out = match Command::new("squeue")
        .args(["--noheader", "--array", "--me", "--format=%F %K %T"])
        .output()
    {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(BTreeMap::new()),
        r => r.context("running squeue")?,
    };
    if !out.status.success() {
        bail!(
            "squeue: {}",
            manirep_data::one_line(String::from_utf8_lossy(&out.stderr))
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            let (job, task, state) = (w.next()?, w.next()?, w.next()?);
            Some(((job.to_string(), task.to_string()), state.to_string()))
        })
        .collect())
}

/// Where one cell stands.
#[derive(Clone, Debug, PartialEq)]
pub enum CellState {
    /// `done.json` written.
    Done,
    /// Its Slurm task waits in the queue (`<array>_<task> PENDING`).
    Queued(String),
    /// Its Slurm task runs (`<array>_<task> RUNNING`).
    Running(String),
    /// Its last attempt failed: the error, or why it ended without one.
    Failed(String),
    /// Started by a local run that has not finished it.
    Started,
    /// Never started.
    NotStarted,
}

impl CellState {
    /// One word: done, queued, running, failed, started, not started.
    pub fn word(&self) -> &'static str {
        match self {
            CellState::Done => "done",
            CellState::Queued(_) => "queued",
            CellState::Running(_) => "running",
            CellState::Failed(_) => "failed",
            CellState::Started => "started",
            CellState::NotStarted => "not started",
        }
    }
}

/// Every cell of the study in `out` (its `study.json`) and where it stands.
pub fn status(out: &Path) -> Result<Vec<(String, CellState)>> {
    let spec: StudySpec = read_json_opt(&out.join("study.json"))?
        .with_context(|| format!("{}: not a study directory (no study.json)", out.display()))?;
    let active = active_cells(out)?;
    let jobs = read_jobs(out)?;
    // The last task each cell was submitted as.
    let mut last_task = BTreeMap::new();
    for s in &jobs.submissions {
        for (i, c) in s.cells.iter().enumerate() {
            last_task.insert(c.clone(), format!("{}_{i}", s.array));
        }
    }
    let mut v = Vec::new();
    for plan in plans(&spec, out, 1) {
        let id = plan.id();
        let cell = CellDir(crate::aggregate::cell_dir(out, &plan));
        let state = if cell.read_done()?.is_some() {
            CellState::Done
        } else if let Some(job) = active.get(&id) {
            if job.ends_with(" PENDING") {
                CellState::Queued(job.clone())
            } else {
                CellState::Running(job.clone())
            }
        } else if let Some(f) = read_json_opt::<schedule::CellFailure>(&cell.failed())? {
            CellState::Failed(f.error)
        } else if let Some(task) = last_task.get(&id) {
            CellState::Failed(format!(
                "Slurm task {task} ended without finishing the cell (cancelled, out of time or memory, or its node failed); see {}",
                cell.log().display()
            ))
        } else if cell.plan().exists() {
            CellState::Started
        } else {
            CellState::NotStarted
        };
        v.push((id, state));
    }
    Ok(v)
}
