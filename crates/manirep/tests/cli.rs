//! The command-line surface: bad input gives one line on stderr and a non-zero exit status, and
//! the happy path runs demos -> train -> policy info -> eval.

use std::process::{Command, Output};

fn manirep(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_manirep"))
        .args(args)
        .output()
        .expect("binary runs")
}

fn one_line_error(out: &Output) -> String {
    assert!(!out.status.success(), "expected failure, got success");
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(
        err.trim_end().lines().count(),
        1,
        "error is not one line: {err}"
    );
    assert!(err.starts_with("error: "), "{err}");
    err
}

#[test]
fn unknown_config_key_fails_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let err = one_line_error(&manirep(&[
        "train",
        "--config",
        "reach",
        "--store",
        "x.zarr",
        "--out",
        out.to_str().unwrap(),
        "--set",
        "train.lr=1",
    ]));
    assert!(err.contains("lr"), "{err}");
    assert!(!out.exists(), "a rejected config created the run directory");
}

#[test]
fn missing_store_fails_with_one_line() {
    let err = one_line_error(&manirep(&["data", "check", "/definitely/not/here.zarr"]));
    assert!(err.contains("/definitely/not/here.zarr"), "{err}");
    let err = one_line_error(&manirep(&["policy", "info", "/definitely/not/here"]));
    assert!(err.contains("/definitely/not/here"), "{err}");
}

#[test]
fn every_command_has_help() {
    for cmd in [
        &["--help"][..],
        &["train", "--help"],
        &["eval", "--help"],
        &["demos", "--help"],
        &["bench", "train", "--help"],
        &["data", "check", "--help"],
        &["policy", "info", "--help"],
        &["quickstart", "--help"],
    ] {
        let out = manirep(cmd);
        assert!(out.status.success(), "{cmd:?}");
        assert!(
            String::from_utf8_lossy(&out.stdout).contains("Usage"),
            "{cmd:?}"
        );
    }
}

#[test]
fn demos_train_info_eval() {
    let dir = tempfile::tempdir().unwrap();
    let p = |s: &str| dir.path().join(s).to_str().unwrap().to_string();
    let store = p("reach.zarr");
    assert!(
        manirep(&[
            "demos",
            "--task",
            "reach",
            "--episodes",
            "6",
            "--out",
            &store
        ])
        .status
        .success()
    );
    assert!(manirep(&["data", "check", &store]).status.success());
    let run = p("run");
    let out = manirep(&[
        "train",
        "--config",
        "reach",
        "--store",
        &store,
        "--out",
        &run,
        "--quiet",
        "--set",
        "train.steps=6",
        "--set",
        "train.batch_size=4",
        "--set",
        "train.checkpoint_every=3",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info = manirep(&["policy", "info", &run]);
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(text.contains("step         6 of 6"), "{text}");
    let out = manirep(&[
        "eval",
        "--checkpoint",
        &run,
        "--task",
        "reach",
        "--episodes",
        "3",
        "--out",
        &p("eval"),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows = std::fs::read_to_string(dir.path().join("eval/results.jsonl")).unwrap();
    assert_eq!(rows.lines().count(), 3);
    // Starting again in the same directory without --resume is refused.
    one_line_error(&manirep(&[
        "train",
        "--config",
        "reach",
        "--store",
        &store,
        "--out",
        &run,
        "--quiet",
        "--set",
        "train.steps=6",
    ]));
}
