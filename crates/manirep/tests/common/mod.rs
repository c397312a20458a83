//! Helpers shared by the command-line tests: running the `manirep` binary under test.
#![allow(dead_code)] // each test file uses its own subset

use std::process::{Command, Output};

/// Run `manirep args` and return what it did, whether it succeeded or not.
pub fn manirep(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_manirep"))
        .args(args)
        .output()
        .expect("the manirep binary runs")
}

/// Run `manirep args`, which must succeed; its stdout followed by its stderr.
pub fn manirep_ok(args: &[&str]) -> String {
    succeeded(args, manirep(args))
}

/// The stdout followed by the stderr of a `manirep args` that must have succeeded.
pub fn succeeded(args: &[&str], out: Output) -> String {
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "manirep {args:?} failed:\n{text}");
    text
}
