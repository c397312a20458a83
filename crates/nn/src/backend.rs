//! Device selection. The `flex` CPU backend is the default; `cuda` is a cargo feature.

use burn::module::Module;
use burn::tensor::Device;
use std::sync::{Mutex, PoisonError};

/// Which compute device a run uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum DeviceKind {
    /// burn's pure-Rust `flex` CPU backend.
    #[default]
    Cpu,
    /// burn's CUDA backend (cargo feature `cuda`).
    Cuda,
}

impl std::str::FromStr for DeviceKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda),
            other => Err(format!("unknown device '{other}' (expected cpu or cuda)")),
        }
    }
}

/// The inference device of the given kind (no autodiff).
pub fn device(kind: DeviceKind) -> Result<Device, String> {
    match kind {
        DeviceKind::Cpu => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        DeviceKind::Cuda => Ok(Device::cuda(0)),
        #[cfg(not(feature = "cuda"))]
        DeviceKind::Cuda => Err(
            "this manirep was built without CUDA; rebuild with `--features cuda` (docs/GPU.md)"
                .into(),
        ),
    }
}

/// The training device: the same device with gradients recorded.
pub fn train_device(kind: DeviceKind) -> Result<Device, String> {
    device(kind).map(|d| d.autodiff())
}

/// Serialises every use of burn's random generator in this process.
static RNG: Mutex<()> = Mutex::new(());

/// Seed burn's random generator and run `draw` with nobody else drawing from it. burn's CPU
/// backend keeps one generator for the whole process, so two threads drawing at once
/// interleave their draws and each gets other values than its seed gives alone: the aux tests'
/// paired runs diverged from their first step in CI that way. Modules draw their parameters
/// lazily, at first use, after `draw` has returned: build them with [`seeded_module`].
pub fn seeded<T>(device: &Device, seed: u64, draw: impl FnOnce() -> T) -> T {
    let _only_us = RNG.lock().unwrap_or_else(PoisonError::into_inner);
    device.seed(seed);
    draw()
}

/// Build a module with its initial parameters drawn from `seed` before this returns, whatever
/// other threads do. Every module construction in manirep goes through here, those whose
/// weights are then loaded from a checkpoint included (their lazy draws would otherwise
/// interleave with a concurrent seeded build's). Tested end to end by the policy crate's
/// `runs_on_concurrent_threads_match_a_run_alone`: a test here would share its process with
/// tests that draw without the lock.
pub fn seeded_module<M: Module>(device: &Device, seed: u64, build: impl FnOnce() -> M) -> M {
    seeded(device, seed, || {
        let m = build();
        crate::params::draw_initial_values(&m);
        m
    })
}
