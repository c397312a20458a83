//! Seed 003's frozen-encoder diagnostics as one resumable study (`kind = "diagnostics"`):
//! encoders from anywhere into the study's zoo, every frame embedded once per encoder,
//! keypoint and reconstruction probes, BC and IQL heads per demonstration count and seed,
//! rollouts in and out of distribution, then the correlation of each probe with each
//! policy outcome, the figures and the report.
//!
//! Owns: the study file ([`spec`]), its job graph and where every output lies ([`jobs`]), the
//! runner that executes, resumes and records failures ([`run`]), and the report ([`report`]).
//! Each job is `manirep` commands in a child process, so a crash fails one job.

pub mod jobs;
pub mod report;
pub mod run;
pub mod spec;

pub use run::{Executor, Outcome};
pub use spec::DiagnosticsSpec;

use crate::cell::write_json;
use crate::schedule::{Backend, Lock};
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

/// The copy of the study file a study directory keeps (`manirep report` reads it).
pub const SPEC_FILE: &str = "diagnostics.json";

/// Run (or resume) the study into `out`: collect the store if needed, run every unfinished
/// job, then write the results and report (also when jobs failed). Returns the outcome and
/// `report.md`.
pub fn run_study(
    spec: &DiagnosticsSpec,
    out: &Path,
    backend: &dyn Backend,
    exec: &dyn Executor,
    threads: usize,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<(Outcome, PathBuf)> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let _lock = Lock::take(out)?;
    write_json(&out.join(SPEC_FILE), spec)?;
    let layout = jobs::Layout::new(spec, out);
    progress(&format!(
        "store {} ({} demonstrations of {})",
        layout.store.display(),
        spec.episodes,
        spec.task
    ));
    backend
        .prepare_store(
            &spec.task,
            spec.demo_seed,
            spec.episodes,
            &layout.store,
            &spec.aux_tasks()?,
        )
        .with_context(|| format!("preparing {}", layout.store.display()))?;
    let order = jobs::plan(spec, out, threads);
    let outcome = run::run_jobs(&order, out, spec.workers, exec, progress)?;
    let report = report::write(spec, out, &outcome.failed)?;
    Ok((outcome, report))
}
