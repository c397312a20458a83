//! A diagnostics study's results, rebuilt from its job outputs: `results.jsonl` (one row per
//! rollout), `encoders.jsonl` (one row per encoder: probe scores and policy outcomes, the
//! table `manirep frozen correlate` reads), `correlations.json`, the figures and `report.md`.

use super::jobs::{Layout, head_name};
use super::run::log_path;
use super::spec::{DiagnosticsSpec, DownstreamSpec, Head, Source};
use crate::aggregate::CheckpointRow;
use crate::correlation::{ColumnAssociation, associate_columns, fit_line, markdown};
use anyhow::{Context, Result};
use manirep_viz::{Chart, Point, Series, Style};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One rollout of one head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    /// Encoder name.
    pub encoder: String,
    /// `bc` or `iql`.
    pub head: String,
    /// Training demonstrations.
    pub demos: usize,
    /// Head seed.
    pub seed: u64,
    /// Rollout task.
    pub task: String,
    /// Whether the task is one of the study's out-of-distribution tasks.
    pub ood: bool,
    /// Episodes.
    pub episodes: usize,
    /// Success rate.
    pub success: f64,
    /// Mean over episodes of the episode's maximum reward (PushT: coverage).
    pub coverage: f64,
    /// Its standard deviation over the episodes.
    pub coverage_sd: f64,
}

/// The rollouts of the study that exist so far.
pub fn rollouts(spec: &DiagnosticsSpec, l: &Layout) -> Result<Vec<Rollout>> {
    let mut out = Vec::new();
    for e in &spec.encoders {
        for m in &spec.methods {
            for &k in m.demos(spec) {
                for &seed in m.seeds(spec) {
                    let head = head_name(m.head, k, seed);
                    for task in spec.tasks() {
                        let path = l.eval(&e.name, &head, task).join("results.jsonl");
                        if !path.exists() {
                            continue;
                        }
                        let results = manirep_eval::read_results(&path)?;
                        let (success, coverage) = manirep_eval::summarize(&results);
                        let var = results
                            .iter()
                            .map(|r| (r.max_reward as f64 - coverage).powi(2))
                            .sum::<f64>()
                            / (results.len().max(2) - 1) as f64;
                        out.push(Rollout {
                            encoder: e.name.clone(),
                            head: m.head.name().into(),
                            demos: k,
                            seed,
                            task: task.into(),
                            ood: task != spec.task,
                            episodes: results.len(),
                            success,
                            coverage,
                            coverage_sd: var.sqrt(),
                        });
                    }
                }
            }
        }
    }
    Ok(out)
}

/// Each episode's maximum reward of one rollout, by scenario seed (None: not rolled out).
fn episode_rewards(l: &Layout, enc: &str, head: &str, task: &str) -> Result<Option<Vec<f64>>> {
    let path = l.eval(enc, head, task).join("results.jsonl");
    if !path.exists() {
        return Ok(None);
    }
    let mut r = manirep_eval::read_results(&path)?;
    r.sort_by_key(|e| e.seed);
    Ok(Some(r.iter().map(|e| e.max_reward as f64).collect()))
}

/// Each encoder's coverage minus the random baseline's (the study's first `init` encoder) on
/// the same scenarios, per head at its largest demonstration count in distribution, with the
/// paired bootstrap's 95 % interval over seeds and scenarios.
fn paired_table(spec: &DiagnosticsSpec, l: &Layout) -> Result<String> {
    let Some(base) = spec.encoders.iter().find(|e| e.from == Source::Init) else {
        return Ok(String::new());
    };
    let mut md = format!(
        "\n## Against {} on the same scenarios\n\nEach encoder's mean max coverage minus {}'s, in distribution at each head's largest demonstration count: the paired bootstrap over seeds and the shared scenarios (2,000 resamples, 95 %); * where the interval excludes 0.\n\n| encoder |{}\n| --- |{}\n",
        base.caption(),
        base.caption(),
        spec.methods
            .iter()
            .map(|m| format!(" {} |", m.head.name().to_uppercase()))
            .collect::<String>(),
        " --- |".repeat(spec.methods.len())
    );
    let group = |enc: &str, m: &super::spec::MethodSpec| -> Result<Option<crate::stats::Group>> {
        let k = *m.demos(spec).iter().max().unwrap();
        let mut g = Vec::new();
        for &seed in m.seeds(spec) {
            match episode_rewards(l, enc, &head_name(m.head, k, seed), &spec.task)? {
                Some(v) => g.push(vec![v]),
                None => return Ok(None),
            }
        }
        Ok(Some(g))
    };
    for e in spec.encoders.iter().filter(|e| e.name != base.name) {
        let mut line = format!("| {} |", e.caption());
        for m in &spec.methods {
            let cell = match (group(&e.name, m)?, group(&base.name, m)?) {
                (Some(a), Some(b)) => {
                    match crate::stats::difference(
                        &a,
                        &b,
                        crate::stats::Convention::MeanOfLast,
                        2000,
                        0.95,
                        0,
                    ) {
                        Ok(d) => format!(
                            " {:+.3} [{:+.3}, {:+.3}]{} |",
                            d.delta,
                            d.lo,
                            d.hi,
                            if d.significant { " *" } else { "" }
                        ),
                        Err(_) => " - |".into(),
                    }
                }
                _ => " - |".into(),
            };
            line.push_str(&cell);
        }
        let _ = writeln!(md, "{line}");
    }
    Ok(md)
}

/// Seed 001's perceptual tasks held out, per fine-tuned encoder, beside the trivial
/// predictions (`scores.json` of each `manirep finetune` run): the ablation of Table 3 when the
/// study fine-tunes with the time tasks, the spatial task and both.
fn finetune_table(spec: &DiagnosticsSpec, l: &Layout) -> Result<String> {
    let tuned: Vec<_> = spec
        .encoders
        .iter()
        .filter(|e| e.from == Source::Finetune)
        .collect();
    if tuned.is_empty() {
        return Ok(String::new());
    }
    let mut md = String::from(
        "\n## Fine-tuning: the perceptual tasks held out (seed 001 Table 3)\n\nOn clips of the held-out episodes (half with a state change): state-change accuracy, PNR frame error (clip frames), AP at IoU 0.5 of the hand and the object; in brackets the trivial prediction's (majority class, uniform distribution, the training frames' mean box).\n\n| encoder | tasks | state change | PNR error | hand AP50 | object AP50 | mAP50 |\n| --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for e in tuned {
        let path = l.finetune_run(&e.name).join("scores.json");
        let Ok(text) = std::fs::read_to_string(&path) else {
            let _ = writeln!(md, "| {} | - | - | - | - | - | - |", e.caption());
            continue;
        };
        let v: Value =
            serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))?;
        let cell = |k: &str| {
            let (a, b) = (v["held_out"][k].as_f64(), v["baselines"][k].as_f64());
            match (a, b) {
                (Some(a), Some(b)) => format!("{a:.3} ({b:.3})"),
                _ => "-".into(),
            }
        };
        let tasks = match (
            v["held_out"]["state_change_accuracy"].is_null(),
            v["held_out"]["map50"].is_null(),
        ) {
            (false, false) => "all three",
            (false, true) => "time (OSCC, PNR)",
            (true, false) => "space (SCOD)",
            (true, true) => "-",
        };
        let _ = writeln!(
            md,
            "| {} | {tasks} | {} | {} | {} | {} | {} |",
            e.caption(),
            cell("state_change_accuracy"),
            cell("pnr_frame_error"),
            cell("ap50_hand"),
            cell("ap50_object"),
            cell("map50")
        );
    }
    Ok(md)
}

fn read_lines(path: &Path) -> Result<Vec<Value>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{} line {}: not JSON", path.display(), i + 1))
        })
        .collect()
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let v: Vec<f64> = v.collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// The outcome columns of a head: in-distribution coverage and success at its largest
/// demonstration count (mean over seeds), coverage out of distribution, and the offline
/// outcome, its validation loss on held-out demonstrations.
fn outcome_columns(spec: &DiagnosticsSpec, h: Head) -> Vec<String> {
    let n = h.name();
    let mut v = vec![format!("{n}_coverage"), format!("{n}_success")];
    if !spec.ood.is_empty() {
        v.push(format!("{n}_ood_coverage"));
    }
    v.push(format!("{n}_val_loss"));
    v
}

/// Every outcome column: each head's, then each downstream study's.
fn all_outcomes(spec: &DiagnosticsSpec) -> Vec<String> {
    spec.methods
        .iter()
        .flat_map(|m| outcome_columns(spec, m.head))
        .chain(spec.downstream.iter().flat_map(DownstreamSpec::columns))
        .collect()
}

/// One encoder's outcome in a downstream study: means over the evaluated checkpoints of its
/// finished cells at that study's largest demonstration count.
#[derive(Clone, Debug, PartialEq)]
pub struct DownstreamOutcome {
    /// Mean success rate.
    pub success: f64,
    /// Mean of the mean max reward.
    pub coverage: f64,
    /// Evaluated checkpoints averaged.
    pub checkpoints: usize,
    /// Training seeds among them.
    pub seeds: usize,
    /// The demonstration count.
    pub demos: usize,
}

/// Per method (named after an encoder) of a downstream study's `results.jsonl`; None while
/// that study has none.
pub fn downstream_outcomes(
    d: &DownstreamSpec,
) -> Result<Option<BTreeMap<String, DownstreamOutcome>>> {
    let path = d.study.join("results.jsonl");
    if !path.exists() {
        return Ok(None);
    }
    let rows = read_lines(&path)?
        .into_iter()
        .enumerate()
        .map(|(i, v)| {
            serde_json::from_value(v).with_context(|| {
                format!(
                    "{} row {}: not a study's checkpoint row",
                    path.display(),
                    i + 1
                )
            })
        })
        .collect::<Result<Vec<CheckpointRow>>>()?;
    fold_downstream(d, &rows)
        .map(Some)
        .with_context(|| format!("downstream '{}' ({})", d.name, path.display()))
}

/// The per-method means of [`downstream_outcomes`] over rows of `d`'s setting.
pub fn fold_downstream(
    d: &DownstreamSpec,
    rows: &[CheckpointRow],
) -> Result<BTreeMap<String, DownstreamOutcome>> {
    let settings: BTreeSet<&str> = rows.iter().map(|r| r.setting.as_str()).collect();
    let setting = match &d.setting {
        Some(s) if settings.contains(s.as_str()) => s.as_str(),
        Some(s) => anyhow::bail!(
            "setting = '{s}' is not one of the study's ({})",
            settings.into_iter().collect::<Vec<_>>().join(", ")
        ),
        None if settings.len() > 1 => anyhow::bail!(
            "the study has settings {}: name one with setting = \"...\"",
            settings.into_iter().collect::<Vec<_>>().join(", ")
        ),
        None => settings.first().copied().unwrap_or_default(),
    };
    let done: Vec<&CheckpointRow> = rows
        .iter()
        .filter(|r| r.cell_done && r.setting == setting)
        .collect();
    let Some(demos) = done.iter().map(|r| r.demos).max() else {
        return Ok(BTreeMap::new());
    };
    let mut by: BTreeMap<String, Vec<&CheckpointRow>> = BTreeMap::new();
    for r in done.into_iter().filter(|r| r.demos == demos) {
        by.entry(r.method.clone()).or_default().push(r);
    }
    Ok(by
        .into_iter()
        .map(|(method, v)| {
            let n = v.len() as f64;
            let outcome = DownstreamOutcome {
                success: v.iter().map(|r| r.success_rate).sum::<f64>() / n,
                coverage: v.iter().map(|r| r.mean_max_reward).sum::<f64>() / n,
                checkpoints: v.len(),
                seeds: v.iter().map(|r| r.seed).collect::<BTreeSet<_>>().len(),
                demos,
            };
            (method, outcome)
        })
        .collect())
}

/// Adds each downstream study's columns to the encoder rows; returns the report's section
/// on them.
fn join_downstream(spec: &DiagnosticsSpec, rows: &mut [Value]) -> Result<String> {
    if spec.downstream.is_empty() {
        return Ok(String::new());
    }
    let mut md = String::from(
        "\n## Downstream policies\n\nPolicies another study trained on these encoders (its methods named after them), at that study's largest demonstration count: mean over its training seeds and their evaluated checkpoints. These columns are correlated with the probes below like the heads' outcomes.\n",
    );
    for d in &spec.downstream {
        let [success, coverage] = d.columns();
        let Some(outcomes) = downstream_outcomes(d)? else {
            let _ = writeln!(
                md,
                "\n{}: `{}` has no results.jsonl yet: run that study, then `manirep report` this one.",
                d.caption(),
                d.study.display()
            );
            continue;
        };
        let _ = writeln!(
            md,
            "\n{} (`{}`):\n\n| encoder | demonstrations | seeds | checkpoints | success | mean max reward |\n| --- | --- | --- | --- | --- | --- |",
            d.caption(),
            d.study.display()
        );
        for (e, row) in spec.encoders.iter().zip(rows.iter_mut()) {
            let Some(o) = outcomes.get(&e.name) else {
                let _ = writeln!(md, "| {} | - | - | - | - | - |", e.caption());
                continue;
            };
            row[&success] = o.success.into();
            row[&coverage] = o.coverage.into();
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {:.3} | {:.3} |",
                e.caption(),
                o.demos,
                o.seeds,
                o.checkpoints,
                o.success,
                o.coverage
            );
        }
    }
    Ok(md)
}

/// One row per encoder: every probe score and every policy outcome.
pub fn encoder_table(spec: &DiagnosticsSpec, l: &Layout, rolls: &[Rollout]) -> Result<Vec<Value>> {
    let mut rows = Vec::new();
    for e in &spec.encoders {
        let mut r = Map::new();
        r.insert("encoder".into(), e.name.clone().into());
        for p in read_lines(&l.keypoints(&e.name))? {
            if let (Some(t), Some(v)) = (p["target"].as_str(), p["log_val_loss"].as_f64()) {
                r.insert(format!("probe_{t}"), v.into());
            }
        }
        for p in read_lines(&l.recon(&e.name))? {
            let o = p["offset"].as_u64().unwrap_or_default();
            for k in ["pixel_mse", "edge_mse", "edge_ssim"] {
                if let Some(v) = p[k].as_f64() {
                    r.insert(format!("recon{o}_{k}"), v.into());
                }
            }
        }
        for method in &spec.probes.modality {
            if let Some(v) = read_lines(&l.modality(&e.name, method))?
                .first()
                .and_then(|p| p["mean_modes"].as_f64())
            {
                r.insert(format!("modes_{}", method.replace('-', "_")), v.into());
            }
        }
        for m in &spec.methods {
            let n = m.head.name();
            let k = *m.demos(spec).iter().max().unwrap();
            let at = |ood: bool| {
                rolls
                    .iter()
                    .filter(move |x| x.encoder == e.name && x.head == n && x.demos == k)
                    .filter(move |x| x.ood == ood)
            };
            if let Some(v) = mean(at(false).map(|x| x.coverage)) {
                r.insert(format!("{n}_coverage"), v.into());
            }
            if let Some(v) = mean(at(false).map(|x| x.success)) {
                r.insert(format!("{n}_success"), v.into());
            }
            if let Some(v) = mean(at(true).map(|x| x.coverage)) {
                r.insert(format!("{n}_ood_coverage"), v.into());
            }
            let losses = m.seeds(spec).iter().filter_map(|&s| {
                let path = l.head_summary(&e.name, &head_name(m.head, k, s));
                read_lines(&path).ok()?.first()?["val_loss"].as_f64()
            });
            if let Some(v) = mean(losses) {
                r.insert(format!("{n}_val_loss"), v.into());
            }
        }
        rows.push(Value::Object(r));
    }
    Ok(rows)
}

/// Whether column `col` takes one value for every encoder that has it (nothing to correlate).
fn constant(rows: &[Value], col: &str) -> bool {
    let v: Vec<f64> = rows.iter().filter_map(|r| r[col].as_f64()).collect();
    v.windows(2).all(|w| w[0] == w[1])
}

/// Every probe score against every policy outcome that varies across encoders.
fn correlations(spec: &DiagnosticsSpec, rows: &[Value]) -> Vec<ColumnAssociation> {
    let mut out = Vec::new();
    for outcome in all_outcomes(spec) {
        if constant(rows, &outcome) {
            continue;
        }
        if let Ok(cols) = associate_columns(rows, &outcome) {
            out.extend(
                cols.into_iter()
                    .filter(|c| c.score.starts_with("probe_") || c.score.starts_with("recon")),
            );
        }
    }
    out
}

fn value(rows: &[Value], enc: &str, col: &str) -> Option<f64> {
    rows.iter()
        .find(|r| r["encoder"] == enc)
        .and_then(|r| r[col].as_f64())
        .filter(|v| v.is_finite())
}

fn point(x: f64, y: f64) -> Point {
    Point {
        x,
        y,
        interval: None,
    }
}

/// A fine-tuning's learned sigma per task against the step, from its `metrics.jsonl`.
fn sigma_chart(caption: &str, metrics: &[Value]) -> Chart {
    let series = ["oscc", "pnr", "scod"]
        .iter()
        .map(|t| Series {
            label: format!("sigma {}", t.to_uppercase()),
            points: metrics
                .iter()
                .filter_map(|m| {
                    let y = m[format!("sigma_{t}")].as_f64()?;
                    Some(point(m["step"].as_f64()?, y))
                })
                .collect(),
            style: Style::Line,
        })
        .filter(|s| !s.points.is_empty())
        .collect();
    Chart {
        title: format!("{caption}: sigma per task"),
        x_label: "step".into(),
        y_label: "sigma".into(),
        series,
        ..Default::default()
    }
}

/// A scatter plot: one marker per encoder, with extra lines.
fn scatter(
    spec: &DiagnosticsSpec,
    rows: &[Value],
    (x, y): (&str, &str),
    title: String,
    lines: Vec<Series>,
) -> Chart {
    let mut series: Vec<Series> = spec
        .encoders
        .iter()
        .filter_map(|e| {
            Some(Series {
                label: e.caption().into(),
                points: vec![point(value(rows, &e.name, x)?, value(rows, &e.name, y)?)],
                style: Style::Markers,
            })
        })
        .collect();
    // A margin above and below, so that the extreme encoders are not drawn on the frame.
    let ys: Vec<f64> = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.y))
        .collect();
    let lo = ys.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let pad = ((hi - lo) * 0.08).max(1e-3);
    series.extend(lines);
    Chart {
        title,
        x_label: x.into(),
        y_label: y.into(),
        series,
        y_range: lo.is_finite().then_some((lo - pad, hi + pad)),
        ..Default::default()
    }
}

/// The figures, each written as PNG and SVG under `figures/`; returns (file stem, caption).
fn figures(
    spec: &DiagnosticsSpec,
    l: &Layout,
    rolls: &[Rollout],
    rows: &[Value],
    assoc: &[ColumnAssociation],
) -> Result<Vec<(String, String)>> {
    let dir = l.out.join("figures");
    std::fs::create_dir_all(&dir)?;
    let mut made = Vec::new();
    let mut put = |chart: Chart, stem: String, caption: String| -> Result<()> {
        if chart.series.iter().any(|s| !s.points.is_empty()) {
            chart.write(&dir.join(&stem))?;
            made.push((stem, caption));
        }
        Ok(())
    };
    for m in &spec.methods {
        let n = m.head.name();
        let series = spec
            .encoders
            .iter()
            .map(|e| Series {
                label: e.caption().into(),
                points: m
                    .demos(spec)
                    .iter()
                    .filter_map(|&k| {
                        let v: Vec<f64> = rolls
                            .iter()
                            .filter(|r| {
                                r.encoder == e.name && r.head == n && r.demos == k && !r.ood
                            })
                            .map(|r| r.coverage)
                            .collect();
                        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
                        let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                        Some(Point {
                            x: k as f64,
                            y: mean(v.iter().copied())?,
                            interval: (v.len() > 1).then_some((lo, hi)),
                        })
                    })
                    .collect(),
                style: Style::LineAndMarkers,
            })
            .collect();
        put(
            Chart {
                title: format!("{}: coverage vs demonstrations", n.to_uppercase()),
                x_label: "demonstrations".into(),
                y_label: "mean max coverage".into(),
                series,
                x_ticks: Some(m.demos(spec).iter().map(|&k| k as f64).collect()),
                ..Default::default()
            },
            format!("sample_efficiency_{n}"),
            format!(
                "Sample efficiency (seed 003 Fig. 4): {} coverage in distribution per demonstration count, bars spanning the seeds",
                n.to_uppercase()
            ),
        )?;
        if !spec.ood.is_empty() {
            let diagonal = Series {
                label: "OOD = ID".into(),
                points: vec![point(0.0, 0.0), point(1.0, 1.0)],
                style: Style::LineAndMarkers,
            };
            put(
                scatter(
                    spec,
                    rows,
                    (&format!("{n}_coverage"), &format!("{n}_ood_coverage")),
                    format!("{}: out of vs in distribution", n.to_uppercase()),
                    vec![diagonal],
                ),
                format!("ood_vs_id_{n}"),
                format!(
                    "OOD vs ID (Fig. 5): {} coverage on {} (mean) against {}",
                    n.to_uppercase(),
                    spec.ood.join(", "),
                    spec.task
                ),
            )?;
        }
    }
    if spec.methods.len() > 1 {
        put(
            scatter(
                spec,
                rows,
                ("bc_coverage", "iql_coverage"),
                "BC vs IQL".into(),
                Vec::new(),
            ),
            "bc_vs_iql".into(),
            "BC vs IQL (Figs. 6-7): in-distribution coverage of the two heads per encoder".into(),
        )?;
    }
    // Scatter plots against the first head's rollout outcome and its offline one, and each
    // downstream study's success.
    let main: Vec<String> = spec
        .methods
        .first()
        .map(|m| {
            let n = m.head.name();
            vec![format!("{n}_coverage"), format!("{n}_val_loss")]
        })
        .unwrap_or_default()
        .into_iter()
        .chain(spec.downstream.iter().map(|d| d.columns()[0].clone()))
        .collect();
    for c in assoc.iter().filter(|c| main.contains(&c.outcome)) {
        let xs: Vec<f64> = c
            .encoders
            .iter()
            .filter_map(|e| value(rows, e, &c.score))
            .collect();
        let mut lines = Vec::new();
        if let Some(line) = fit_line(
            &xs,
            &c.encoders
                .iter()
                .filter_map(|e| value(rows, e, &c.outcome))
                .collect::<Vec<_>>(),
        ) {
            let lo = xs.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            lines.push(Series {
                label: "least squares".into(),
                points: [lo, hi]
                    .iter()
                    .map(|&x| point(x, line.intercept + line.slope * x))
                    .collect(),
                style: Style::Line,
            });
        }
        let a = &c.association;
        put(
            scatter(
                spec,
                rows,
                (&c.score, &c.outcome),
                format!(
                    "r = {:+.2} (p {:.2}), rho = {:+.2} (p {:.2})",
                    a.pearson.r, a.pearson.p, a.spearman.r, a.spearman.p
                ),
                lines,
            ),
            format!("{}_vs_{}", c.score, c.outcome),
            format!(
                "Probe vs policy (Figs. 8, 10, 11, 14): {} against {}",
                c.score, c.outcome
            ),
        )?;
    }
    for e in spec.encoders.iter().filter(|e| e.from == Source::Finetune) {
        let metrics = read_lines(&l.finetune_run(&e.name).join("metrics.jsonl"))?;
        put(
            sigma_chart(e.caption(), &metrics),
            format!("sigmas_{}", e.name),
            format!(
                "Learned sigmas of eq. 5 (seed 001 A.5, Figs. 16-18): {}",
                e.caption()
            ),
        )?;
    }
    Ok(made)
}

/// Three decimals, or three significant digits for small values (pixel errors).
fn fmt(v: Option<f64>) -> String {
    match v {
        None => "-".into(),
        Some(v) if v != 0.0 && v.abs() < 0.01 => format!("{v:.2e}"),
        Some(v) => format!("{v:.3}"),
    }
}

fn source(e: &super::spec::EncoderSpec) -> String {
    let steps = e.steps.map(|s| format!(", {s} steps")).unwrap_or_default();
    let set = if e.set.is_empty() {
        String::new()
    } else {
        format!(", `{}`", e.set.join(" "))
    };
    match e.from {
        Source::Init => format!("random init of `{}`", e.config.as_deref().unwrap_or("")),
        Source::Pretrain => format!(
            "`pretrain --objective {}`{steps}{set}",
            e.objective.as_deref().unwrap_or("")
        ),
        Source::Policy => format!(
            "policy `{}`{steps}{set}, its camera encoder",
            e.config.as_deref().unwrap_or("")
        ),
        Source::Import => format!(
            "imported {}",
            e.path.as_deref().unwrap_or(Path::new("")).display()
        ),
        Source::Checkpoint => format!(
            "extracted from {}",
            e.path.as_deref().unwrap_or(Path::new("")).display()
        ),
        Source::Finetune => format!(
            "`{}` fine-tuned by the Task Fusion Decoder{steps}{set}",
            e.base.as_deref().unwrap_or("")
        ),
    }
}

/// Seconds per kind of job (the ids' first component), from the finished jobs' markers.
fn cost(l: &Layout) -> Vec<(String, usize, f64)> {
    let mut by: Vec<(String, usize, f64)> = Vec::new();
    let Ok(dir) = std::fs::read_dir(l.jobs()) else {
        return by;
    };
    for entry in dir.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        let Some(id) = name.strip_suffix(".done") else {
            continue;
        };
        let mut kind = id.split("__").next().unwrap_or("").to_string();
        if kind == "head" {
            kind = format!(
                "head {}",
                id.rsplit("__")
                    .next()
                    .unwrap_or("")
                    .split('-')
                    .next()
                    .unwrap_or("")
            );
        }
        let secs = std::fs::read_to_string(entry.path())
            .ok()
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            .and_then(|v| v["seconds"].as_f64())
            .unwrap_or(0.0);
        match by.iter_mut().find(|b| b.0 == kind) {
            Some(b) => (b.1, b.2) = (b.1 + 1, b.2 + secs),
            None => by.push((kind, 1, secs)),
        }
    }
    by.sort_by(|a, b| a.0.cmp(&b.0));
    by
}

/// Write the study's results, table, correlations, figures and report; returns `report.md`.
pub fn write(spec: &DiagnosticsSpec, out: &Path, failed: &[(String, String)]) -> Result<PathBuf> {
    let l = Layout::new(spec, out);
    if !l.jobs().is_dir() && out.join("encoders.jsonl").is_file() {
        return redraw_published(spec, &l);
    }
    let rolls = rollouts(spec, &l)?;
    let mut rows = encoder_table(spec, &l, &rolls)?;
    let downstream = join_downstream(spec, &mut rows)?;
    let assoc = correlations(spec, &rows);
    let lines = |v: Vec<String>| v.join("\n") + "\n";
    let write = |name: &str, text: &str| {
        manirep_policy::checkpoint::write_atomic(&out.join(name), text.as_bytes())
    };
    write(
        "results.jsonl",
        &lines(rolls.iter().map(|r| json!(r).to_string()).collect()),
    )?;
    write(
        "encoders.jsonl",
        &lines(rows.iter().map(Value::to_string).collect()),
    )?;
    write("correlations.json", &serde_json::to_string_pretty(&assoc)?)?;
    let figs = figures(spec, &l, &rolls, &rows, &assoc)?;
    let mut md = report_md(spec, &l, &rolls, &rows, &assoc, &figs, failed);
    // After the policies table: the differences it cannot show by eye, and what the
    // fine-tunings learned of their own tasks.
    if let Some(at) = md.find("\n## Probes") {
        let mut extra = paired_table(spec, &l)?;
        extra.push_str(&downstream);
        extra.push_str(&finetune_table(spec, &l)?);
        md.insert_str(at, &extra);
    }
    write("report.md", &md)?;
    Ok(out.join("report.md"))
}

/// A published copy of the study (`results.jsonl` and `encoders.jsonl`, no jobs): redraw its
/// figures from them and keep every other file.
fn redraw_published(spec: &DiagnosticsSpec, l: &Layout) -> Result<PathBuf> {
    let read = |name: &str| -> Result<Vec<Value>> {
        let path = l.out.join(name);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        text.lines()
            .enumerate()
            .map(|(i, line)| {
                serde_json::from_str(line)
                    .with_context(|| format!("{}: line {}", path.display(), i + 1))
            })
            .collect()
    };
    let rolls: Vec<Rollout> = read("results.jsonl")?
        .into_iter()
        .map(serde_json::from_value)
        .collect::<std::result::Result<_, _>>()
        .with_context(|| format!("{}: a rollout row", l.out.join("results.jsonl").display()))?;
    let rows = read("encoders.jsonl")?;
    let assoc = correlations(spec, &rows);
    figures(spec, l, &rolls, &rows, &assoc)?;
    Ok(l.out.join("report.md"))
}

fn report_md(
    spec: &DiagnosticsSpec,
    l: &Layout,
    rolls: &[Rollout],
    rows: &[Value],
    assoc: &[ColumnAssociation],
    figs: &[(String, String)],
    failed: &[(String, String)],
) -> String {
    let mut md = format!("# {}\n\n{}\n\n", spec.name, spec.description);
    let _ = writeln!(
        md,
        "Task `{}` ({} demonstrations from scenario {}), camera `{}`; heads at {} steps; rollouts of {} scenarios from seed {}.\n",
        spec.task,
        spec.episodes,
        spec.demo_seed,
        spec.camera,
        spec.methods
            .iter()
            .map(|m| format!("{} {}", m.head.name(), m.steps))
            .collect::<Vec<_>>()
            .join(", "),
        spec.eval.episodes,
        spec.eval.first_seed
    );
    if !failed.is_empty() {
        md.push_str("**Incomplete: these jobs failed in the last run (rerun the study to retry them):**\n\n");
        for (id, e) in failed {
            let _ = writeln!(md, "- `{id}`: {e}");
        }
        md.push('\n');
    }
    md.push_str("## Encoders\n\n| encoder | from |\n| --- | --- |\n");
    for e in &spec.encoders {
        let _ = writeln!(md, "| {} | {} |", e.caption(), source(e));
    }
    md.push_str("\n## Policies per encoder (Fig. 1)\n\n");
    md.push_str("Success rate / mean max coverage ± its standard error over episodes, in distribution per demonstration count (mean over seeds) and out of distribution at the largest count.\n\n");
    for m in &spec.methods {
        let n = m.head.name();
        let demos = m.demos(spec);
        let largest = *demos.iter().max().unwrap();
        let mut head = format!("| {} | ", n.to_uppercase());
        head.push_str(
            &demos
                .iter()
                .map(|k| format!("{k} demos"))
                .collect::<Vec<_>>()
                .join(" | "),
        );
        for t in &spec.ood {
            let _ = write!(head, " | {t} ({largest})");
        }
        let cols = demos.len() + spec.ood.len();
        let _ = writeln!(md, "{head} |\n| --- |{}", " --- |".repeat(cols));
        for e in &spec.encoders {
            let cell = |k: usize, task: &str| {
                let v: Vec<&Rollout> = rolls
                    .iter()
                    .filter(|r| {
                        r.encoder == e.name && r.head == n && r.demos == k && r.task == task
                    })
                    .collect();
                // The standard error of the mean of the rollouts' means.
                let se = v
                    .iter()
                    .map(|r| r.coverage_sd.powi(2) / r.episodes.max(1) as f64)
                    .sum::<f64>()
                    .sqrt()
                    / v.len().max(1) as f64;
                match (
                    mean(v.iter().map(|r| r.success)),
                    mean(v.iter().map(|r| r.coverage)),
                ) {
                    (Some(s), Some(c)) => format!("{s:.2} / {c:.3} ± {se:.3}"),
                    _ => "-".into(),
                }
            };
            let mut line = format!("| {} |", e.caption());
            for &k in demos {
                let _ = write!(line, " {} |", cell(k, &spec.task));
            }
            for t in &spec.ood {
                let _ = write!(line, " {} |", cell(largest, t));
            }
            let _ = writeln!(md, "{line}");
        }
        md.push('\n');
    }
    md.push_str("## Probes\n\n");
    md.push_str("Keypoint probes: ln of the validation MSE of the standardised target (lower: better); reconstruction probes: pixel MSE, Sobel-edge MSE and edge SSIM on held-out frames, per frame offset.\n\n");
    let mut cols: Vec<String> = Vec::new();
    for r in rows {
        if let Some(o) = r.as_object() {
            for k in o.keys() {
                if (k.starts_with("probe_") || k.starts_with("recon")) && !cols.contains(k) {
                    cols.push(k.clone());
                }
            }
        }
    }
    let _ = writeln!(
        md,
        "| encoder | {} |\n| --- |{}",
        cols.join(" | "),
        " --- |".repeat(cols.len())
    );
    for e in &spec.encoders {
        let vals: Vec<String> = cols.iter().map(|c| fmt(value(rows, &e.name, c))).collect();
        let _ = writeln!(md, "| {} | {} |", e.caption(), vals.join(" | "));
    }
    if !spec.probes.modality.is_empty() {
        md.push_str("\n## Action modality (Table 10)\n\n");
        md.push_str("States (the frames' embeddings) clustered, then each state cluster's expert actions clustered again (Algorithm 1): the mean count of action clusters is the modality the encoder's state space leaves to the policy.\n\n");
        md.push_str("| encoder | method | frames | state clusters | unclustered | silhouette | mean modes |\n| --- | --- | --- | --- | --- | --- | --- |\n");
        for e in &spec.encoders {
            for method in &spec.probes.modality {
                let Some(p) = read_lines(&l.modality(&e.name, method))
                    .ok()
                    .and_then(|v| v.into_iter().next())
                else {
                    continue;
                };
                let _ = writeln!(
                    md,
                    "| {} | {method} | {} | {} | {} | {} | {} |",
                    e.caption(),
                    p["frames"],
                    p["state_clusters"],
                    fmt(p["noise_fraction"].as_f64()),
                    fmt(p["silhouette"].as_f64()),
                    fmt(p["mean_modes"].as_f64())
                );
            }
        }
    }
    md.push_str("\n## Correlations across encoders\n\n");
    md.push_str("Each probe score against each policy outcome (`encoders.jsonl`; `manirep frozen correlate` on it gives the same).\n\n");
    let flat: Vec<String> = all_outcomes(spec)
        .into_iter()
        .filter(|c| constant(rows, c) && rows.iter().any(|r| r[c].is_number()))
        .collect();
    if !flat.is_empty() {
        let _ = writeln!(
            md,
            "Not correlated: {} (one value for every encoder: {}).\n",
            flat.join(", "),
            flat.iter()
                .map(|c| fmt(rows.iter().find_map(|r| r[c].as_f64())))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    md.push_str(&markdown(assoc));
    md.push_str("\n## Figures\n\n");
    for (stem, caption) in figs {
        let _ = writeln!(
            md,
            "- {caption}: [png](figures/{stem}.png), [svg](figures/{stem}.svg)"
        );
    }
    let pics = l.pictures();
    if let Ok(dir) = std::fs::read_dir(&pics) {
        let mut names: Vec<String> = dir
            .flatten()
            .map(|e| e.file_name().to_string_lossy().to_string())
            .filter(|n| n.ends_with(".png"))
            .collect();
        names.sort();
        if !names.is_empty() {
            md.push_str("- Reconstructions with error and edge maps (Fig. 9): ");
            let links: Vec<String> = names
                .iter()
                .map(|n| {
                    format!(
                        "[{}](figures/reconstructions/{n})",
                        n.trim_end_matches(".png")
                    )
                })
                .collect();
            let _ = writeln!(md, "{}", links.join(", "));
        }
    }
    md.push_str("\n## Cost per stage\n\n| jobs | count | total wall time |\n| --- | --- | --- |\n");
    for (kind, n, secs) in cost(l) {
        let _ = writeln!(md, "| {kind} | {n} | {} |", crate::schedule::duration(secs));
    }
    let _ = writeln!(
        md,
        "\nEach job's log: `jobs/<job>.log` (e.g. `{}`).",
        log_path(Path::new("jobs"), "encoder/NAME").display()
    );
    md
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(
        setting: &str,
        method: &str,
        demos: usize,
        seed: u64,
        done: bool,
        success: f64,
    ) -> CheckpointRow {
        CheckpointRow {
            setting: setting.into(),
            method: method.into(),
            demos,
            seed,
            step: 1500,
            cell_done: done,
            episodes: 10,
            successes: (success * 10.0) as usize,
            success_rate: success,
            mean_max_reward: success / 2.0,
            failures: BTreeMap::new(),
            scenario_seeds: Vec::new(),
            scenario_success: Vec::new(),
            scenario_reward: Vec::new(),
        }
    }

    fn downstream(setting: Option<&str>) -> DownstreamSpec {
        DownstreamSpec {
            name: "bc_mlp".into(),
            label: None,
            study: "unused".into(),
            setting: setting.map(Into::into),
        }
    }

    #[test]
    fn a_downstream_study_folds_into_per_encoder_means_of_its_finished_cells() {
        let rows = [
            row("top", "dp", 200, 0, true, 0.4),
            row("top", "dp", 200, 1, true, 0.2),
            row("top", "dp", 50, 0, true, 0.9), // a smaller demonstration count
            row("top", "dp", 200, 2, false, 1.0), // a cell still running
            row("wrist", "dp", 200, 0, true, 0.8), // another setting
            row("top", "random", 200, 0, true, 0.0),
        ];
        let e = fold_downstream(&downstream(None), &rows)
            .unwrap_err()
            .to_string();
        assert!(e.contains("settings top, wrist"), "{e}");
        let e = fold_downstream(&downstream(Some("side")), &rows)
            .unwrap_err()
            .to_string();
        assert!(e.contains("setting = 'side'"), "{e}");
        let by = fold_downstream(&downstream(Some("top")), &rows).unwrap();
        let dp = &by["dp"];
        assert!((dp.success - 0.3).abs() < 1e-12 && (dp.coverage - 0.15).abs() < 1e-12);
        assert_eq!((dp.checkpoints, dp.seeds, dp.demos), (2, 2, 200));
        assert_eq!(by["random"].success, 0.0);
        assert_eq!(by.len(), 2);
    }

    #[test]
    fn a_downstream_study_joins_the_encoder_rows_once_it_has_results() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../studies/diagnostics-pickplace-cpu.toml");
        let mut spec = DiagnosticsSpec::load(&file).unwrap();
        let dir = tempfile::tempdir().unwrap();
        spec.downstream.truncate(1);
        spec.downstream[0].study = dir.path().to_path_buf();
        let mut rows: Vec<Value> = spec
            .encoders
            .iter()
            .map(|e| json!({"encoder": e.name}))
            .collect();
        let md = join_downstream(&spec, &mut rows).unwrap();
        assert!(md.contains("has no results.jsonl yet"), "{md}");
        assert!(rows.iter().all(|r| r.get("bc_mlp_success").is_none()));
        let lines: Vec<String> = [
            row("top", "dp", 200, 0, true, 0.4),
            row("top", "mae", 200, 0, true, 0.1),
        ]
        .iter()
        .map(|r| serde_json::to_string(r).unwrap())
        .collect();
        std::fs::write(dir.path().join("results.jsonl"), lines.join("\n")).unwrap();
        let md = join_downstream(&spec, &mut rows).unwrap();
        let dp = spec.encoders.iter().position(|e| e.name == "dp").unwrap();
        assert_eq!(rows[dp]["bc_mlp_success"], 0.4);
        assert_eq!(rows[dp]["bc_mlp_coverage"], 0.2);
        let random = spec
            .encoders
            .iter()
            .position(|e| e.name == "random")
            .unwrap();
        assert!(
            rows[random].get("bc_mlp_success").is_none(),
            "no method for it"
        );
        assert!(
            md.contains("| Diffusion Policy | 200 | 1 | 1 | 0.400 | 0.200 |"),
            "{md}"
        );
        assert!(md.contains("| random init | - |"), "{md}");
    }
}
