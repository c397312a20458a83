//! Running a study: prepare each setting's demonstration store, run the cells that are not
//! finished (in parallel up to `workers`), record failures and go on, then aggregate.
//!
//! Resumption rests on files only: a cell with `done.json` and the same plan is skipped; a
//! cell killed halfway resumes its training from the latest checkpoint and skips the
//! checkpoints already evaluated. `results.jsonl` is rebuilt from the cells every time.

use crate::aggregate::cell_dir;
use crate::cell::{CellDir, CellPlan, write_json};
use crate::spec::StudySpec;
use anyhow::{Context, Result, bail};
use manirep_data::store::EpisodeStore;
use manirep_policy::config::AuxTask;
use serde::{Deserialize, Serialize};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Where a study's work is done.
pub trait Backend: Sync {
    /// Make `store` hold at least `episodes` demonstrations of `task` from scenario `seed` on
    /// (collect or finish collecting), with the ground truth the auxiliary tasks `aux` train on.
    fn prepare_store(
        &self,
        task: &str,
        seed: u64,
        episodes: usize,
        store: &Path,
        aux: &[AuxTask],
    ) -> Result<()>;
    /// Run one cell to completion in `dir` (its `plan.json` written): `done.json` on success.
    fn run_cell(&self, dir: &Path, plan: &CellPlan) -> Result<()>;
}

/// The error of a failed cell (`failed.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellFailure {
    /// Cell id.
    pub cell: String,
    /// One-line error.
    pub error: String,
}

/// How a study run went.
#[derive(Clone, Debug, PartialEq)]
pub struct StudyOutcome {
    /// Cells in the grid.
    pub cells: usize,
    /// Cells finished before this run.
    pub skipped: usize,
    /// Cells finished by this run.
    pub ran: usize,
    /// Cells that failed (this run).
    pub failed: Vec<CellFailure>,
    /// Wall time of this run.
    pub seconds: f64,
    /// `report.md`.
    pub report: PathBuf,
}

/// Every cell of the grid, in table order (setting, method, demonstrations, seed).
pub fn plans(spec: &StudySpec, out: &Path, threads: usize) -> Vec<CellPlan> {
    let mut v = Vec::new();
    let base = crate::aggregate::baseline(spec);
    let most = spec.demos_needed();
    for s in &spec.settings {
        let store = spec.store_path(s, out);
        for m in &spec.methods {
            for &k in &spec.demos {
                for &seed in &spec.seeds {
                    v.push(CellPlan {
                        setting: s.name.clone(),
                        method: m.name.clone(),
                        demos: k,
                        seed,
                        config: spec.method_config(m).to_string(),
                        set: spec.cell_overrides(s, m, k, seed),
                        store: store.clone(),
                        task: s.task.clone(),
                        eval: spec.eval.clone(),
                        threads,
                        untrained: spec.eval.untrained && m.name == base && k == most,
                    });
                }
            }
        }
    }
    v
}

/// Threads per cell: the machine's cores shared by the workers.
pub fn threads_per_worker(workers: usize) -> usize {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    (cores / workers.max(1)).max(1)
}

/// One-line error text, with its causes.
pub fn one_line(e: &anyhow::Error) -> String {
    manirep_data::one_line(format!("{e:#}"))
}

/// A lock on the study directory so that two runs never share it.
pub(crate) struct Lock(PathBuf);

impl Lock {
    pub(crate) fn take(out: &Path) -> Result<Self> {
        let path = out.join("study.lock");
        if let Ok(text) = std::fs::read_to_string(&path)
            && let Ok(pid) = text.trim().parse::<u32>()
            && pid != std::process::id()
            && Path::new(&format!("/proc/{pid}")).exists()
        {
            bail!(
                "{}: another study run (pid {pid}) is using this directory; wait for it or stop it",
                out.display()
            );
        }
        std::fs::write(&path, std::process::id().to_string())
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(Lock(path))
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Run (or resume) the study into `out`, then write its results, tables, plots and report
/// (also when cells failed). Progress goes to `progress`, one line per event.
pub fn run_study(
    spec: &StudySpec,
    out: &Path,
    backend: &dyn Backend,
    threads: usize,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<StudyOutcome> {
    let started = Instant::now();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let _lock = Lock::take(out)?;
    write_json(&out.join("study.json"), spec)?;
    let all = plans(spec, out, threads);
    let (mut pending, skipped) = unfinished(out, &all)?;
    let queued = crate::slurm::active_cells(out)?;
    if let Some((cell, job)) = queued.iter().next() {
        bail!(
            "{}: {} cells are queued or running on Slurm (cell {cell}: job {job}); wait for them (`manirep study status {}`) or scancel them",
            out.display(),
            queued.len(),
            out.display()
        );
    }
    progress(&format!(
        "study {}: {} cells, {skipped} already finished, {} to run ({} at a time, {threads} threads each)",
        spec.name,
        all.len(),
        pending.len(),
        spec.workers
    ));
    if !pending.is_empty() {
        prepare_stores(spec, out, backend, &pending, progress)?;
    }
    // Longest first, so that parallel workers finish together instead of one running the
    // most expensive cell alone at the end.
    pending.sort_by_cached_key(|p| std::cmp::Reverse(relative_cost(p)));
    let failed = run_cells(spec, out, backend, &pending, skipped, all.len(), progress);
    let seconds = started.elapsed().as_secs_f64();
    let info = crate::report::RunInfo { seconds };
    write_json(&out.join("last_run.json"), &info)?;
    let report = crate::report::write(spec, out, &all, &info)?;
    Ok(StudyOutcome {
        cells: all.len(),
        skipped,
        ran: pending.len() - failed.len(),
        failed,
        seconds,
        report,
    })
}

/// The cells of `all` not finished in `out`, and how many are. A cell directory written
/// under another plan would mix two experiments in one table: an error.
pub(crate) fn unfinished(out: &Path, all: &[CellPlan]) -> Result<(Vec<CellPlan>, usize)> {
    let mut pending = Vec::new();
    let mut skipped = 0;
    for plan in all {
        let cell = CellDir(cell_dir(out, plan));
        match cell.read_plan()? {
            Some(p) if !plan.same_experiment(&p) => bail!(
                "cell {}: {} was written by a different plan (config, overrides, store or protocol changed); use another study directory or delete that cell",
                plan.id(),
                cell.plan().display()
            ),
            Some(_) if cell.read_done()?.is_some() => skipped += 1,
            _ => pending.push(plan.clone()),
        }
    }
    Ok((pending, skipped))
}

/// Make `plan`'s cell directory ready to run: created, its last failure cleared, `plan.json`
/// written.
pub(crate) fn start_cell(out: &Path, plan: &CellPlan) -> Result<CellDir> {
    let cell = CellDir(cell_dir(out, plan));
    std::fs::create_dir_all(&cell.0).with_context(|| format!("creating {}", cell.0.display()))?;
    let _ = std::fs::remove_file(cell.failed());
    write_json(&cell.plan(), plan)?;
    Ok(cell)
}

/// A cell's training cost in baseline steps: the baseline step plus each objective's
/// ([`AuxTask::relative_cost`]).
pub(crate) fn relative_cost(p: &CellPlan) -> usize {
    p.run_config().map_or(0, |c| {
        let objectives: usize = c.aux.tasks.iter().map(|t| t.relative_cost()).sum();
        c.train.steps * (1 + objectives)
    })
}

fn prepare_stores(
    spec: &StudySpec,
    out: &Path,
    backend: &dyn Backend,
    pending: &[CellPlan],
    progress: &(dyn Fn(&str) + Sync),
) -> Result<()> {
    for s in &spec.settings {
        let Some(aux) = objectives_of(pending, &s.name)? else {
            continue;
        };
        let store = spec.store_path(s, out);
        progress(&format!(
            "setting {}: store {} ({} demonstrations of {}, the last {} held out)",
            s.name,
            store.display(),
            spec.demos_to_collect(),
            s.task,
            spec.validation
        ));
        backend
            .prepare_store(&s.task, s.demo_seed, spec.demos_to_collect(), &store, &aux)
            .with_context(|| format!("setting '{}': preparing {}", s.name, store.display()))?;
    }
    Ok(())
}

/// The auxiliary objectives the cells of `pending` in setting `setting` train, or `None` when
/// no cell of `pending` is in it.
fn objectives_of(pending: &[CellPlan], setting: &str) -> Result<Option<Vec<AuxTask>>> {
    let mine: Vec<&CellPlan> = pending.iter().filter(|p| p.setting == setting).collect();
    if mine.is_empty() {
        return Ok(None);
    }
    let mut aux: Vec<AuxTask> = Vec::new();
    for p in &mine {
        for t in p.run_config()?.aux.tasks {
            if !aux.contains(&t) {
                aux.push(t);
            }
        }
    }
    Ok(Some(aux))
}

/// Whether every store the cells of `pending` train on holds its demonstrations and the
/// ground truth their objectives need, so that no collection or annotation has to run.
pub(crate) fn stores_ready(spec: &StudySpec, out: &Path, pending: &[CellPlan]) -> Result<bool> {
    for s in &spec.settings {
        let Some(aux) = objectives_of(pending, &s.name)? else {
            continue;
        };
        let Ok(store) = EpisodeStore::open(&spec.store_path(s, out)) else {
            return Ok(false);
        };
        if store.num_episodes() < spec.demos_to_collect()
            || !missing_ground_truth(&store, &aux).is_empty()
        {
            return Ok(false);
        }
    }
    Ok(true)
}

/// Collect and annotate the stores of the study in `out` that its unfinished cells need
/// (the store-preparation step of [`run_study`], alone: a Slurm job runs it before the cells).
pub fn prepare(
    spec: &StudySpec,
    out: &Path,
    backend: &dyn Backend,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<()> {
    let all = plans(spec, out, 1);
    let (pending, _) = unfinished(out, &all)?;
    prepare_stores(spec, out, backend, &pending, progress)
}

/// The objectives in `aux` whose ground truth `manirep annotate` must add to `store`
/// ([`manirep_data::ground_truth::GroundTruth::present`]: masks are also derived from instance ids, which PushT records
/// and worker stores get by replay).
fn missing_ground_truth(store: &EpisodeStore, aux: &[AuxTask]) -> Vec<&'static str> {
    aux.iter()
        .filter(|t| t.ground_truth().is_some_and(|k| !k.present(store)))
        .map(|t| t.name())
        .collect()
}

fn run_cells(
    spec: &StudySpec,
    out: &Path,
    backend: &dyn Backend,
    pending: &[CellPlan],
    skipped: usize,
    total: usize,
    progress: &(dyn Fn(&str) + Sync),
) -> Vec<CellFailure> {
    let next = AtomicUsize::new(0);
    let failed = Mutex::new(Vec::new());
    let finished = Mutex::new(Vec::<Duration>::new());
    let running = crate::watch::Running::default();
    std::thread::scope(|scope| {
        scope.spawn(|| running.report_every(progress));
        let workers: Vec<_> = (0..spec.workers.clamp(1, pending.len().max(1)))
            .map(|_| {
                scope.spawn(|| {
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(plan) = pending.get(i) else { break };
                        let t = Instant::now();
                        let cell = CellDir(cell_dir(out, plan));
                        let metrics = cell.run().join("metrics.jsonl");
                        running.enter(&plan.id(), &cell.log(), Some(metrics));
                        let result = run_one(out, backend, plan);
                        running.leave(&plan.id());
                        let took = t.elapsed();
                        let mut f = failed.lock().expect("no panics while holding");
                        let mut d = finished.lock().expect("no panics while holding");
                        d.push(took);
                        let status = match result {
                            Ok(()) => "done".to_string(),
                            Err(e) => {
                                let failure = CellFailure {
                                    cell: plan.id(),
                                    error: one_line(&e),
                                };
                                let _ =
                                    write_json(&CellDir(cell_dir(out, plan)).failed(), &failure);
                                let msg = format!("FAILED: {}", failure.error);
                                f.push(failure);
                                msg
                            }
                        };
                        let mean = d.iter().sum::<Duration>().as_secs_f64() / d.len() as f64;
                        let left = pending.len() - d.len();
                        let eta = mean * left as f64 / spec.workers.min(left.max(1)) as f64;
                        progress(&format!(
                            "[{}/{total} cells, {} failed] {} {status} in {}; ETA {}",
                            skipped + d.len() - f.len(),
                            f.len(),
                            plan.id(),
                            duration(took.as_secs_f64()),
                            duration(eta)
                        ));
                    }
                })
            })
            .collect();
        for w in workers {
            let _ = w.join();
        }
        running.finish();
    });
    failed.into_inner().expect("threads joined")
}

fn run_one(out: &Path, backend: &dyn Backend, plan: &CellPlan) -> Result<()> {
    let cell = start_cell(out, plan)?;
    // A panicking backend is one failed cell, not a stopped study.
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        backend.run_cell(&cell.0, plan)
    }))
    .unwrap_or_else(|p| {
        let msg = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "panic".into());
        Err(anyhow::anyhow!("panicked: {msg}"))
    });
    r?;
    if cell.read_done()?.is_none() {
        bail!("the cell ended without writing {}", cell.done().display());
    }
    Ok(())
}

/// `1h02m`, `3m10s`, `12s`.
pub fn duration(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s}s"),
        60..3600 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, (s % 3600) / 60),
    }
}

/// Set in the environment of every child: the child exits when its parent is gone.
pub const EXIT_WITH_PARENT: &str = "MANIREP_EXIT_WITH_PARENT";

/// Runs cells and collections as child processes of the `manirep` executable: each cell in
/// its own process (`manirep study-cell DIR`, output to the cell's `log.txt`), so a crash or
/// an out-of-memory kill fails one cell, and cells never share a random-number generator or
/// a thread pool.
pub struct ProcessBackend {
    /// The manirep executable.
    pub exe: PathBuf,
    /// Threads per cell.
    pub threads: usize,
    /// Threads for collecting demonstrations (which runs alone, before the cells).
    pub collect_threads: usize,
}

impl ProcessBackend {
    fn command(&self, threads: usize) -> Command {
        let mut c = Command::new(&self.exe);
        let t = threads.to_string();
        c.env("RAYON_NUM_THREADS", &t)
            .env("OMP_NUM_THREADS", &t)
            .env(EXIT_WITH_PARENT, "1");
        c
    }

    fn run(&self, c: Command, log: &Path, what: &str) -> Result<()> {
        self.exec(c, log, false, what).map(drop)
    }

    /// Run `c` with its standard error appended to `log`, and its standard output too unless
    /// `capture` (then returned); a failure names `what` and the child's last `error:` line.
    fn exec(&self, mut c: Command, log: &Path, capture: bool, what: &str) -> Result<Vec<u8>> {
        if let Some(d) = log.parent() {
            std::fs::create_dir_all(d)?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .with_context(|| format!("opening {}", log.display()))?;
        let stdout = if capture {
            Stdio::piped()
        } else {
            file.try_clone()?.into()
        };
        let output = c
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(file)
            .output()
            .with_context(|| format!("starting {}", self.exe.display()))?;
        if output.status.success() {
            return Ok(output.stdout);
        }
        let text = std::fs::read_to_string(log).unwrap_or_default();
        let reason = text
            .lines()
            .rev()
            .find(|l| l.starts_with("error:"))
            .map(|l| l.trim_start_matches("error:").trim().to_string())
            .unwrap_or_else(|| format!("exited with {} (see {})", output.status, log.display()));
        bail!("{what}: {reason}")
    }
}

impl crate::diagnostics::Executor for ProcessBackend {
    fn run(&self, args: &[std::ffi::OsString], log: &Path, capture: bool) -> Result<Vec<u8>> {
        let mut c = self.command(self.threads);
        c.args(args);
        let what = args.first().map_or(String::new(), |a| {
            format!("manirep {}", a.to_string_lossy())
        });
        self.exec(c, log, capture, &what)
    }
}

impl Backend for ProcessBackend {
    fn prepare_store(
        &self,
        task: &str,
        seed: u64,
        episodes: usize,
        store: &Path,
        aux: &[AuxTask],
    ) -> Result<()> {
        let log = store.with_extension("log");
        let have = EpisodeStore::open(store)
            .map(|s| s.num_episodes())
            .unwrap_or(0);
        if have < episodes {
            let mut c = self.command(self.collect_threads);
            c.args(["demos", "--task", task, "--episodes"])
                .arg(episodes.to_string())
                .arg("--seed")
                .arg(seed.to_string())
                .arg("--out")
                .arg(store)
                .args(["--threads", &self.collect_threads.to_string(), "--quiet"]);
            self.run(c, &log, "collecting demonstrations")?;
        }
        let s = EpisodeStore::open(store)?;
        if s.num_episodes() < episodes {
            bail!(
                "{} holds {} demonstrations; the study needs {episodes}",
                store.display(),
                s.num_episodes()
            );
        }
        let missing = missing_ground_truth(&s, aux);
        if !missing.is_empty() {
            let mut c = self.command(self.collect_threads);
            c.arg("annotate")
                .arg(store)
                .args(["--aux", &missing.join(",")]);
            self.run(c, &log, "annotating ground truth")?;
        }
        Ok(())
    }

    fn run_cell(&self, dir: &Path, _plan: &CellPlan) -> Result<()> {
        let mut c = self.command(self.threads);
        c.arg("study-cell").arg(dir);
        let log = CellDir(dir.to_path_buf()).log();
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)?;
        writeln!(f, "--- {} ---", std::process::id())?;
        self.run(c, &log, "cell")
    }
}
