//! The study runner on a fake backend: known results, failing and panicking cells, reruns.

use anyhow::{Result, bail};
use manirep_eval::{EpisodeResult, write_results};
use manirep_lab::cell::{CellDir, CellDone, CellPlan, write_json};
use manirep_lab::report::read_rows;
use manirep_lab::{Backend, StudySpec, run_study};
use std::collections::BTreeSet;
use std::path::Path;
use std::sync::Mutex;

/// Writes evaluations whose outcomes follow from the plan: scenario i of method `good`
/// succeeds for every i, of `baseline` when i < demos / 4 (so 1 or 2 of 8 scenarios); `broken`
/// fails, `panics` panics.
#[derive(Default)]
struct Fake {
    cells: Mutex<Vec<String>>,
    stores: Mutex<usize>,
}

impl Backend for Fake {
    fn prepare_store(
        &self,
        _: &str,
        _: u64,
        _: usize,
        _: &Path,
        _: &[manirep_policy::config::AuxTask],
    ) -> Result<()> {
        *self.stores.lock().unwrap() += 1;
        Ok(())
    }

    fn run_cell(&self, dir: &Path, plan: &CellPlan) -> Result<()> {
        self.cells.lock().unwrap().push(plan.id());
        match plan.method.as_str() {
            "broken" => bail!("cannot load data/image_nope"),
            "panics" => panic!("index out of bounds"),
            _ => {}
        }
        let cell = CellDir(dir.to_path_buf());
        let steps = [20, 30];
        for step in steps {
            let results: Vec<EpisodeResult> = plan
                .scenario_seeds()
                .iter()
                .enumerate()
                .map(|(i, &seed)| {
                    let success = plan.method == "good" || i < plan.demos / 4;
                    EpisodeResult {
                        seed,
                        max_reward: if success { 1.0 } else { 0.25 },
                        success,
                        length: 10,
                        failure: (!success).then_some(manirep_sim::FailureMode::OffTarget),
                        trajectory: vec![],
                    }
                })
                .collect();
            write_results(&cell.eval(step), &results)?;
        }
        let done = CellDone {
            steps: 30,
            median_step_ms: 1.0,
            train_seconds: 0.1,
            eval_seconds: 0.1,
            evaluated: steps.to_vec(),
            num_params: 1,
        };
        write_json(&cell.done(), &done)
    }
}

fn study(dir: &Path, methods: &[&str]) -> StudySpec {
    let mut text = String::from(
        r#"
name = "fake"
config = "pusht-baseline"
set = ["train.steps=30"]
demos = [4, 8]
seeds = [0, 1]
workers = 2
[[setting]]
name = "pusht"
task = "pusht:48"
[eval]
checkpoint_every = 10
last_checkpoints = 2
scenarios = 8
"#,
    );
    for m in methods {
        text.push_str(&format!("[[method]]\nname = \"{m}\"\n"));
    }
    let p = dir.join("s.toml");
    std::fs::write(&p, text).unwrap();
    StudySpec::load(&p).unwrap()
}

fn quiet(_: &str) {}

#[test]
fn known_results_reach_the_tables_and_failing_cells_do_not_stop_the_study() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let spec = study(dir.path(), &["baseline", "good", "broken", "panics"]);
    let fake = Fake::default();
    let o = run_study(&spec, &out, &fake, 1, &quiet).unwrap();
    assert_eq!(o.cells, 16);
    assert_eq!(o.ran, 8);
    let failed: BTreeSet<&str> = o.failed.iter().map(|f| f.cell.as_str()).collect();
    assert_eq!(failed.len(), 8);
    assert!(failed.contains("pusht/broken/demos-4/seed-1"));
    assert!(
        o.failed
            .iter()
            .any(|f| f.error.contains("panicked: index out of bounds"))
    );
    assert!(o.failed.iter().any(|f| f.error.contains("image_nope")));
    // Every cell was attempted.
    assert_eq!(fake.cells.lock().unwrap().len(), 16);
    let rows = read_rows(&out).unwrap();
    assert_eq!(rows.len(), 8 * 2, "two checkpoints per finished cell");
    assert!(
        rows.iter()
            .all(|r| r.method == "baseline" || r.method == "good")
    );
    let report = std::fs::read_to_string(&o.report).unwrap();
    // Baseline: 1 of 8 scenarios at 4 demos, 2 of 8 at 8; good: all, and better than the noise.
    assert!(report.contains("| Baseline | 0.125 | 0.250 |"), "{report}");
    assert!(
        report.contains("| good | **1.000** ▲ | **1.000** ▲ |"),
        "{report}"
    );
    assert!(report.contains("8 cells failed"));
    assert!(report.contains("**failed**: panicked: index out of bounds"));
    // Failure modes: 7 + 7 off-target of 8 scenarios x 2 checkpoints x 2 seeds for the baseline at 4.
    assert!(
        report.contains("| Off-target Execution | 28 | 24 | 0 | 0 |"),
        "{report}"
    );
    for plot in ["sample_efficiency_pusht", "reward_pusht"] {
        for ext in ["png", "svg"] {
            assert!(
                out.join("plots").join(format!("{plot}.{ext}")).exists(),
                "{plot}.{ext}"
            );
        }
    }
}

#[test]
fn rerunning_skips_finished_cells_retries_failed_ones_and_never_duplicates_rows() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let spec = study(dir.path(), &["baseline", "broken"]);
    let first = Fake::default();
    run_study(&spec, &out, &first, 1, &quiet).unwrap();
    let rows = read_rows(&out).unwrap();
    let again = Fake::default();
    let o = run_study(&spec, &out, &again, 1, &quiet).unwrap();
    assert_eq!(o.skipped, 4);
    let rerun = again.cells.lock().unwrap().clone();
    assert_eq!(rerun.len(), 4);
    assert!(
        rerun.iter().all(|c| c.starts_with("pusht/broken/")),
        "{rerun:?}"
    );
    assert_eq!(read_rows(&out).unwrap(), rows);
    let keys: BTreeSet<_> = rows
        .iter()
        .map(|r| (&r.method, r.demos, r.seed, r.step))
        .collect();
    assert_eq!(keys.len(), rows.len());
    // Nothing left to do, nothing prepared.
    let spec_ok = study(dir.path(), &["baseline"]);
    let idle = Fake::default();
    let o = run_study(&spec_ok, &out, &idle, 1, &quiet).unwrap();
    assert_eq!((o.skipped, o.ran), (4, 0));
    assert_eq!(*idle.stores.lock().unwrap(), 0);
}

#[test]
fn a_cell_written_by_another_plan_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let spec = study(dir.path(), &["baseline"]);
    run_study(&spec, &out, &Fake::default(), 1, &quiet).unwrap();
    let mut changed = spec.clone();
    changed.eval.scenarios = 9;
    let e = run_study(&changed, &out, &Fake::default(), 1, &quiet).unwrap_err();
    let e = format!("{e:#}");
    assert!(
        e.contains("cell pusht/baseline/demos-4/seed-0") && e.contains("different plan"),
        "{e}"
    );
}

/// Every training study shipped in `studies/` loads (`paper.toml`'s robosuite tasks need the
/// robosuite interpreter: the README's test command names it).
#[test]
fn shipped_studies_load() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../studies");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        seen += 1;
        // Diagnostics studies are another kind, loaded by their own tests
        // (`manirep_lab::diagnostics::spec`).
        if manirep_lab::diagnostics::spec::is_diagnostics(&p).unwrap() {
            continue;
        }
        let s = StudySpec::load(&p).unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
        assert!(!s.description.is_empty(), "{}: no description", p.display());
    }
    assert!(seen >= 7, "{seen} study files");
}

#[test]
fn a_moved_study_directory_reports_the_same_rows() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let spec = study(dir.path(), &["baseline", "good"]);
    run_study(&spec, &out, &Fake::default(), 1, &quiet).unwrap();
    let rows = read_rows(&out).unwrap();
    assert!(!rows.is_empty());
    let moved = dir.path().join("copied-off-the-cluster");
    std::fs::rename(&out, &moved).unwrap();
    std::fs::remove_file(moved.join("results.jsonl")).unwrap();
    let threads = manirep_lab::schedule::threads_per_worker(spec.workers);
    let plans = manirep_lab::schedule::plans(&spec, &moved, threads);
    manirep_lab::report::write(&spec, &moved, &plans, &Default::default()).unwrap();
    assert_eq!(read_rows(&moved).unwrap(), rows);
}

/// A published copy (results.jsonl and study.json, no cells) gets its result plots redrawn
/// from results.jsonl, and keeps its results and report as they were.
#[test]
fn a_published_copy_redraws_its_plots_and_keeps_its_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let spec = study(dir.path(), &["baseline", "good"]);
    run_study(&spec, &out, &Fake::default(), 1, &quiet).unwrap();
    let published = dir.path().join("docs-results");
    std::fs::create_dir_all(&published).unwrap();
    for f in ["results.jsonl", "study.json"] {
        std::fs::copy(out.join(f), published.join(f)).unwrap();
    }
    std::fs::write(published.join("report.md"), "the committed report\n").unwrap();
    assert!(manirep_lab::report::results_only(&published));
    let plans = manirep_lab::schedule::plans(&spec, &published, 1);
    manirep_lab::report::write(&spec, &published, &plans, &Default::default()).unwrap();
    let read = |d: &Path, f: &str| std::fs::read_to_string(d.join(f)).unwrap();
    assert_eq!(
        read(&published, "results.jsonl"),
        read(&out, "results.jsonl")
    );
    assert_eq!(read(&published, "report.md"), "the committed report\n");
    for plot in ["sample_efficiency_pusht", "reward_pusht"] {
        for ext in ["png", "svg"] {
            let p = published.join("plots").join(format!("{plot}.{ext}"));
            assert_eq!(
                std::fs::read(&p).unwrap(),
                std::fs::read(out.join("plots").join(format!("{plot}.{ext}"))).unwrap(),
                "{} differs from the study's own",
                p.display()
            );
        }
    }
}
