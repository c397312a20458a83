//! Running the job graph: up to `workers` jobs at once, each job's commands as child
//! processes (output to `jobs/<id>.log`), a marker written when a job finished. A rerun skips
//! every job with a marker naming the same commands, refuses one whose marker names other
//! commands (the study file changed under a finished job), retries failed jobs, and skips the
//! dependents of a failure.

use super::jobs::{Job, Step};
use crate::cell::{read_json_opt, write_json};
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex};

/// Runs one step of a job (a child process in the study; a stand-in in tests).
pub trait Executor: Sync {
    /// Run `manirep args`, its standard error (and, unless `capture`, its standard output)
    /// appended to `log`; returns the captured standard output.
    fn run(&self, args: &[std::ffi::OsString], log: &Path, capture: bool) -> Result<Vec<u8>>;
}

/// What a finished job's marker records.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Marker {
    /// Each step's arguments, the study directory written as `<study>`.
    steps: Vec<Vec<String>>,
    /// Wall time of the job.
    seconds: f64,
}

/// How a run of the graph went.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Outcome {
    /// Jobs in the graph.
    pub jobs: usize,
    /// Finished before this run.
    pub skipped: usize,
    /// Finished by this run.
    pub ran: usize,
    /// (job, one-line error) of each failure of this run.
    pub failed: Vec<(String, String)>,
    /// Jobs not run because a job they need failed.
    pub blocked: usize,
}

fn flat(id: &str) -> String {
    id.replace('/', "__")
}

fn marker_path(jobs: &Path, id: &str) -> PathBuf {
    jobs.join(format!("{}.done", flat(id)))
}

/// The log of job `id`.
pub fn log_path(jobs: &Path, id: &str) -> PathBuf {
    jobs.join(format!("{}.log", flat(id)))
}

fn recorded(job: &Job, out: &Path) -> Vec<Vec<String>> {
    let prefix = out.display().to_string();
    job.steps
        .iter()
        .map(|s| {
            s.args
                .iter()
                .map(|a| a.to_string_lossy().replace(&prefix, "<study>"))
                .collect()
        })
        .collect()
}

/// Whether `job` finished before (its marker matches); an error when its marker records
/// different commands.
fn finished(job: &Job, out: &Path, jobs: &Path) -> Result<bool> {
    let Some(m) = read_json_opt::<Marker>(&marker_path(jobs, &job.id))? else {
        return Ok(false);
    };
    if m.steps != recorded(job, out) {
        bail!(
            "job {} finished with other commands than the study file gives now (the file changed); restore it, or delete {} and the job's outputs to redo it",
            job.id,
            marker_path(jobs, &job.id).display()
        );
    }
    Ok(true)
}

fn run_job(job: &Job, out: &Path, jobs: &Path, exec: &dyn Executor) -> Result<()> {
    let started = std::time::Instant::now();
    for p in &job.clean {
        if p.is_dir() {
            std::fs::remove_dir_all(p).with_context(|| format!("removing {}", p.display()))?;
        } else if p.exists() {
            std::fs::remove_file(p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    let log = log_path(jobs, &job.id);
    for (i, Step { args, resume_if }) in job.steps.iter().enumerate() {
        let mut args = args.clone();
        if resume_if.as_deref().is_some_and(Path::exists) {
            args.push("--resume".into());
        }
        let last = i + 1 == job.steps.len();
        let capture = last && job.stdout.is_some();
        let text = exec.run(&args, &log, capture)?;
        if let (true, Some(path)) = (capture, &job.stdout) {
            manirep_policy::checkpoint::write_atomic(path, &text)?;
        }
    }
    write_json(
        &marker_path(jobs, &job.id),
        &Marker {
            steps: recorded(job, out),
            seconds: started.elapsed().as_secs_f64(),
        },
    )
}

#[derive(Default)]
struct State {
    done: HashSet<String>,
    failed: HashSet<String>,
    started: HashSet<String>,
    store_busy: bool,
    running: usize,
    outcome: Outcome,
}

enum Next<'a> {
    Run(&'a Job),
    Wait,
    Finished,
}

impl State {
    /// The first job that may start now, skipping (and counting) those a failure blocks.
    fn next<'a>(&mut self, order: &'a [Job]) -> Next<'a> {
        let mut waiting = false;
        for j in order {
            if self.started.contains(&j.id) {
                continue;
            }
            if j.deps.iter().any(|d| self.failed.contains(d)) {
                self.started.insert(j.id.clone());
                self.failed.insert(j.id.clone());
                self.outcome.blocked += 1;
                continue;
            }
            if j.deps.iter().all(|d| self.done.contains(d)) && !(j.writes_store && self.store_busy)
            {
                return Next::Run(j);
            }
            waiting = true;
        }
        if waiting || self.running > 0 {
            Next::Wait
        } else {
            Next::Finished
        }
    }
}

/// Run every unfinished job of `order` (dependencies first) with `workers` at once.
pub fn run_jobs(
    order: &[Job],
    out: &Path,
    workers: usize,
    exec: &dyn Executor,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<Outcome> {
    let jobs_dir = out.join("jobs");
    std::fs::create_dir_all(&jobs_dir)
        .with_context(|| format!("creating {}", jobs_dir.display()))?;
    let known: HashMap<&str, usize> = order
        .iter()
        .enumerate()
        .map(|(i, j)| (j.id.as_str(), i))
        .collect();
    let mut state = State::default();
    for (i, j) in order.iter().enumerate() {
        for d in &j.deps {
            if known.get(d.as_str()).is_none_or(|&k| k >= i) {
                bail!("job {}: its dependency {d} does not come before it", j.id);
            }
        }
        if finished(j, out, &jobs_dir)? {
            state.done.insert(j.id.clone());
            state.started.insert(j.id.clone());
            state.outcome.skipped += 1;
        }
    }
    state.outcome.jobs = order.len();
    let pending = order.len() - state.outcome.skipped;
    progress(&format!(
        "{} jobs, {} finished before, {pending} to run with {workers} at a time",
        order.len(),
        state.outcome.skipped
    ));
    let shared = (Mutex::new(state), Condvar::new());
    let running = crate::watch::Running::default();
    std::thread::scope(|scope| {
        scope.spawn(|| running.report_every(progress));
        let all: Vec<_> = (0..workers.max(1))
            .map(|_| scope.spawn(|| worker(order, out, exec, &shared, pending, &running, progress)))
            .collect();
        for w in all {
            let _ = w.join();
        }
        running.finish();
    });
    Ok(shared.0.into_inner().unwrap().outcome)
}

fn worker(
    order: &[Job],
    out: &Path,
    exec: &dyn Executor,
    (lock, cv): &(Mutex<State>, Condvar),
    pending: usize,
    running: &crate::watch::Running,
    progress: &(dyn Fn(&str) + Sync),
) {
    loop {
        let job = {
            let mut s = lock.lock().unwrap();
            loop {
                match s.next(order) {
                    Next::Run(j) => {
                        s.started.insert(j.id.clone());
                        s.running += 1;
                        s.store_busy |= j.writes_store;
                        break j;
                    }
                    Next::Wait => s = cv.wait(s).unwrap(),
                    Next::Finished => {
                        cv.notify_all();
                        return;
                    }
                }
            }
        };
        let started = std::time::Instant::now();
        let jobs_dir = out.join("jobs");
        running.enter(&job.id, &log_path(&jobs_dir, &job.id), None);
        let result = run_job(job, out, &jobs_dir, exec);
        running.leave(&job.id);
        let mut s = lock.lock().unwrap();
        s.running -= 1;
        if job.writes_store {
            s.store_busy = false;
        }
        let n = s.outcome.ran + s.outcome.failed.len() + 1;
        match result {
            Ok(()) => {
                s.done.insert(job.id.clone());
                s.outcome.ran += 1;
                progress(&format!(
                    "[{n}/{pending}] {} ({})",
                    job.id,
                    crate::schedule::duration(started.elapsed().as_secs_f64())
                ));
            }
            Err(e) => {
                let line = crate::schedule::one_line(&e);
                s.failed.insert(job.id.clone());
                progress(&format!("[{n}/{pending}] {} FAILED: {line}", job.id));
                s.outcome.failed.push((job.id.clone(), line));
            }
        }
        cv.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::ffi::OsString;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Runs nothing: fails a command whose arguments hold `fail` while `failing`, prints its
    /// arguments, and counts how many store writers run at once.
    #[derive(Default)]
    struct Fake {
        failing: bool,
        seen: Mutex<Vec<Vec<String>>>,
        writers: AtomicUsize,
        most_writers: AtomicUsize,
    }

    impl Executor for Fake {
        fn run(&self, args: &[OsString], _log: &Path, _capture: bool) -> Result<Vec<u8>> {
            let a: Vec<String> = args.iter().map(|a| a.to_string_lossy().into()).collect();
            self.seen.lock().unwrap().push(a.clone());
            let writer = a.iter().any(|x| x == "embed");
            if writer {
                let n = self.writers.fetch_add(1, Ordering::SeqCst) + 1;
                self.most_writers.fetch_max(n, Ordering::SeqCst);
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
            if writer {
                self.writers.fetch_sub(1, Ordering::SeqCst);
            }
            if self.failing && a.iter().any(|x| x == "fail") {
                bail!("manirep {}: it failed", a[0]);
            }
            Ok(a.join(" ").into_bytes())
        }
    }

    fn job(id: &str, deps: &[&str], args: &[&str]) -> Job {
        Job {
            id: id.into(),
            deps: deps.iter().map(|d| d.to_string()).collect(),
            steps: vec![Step {
                args: args.iter().map(OsString::from).collect(),
                resume_if: None,
            }],
            stdout: None,
            clean: Vec::new(),
            writes_store: false,
        }
    }

    fn quiet(_: &str) {}

    #[test]
    fn failures_block_their_dependents_and_a_rerun_runs_only_what_is_left() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        let mut b = job("b", &["a"], &["frozen", "fail"]);
        b.stdout = Some(out.join("b.txt"));
        let order = vec![
            job("a", &[], &["encoder", "init"]),
            b,
            job("c", &["b"], &["eval"]),
            job("d", &["a"], &["frozen", "probe"]),
        ];
        let fake = Fake {
            failing: true,
            ..Default::default()
        };
        let o = run_jobs(&order, out, 2, &fake, &quiet).unwrap();
        assert_eq!((o.jobs, o.skipped, o.ran, o.blocked), (4, 0, 2, 1));
        assert_eq!(o.failed.len(), 1);
        assert_eq!(o.failed[0].0, "b");
        assert!(o.failed[0].1.contains("it failed"), "{}", o.failed[0].1);
        assert!(!out.join("b.txt").exists(), "a failed job leaves no output");
        let ran = fake.seen.lock().unwrap().len();
        assert_eq!(ran, 3, "c never started");

        let fake = Fake::default();
        let o = run_jobs(&order, out, 2, &fake, &quiet).unwrap();
        assert_eq!((o.skipped, o.ran, o.blocked, o.failed.len()), (2, 2, 0, 0));
        let seen = fake.seen.lock().unwrap().clone();
        assert_eq!(seen, vec![vec!["frozen", "fail"], vec!["eval"]]);
        assert_eq!(
            std::fs::read_to_string(out.join("b.txt")).unwrap(),
            "frozen fail"
        );
        let o = run_jobs(&order, out, 2, &Fake::default(), &quiet).unwrap();
        assert_eq!((o.skipped, o.ran), (4, 0));
    }

    #[test]
    fn a_finished_job_whose_commands_changed_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let at = |steps: &str| {
            let order = vec![job("a", &[], &["frozen", "bc", "--steps", steps])];
            run_jobs(&order, dir.path(), 1, &Fake::default(), &quiet)
        };
        at("100").unwrap();
        let e = at("200").unwrap_err().to_string();
        assert!(e.contains("job a finished with other commands"), "{e}");
    }

    #[test]
    fn the_study_directory_may_move() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        let order = |out: &Path| {
            let p = out.join("store.zarr").display().to_string();
            vec![job("e", &[], &["encoder", "embed", &p])]
        };
        run_jobs(&order(&a), &a, 1, &Fake::default(), &quiet).unwrap();
        std::fs::rename(&a, &b).unwrap();
        let o = run_jobs(&order(&b), &b, 1, &Fake::default(), &quiet).unwrap();
        assert_eq!((o.skipped, o.ran), (1, 0));
    }

    #[test]
    fn store_writers_run_one_at_a_time_and_partial_outputs_are_cleaned() {
        let dir = tempfile::tempdir().unwrap();
        let partial = dir.path().join("heads").join("x");
        std::fs::create_dir_all(&partial).unwrap();
        let checkpoint = dir.path().join("latest.json");
        std::fs::write(&checkpoint, "{}").unwrap();
        let mut order: Vec<Job> = (0..4)
            .map(|i| {
                let mut j = job(&format!("embed/{i}"), &[], &["encoder", "embed"]);
                j.writes_store = true;
                j
            })
            .collect();
        let mut head = job("head", &[], &["train"]);
        head.clean.push(partial.clone());
        head.steps[0].resume_if = Some(checkpoint);
        order.push(head);
        let fake = Fake::default();
        run_jobs(&order, dir.path(), 4, &fake, &quiet).unwrap();
        assert_eq!(fake.most_writers.load(Ordering::SeqCst), 1);
        assert!(!partial.exists());
        let seen = fake.seen.lock().unwrap().clone();
        assert!(seen.contains(&vec!["train".to_string(), "--resume".into()]));
    }

    #[test]
    fn a_dependency_after_its_dependent_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let order = vec![job("b", &["a"], &["x"]), job("a", &[], &["y"])];
        let e = run_jobs(&order, dir.path(), 1, &Fake::default(), &quiet).unwrap_err();
        assert!(e.to_string().contains("job b: its dependency a"), "{e}");
    }
}
