//! Studies: the sample-efficiency experiment of seed 000 as one resumable command.
//!
//! Owns: the study file ([`spec`]), the cells of its grid and how one runs ([`cell`]), the
//! scheduler that runs them in parallel, records failures and resumes ([`schedule`]), the
//! statistics ([`stats`]), aggregation into `results.jsonl` and summaries ([`aggregate`]), and
//! the tables, plots and report ([`report`]); the frozen-encoder diagnostics study of seed 003
//! ([`diagnostics`]).
//!
//! Must not know: how a policy trains or an environment steps inside; it composes the
//! `policy`, `eval` and `sim` crates and reads and writes files.

pub mod aggregate;
pub mod cell;
pub mod correlation;
pub mod diagnostics;
pub mod modality;
pub mod report;
pub mod schedule;
pub mod slurm;
pub mod spec;
pub mod stats;
pub mod tsne;
pub mod watch;

pub use diagnostics::DiagnosticsSpec;
pub use schedule::{Backend, ProcessBackend, StudyOutcome, run_study};
pub use spec::StudySpec;
