//! A study's outputs: `results.jsonl`, the tables in the paper's format (Table IV, the
//! per-setting Tables VII-IX, the failure modes of Table VI) and Diffusion Policy's, the
//! sample-efficiency, loss-weight and gradient-interference plots (PNG and SVG), and
//! `report.md` that ties them together.

use crate::aggregate::{self, CheckpointRow, ConventionKey, Estimate, Metric, Summary, cell_dir};
use crate::cell::{CellDir, CellPlan};
use crate::schedule::{CellFailure, duration};
use crate::spec::{IntervalKind, StudySpec};
use anyhow::{Context, Result};
use manirep_policy::checkpoint::write_atomic;
use manirep_viz::{Chart, Point, Series};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// What the report needs to know about the run that wrote it.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct RunInfo {
    /// Wall seconds of the last `manirep study` run.
    pub seconds: f64,
}

/// Cells whose last attempt failed and that have not finished since.
fn failures(out: &Path, plans: &[CellPlan]) -> Result<Vec<CellFailure>> {
    let mut v = Vec::new();
    for p in plans {
        let cell = CellDir(cell_dir(out, p));
        if cell.read_done()?.is_none()
            && let Some(f) = crate::cell::read_json_opt::<CellFailure>(&cell.failed())?
        {
            v.push(f);
        }
    }
    Ok(v)
}

/// What the tables and plots of one report share.
struct Ctx<'a> {
    spec: &'a StudySpec,
    summaries: &'a [Summary],
    labels: &'a BTreeMap<String, String>,
    plots: &'a Path,
}

/// Whether `out` holds only a study's results (`results.jsonl`, no `cells/`): a published
/// copy such as `docs/results/<study>`.
pub fn results_only(out: &Path) -> bool {
    !out.join("cells").is_dir() && out.join("results.jsonl").is_file()
}

/// Write every output of the study into `out`; returns the report's path. From a
/// [`results_only`] directory only the plots drawn from `results.jsonl` are redrawn, and
/// `results.jsonl` and `report.md` (whose per-cell sections need the cells) stay as they are.
pub fn write(
    spec: &StudySpec,
    out: &Path,
    plans: &[CellPlan],
    info: &RunInfo,
) -> Result<std::path::PathBuf> {
    let published = results_only(out);
    let rows = if published {
        read_rows(out)?
    } else {
        aggregate::collect(out, plans)?
    };
    if !published {
        let mut jsonl = String::new();
        for r in &rows {
            jsonl.push_str(&serde_json::to_string(r)?);
            jsonl.push('\n');
        }
        write_atomic(&out.join("results.jsonl"), jsonl.as_bytes())?;
    }
    let summaries = aggregate::summarize(spec, &rows)?;
    let labels = labels(spec);
    let plots = out.join("plots");
    std::fs::create_dir_all(&plots)?;
    let mut md = String::new();
    let failed = failures(out, plans)?;
    let lead = lead(
        spec,
        &summaries,
        &aggregate::untrained(spec, &rows),
        &labels,
    );
    header(&mut md, spec, out, plans, info, failed.len(), &lead)?;
    let _ = writeln!(
        md,
        "## Success rates (the auxiliary-task paper's convention)\n"
    );
    let _ = writeln!(
        md,
        "Each entry: the mean over training seeds of the mean success rate of the last {} checkpoints, each evaluated on {} scenarios. **Bold**: best in its column. ▲ / ▼: better / worse than the baseline by more than the noise (the {:.0} % paired-bootstrap interval of the difference excludes zero); unmarked differences are inside it.\n",
        spec.eval.last_checkpoints,
        spec.eval.scenarios,
        100.0 * spec.stats.confidence
    );
    if spec.settings.len() > 1 {
        let _ = writeln!(
            md,
            "### Averaged over the {} settings (Table IV)\n",
            spec.settings.len()
        );
        md.push_str(&average_table(spec, &summaries, &labels));
    }
    let ctx = Ctx {
        spec,
        summaries: &summaries,
        labels: &labels,
        plots: &plots,
    };
    let weights = if labels.values().any(|l| l.starts_with('+')) {
        " (w = 0.2 unless otherwise specified)"
    } else {
        ""
    };
    for s in &spec.settings {
        let caption = s.caption();
        let _ = writeln!(md, "### {caption}{weights}\n");
        md.push_str(&ctx.table(&s.name, Metric::Success, false));
        let _ = writeln!(
            md,
            "\nWith {:.0} % intervals ({}):\n",
            100.0 * spec.stats.confidence,
            interval_name(spec)
        );
        md.push_str(&ctx.table(&s.name, Metric::Success, true));
        let title = format!("{caption}: success vs demonstrations");
        let chart = ctx.curves(&s.name, Metric::Success, &title, "success rate");
        ctx.plot(&mut md, &chart, &format!("sample_efficiency_{}", s.name))?;
    }
    let _ = writeln!(md, "## Mean max reward\n");
    let _ = writeln!(
        md,
        "The reward of the task{}, the highest reached in each episode, averaged like the success rates; it separates policies that all fail the success threshold.\n",
        task_terms(spec).1
    );
    for s in &spec.settings {
        let caption = s.caption();
        let _ = writeln!(md, "### {caption}\n");
        md.push_str(&ctx.table(&s.name, Metric::Reward, true));
        let title = format!("{caption}: mean max reward vs demonstrations");
        let chart = ctx.curves(&s.name, Metric::Reward, &title, "mean max reward");
        ctx.plot(&mut md, &chart, &format!("reward_{}", s.name))?;
    }
    let _ = writeln!(md, "## Diffusion Policy's convention\n");
    let _ = writeln!(
        md,
        "max / average of the success rate over the last {} checkpoints, each the mean over training seeds.\n",
        spec.eval.last_checkpoints
    );
    for s in &spec.settings {
        let _ = writeln!(md, "### {}\n", s.caption());
        md.push_str(&dp_table(spec, &summaries, &labels, &s.name));
        md.push('\n');
    }
    weights_section(&mut md, &ctx)?;
    failures_section(&mut md, spec, &summaries, &labels);
    learning_section(&mut md, &ctx, out, plans)?;
    interference_section(&mut md, &ctx, out, plans)?;
    cells_section(&mut md, out, plans, &failed)?;
    let path = out.join("report.md");
    if !published {
        write_atomic(&path, md.as_bytes())?;
    }
    Ok(path)
}

fn interval_name(spec: &StudySpec) -> String {
    match spec.stats.interval {
        IntervalKind::Bootstrap => format!(
            "percentile bootstrap, {} resamples of training seeds and scenarios",
            spec.stats.resamples
        ),
        IntervalKind::Wilson => "Wilson score, n = seeds x scenarios".into(),
    }
}

/// Row labels by method name.
fn labels(spec: &StudySpec) -> BTreeMap<String, String> {
    spec.methods
        .iter()
        .map(|m| {
            let label = spec
                .run_config(&spec.settings[0], m, spec.demos[0], spec.seeds[0])
                .map(|c| spec.method_label(m, &c))
                .unwrap_or_else(|_| m.name.clone());
            (m.name.clone(), label)
        })
        .collect()
}

/// The machine writing the report: CPU, vector features, kernels chosen, cores.
fn machine() -> String {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{}; {cores} cores available", manirep_nn::cpu::report())
}

/// The distinct machines the cells trained on, from the comment that heads each run's
/// config.toml (a study resumed elsewhere lists each).
fn training_machines(out: &Path, plans: &[CellPlan]) -> Vec<String> {
    let mut seen: Vec<String> = Vec::new();
    for p in plans {
        let config = CellDir(cell_dir(out, p)).run().join("config.toml");
        let Ok(text) = std::fs::read_to_string(config) else {
            continue;
        };
        if let Some(m) = text.lines().next().and_then(|l| l.strip_prefix("# "))
            && !seen.iter().any(|s| s == m)
        {
            seen.push(m.to_string());
        }
    }
    seen
}

/// The report's first lines: what success and reward mean, and, where the study evaluated
/// the untrained policy, whether the trained baseline beats it.
fn lead(
    spec: &StudySpec,
    summaries: &[Summary],
    untrained: &[aggregate::Untrained],
    labels: &BTreeMap<String, String>,
) -> String {
    let mut md = String::new();
    let (success, reward) = task_terms(spec);
    let _ = writeln!(
        md,
        "**What the numbers mean.** *Success* is the share of episodes that reached the task's goal{success}. *Mean max reward* is the highest reward an episode reached, averaged over episodes{reward}; it shows progress long before success does. Each is averaged over the last {} checkpoints and the training seeds; intervals are {:.0} %.\n",
        spec.eval.last_checkpoints,
        100.0 * spec.stats.confidence
    );
    let base = aggregate::baseline(spec);
    let k = spec.demos_needed();
    for u in untrained {
        let (Some(ur), Some(tr)) = (
            u.values.get(&Metric::Reward),
            find(summaries, &u.setting, &base, k)
                .and_then(|s| s.values.get(&(Metric::Reward, ConventionKey::Mean))),
        ) else {
            continue;
        };
        let verdict = if tr.lo > ur.hi {
            format!(
                "the intervals do not overlap: **the trained policy learned** (+{:.2} mean max reward).",
                tr.value - ur.value
            )
        } else if tr.hi < ur.lo {
            "**the trained policy is worse than the untrained one**: training went wrong.".into()
        } else {
            "the intervals overlap: **at this budget the trained policy is not distinguishable from an untrained one**; it needs more training (docs/LEARNING.md).".into()
        };
        let _ = writeln!(
            md,
            "**Did training work?** On `{}`, the untrained policy (its initial weights, on the same scenarios) reaches a mean max reward of {:.3} [{:.3}, {:.3}]; {} trained on {k} demonstrations reaches {:.3} [{:.3}, {:.3}]: {verdict}\n",
            u.setting, ur.value, ur.lo, ur.hi, labels[&base], tr.value, tr.lo, tr.hi
        );
    }
    md
}

/// What success and reward are on the study's task, as parenthetical clauses (empty where
/// the settings mix tasks or the task has no description here).
fn task_terms(spec: &StudySpec) -> (&'static str, &'static str) {
    let all = |prefix: &str| spec.settings.iter().all(|s| s.task.starts_with(prefix));
    if all("pusht") {
        (
            " (PushT: the T block covers at least 95 % of its target)",
            " (PushT: the block's coverage of the target divided by 0.95, capped at 1; an untrained policy that only bumps the block gets about 0.15)",
        )
    } else if all("pickplace") {
        (
            " (pick-and-place: the block was picked up and let go with at least 95 % of its area inside the target region, and stayed there with the fingers open for 3 steps)",
            " (pick-and-place: the share of the block's area inside the target region, whether held or not; every block starts outside it, so a policy that never carries the block scores 0)",
        )
    } else {
        ("", "")
    }
}

fn header(
    md: &mut String,
    spec: &StudySpec,
    out: &Path,
    plans: &[CellPlan],
    info: &RunInfo,
    failed: usize,
    lead: &str,
) -> Result<()> {
    let _ = writeln!(md, "# Study `{}`\n", spec.name);
    md.push_str(lead);
    if !spec.description.is_empty() {
        let _ = writeln!(md, "{}\n", spec.description.trim());
    }
    let (mut cell_s, mut done) = (0.0, 0);
    for p in plans {
        if let Some(d) = CellDir(cell_dir(out, p)).read_done()? {
            cell_s += d.train_seconds + d.eval_seconds;
            done += 1;
        }
    }
    let settings: Vec<String> = spec
        .settings
        .iter()
        .map(|s| format!("`{}` ({})", s.name, s.task))
        .collect();
    let _ = writeln!(
        md,
        "- grid: {} settings x {} methods x demonstrations {:?} x training seeds {:?} = {} cells, {done} finished",
        spec.settings.len(),
        spec.methods.len(),
        spec.demos,
        spec.seeds,
        plans.len()
    );
    let _ = writeln!(md, "- settings: {}", settings.join(", "));
    let _ = writeln!(
        md,
        "- training: config `{}` plus overrides {:?}; each cell trains on the first k demonstrations of its setting's store",
        spec.config, spec.set
    );
    let _ = writeln!(
        md,
        "- evaluation: the last {} checkpoints (every {} steps) of each cell, {} scenarios each (seeds {}..{}), EMA weights{}",
        spec.eval.last_checkpoints,
        spec.eval.checkpoint_every,
        spec.eval.scenarios,
        spec.eval.first_seed,
        spec.eval.first_seed + spec.eval.scenarios as u64 - 1,
        spec.eval
            .sampler
            .as_ref()
            .map_or(String::new(), |s| format!(", sampler {s}"))
    );
    let _ = writeln!(
        md,
        "- intervals: {:.0} % {}",
        100.0 * spec.stats.confidence,
        interval_name(spec)
    );
    let _ = writeln!(md, "- machine: {}", machine());
    let trained = training_machines(out, plans);
    if !trained.is_empty() {
        let _ = writeln!(md, "- cells trained on: {}", trained.join("; and "));
    }
    let _ = writeln!(
        md,
        "- time: {} of cell work (training and evaluation, summed over finished cells); the last `manirep study` run took {} wall time, {} worker(s)",
        duration(cell_s),
        duration(info.seconds),
        spec.workers
    );
    let _ = writeln!(
        md,
        "- raw results: `results.jsonl` (one row per evaluated checkpoint, with per-scenario outcomes)\n"
    );
    if failed > 0 {
        let _ = writeln!(
            md,
            "**{failed} cells failed** (listed at the end with their errors); the tables leave them out. Rerunning `manirep study` retries them.\n"
        );
    }
    Ok(())
}

fn find<'a>(s: &'a [Summary], setting: &str, method: &str, demos: usize) -> Option<&'a Summary> {
    s.iter()
        .find(|x| x.setting == setting && x.method == method && x.demos == demos)
}

fn marker(e: &Estimate) -> &'static str {
    match e.vs_baseline {
        Some(d) if d.significant && d.delta > 0.0 => " ▲",
        Some(d) if d.significant && d.delta < 0.0 => " ▼",
        _ => "",
    }
}

/// Column maxima, for bold.
fn best(values: &[Vec<Option<f64>>], col: usize) -> Option<f64> {
    values
        .iter()
        .filter_map(|r| r[col])
        .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))))
}

fn bold_if(text: String, v: f64, best: Option<f64>) -> String {
    if best.is_some_and(|b| (v - b).abs() < 1e-9) {
        format!("**{text}**")
    } else {
        text
    }
}

fn table_header(spec: &StudySpec) -> String {
    let mut t = String::from("| Demo Quantity |");
    for k in &spec.demos {
        let _ = write!(t, " {k} |");
    }
    t.push_str("\n|---|");
    t.push_str(&"---|".repeat(spec.demos.len()));
    t.push('\n');
    t
}

impl Ctx<'_> {
    /// A per-setting table of `metric` in seed 000's convention.
    fn table(&self, setting: &str, metric: Metric, intervals: bool) -> String {
        let (spec, s, labels, ck) = (self.spec, self.summaries, self.labels, ConventionKey::Mean);
        let ests: Vec<Vec<Option<Estimate>>> = spec
            .methods
            .iter()
            .map(|m| {
                spec.demos
                    .iter()
                    .map(|&k| {
                        find(s, setting, &m.name, k)
                            .and_then(|x| x.values.get(&(metric, ck)).copied())
                    })
                    .collect()
            })
            .collect();
        let values: Vec<Vec<Option<f64>>> = ests
            .iter()
            .map(|r| r.iter().map(|e| e.map(|e| e.value)).collect())
            .collect();
        let mut t = table_header(spec);
        for (m, row) in spec.methods.iter().zip(&ests) {
            let _ = write!(t, "| {} |", labels[&m.name]);
            for (c, e) in row.iter().enumerate() {
                let cell = match e {
                    None => "-".to_string(),
                    Some(e) => {
                        let mut x = bold_if(format!("{:.3}", e.value), e.value, best(&values, c));
                        if intervals {
                            let _ = write!(x, " [{:.3}, {:.3}]", e.lo, e.hi);
                        }
                        x.push_str(marker(e));
                        x
                    }
                };
                let _ = write!(t, " {cell} |");
            }
            t.push('\n');
        }
        t
    }

    /// A curve per method of `metric` against the demonstration count.
    fn curves(&self, setting: &str, metric: Metric, title: &str, y_label: &str) -> Chart {
        let series = self
            .spec
            .methods
            .iter()
            .map(|m| self.series(setting, &m.name, &self.labels[&m.name], metric))
            .collect();
        self.demo_chart(title, y_label, series)
    }

    fn demo_chart(&self, title: &str, y_label: &str, series: Vec<Series>) -> Chart {
        Chart {
            title: title.into(),
            x_label: "demonstrations".into(),
            y_label: y_label.into(),
            series,
            y_range: Some((0.0, 1.0)),
            x_ticks: Some(self.spec.demos.iter().map(|&k| k as f64).collect()),
        }
    }

    fn series(&self, setting: &str, method: &str, label: &str, metric: Metric) -> Series {
        Series {
            label: label.to_string(),
            points: self
                .spec
                .demos
                .iter()
                .filter_map(|&k| {
                    let e = find(self.summaries, setting, method, k)?
                        .values
                        .get(&(metric, ConventionKey::Mean))?;
                    Some(Point {
                        x: k as f64,
                        y: e.value,
                        interval: Some((e.lo, e.hi)),
                    })
                })
                .collect(),
            ..Default::default()
        }
    }

    /// Write `plots/<name>.{png,svg}` and link them from the report.
    fn plot(&self, md: &mut String, chart: &Chart, name: &str) -> Result<()> {
        chart.write(&self.plots.join(name))?;
        let _ = writeln!(
            md,
            "\n![{name}](plots/{name}.png) ([SVG](plots/{name}.svg))\n"
        );
        Ok(())
    }
}

fn dp_table(
    spec: &StudySpec,
    s: &[Summary],
    labels: &BTreeMap<String, String>,
    setting: &str,
) -> String {
    let mut t = table_header(spec);
    for m in &spec.methods {
        let _ = write!(t, "| {} |", labels[&m.name]);
        for &k in &spec.demos {
            let cell = find(s, setting, &m.name, k).map_or("-".to_string(), |x| {
                let v = |ck| x.values[&(Metric::Success, ck)].value;
                format!(
                    "{:.3} / {:.3}",
                    v(ConventionKey::Max),
                    v(ConventionKey::Mean)
                )
            });
            let _ = write!(t, " {cell} |");
        }
        t.push('\n');
    }
    t
}

fn average_table(spec: &StudySpec, s: &[Summary], labels: &BTreeMap<String, String>) -> String {
    let values: Vec<Vec<Option<f64>>> = spec
        .methods
        .iter()
        .map(|m| {
            spec.demos
                .iter()
                .map(|&k| {
                    let v: Vec<f64> = spec
                        .settings
                        .iter()
                        .filter_map(|st| find(s, &st.name, &m.name, k))
                        .map(|x| x.values[&(Metric::Success, ConventionKey::Mean)].value)
                        .collect();
                    (v.len() == spec.settings.len()).then(|| v.iter().sum::<f64>() / v.len() as f64)
                })
                .collect()
        })
        .collect();
    let mut t = table_header(spec);
    for (m, row) in spec.methods.iter().zip(&values) {
        let _ = write!(t, "| {} |", labels[&m.name]);
        for (c, v) in row.iter().enumerate() {
            let cell = v.map_or("-".into(), |v| {
                bold_if(format!("{v:.3}"), v, best(&values, c))
            });
            let _ = write!(t, " {cell} |");
        }
        t.push('\n');
    }
    t.push('\n');
    t
}

/// Fig. 21: methods that share their auxiliary tasks but not their weight.
fn weights_section(md: &mut String, ctx: &Ctx) -> Result<()> {
    let spec = ctx.spec;
    let mut groups: BTreeMap<String, Vec<(f64, String)>> = BTreeMap::new();
    for m in &spec.methods {
        if let Ok(c) = spec.run_config(&spec.settings[0], m, spec.demos[0], spec.seeds[0])
            && !c.aux.tasks.is_empty()
        {
            let key: Vec<&str> = c.aux.tasks.iter().map(|t| t.name()).collect();
            groups
                .entry(key.join("+"))
                .or_default()
                .push((c.aux.weight, m.name.clone()));
        }
    }
    groups.retain(|_, v| {
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        v.windows(2).any(|w| w[0].0 != w[1].0)
    });
    if groups.is_empty() {
        return Ok(());
    }
    let _ = writeln!(md, "## Auxiliary loss weight (Fig. 21)\n");
    let base = aggregate::baseline(spec);
    for st in &spec.settings {
        for (tasks, members) in &groups {
            let mut series = vec![ctx.series(&st.name, &base, &ctx.labels[&base], Metric::Success)];
            for (w, name) in members {
                series.push(ctx.series(&st.name, name, &format!("w = {w}"), Metric::Success));
            }
            let name = format!("loss_weight_{}_{}", st.name, tasks.replace('+', "-"));
            let title = format!("{}: +{tasks} by loss weight", st.name);
            ctx.plot(md, &ctx.demo_chart(&title, "success rate", series), &name)?;
        }
    }
    Ok(())
}

/// Table VI: failure modes per method and demonstration count.
fn failures_section(
    md: &mut String,
    spec: &StudySpec,
    s: &[Summary],
    labels: &BTreeMap<String, String>,
) {
    let _ = writeln!(md, "## Failure modes (Table VI)\n");
    for st in &spec.settings {
        let cols: Vec<&Summary> = spec
            .methods
            .iter()
            .flat_map(|m| {
                spec.demos
                    .iter()
                    .filter_map(|&k| find(s, &st.name, &m.name, k))
            })
            .collect();
        if cols.is_empty() {
            continue;
        }
        let mut modes: Vec<String> = cols
            .iter()
            .flat_map(|c| c.failures.keys().cloned())
            .collect();
        modes.sort();
        modes.dedup();
        let _ = writeln!(md, "### {}\n", st.name);
        let _ = writeln!(
            md,
            "Failed episodes by cause, counted over every evaluated checkpoint and seed (episodes per column in the last row); the categories and their thresholds are in the task's classifier (PushT: `crates/sim/src/pusht/failure.rs`; pick-and-place: `classify` in `crates/sim/src/pickplace.rs`).\n"
        );
        let mut t = String::from("| failure mode |");
        for c in &cols {
            let _ = write!(t, " {} ({}) |", labels[&c.method], c.demos);
        }
        t.push_str("\n|---|");
        t.push_str(&"---|".repeat(cols.len()));
        t.push('\n');
        for mode in &modes {
            let _ = write!(t, "| {} |", mode_label(mode));
            for c in &cols {
                let _ = write!(t, " {} |", c.failures.get(mode).copied().unwrap_or(0));
            }
            t.push('\n');
        }
        t.push_str("| episodes |");
        for c in &cols {
            let _ = write!(t, " {} |", c.episodes);
        }
        t.push('\n');
        md.push_str(&t);
        md.push('\n');
    }
}

fn mode_label(name: &str) -> String {
    use manirep_sim::FailureMode as F;
    [
        F::GripperStuck,
        F::ExecutionStalling,
        F::OffTarget,
        F::BlindExecution,
        F::ObjectDrop,
        F::NeverTouched,
        F::WrongOrientation,
        F::Unclassified,
    ]
    .iter()
    .find(|f| f.name() == name)
    .map_or(name.to_string(), |f| f.label().to_string())
}

/// Gradient interference: cosine between the action and auxiliary gradients on the encoders
/// over training, per method (mean over seeds), at the largest demonstration count.
/// A training-metrics column of every seed's run of one cell, by step.
type ByStep<T = f64> = BTreeMap<usize, Vec<T>>;

/// `column` of the metrics rows of the runs of (`setting`, `method`, `demos`), all seeds, by step.
fn metric_by_step<T>(
    out: &Path,
    plans: &[CellPlan],
    (setting, method, demos): (&str, &str, usize),
    column: impl Fn(&manirep_policy::train::MetricsRow) -> Option<T>,
) -> Result<ByStep<T>> {
    let mut by_step = ByStep::new();
    for p in plans
        .iter()
        .filter(|p| p.setting == setting && p.method == method && p.demos == demos)
    {
        let run = CellDir(cell_dir(out, p)).run();
        if !run.join("metrics.jsonl").exists() {
            continue;
        }
        for r in manirep_policy::train::metrics(&run)? {
            if let Some(v) = column(&r) {
                by_step.entry(r.step).or_default().push(v);
            }
        }
    }
    Ok(by_step)
}

/// The mean over seeds at each step, with the seeds' range as the interval when there are two
/// or more.
fn step_series(label: &str, by_step: &ByStep) -> Series {
    let points = by_step
        .iter()
        .map(|(&step, v)| {
            let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            Point {
                x: step as f64,
                y: v.iter().sum::<f64>() / v.len() as f64,
                interval: (v.len() > 1).then_some((lo, hi)),
            }
        })
        .collect();
    Series {
        label: label.to_string(),
        points,
        ..Default::default()
    }
}

fn step_chart(title: String, y_label: &str, series: Vec<Series>) -> Chart {
    Chart {
        title,
        x_label: "training step".into(),
        y_label: y_label.into(),
        series,
        y_range: None,
        x_ticks: None,
    }
}

/// The held-out signals of every checkpoint (validation loss, open-loop action error): a
/// table of the last checkpoint's per cell, and curves against the step at the largest
/// demonstration count.
fn learning_section(md: &mut String, ctx: &Ctx, out: &Path, plans: &[CellPlan]) -> Result<()> {
    let (spec, labels) = (ctx.spec, ctx.labels);
    let k_max = spec.demos_needed();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let mut wrote = false;
    for st in &spec.settings {
        let mut rows_md = String::new();
        let (mut loss_lines, mut action_lines) = (Vec::new(), Vec::new());
        for m in &spec.methods {
            for &k in &spec.demos {
                // One read of the cell's metrics: (validation loss, action error) by step.
                let pairs = metric_by_step(out, plans, (&st.name, &m.name, k), |r| {
                    r.val.map(|v| [v.val_loss, v.val_action_mse])
                })?;
                let split = |i: usize| -> ByStep {
                    pairs
                        .iter()
                        .map(|(&s, v)| (s, v.iter().map(|p| p[i]).collect()))
                        .collect()
                };
                let (loss, action) = (split(0), split(1));
                let (Some((step, l)), Some((_, a))) =
                    (loss.last_key_value(), action.last_key_value())
                else {
                    continue;
                };
                let label = &labels[&m.name];
                let _ = writeln!(
                    rows_md,
                    "| {label} | {k} | {step} | {:.4} | {:.4} |",
                    mean(l),
                    mean(a)
                );
                if k == k_max {
                    loss_lines.push(step_series(label, &loss));
                    action_lines.push(step_series(label, &action));
                }
            }
        }
        if rows_md.is_empty() {
            continue;
        }
        section_once(
            md,
            &mut wrote,
            "Learning signals",
            "Scored at every checkpoint on the held-out demonstrations, with the EMA weights, without rollouts: the validation loss (the training objective, on fixed noise and diffusion steps, so checkpoints and runs compare) and the open-loop action error (MSE of the sampled action chunk against the demonstration's over the prediction horizon, actions normalised to [-1, 1]). Lower is better; means over training seeds, bars their range.\n",
        );
        let _ = writeln!(
            md,
            "| method | demonstrations | step | validation loss | action error |\n|---|---|---|---|---|\n{rows_md}"
        );
        for (name, series, y_label) in [
            ("val_loss", loss_lines, "validation loss"),
            ("action_error", action_lines, "open-loop action MSE"),
        ] {
            let title = format!("{}: {y_label}, {k_max} demonstrations", st.name);
            let name = format!("{name}_{}", st.name);
            ctx.plot(md, &step_chart(title, y_label, series), &name)?;
        }
    }
    Ok(())
}

/// A section's heading and introduction, before its first table only.
fn section_once(md: &mut String, wrote: &mut bool, heading: &str, intro: &str) {
    if !*wrote {
        let _ = writeln!(md, "## {heading}\n\n{intro}");
        *wrote = true;
    }
}

fn interference_section(md: &mut String, ctx: &Ctx, out: &Path, plans: &[CellPlan]) -> Result<()> {
    let (spec, labels) = (ctx.spec, ctx.labels);
    let k = spec.demos_needed();
    let mut wrote = false;
    for st in &spec.settings {
        let mut series = Vec::new();
        let mut rows_md = String::new();
        for m in &spec.methods {
            let by_step = metric_by_step(out, plans, (&st.name, &m.name, k), |r| r.grad_cos)?;
            if by_step.is_empty() {
                continue;
            }
            let all: Vec<f64> = by_step.values().flatten().copied().collect();
            let neg = all.iter().filter(|c| **c < 0.0).count();
            let _ = writeln!(
                rows_md,
                "| {} | {} | {:.3} | {:.0} % |",
                labels[&m.name],
                all.len(),
                all.iter().sum::<f64>() / all.len() as f64,
                100.0 * neg as f64 / all.len() as f64
            );
            let mut line = step_series(&labels[&m.name], &by_step);
            line.points.iter_mut().for_each(|p| p.interval = None);
            series.push(line);
        }
        if series.is_empty() {
            continue;
        }
        let intro = format!(
            "Cosine between the gradients of L_action and of w * L_aux on the shared encoders, logged during training (`aux.interference_every`), mean over seeds, {k} demonstrations. Negative: the auxiliary task pulls the encoder against the policy.\n"
        );
        section_once(md, &mut wrote, "Gradient interference", &intro);
        let name = format!("interference_{}", st.name);
        let _ = writeln!(
            md,
            "| method | measurements | mean cosine | negative |\n|---|---|---|---|\n{rows_md}"
        );
        let title = format!("{}: gradient cosine (action vs auxiliary)", st.name);
        ctx.plot(md, &step_chart(title, "cosine", series), &name)?;
    }
    Ok(())
}

fn cells_section(
    md: &mut String,
    out: &Path,
    plans: &[CellPlan],
    failed: &[CellFailure],
) -> Result<()> {
    let _ = writeln!(md, "## Cells\n");
    let _ = writeln!(
        md,
        "| cell | status | training | evaluation | median step | checkpoints evaluated |\n|---|---|---|---|---|---|"
    );
    for p in plans {
        let cell = CellDir(cell_dir(out, p));
        match (cell.read_done()?, failed.iter().find(|f| f.cell == p.id())) {
            (Some(d), _) => {
                let _ = writeln!(
                    md,
                    "| {} | done | {} | {} | {:.0} ms | {:?} |",
                    p.id(),
                    duration(d.train_seconds),
                    duration(d.eval_seconds),
                    d.median_step_ms,
                    d.evaluated
                );
            }
            (None, Some(f)) => {
                let _ = writeln!(
                    md,
                    "| {} | **failed**: {} | | | | |",
                    p.id(),
                    f.error.replace('|', "\\|")
                );
            }
            (None, None) => {
                let _ = writeln!(md, "| {} | not finished | | | | |", p.id());
            }
        }
    }
    md.push('\n');
    Ok(())
}

/// Rows of `results.jsonl`.
pub fn read_rows(out: &Path) -> Result<Vec<CheckpointRow>> {
    let path = out.join("results.jsonl");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| format!("{}: line {}", path.display(), i + 1))
        })
        .collect()
}
