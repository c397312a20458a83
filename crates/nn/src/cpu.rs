//! What the CPU offers, how far a run may use it, and which kernels manirep chose on it.
//!
//! One variable caps the instruction set of every CPU kernel of a run: `ONEDNN_MAX_CPU_ISA`
//! (or its older name `DNNL_MAX_CPU_ISA`), which oneDNN reads itself and manirep's own kernels
//! ([`crate::simd`]) honour too, so that a machine with AVX-512 runs a test suite or a benchmark
//! as an AVX2-only machine would (`ONEDNN_MAX_CPU_ISA=AVX2`). burn's matrix products (the
//! `gemm` crate) pick their kernels themselves and are not capped.
//!
//! [`report`] names the CPU, its vector features, the cap and the paths chosen: benchmarks print
//! it and every training run writes it at the top of its `config.toml`, so that a figure always
//! says where it came from.

use crate::simd::Width;

/// The values oneDNN 2.6 accepts for `ONEDNN_MAX_CPU_ISA`, each with the widest vectors it
/// lets manirep's kernels use and whether oneDNN can convolve in bf16 under it (bf16
/// convolutions need `avx512_core` or above).
const CAPS: [(&str, Width, bool); 11] = [
    ("SSE41", Width::Baseline, false),
    ("AVX", Width::Baseline, false),
    ("AVX2", Width::Avx2, false),
    ("AVX2_VNNI", Width::Avx2, false),
    ("AVX512_MIC", Width::Avx2, false),
    ("AVX512_MIC_4OPS", Width::Avx2, false),
    ("AVX512_CORE", Width::Avx512, true),
    ("AVX512_CORE_VNNI", Width::Avx512, true),
    ("AVX512_CORE_BF16", Width::Avx512, true),
    ("AVX512_CORE_AMX", Width::Avx512, true),
    ("ALL", Width::Avx512, true),
];

/// A run's instruction-set cap, from `ONEDNN_MAX_CPU_ISA` or `DNNL_MAX_CPU_ISA`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct IsaCap {
    /// The variable's value, upper-cased (one of oneDNN's names).
    pub name: String,
    /// The widest vectors manirep's kernels may use under it.
    pub width: Width,
    /// Whether oneDNN's bf16 convolutions stay allowed under it.
    pub bf16: bool,
}

/// The cap set in the environment (`ONEDNN_MAX_CPU_ISA` first, as oneDNN reads them):
/// `Ok(None)` without one or with an empty value, an error naming the variable and the accepted
/// values for a value oneDNN does not know.
pub fn isa_cap() -> Result<Option<IsaCap>, String> {
    for var in ["ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"] {
        if let Ok(value) = std::env::var(var)
            && !value.trim().is_empty()
        {
            return parse_cap(&value)
                .map(Some)
                .map_err(|accepted| format!("{var}='{value}': expected one of {accepted}"));
        }
    }
    Ok(None)
}

/// The cap named `value` (any case), or the list of accepted names.
pub fn parse_cap(value: &str) -> Result<IsaCap, String> {
    let name = value.trim().to_ascii_uppercase();
    CAPS.iter()
        .find(|(n, _, _)| *n == name)
        .map(|&(_, width, bf16)| IsaCap {
            name: name.clone(),
            width,
            bf16,
        })
        .ok_or_else(|| {
            CAPS.iter()
                .map(|(n, _, _)| *n)
                .collect::<Vec<_>>()
                .join(", ")
        })
}

/// The CPU's vector features that decide manirep's and oneDNN's kernels, as Rust names them.
pub fn features() -> Vec<&'static str> {
    let mut found = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        macro_rules! probe {
            ($($f:tt),*) => {
                $(if is_x86_feature_detected!($f) { found.push($f); })*
            };
        }
        probe!(
            "avx",
            "avx2",
            "fma",
            "avx512f",
            "avx512bw",
            "avx512dq",
            "avx512vl",
            "avx512vnni",
            "avx512bf16"
        );
    }
    found
}

/// The CPU's model name as the kernel reports it (Linux), or "unknown".
pub fn model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|text| {
            text.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// Where a run's numbers come from: the CPU, the cap, and the kernel paths chosen.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CpuReport {
    /// The CPU's model name.
    pub model: String,
    /// Its vector features ([`features`]).
    pub features: Vec<&'static str>,
    /// `ONEDNN_MAX_CPU_ISA` as set (upper-cased), if any.
    pub max_isa: Option<String>,
    /// The vector width of manirep's own kernels: "avx512", "avx2" or "baseline".
    pub kernels: &'static str,
    /// Where convolutions run: "onednn X.Y.Z" or "burn".
    pub conv: String,
    /// The widest instruction set oneDNN dispatches to (its own name), when it is loaded.
    pub onednn_isa: Option<&'static str>,
    /// Whether bf16 convolutions are available (`train.precision = "bf16"`).
    pub bf16_conv: bool,
}

/// The report for this process.
pub fn report() -> CpuReport {
    CpuReport {
        model: model(),
        features: features(),
        max_isa: isa_cap().ok().flatten().map(|c| c.name),
        kernels: crate::simd::width().name(),
        conv: crate::conv::conv_path(),
        onednn_isa: crate::conv::onednn_isa(),
        bf16_conv: crate::conv::bf16_support().is_ok(),
    }
}

impl std::fmt::Display for CpuReport {
    /// One line: `AMD EPYC [avx avx2 fma]; kernels avx2; onednn 2.6.3 (avx2); bf16 no`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} [{}]", self.model, self.features.join(" "))?;
        if let Some(cap) = &self.max_isa {
            write!(f, " capped at {cap}")?;
        }
        write!(f, "; kernels {}; conv {}", self.kernels, self.conv)?;
        if let Some(isa) = self.onednn_isa {
            write!(f, " ({isa})")?;
        }
        write!(
            f,
            "; bf16 conv {}",
            if self.bf16_conv { "yes" } else { "no" }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn caps_parse_in_any_case_and_unknown_names_list_the_accepted_ones() {
        let avx2 = parse_cap("avx2").unwrap();
        assert_eq!(
            (avx2.name.as_str(), avx2.width, avx2.bf16),
            ("AVX2", Width::Avx2, false)
        );
        assert_eq!(parse_cap(" AVX ").unwrap().width, Width::Baseline);
        let core = parse_cap("Avx512_Core_Amx").unwrap();
        assert_eq!((core.width, core.bf16), (Width::Avx512, true));
        let err = parse_cap("avx3").unwrap_err();
        assert!(
            err.starts_with("SSE41, AVX, AVX2") && err.ends_with("ALL"),
            "{err}"
        );
    }
}
