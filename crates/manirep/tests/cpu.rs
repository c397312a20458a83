//! The machine a run lands on, at the command line: `train.precision = "bf16"` trains where
//! oneDNN has bf16 convolutions and is refused in one line, before anything is written,
//! elsewhere; an unknown `ONEDNN_MAX_CPU_ISA` is refused; every run's config.toml and every
//! benchmark name the CPU and the kernels chosen.
//!
//! The expectation comes from the library's own report of this process, which
//! crates/nn/tests/cpu.rs checks against the CPU's features and the cap.

use std::process::{Command, Output};

mod common;
use common::manirep;

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn train(store: &str, run: &str, precision: &str) -> Output {
    let precision = format!("train.precision={precision}");
    manirep(&[
        "train",
        "--config",
        "reach",
        "--store",
        store,
        "--out",
        run,
        "--quiet",
        "--set",
        "train.steps=2",
        "--set",
        "train.batch_size=4",
        "--set",
        &precision,
    ])
}

#[test]
fn bf16_trains_where_the_cpu_has_it_and_is_refused_in_one_line_elsewhere() {
    let dir = tempfile::tempdir().unwrap();
    let p = |s: &str| dir.path().join(s).to_str().unwrap().to_string();
    let store = p("reach.zarr");
    let out = manirep(&[
        "demos",
        "--task",
        "reach",
        "--episodes",
        "3",
        "--out",
        &store,
    ]);
    assert!(out.status.success(), "{}", stderr(&out));

    let out = train(&store, &p("f32"), "f32");
    assert!(out.status.success(), "{}", stderr(&out));
    let config = std::fs::read_to_string(dir.path().join("f32/config.toml")).unwrap();
    let report = manirep_nn::cpu::report();
    let header = config.lines().next().unwrap();
    assert!(
        header.starts_with("# ") && header.contains(&report.model),
        "{header}"
    );
    assert!(
        header.contains(&format!("kernels {}", report.kernels)),
        "{header}"
    );

    let out = train(&store, &p("bf16"), "bf16");
    if report.bf16_conv {
        assert!(out.status.success(), "{}", stderr(&out));
        let config = std::fs::read_to_string(dir.path().join("bf16/config.toml")).unwrap();
        assert!(config.contains("precision = \"bf16\""), "{config}");
    } else {
        assert!(
            !out.status.success(),
            "bf16 trained without bf16 convolutions"
        );
        let err = stderr(&out);
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(
            err.starts_with("error: train.precision = \"bf16\": bf16 convolutions need"),
            "{err}"
        );
        assert!(
            !dir.path().join("bf16").exists(),
            "the refused run wrote files"
        );
    }
}

#[test]
fn an_unknown_isa_cap_is_refused_with_the_accepted_names() {
    let out = Command::new(env!("CARGO_BIN_EXE_manirep"))
        .args(["data", "info", "/not/here.zarr"])
        .env("ONEDNN_MAX_CPU_ISA", "avx3")
        .output()
        .expect("binary runs");
    assert!(!out.status.success());
    let err = stderr(&out);
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(
        err.contains("ONEDNN_MAX_CPU_ISA='avx3'") && err.contains("AVX2, AVX2_VNNI"),
        "{err}"
    );
}

#[test]
fn benchmarks_name_the_cpu_and_the_kernels() {
    let out = manirep(&[
        "bench",
        "env",
        "--task",
        "reach",
        "--steps",
        "50",
        "--threads",
        "1",
        "--repeats",
        "1",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let report = manirep_nn::cpu::report();
    assert_eq!(v["cpu"]["model"], report.model.as_str());
    assert_eq!(v["cpu"]["kernels"], report.kernels);
    assert_eq!(v["cpu"]["conv"], report.conv.as_str());
}
