//! `manirep study --executor slurm` against a real Slurm: a one-node cluster (Debian's
//! slurmctld, slurmd and munge, started by `tools/slurm-local.sh` under a temporary
//! directory) runs a 4-cell study as a job array; one task is cancelled while its cell
//! trains, `manirep study status` reports it failed, a second submission resubmits only that
//! cell, and the results and report equal the local runner's for the same grid.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

mod common;

const STUDY: &str = r#"
name = "slurm-four"
description = "4 cells through Slurm (tens of training steps: the numbers mean nothing)"
config = "pusht-baseline"
set = ["train.steps=60", "train.batch_size=8", "train.log_every=5", "train.optim.warmup_steps=5"]
demos = [4]
seeds = [0, 1]
workers = 2

[[setting]]
name = "pusht"
task = "pusht:48"

[[method]]
name = "baseline"

[[method]]
name = "mask"
config = "pusht-mask"

[eval]
checkpoint_every = 30
last_checkpoints = 2
scenarios = 3
sampler = "ddim-8"
untrained = true
"#;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The cluster, stopped when the test ends however it ends.
struct Cluster {
    dir: PathBuf,
    conf: String,
}

impl Cluster {
    fn start(dir: &Path) -> Self {
        let out = Command::new(repo().join("tools/slurm-local.sh"))
            .arg("start")
            .arg(dir)
            .output()
            .expect("running tools/slurm-local.sh");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "starting the one-node Slurm cluster failed (Slurm and munge come from `tools/setup-tests.sh`):\n{text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let conf = text
            .lines()
            .find_map(|l| l.strip_prefix("export SLURM_CONF="))
            .expect("slurm-local.sh prints SLURM_CONF")
            .to_string();
        Cluster {
            dir: dir.to_path_buf(),
            conf,
        }
    }

    fn command(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf).env(
            "PATH",
            format!("{}:/usr/sbin", std::env::var("PATH").unwrap_or_default()),
        );
        c
    }

    fn manirep(&self, args: &[&str]) -> String {
        let out = self
            .command(env!("CARGO_BIN_EXE_manirep"))
            .args(args)
            .output()
            .unwrap();
        common::succeeded(args, out)
    }

    /// Jobs of this user still in the queue.
    fn queued(&self) -> usize {
        let out = self
            .command("squeue")
            .args(["--noheader", "--me", "--array"])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).lines().count()
    }

    fn wait_for_empty_queue(&self) {
        let t = Instant::now();
        while self.queued() > 0 {
            assert!(
                t.elapsed() < Duration::from_secs(600),
                "jobs still queued after 10 minutes"
            );
            std::thread::sleep(Duration::from_millis(500));
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new(repo().join("tools/slurm-local.sh"))
            .arg("stop")
            .arg(&self.dir)
            .status();
    }
}

/// report.md less what differs between two runs of one grid: the wall times.
fn report_tables(dir: &Path) -> String {
    let text = std::fs::read_to_string(dir.join("report.md")).unwrap();
    let body = text.split("## Cells").next().unwrap();
    body.lines()
        .filter(|l| !l.starts_with("- time:"))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn a_study_runs_on_slurm_survives_a_cancelled_task_and_matches_the_local_runner() {
    let tmp = tempfile::tempdir().unwrap();
    let cluster = Cluster::start(&tmp.path().join("cluster"));
    let study = tmp.path().join("four.toml");
    std::fs::write(&study, STUDY).unwrap();
    let (study_arg, local, slurm) = (
        study.to_str().unwrap(),
        tmp.path().join("local"),
        tmp.path().join("slurm"),
    );
    cluster.manirep(&["study", study_arg, "--out", local.to_str().unwrap()]);

    let slurm_arg = slurm.to_str().unwrap();
    let submit = [
        "study",
        study_arg,
        "--out",
        slurm_arg,
        "--executor",
        "slurm",
        "--cpus-per-task",
        "1",
    ];
    let first = cluster.manirep(&submit);
    assert!(first.contains("submitted 4 as job array"), "{first}");
    assert!(first.contains("after store preparation"), "{first}");
    let array = first
        .split("job array ")
        .nth(1)
        .unwrap()
        .split_whitespace()
        .next()
        .unwrap();
    // Submitting again while the tasks wait or run submits nothing.
    let again = cluster.manirep(&submit);
    assert!(
        again.contains("4 queued or running; nothing to submit"),
        "{again}"
    );

    // Cancel the task of the first cell seen training, while it trains.
    let t = Instant::now();
    let victim = loop {
        assert!(
            t.elapsed() < Duration::from_secs(300),
            "no cell started training"
        );
        let status = cluster.manirep(&["study", "status", slurm_arg]);
        let running = status.lines().find_map(|l| {
            let (cell, rest) = l.trim().split_once(": running: ")?;
            let task = rest.split_whitespace().next()?.to_string();
            let log = slurm.join("cells").join(cell).join("log.txt");
            std::fs::read_to_string(log)
                .ok()?
                .contains(": training ")
                .then(|| (cell.to_string(), task))
        });
        if let Some(v) = running {
            break v;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(victim.1.starts_with(&format!("{array}_")), "{victim:?}");
    let st = cluster.command("scancel").arg(&victim.1).status().unwrap();
    assert!(st.success());
    cluster.wait_for_empty_queue();
    let status = cluster.manirep(&["study", "status", slurm_arg]);
    assert!(
        status.contains("3 done") && status.contains("1 failed"),
        "{status}"
    );
    let line = format!(
        "  {}: failed: Slurm task {} ended without finishing",
        victim.0, victim.1
    );
    assert!(status.contains(&line), "{status}");

    // The rerun submits that cell alone, which resumes from its last checkpoint.
    let second = cluster.manirep(&submit);
    assert!(
        second.contains("3 finished, 0 queued or running; submitted 1 as job array"),
        "{second}"
    );
    assert!(
        !second.contains("store preparation"),
        "the store was complete: {second}"
    );
    cluster.wait_for_empty_queue();
    let status = cluster.manirep(&["study", "status", slurm_arg]);
    assert!(status.contains("4 cells: 4 done"), "{status}");
    let log = std::fs::read_to_string(slurm.join("cells").join(&victim.0).join("log.txt")).unwrap();
    assert_eq!(log.matches("--- slurm task").count(), 2, "{log}");

    // The report job wrote what the local runner writes for the same grid.
    assert_eq!(
        std::fs::read_to_string(slurm.join("results.jsonl")).unwrap(),
        std::fs::read_to_string(local.join("results.jsonl")).unwrap()
    );
    assert_eq!(report_tables(&slurm), report_tables(&local));
    assert!(report_tables(&local).contains("4 cells, 4 finished"));
}
