//! Device selection. The `flex` CPU backend is the default; `cuda` is a cargo feature.

use burn::tensor::Device;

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
