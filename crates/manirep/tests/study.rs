//! `manirep study` end to end on the smoke study: killed mid-study and rerun, it loses no
//! finished cell, duplicates no row, and writes every table and plot.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant, SystemTime};

fn exe() -> &'static str {
    env!("CARGO_BIN_EXE_manirep")
}

fn done_files(out: &Path) -> Vec<(PathBuf, SystemTime)> {
    fn walk(dir: &Path, acc: &mut Vec<(PathBuf, SystemTime)>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, acc);
            } else if p.file_name().is_some_and(|n| n == "done.json") {
                acc.push((p.clone(), e.metadata().unwrap().modified().unwrap()));
            }
        }
    }
    let mut acc = Vec::new();
    walk(&out.join("cells"), &mut acc);
    acc.sort();
    acc
}

#[test]
fn smoke_study_survives_a_kill_and_writes_every_output() {
    let dir = tempfile::tempdir().unwrap();
    let study = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../studies/pusht-smoke.toml");
    let out = dir.path().join("smoke");
    let mut child = Command::new(exe())
        .arg("study")
        .arg(&study)
        .arg("--out")
        .arg(&out)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Kill it once two cells have finished (and others are under way).
    let t = Instant::now();
    while done_files(&out).len() < 2 {
        assert!(
            t.elapsed() < Duration::from_secs(600),
            "no cell finished in 10 minutes"
        );
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the study ended before it was killed: {status}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let before = done_files(&out);
    assert!(
        before.len() >= 2 && before.len() < 8,
        "{} cells done at the kill",
        before.len()
    );
    // The cells it had started notice and stop (they poll their parent twice a second).
    std::thread::sleep(Duration::from_millis(1500));

    let status = Command::new(exe())
        .arg("study")
        .arg(&study)
        .arg("--out")
        .arg(&out)
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success());
    let after = done_files(&out);
    assert_eq!(after.len(), 8);
    for (path, mtime) in &before {
        let again = after.iter().find(|(p, _)| p == path).unwrap();
        assert_eq!(again.1, *mtime, "{} was redone", path.display());
    }

    let results = std::fs::read_to_string(out.join("results.jsonl")).unwrap();
    let rows: Vec<serde_json::Value> = results
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(
        rows.len(),
        8 * 2 + 1,
        "8 cells x 2 evaluated checkpoints, and the untrained policy"
    );
    let untrained: Vec<_> = rows.iter().filter(|r| r["step"] == 0).collect();
    assert_eq!(untrained.len(), 1);
    assert!(untrained[0]["method"] == "baseline" && untrained[0]["demos"] == 8);
    let mut keys: Vec<String> = rows
        .iter()
        .map(|r| format!("{}/{}/{}/{}", r["method"], r["demos"], r["seed"], r["step"]))
        .collect();
    keys.sort();
    keys.dedup();
    assert_eq!(keys.len(), rows.len(), "duplicate rows");
    assert!(
        rows.iter()
            .all(|r| r["episodes"] == 3 && r["cell_done"] == true)
    );

    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for heading in [
        "8 cells, 8 finished",
        "**What the numbers mean.**",
        "**Did training work?** On `pusht`, the untrained policy",
        "## Learning signals",
        "## Success rates (the auxiliary-task paper's convention)",
        "## Mean max reward",
        "## Diffusion Policy's convention",
        "## Auxiliary loss weight (Fig. 21)",
        "## Failure modes (Table VI)",
        "## Gradient interference",
        "| + Mask Extraction (w = 0.5) |",
        "| + Keypoint Prediction |",
    ] {
        assert!(report.contains(heading), "report.md lacks {heading:?}");
    }
    // Every cell trained here, so the machine the cells name is this one, once.
    let machine = format!("- cells trained on: {}\n", manirep_nn::cpu::report());
    assert!(report.contains(&machine), "report.md lacks {machine:?}");
    for plot in [
        "sample_efficiency_pusht",
        "reward_pusht",
        "loss_weight_pusht_mask",
        "interference_pusht",
        "val_loss_pusht",
        "action_error_pusht",
    ] {
        for ext in ["png", "svg"] {
            let p = out.join("plots").join(format!("{plot}.{ext}"));
            assert!(
                std::fs::metadata(&p).is_ok_and(|m| m.len() > 500),
                "{}",
                p.display()
            );
        }
    }
    // The report is rebuilt from the cells alone, identically.
    std::fs::remove_file(out.join("results.jsonl")).unwrap();
    let st = Command::new(exe())
        .arg("report")
        .arg(&out)
        .output()
        .unwrap();
    assert!(st.status.success());
    assert_eq!(
        std::fs::read_to_string(out.join("results.jsonl")).unwrap(),
        results
    );
}

#[test]
fn a_study_compares_policy_classes_side_by_side() {
    let dir = tempfile::tempdir().unwrap();
    let study = dir.path().join("classes.toml");
    std::fs::write(
        &study,
        r#"name = "classes"
description = "Diffusion Policy beside a BC MLP head, tens of steps: the numbers are not results."
config = "pusht-baseline"
set = ["train.steps=20", "train.batch_size=8", "train.log_every=5", "train.optim.warmup_steps=5"]
demos = [4]
seeds = [0]
workers = 2

[[setting]]
name = "pusht"
task = "pusht:48"

[[method]]
name = "baseline"

[[method]]
name = "bc-mlp"
config = "pusht-bc-mlp"

[eval]
checkpoint_every = 10
last_checkpoints = 2
scenarios = 3
sampler = "ddim-8"
"#,
    )
    .unwrap();
    let out = dir.path().join("out");
    let st = Command::new(exe())
        .arg("study")
        .arg(&study)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(out.join("results.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    for method in ["baseline", "bc-mlp"] {
        let steps: Vec<&serde_json::Value> = rows
            .iter()
            .filter(|r| r["method"] == method)
            .map(|r| &r["step"])
            .collect();
        assert_eq!(steps, [10, 20], "{method}: evaluated checkpoints");
    }
    let cfg =
        std::fs::read_to_string(out.join("cells/pusht/bc-mlp/demos-4/seed-0/run/config.toml"))
            .unwrap();
    assert!(cfg.contains("kind = \"bc-mlp\""), "{cfg}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("| bc-mlp |"), "report.md has no bc-mlp row");
}

/// The job markers of a diagnostics study directory, with their modification times.
fn job_markers(out: &Path) -> Vec<(PathBuf, SystemTime)> {
    let mut v: Vec<(PathBuf, SystemTime)> = std::fs::read_dir(out.join("jobs"))
        .map(|d| {
            d.flatten()
                .filter(|e| e.file_name().to_string_lossy().ends_with(".done"))
                .map(|e| (e.path(), e.metadata().unwrap().modified().unwrap()))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn diagnostics_study_survives_a_kill_and_correlates_probes_with_policies() {
    let dir = tempfile::tempdir().unwrap();
    let study = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../studies/diagnostics-smoke.toml");
    let out = dir.path().join("diag");
    let run = || {
        let mut c = Command::new(exe());
        c.arg("study")
            .arg(&study)
            .arg("--out")
            .arg(&out)
            .stderr(std::process::Stdio::null());
        c
    };
    let mut child = run().spawn().unwrap();
    let t = Instant::now();
    while job_markers(&out).len() < 3 {
        assert!(
            t.elapsed() < Duration::from_secs(600),
            "no job finished in 10 minutes"
        );
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the study ended before it was killed: {status}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let before = job_markers(&out);
    assert!(run().status().unwrap().success());
    let after = job_markers(&out);
    // 4 encoders x (zoo entry, embeddings, 2 probes, the modality analysis, BC at 5 and 10
    // demonstrations rolled out in distribution and, at 10, with clutter; IQL at 10 on both
    // tasks), and the store's fine-tuning labels.
    assert_eq!(after.len(), 4 * (5 + 2 + 3 + 1 + 2) + 1);
    for (path, mtime) in &before {
        let again = after.iter().find(|(p, _)| p == path).unwrap();
        assert_eq!(again.1, *mtime, "{} was redone", path.display());
    }

    let table = std::fs::read_to_string(out.join("encoders.jsonl")).unwrap();
    let rows: Vec<serde_json::Value> = table
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let names: Vec<&str> = rows
        .iter()
        .map(|r| r["encoder"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["dp-keypoints", "random", "tcn", "random-tfd"]);
    for r in &rows {
        for col in [
            "probe_agent",
            "probe_object",
            "recon0_edge_ssim",
            "bc_coverage",
            "bc_ood_coverage",
            "iql_coverage",
            "bc_val_loss",
            "modes_umap_hdbscan",
        ] {
            assert!(
                r[col].as_f64().is_some_and(f64::is_finite),
                "{}: no {col}",
                r["encoder"]
            );
        }
    }
    let results = std::fs::read_to_string(out.join("results.jsonl")).unwrap();
    assert_eq!(results.lines().count(), 4 * 5, "one row per rollout");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for part in [
        "## Policies per encoder (Fig. 1)",
        "| BC | 5 demos | 10 demos | pusht:48:clutter (10) |",
        "## Correlations across encoders",
        "| probe_object | bc_coverage | 4 |",
        "## Action modality (Table 10)",
        "## Against random on the same scenarios",
        "| random-tfd | all three |",
        "Reconstructions with error and edge maps (Fig. 9)",
        "## Cost per stage",
    ] {
        assert!(report.contains(part), "report.md lacks {part:?}");
    }
    for fig in [
        "sample_efficiency_bc",
        "ood_vs_id_bc",
        "bc_vs_iql",
        "probe_object_vs_bc_coverage",
        "sigmas_random-tfd",
    ] {
        let p = out.join("figures").join(format!("{fig}.png"));
        assert!(
            std::fs::metadata(&p).is_ok_and(|m| m.len() > 500),
            "{}",
            p.display()
        );
    }
    // Rebuilt from the job outputs alone, identically.
    std::fs::remove_file(out.join("encoders.jsonl")).unwrap();
    assert!(
        Command::new(exe())
            .arg("report")
            .arg(&out)
            .status()
            .unwrap()
            .success()
    );
    assert_eq!(
        std::fs::read_to_string(out.join("encoders.jsonl")).unwrap(),
        table
    );
    assert_eq!(
        std::fs::read_to_string(out.join("report.md")).unwrap(),
        report
    );
}
