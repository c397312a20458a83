//! The command-line surface: bad input gives one line on stderr and a non-zero exit status, and
//! the happy path runs demos -> train -> policy info -> eval.

use std::process::{Command, Output};

mod common;
use common::manirep;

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
        &["bench", "env", "--help"],
        &["render", "--help"],
        &["annotate", "--help"],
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
        "--set",
        "data.val_ratio=0.2",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info = manirep(&["policy", "info", &run]);
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(text.contains("step         6 of 6"), "{text}");
    // Every checkpoint's metrics row carries the held-out signals ...
    let rows: Vec<serde_json::Value> =
        std::fs::read_to_string(dir.path().join("run/metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
    let scored: Vec<&serde_json::Value> = rows
        .iter()
        .filter(|r| r.get("val_loss").is_some())
        .collect();
    assert_eq!(
        scored
            .iter()
            .map(|r| r["step"].as_u64().unwrap())
            .collect::<Vec<_>>(),
        vec![3, 6]
    );
    for r in &scored {
        for key in ["val_loss", "val_action_mse"] {
            let v = r[key].as_f64().unwrap();
            assert!(v.is_finite() && v > 0.0, "{key} = {v}");
        }
    }
    // ... and `policy validate` scores the checkpoint again: the same value every time, equal
    // to the one the trainer logged for it.
    let validate = || {
        let out = manirep(&["policy", "validate", &run]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).trim().to_string()
    };
    let first = validate();
    assert_eq!(first, validate(), "validation is not deterministic");
    let score: serde_json::Value = serde_json::from_str(&first).unwrap();
    let logged = scored[1]["val_loss"].as_f64().unwrap();
    let again = score["loss"].as_f64().unwrap();
    assert!(
        (logged - again).abs() <= 1e-6 * logged,
        "trainer logged {logged}, policy validate gives {again}"
    );
    // Three scenarios with the checkpoint's settings, then with `extra` flags.
    let eval_with = |extra: &[&str], out: &str| {
        let mut args = vec!["eval", "--checkpoint", &run, "--task", "reach"];
        args.extend(["--episodes", "3", "--out", out]);
        args.extend(extra);
        manirep(&args)
    };
    let out = eval_with(&[], &p("eval"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows = std::fs::read_to_string(dir.path().join("eval/results.jsonl")).unwrap();
    assert_eq!(rows.lines().count(), 3);
    // Re-planning after every action: the same scenarios, other trajectories; more actions
    // per chunk than the chunk holds are refused.
    let out = eval_with(&["--action-steps", "1"], &p("eval-1"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let replanned = std::fs::read_to_string(dir.path().join("eval-1/results.jsonl")).unwrap();
    assert_eq!(replanned.lines().count(), 3);
    assert_ne!(replanned, rows, "--action-steps 1 changed nothing");
    let e = one_line_error(&eval_with(&["--action-steps", "999"], &p("eval-999")));
    assert!(e.contains("999 action steps"), "{e}");
    // A policy trained on one of the task's two cameras is fed that camera alone.
    let one = p("one-camera");
    let mut args = vec![
        "train", "--config", "reach", "--store", &store, "--out", &one,
    ];
    args.extend([
        "--quiet",
        "--set",
        "train.steps=2",
        "--set",
        "train.batch_size=4",
    ]);
    args.extend(["--set", "data.cameras=[\"image_wrist\"]"]);
    let eval_one = p("eval-one-camera");
    for args in [
        args,
        vec![
            "eval",
            "--checkpoint",
            &one,
            "--task",
            "reach",
            "--episodes",
            "2",
            "--out",
            &eval_one,
        ],
    ] {
        let out = manirep(&args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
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

/// (step, loss bits, grad-norm bits, validation-loss bits) of every metrics row.
fn curve(run: &std::path::Path) -> Vec<(u64, u64, u64, Option<u64>)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["step"].as_u64().unwrap(),
                v["loss"].as_f64().unwrap().to_bits(),
                v["grad_norm"].as_f64().unwrap().to_bits(),
                v.get("val_loss").map(|x| x.as_f64().unwrap().to_bits()),
            )
        })
        .collect()
}

#[test]
fn sigkill_then_resume_gives_the_same_loss_curve() {
    let dir = tempfile::tempdir().unwrap();
    let p = |s: &str| dir.path().join(s).to_str().unwrap().to_string();
    let store = p("reach.zarr");
    assert!(
        manirep(&[
            "demos",
            "--task",
            "reach",
            "--episodes",
            "8",
            "--out",
            &store
        ])
        .status
        .success()
    );
    let args = |run: &str| -> Vec<String> {
        [
            "train",
            "--config",
            "reach",
            "--store",
            &store,
            "--out",
            run,
            "--quiet",
            "--set",
            "train.steps=60",
            "--set",
            "train.batch_size=4",
            "--set",
            "train.checkpoint_every=10",
            "--set",
            "train.log_every=2",
            "--set",
            "data.val_ratio=0.2",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let full = p("full");
    assert!(
        Command::new(env!("CARGO_BIN_EXE_manirep"))
            .args(args(&full))
            .status()
            .unwrap()
            .success()
    );

    let killed = p("killed");
    let mut child = Command::new(env!("CARGO_BIN_EXE_manirep"))
        .args(args(&killed))
        .spawn()
        .unwrap();
    // Kill it once it has passed its first checkpoint (SIGKILL: no cleanup runs).
    let first = dir.path().join("killed/checkpoints/step_00000010.json");
    let t0 = std::time::Instant::now();
    while !first.exists() && t0.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let rows_before = std::fs::read_to_string(dir.path().join("killed/metrics.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert!(
        rows_before < 30,
        "the run finished before it was killed ({rows_before} rows)"
    );
    let mut resume = args(&killed);
    resume.push("--resume".into());
    let out = Command::new(env!("CARGO_BIN_EXE_manirep"))
        .args(&resume)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (a, b) = (
        curve(dir.path().join("full").as_path()),
        curve(dir.path().join("killed").as_path()),
    );
    assert_eq!(a.len(), 30);
    assert_eq!(a.iter().filter(|r| r.3.is_some()).count(), 6);
    assert_eq!(
        a, b,
        "the resumed run's loss curve differs from the uninterrupted one"
    );
}

fn zarr_attr(store: &str, key: &str) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(std::path::Path::new(store).join("zarr.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v["attributes"].get(key).cloned()
}

/// A collection killed mid-way leaves a valid store of its finished episodes; rerunning the
/// same command finishes it without redoing them, and the result equals an uninterrupted run.
#[test]
fn pusht_demos_survive_sigkill_and_resume() {
    let dir = tempfile::tempdir().unwrap();
    let p = |s: &str| dir.path().join(s).to_str().unwrap().to_string();
    let args = |out: &str| -> Vec<String> {
        [
            "demos",
            "--task",
            "pusht:32",
            "--episodes",
            "3",
            "--seed",
            "0",
            "--quiet",
            "--out",
            out,
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let whole = p("whole.zarr");
    let out = Command::new(env!("CARGO_BIN_EXE_manirep"))
        .args(args(&whole))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let cut = p("cut.zarr");
    let mut child = Command::new(env!("CARGO_BIN_EXE_manirep"))
        .args(args(&cut))
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while zarr_attr(&cut, "next_seed").is_none() && t0.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let check = manirep(&["data", "check", &cut]);
    assert!(
        check.status.success(),
        "killed store invalid: {}",
        String::from_utf8_lossy(&check.stderr)
    );
    let out = Command::new(env!("CARGO_BIN_EXE_manirep"))
        .args(args(&cut))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for key in [
        "image_top",
        "ids_wrist",
        "flow_top",
        "action",
        "state",
        "block_pose",
    ] {
        let a = manirep_data::store::EpisodeStore::open(std::path::Path::new(&whole)).unwrap();
        let b = manirep_data::store::EpisodeStore::open(std::path::Path::new(&cut)).unwrap();
        assert_eq!(a.episode_ends(), b.episode_ends());
        let n = a.num_frames();
        assert_eq!(
            a.read(key, 0..n).unwrap(),
            b.read(key, 0..n).unwrap(),
            "{key}"
        );
    }
    // Another task into the same store is refused.
    let mut other = args(&cut);
    other[2] = "pusht:shadow:32".into();
    let err = one_line_error(&manirep(
        &other.iter().map(String::as_str).collect::<Vec<_>>(),
    ));
    assert!(err.contains("another task"), "{err}");

    // A filmstrip of a stored episode, with every overlay.
    let png = p("film.png");
    let out = manirep(&[
        "render",
        "--store",
        &cut,
        "--episode",
        "1",
        "--overlay",
        "ids,flow",
        "--out",
        &png,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
    let err = one_line_error(&manirep(&[
        "render",
        "--store",
        &cut,
        "--episode",
        "9",
        "--out",
        &png,
    ]));
    assert!(err.contains("--episode 9"), "{err}");
}

#[test]
fn render_live_episode_and_bad_options() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("f.png");
    let png = png.to_str().unwrap();
    let out = manirep(&[
        "render",
        "--task",
        "pusht:shadow:32",
        "--seed",
        "0",
        "--frames",
        "4",
        "--overlay",
        "mask,flow",
        "--out",
        png,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(std::path::Path::new(png).exists());
    let err = one_line_error(&manirep(&["render", "--task", "pusht:fog", "--out", png]));
    assert!(err.contains("'fog'"), "{err}");
    let err = one_line_error(&manirep(&[
        "render", "--task", "pusht", "--camera", "side", "--out", png,
    ]));
    assert!(err.contains("side"), "{err}");
    let err = one_line_error(&manirep(&[
        "render",
        "--task",
        "reach",
        "--overlay",
        "flow",
        "--out",
        png,
    ]));
    assert!(err.contains("flow"), "{err}");
}

/// The allocator tunables: the program runs with ours added to the caller's `GLIBC_TUNABLES`
/// (a tunable the caller set keeps the caller's value) and hands its children the caller's
/// setting back. A stand-in "Python" for the robosuite worker records its own environment and
/// the one its parent, the manirep process, was started with, then fails.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[test]
fn glibc_tunables_are_ours_in_the_process_and_the_callers_in_its_children() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().display();
    let python = dir.path().join("python");
    std::fs::write(
        &python,
        format!(
            "#!/bin/sh\nenv > {d}/child_env\ntr '\\0' '\\n' < /proc/$PPID/environ > {d}/parent_env\nexit 3\n"
        ),
    )
    .unwrap();
    std::fs::set_permissions(&python, std::fs::Permissions::from_mode(0o755)).unwrap();
    let child_tunables = || -> Vec<String> {
        std::fs::read_to_string(dir.path().join("child_env"))
            .unwrap()
            .lines()
            .filter(|l| l.starts_with("GLIBC_TUNABLES=") || l.starts_with("MANIREP_GLIBC"))
            .map(String::from)
            .collect()
    };
    for caller in [None, Some("glibc.malloc.mmap_threshold=1048576")] {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_manirep"));
        cmd.args(["demos", "--task", "robosuite:square", "--episodes", "1"])
            .args(["--threads", "1", "--quiet", "--out"])
            .arg(dir.path().join("square.zarr"))
            .env("MANIREP_ROBOSUITE_PYTHON", &python)
            .env_remove("GLIBC_TUNABLES");
        if let Some(c) = caller {
            cmd.env("GLIBC_TUNABLES", c);
        }
        let out = cmd.output().unwrap();
        assert!(!out.status.success(), "the stand-in worker cannot succeed");
        let child = child_tunables();
        let want_child: Vec<String> = caller
            .map(|c| format!("GLIBC_TUNABLES={c}"))
            .into_iter()
            .collect();
        assert_eq!(
            child, want_child,
            "caller {caller:?}: the worker's environment"
        );
        // glibc splits the variable it parsed at its colons in place, so the process's start
        // environment shows the tunables as separate strings.
        let mut set: Vec<String> = std::fs::read_to_string(dir.path().join("parent_env"))
            .unwrap()
            .lines()
            .flat_map(|l| l.trim_start_matches("GLIBC_TUNABLES=").split(':'))
            .filter(|t| t.starts_with("glibc."))
            .map(String::from)
            .collect();
        set.sort();
        let threshold = caller.unwrap_or("glibc.malloc.mmap_threshold=268435456");
        let want = [threshold, "glibc.malloc.trim_threshold=4294967296"];
        assert_eq!(set, want, "caller {caller:?}: the process's tunables");
    }
}

#[test]
fn pickplace_demos_annotate_and_train_with_every_auxiliary_task() {
    let dir = tempfile::tempdir().unwrap();
    let p = |s: &str| dir.path().join(s).to_str().unwrap().to_string();
    let store = p("pickplace.zarr");
    let ok = |out: Output| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    ok(manirep(&[
        "demos",
        "--task",
        "pickplace:48",
        "--episodes",
        "4",
        "--out",
        &store,
        "--quiet",
    ]));
    // Algorithm 2 sees the close on the block and the open over the target in every episode.
    let text = ok(manirep(&["annotate", &store, "--aux", "keypoints"]));
    assert!(text.contains("8 transitions in 4 episodes"), "{text}");
    let run = p("run");
    ok(manirep(&[
        "train",
        "--config",
        "pickplace-mask",
        "--store",
        &store,
        "--out",
        &run,
        "--quiet",
        "--set",
        r#"aux.tasks=["mask","keypoints","flow"]"#,
        "--set",
        "train.steps=4",
        "--set",
        "train.batch_size=4",
        "--set",
        "train.log_every=2",
        "--set",
        "train.checkpoint_every=4",
        "--set",
        "data.val_ratio=0.25",
    ]));
    let last: serde_json::Value = std::fs::read_to_string(dir.path().join("run/metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .next_back()
        .unwrap();
    for task in ["mask", "keypoints", "flow"] {
        let v = last["aux_losses"][task].as_f64();
        assert!(v.is_some_and(f64::is_finite), "{task}: {last}");
    }
    let text = ok(manirep(&[
        "eval",
        "--checkpoint",
        &run,
        "--task",
        "pickplace:48",
        "--episodes",
        "2",
        "--out",
        &p("eval"),
    ]));
    assert!(text.contains("2 episodes"), "{text}");
}

#[path = "../../lerobot/tests/pattern/mod.rs"]
mod pattern;

/// Import the policy fixture `fixture` with `policy import KIND ... --camera CAMERA` into a new
/// run under `tmp` and roll it out for one PushT episode at 96 x 96 (`eval_extra` added to
/// `eval`). Returns the import's output, the run directory and the import's arguments.
fn import_and_roll_out(
    tmp: &std::path::Path,
    fixture: &str,
    kind: &str,
    camera: &str,
    eval_extra: &[&str],
) -> (String, String, Vec<String>) {
    let dir = pattern::saved_policy(fixture, tmp).display().to_string();
    let run = tmp.join("run").display().to_string();
    let import: Vec<String> = ["policy", "import", kind, &dir, "--out", &run]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let args: Vec<&str> = import.iter().map(String::as_str).collect();
    let text = common::manirep_ok(&[&args[..], &["--camera", camera]].concat());
    let evald = tmp.join("eval").display().to_string();
    let eval = ["eval", "--checkpoint", &run, "--task", "pusht:96"];
    let rest = ["--episodes", "1", "--threads", "1", "--out", &evald];
    common::manirep_ok(&[&eval[..], eval_extra, &rest[..]].concat());
    let rows = std::fs::read_to_string(tmp.join("eval/results.jsonl")).unwrap();
    assert_eq!(rows.lines().count(), 1, "{rows}");
    (text, run, import)
}

/// A Diffusion Policy saved by LeRobot (its weights a pattern, crates/lerobot/tests/policy.rs
/// checks their arithmetic) becomes a run directory that `policy info` reads and `eval` rolls
/// out on PushT at LeRobot's 96 x 96, its camera renamed to the task's.
#[test]
fn a_lerobot_policy_imports_and_evaluates_on_pusht() {
    let tmp = tempfile::tempdir().unwrap();
    let (text, run, import) = import_and_roll_out(
        tmp.path(),
        "policy-pusht",
        "lerobot",
        "observation.image=top",
        &[],
    );
    assert!(
        text.contains("[\"image_top\"]") && text.contains("Ddim"),
        "{text}"
    );
    let info = common::manirep_ok(&["policy", "info", &run]);
    assert!(info.contains("image_top"), "{info}");
    // A second import into the same directory, and a directory that is not a policy, are
    // refused with one line naming the place.
    let import: Vec<&str> = import.iter().map(String::as_str).collect();
    let err = one_line_error(&manirep(&import));
    assert!(err.contains("not empty"), "{err}");
    let other = tmp.path().join("other").display().to_string();
    let err = one_line_error(&manirep(&[
        "policy", "import", "lerobot", &run, "--out", &other,
    ]));
    assert!(err.contains("config.json"), "{err}");
}

#[test]
fn a_diffusion_policy_checkpoint_imports_and_evaluates_on_pusht() {
    let tmp = tempfile::tempdir().unwrap();
    let (text, _, import) = import_and_roll_out(
        tmp.path(),
        "dp-pusht",
        "diffusion-policy",
        "image=top",
        &["--sampler", "ddim-8"],
    );
    assert!(
        text.contains("[\"image_top\"]")
            && text.contains("[\"agent_pos\"]")
            && text.contains("Ddpm"),
        "{text}"
    );
    let import: Vec<&str> = import.iter().map(String::as_str).collect();
    let err = one_line_error(&manirep(&import));
    assert!(err.contains("not empty"), "{err}");
}
