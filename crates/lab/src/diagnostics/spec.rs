//! The diagnostics study file (`studies/diagnostics-*.toml`, `kind = "diagnostics"`): where
//! the encoders come from, the frozen-encoder heads trained on each (methods x demonstration
//! counts x seeds), the probes, and the tasks (in and out of distribution) the heads are
//! rolled out in. Unknown keys are errors that name them.

use anyhow::{Context, Result, bail};
use manirep_policy::RunConfig;
use manirep_policy::config::AuxTask;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The value of `kind` that marks a diagnostics study.
pub const KIND: &str = "diagnostics";

/// A whole diagnostics study.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiagnosticsSpec {
    /// Always `"diagnostics"`.
    pub kind: String,
    /// Short name (directory-safe).
    pub name: String,
    /// One paragraph for the report: what the grid is and why it has this size.
    #[serde(default)]
    pub description: String,
    /// Task of the demonstrations and of the in-distribution rollouts, e.g. `pusht:48`.
    pub task: String,
    /// Demonstrations collected (the heads split off 10 % for validation, by seed).
    pub episodes: usize,
    /// First scenario seed of the collection.
    #[serde(default)]
    pub demo_seed: u64,
    /// An existing store to use instead of collecting `store.zarr` (relative to the file).
    #[serde(default)]
    pub store: Option<PathBuf>,
    /// The camera every encoder is judged on (its embeddings feed the heads and probes).
    pub camera: String,
    /// Out-of-distribution tasks the heads are also rolled out in (e.g. `pusht:48:clutter`),
    /// at the largest demonstration count of each method.
    #[serde(default)]
    pub ood: Vec<String>,
    /// Demonstration counts (training episodes kept after the validation split).
    pub demos: Vec<usize>,
    /// Head seeds (split, initialisation, batches).
    pub seeds: Vec<u64>,
    /// Jobs run at once (each gets cores / workers threads).
    #[serde(default = "one")]
    pub workers: usize,
    /// Where embeddings, heads, probes and rollouts run (`cuda` needs a build with the
    /// feature; pretraining and policy encoders follow their configuration's `device`).
    #[serde(default)]
    pub device: manirep_nn::backend::DeviceKind,
    /// The encoders compared.
    #[serde(rename = "encoder")]
    pub encoders: Vec<EncoderSpec>,
    /// The heads trained on each encoder.
    #[serde(rename = "method")]
    pub methods: Vec<MethodSpec>,
    /// Rollouts.
    pub eval: EvalSpec,
    /// Probes.
    #[serde(default)]
    pub probes: ProbeSpec,
    /// Policies another study trained on this study's encoders, whose outcomes join the
    /// encoder table beside the heads' (e.g. frozen-encoder bc-mlp policies, where the
    /// seed's heads do not succeed).
    #[serde(default, rename = "downstream")]
    pub downstream: Vec<DownstreamSpec>,
}

/// A study (`manirep study`) whose methods are named after this study's encoders and train a
/// policy on each of them: its success and mean max reward become the encoder table's
/// `<name>_success` and `<name>_coverage`, correlated with the probes like the heads'.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DownstreamSpec {
    /// Column prefix (letters, digits, `_`; not a head's name).
    pub name: String,
    /// Caption in the report (default: the name).
    #[serde(default)]
    pub label: Option<String>,
    /// That study's directory (its `results.jsonl`; relative to the study file).
    pub study: PathBuf,
    /// Its setting to read (default: its only one).
    #[serde(default)]
    pub setting: Option<String>,
}

impl DownstreamSpec {
    /// The label in tables.
    pub fn caption(&self) -> &str {
        self.label.as_deref().unwrap_or(&self.name)
    }

    /// Its two columns of the encoder table: success, then mean max reward.
    pub fn columns(&self) -> [String; 2] {
        [
            format!("{}_success", self.name),
            format!("{}_coverage", self.name),
        ]
    }
}

fn one() -> usize {
    1
}

/// Where an encoder comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Source {
    /// Freshly drawn weights of `config`'s encoder (`manirep encoder init`).
    Init,
    /// Pretrained by `objective` alone on the study's store (`manirep pretrain`).
    Pretrain,
    /// The camera encoder of a policy trained on the study's store with `config`
    /// (`manirep train`, then `encoder extract`): Diffusion Policy with or without
    /// auxiliary tasks.
    Policy,
    /// A converted PyTorch checkpoint (`manirep encoder import`).
    Import,
    /// One camera of an existing manirep checkpoint (`manirep encoder extract`).
    Checkpoint,
    /// Another encoder of the study fine-tuned by seed 001's Task Fusion Decoder on the
    /// study's store (`manirep finetune`, after `manirep annotate --aux tfd`).
    Finetune,
}

/// One encoder of the comparison.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSpec {
    /// Short name (directory-safe); the encoder's name in the study's zoo.
    pub name: String,
    /// Row label (default: the name).
    #[serde(default)]
    pub label: Option<String>,
    /// Where it comes from.
    pub from: Source,
    /// `init`, `pretrain`, `policy`: the configuration (preset or file) of the network and
    /// recipe.
    #[serde(default)]
    pub config: Option<String>,
    /// `pretrain`: the objectives (comma-separated, as `manirep pretrain --objective`).
    #[serde(default)]
    pub objective: Option<String>,
    /// `pretrain`, `policy`: training steps.
    #[serde(default)]
    pub steps: Option<usize>,
    /// `init`, `pretrain`, `policy`: seed.
    #[serde(default)]
    pub seed: u64,
    /// `pretrain`, `policy`: further overrides; `init`: overrides of its config (e.g. its
    /// `policy.crop`).
    #[serde(default)]
    pub set: Vec<String>,
    /// `import`: the converted `.safetensors`; `checkpoint`: the checkpoint (relative to the
    /// study file).
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// `finetune`: the study's encoder it starts from (listed before it).
    #[serde(default)]
    pub base: Option<String>,
}

impl EncoderSpec {
    /// The label in tables and legends.
    pub fn caption(&self) -> &str {
        self.label.as_deref().unwrap_or(&self.name)
    }

    /// The configuration of an `init`, `pretrain` or `policy` encoder, as the command will
    /// resolve it.
    pub fn run_config(&self) -> Result<Option<RunConfig>> {
        let config = match self.from {
            Source::Pretrain => {
                let objective = self.objective.as_deref().unwrap_or_default();
                let mut set = self.set.clone();
                set.push(format!("aux.tasks=[{objective}]"));
                let own = format!("pusht-{objective}");
                let preset = manirep_policy::config::PRESETS
                    .iter()
                    .any(|(n, _)| *n == own);
                let name = self
                    .config
                    .clone()
                    .unwrap_or_else(|| if preset { own } else { "pusht-baseline".into() });
                (name, set)
            }
            Source::Policy | Source::Init => {
                (self.config.clone().unwrap_or_default(), self.set.clone())
            }
            _ => return Ok(None),
        };
        RunConfig::load(&config.0, &config.1)
            .map(Some)
            .map_err(anyhow::Error::msg)
    }

    /// The ground truth its training reads from the store (`manirep annotate` before it).
    pub fn aux_tasks(&self) -> Result<Vec<AuxTask>> {
        if self.from == Source::Init {
            return Ok(Vec::new());
        }
        Ok(self
            .run_config()?
            .map(|c| c.aux.tasks.clone())
            .unwrap_or_default())
    }

    fn validate(&self) -> Result<()> {
        let need = |what: bool, key: &str| -> Result<()> {
            if !what {
                bail!("{key} is required for from = {:?}", self.from);
            }
            Ok(())
        };
        match self.from {
            Source::Init => need(self.config.is_some(), "config")?,
            Source::Pretrain => need(self.objective.is_some(), "objective")?,
            Source::Policy => need(self.config.is_some(), "config")?,
            Source::Import | Source::Checkpoint => need(self.path.is_some(), "path")?,
            Source::Finetune => need(self.base.is_some(), "base")?,
        }
        if let Some(p) = &self.path
            && !p.exists()
        {
            bail!("path {} does not exist", p.display());
        }
        if self.steps == Some(0) {
            bail!("steps must be at least 1");
        }
        self.run_config()?;
        Ok(())
    }
}

/// The two frozen-encoder policy classes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// Behaviour cloning (`manirep frozen bc`).
    Bc,
    /// Reward-free offline RL (`manirep frozen iql`).
    Iql,
}

impl Head {
    /// Every head (their names prefix the encoder table's columns).
    pub const ALL: [Head; 2] = [Head::Bc, Head::Iql];

    /// The subcommand and the name in tables.
    pub fn name(self) -> &'static str {
        match self {
            Head::Bc => "bc",
            Head::Iql => "iql",
        }
    }
}

/// One head trained on every encoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodSpec {
    /// Which head.
    pub head: Head,
    /// Gradient steps (the seed's 10,000).
    #[serde(default = "d_steps")]
    pub steps: usize,
    /// Demonstration counts of this head (default: the study's).
    #[serde(default)]
    pub demos: Option<Vec<usize>>,
    /// Seeds of this head (default: the study's).
    #[serde(default)]
    pub seeds: Option<Vec<u64>>,
}

fn d_steps() -> usize {
    10_000
}

/// Rollouts of every head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    /// Episodes per rollout (scenario seeds first_seed, first_seed + 1, ...).
    pub episodes: usize,
    /// First scenario seed (the same scenarios for every head and task).
    #[serde(default = "d_first")]
    pub first_seed: u64,
}

fn d_first() -> u64 {
    100_000
}

/// Probes of every encoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProbeSpec {
    /// Steps of each linear keypoint probe (0: none).
    #[serde(default = "d_steps")]
    pub keypoint_steps: usize,
    /// Frame offsets of the reconstruction probes (empty: none).
    #[serde(default = "d_offsets")]
    pub recon_offsets: Vec<usize>,
    /// Steps of each reconstruction probe.
    #[serde(default = "d_recon_steps")]
    pub recon_steps: usize,
    /// The study's encoder (a VGG-16 import) whose perceptual loss the reconstruction probes
    /// add to their pixel MSE, as seed 003 trains them (none: pixel MSE alone).
    #[serde(default)]
    pub perceptual: Option<String>,
    /// Action-modality analyses (Appendix F): `umap-hdbscan`, `optics` (empty: none).
    #[serde(default)]
    pub modality: Vec<String>,
    /// Frames each modality analysis clusters.
    #[serde(default = "d_modality_frames")]
    pub modality_frames: usize,
}

fn d_modality_frames() -> usize {
    4000
}

fn d_offsets() -> Vec<usize> {
    vec![0, 5, 20]
}

fn d_recon_steps() -> usize {
    3_000
}

impl Default for ProbeSpec {
    fn default() -> Self {
        Self {
            keypoint_steps: d_steps(),
            recon_offsets: d_offsets(),
            recon_steps: d_recon_steps(),
            perceptual: None,
            modality: Vec::new(),
            modality_frames: d_modality_frames(),
        }
    }
}

impl MethodSpec {
    /// Demonstration counts of this head.
    pub fn demos<'a>(&'a self, spec: &'a DiagnosticsSpec) -> &'a [usize] {
        self.demos.as_deref().unwrap_or(&spec.demos)
    }

    /// Seeds of this head.
    pub fn seeds<'a>(&'a self, spec: &'a DiagnosticsSpec) -> &'a [u64] {
        self.seeds.as_deref().unwrap_or(&spec.seeds)
    }
}

/// `path` with each `dir/..` pair removed (`studies/../runs/x` is `runs/x`), so that reports
/// name a downstream study as a user would.
fn without_parent_steps(path: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in path.components() {
        match c {
            Component::ParentDir
                if matches!(out.components().next_back(), Some(Component::Normal(_))) =>
            {
                out.pop();
            }
            c => out.push(c),
        }
    }
    out
}

/// Whether `path` is a diagnostics study file (its `kind`).
pub fn is_diagnostics(path: &Path) -> Result<bool> {
    let value: toml::Value = crate::spec::read_toml(path)?;
    Ok(value.get("kind").and_then(|k| k.as_str()) == Some(KIND))
}

impl DiagnosticsSpec {
    /// Read and check a study file; relative paths become relative to its directory.
    pub fn load(path: &Path) -> Result<Self> {
        let mut spec: DiagnosticsSpec = crate::spec::read_toml(path)?;
        let base = path.parent().unwrap_or(Path::new("."));
        let fix = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        if let Some(p) = &mut spec.store {
            fix(p);
        }
        for d in &mut spec.downstream {
            fix(&mut d.study);
            d.study = without_parent_steps(&d.study);
        }
        for e in &mut spec.encoders {
            if let Some(p) = &mut e.path {
                fix(p);
            }
            if let Some(c) = &mut e.config
                && c.ends_with(".toml")
                && Path::new(c.as_str()).is_relative()
            {
                *c = base.join(&*c).display().to_string();
            }
        }
        spec.validate()
            .with_context(|| format!("study {}", path.display()))?;
        Ok(spec)
    }

    /// Consistency checks, each naming the key at fault.
    pub fn validate(&self) -> Result<()> {
        if self.kind != KIND {
            bail!(
                "kind = '{}': a diagnostics study has kind = '{KIND}'",
                self.kind
            );
        }
        crate::spec::safe_name("study", &self.name)?;
        if self.encoders.is_empty() || self.methods.is_empty() {
            bail!("a diagnostics study needs at least one [[encoder]] and one [[method]]");
        }
        if self.demos.is_empty() || self.seeds.is_empty() || self.demos.contains(&0) {
            bail!("demos and seeds must not be empty, and every demonstration count at least 1");
        }
        if self.episodes == 0 || self.eval.episodes == 0 || self.workers == 0 {
            bail!("episodes, eval.episodes and workers must be at least 1");
        }
        for t in std::iter::once(&self.task).chain(&self.ood) {
            manirep_bridge::check_task(t).map_err(|e| anyhow::anyhow!("task '{t}': {e}"))?;
        }
        for (i, e) in self.encoders.iter().enumerate() {
            crate::spec::safe_name("encoder", &e.name)?;
            if self.encoders[..i].iter().any(|o| o.name == e.name) {
                bail!("encoder '{}' appears twice", e.name);
            }
            e.validate()
                .with_context(|| format!("encoder '{}'", e.name))?;
            if let Some(b) = &e.base
                && !self.encoders[..i].iter().any(|o| &o.name == b)
            {
                bail!(
                    "encoder '{}': base = '{b}' is not an encoder listed before it",
                    e.name
                );
            }
        }
        for (i, m) in self.methods.iter().enumerate() {
            if self.methods[..i].iter().any(|o| o.head == m.head) {
                bail!("method '{}' appears twice", m.head.name());
            }
            if m.steps == 0 || m.demos(self).is_empty() || m.demos(self).contains(&0) {
                bail!(
                    "method '{}': steps and every demonstration count must be at least 1",
                    m.head.name()
                );
            }
        }
        if self.probes.recon_steps == 0 && !self.probes.recon_offsets.is_empty() {
            bail!("probes.recon_steps must be at least 1");
        }
        if let Some(p) = &self.probes.perceptual
            && !self.encoders.iter().any(|e| &e.name == p)
        {
            bail!("probes.perceptual = '{p}' is not one of the study's encoders");
        }
        for m in &self.probes.modality {
            if !["umap-hdbscan", "optics"].contains(&m.as_str()) {
                bail!("probes.modality: '{m}' is not umap-hdbscan or optics");
            }
        }
        for (i, d) in self.downstream.iter().enumerate() {
            let column_safe = !d.name.is_empty()
                && d.name
                    .chars()
                    .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_');
            if !column_safe {
                bail!(
                    "downstream.name = '{}': use lower-case letters, digits and '_'",
                    d.name
                );
            }
            if Head::ALL.iter().any(|h| h.name() == d.name)
                || self.downstream[..i].iter().any(|o| o.name == d.name)
            {
                bail!(
                    "downstream.name = '{}' is taken (by a head or another downstream)",
                    d.name
                );
            }
        }
        Ok(())
    }

    /// Whether an encoder is fine-tuned (the store gets seed 001's labels first).
    pub fn finetunes(&self) -> bool {
        self.encoders.iter().any(|e| e.from == Source::Finetune)
    }

    /// The ground truth any encoder's training reads (annotated into the store first).
    pub fn aux_tasks(&self) -> Result<Vec<AuxTask>> {
        let mut all = Vec::new();
        for e in &self.encoders {
            for t in e.aux_tasks()? {
                if !all.contains(&t) {
                    all.push(t);
                }
            }
        }
        Ok(all)
    }

    /// The rollout tasks: in distribution first.
    pub fn tasks(&self) -> Vec<&str> {
        std::iter::once(self.task.as_str())
            .chain(self.ood.iter().map(String::as_str))
            .collect()
    }

    /// The store path: the given one, else `out/store.zarr`.
    pub fn store_path(&self, out: &Path) -> PathBuf {
        self.store.clone().unwrap_or_else(|| out.join("store.zarr"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn studies() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../studies")
    }

    #[test]
    fn the_shipped_studies_load_and_plan_their_grid() {
        let spec = DiagnosticsSpec::load(&studies().join("diagnostics-cpu.toml")).unwrap();
        assert!(is_diagnostics(&studies().join("diagnostics-cpu.toml")).unwrap());
        assert!(!is_diagnostics(&studies().join("pusht-cpu.toml")).unwrap());
        assert_eq!(spec.encoders.len(), 7);
        let aux = spec.aux_tasks().unwrap();
        assert!(aux.contains(&AuxTask::Keypoints) && aux.contains(&AuxTask::Contrastive));
        let jobs = crate::diagnostics::jobs::plan(&spec, Path::new("/s"), 1);
        // Per encoder: zoo entry, embeddings, 2 probes; BC 3 counts x 2 seeds, rolled out in
        // distribution (4) and on 4 tasks at 40 demonstrations (2 x 4); IQL 1 head x 4 tasks.
        // And two modality analyses.
        assert_eq!(jobs.len(), 7 * (4 + 6 + 4 + 8 + 1 + 4 + 2));
        let embeds: Vec<&crate::diagnostics::jobs::Job> =
            jobs.iter().filter(|j| j.writes_store).collect();
        assert_eq!(embeds.len(), 7);
        assert!(
            embeds[1].deps.contains(&embeds[0].id),
            "embeddings are written one encoder at a time"
        );
        DiagnosticsSpec::load(&studies().join("diagnostics-smoke.toml")).unwrap();
    }

    #[test]
    fn a_downstream_study_is_read_beside_the_file_and_its_column_names_are_checked() {
        let file = studies().join("diagnostics-pickplace-cpu.toml");
        let spec = DiagnosticsSpec::load(&file).unwrap();
        assert_eq!(spec.downstream.len(), 2);
        let d = &spec.downstream[0];
        assert_eq!(d.columns(), ["bc_mlp_success", "bc_mlp_coverage"]);
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        assert_eq!(
            d.study,
            without_parent_steps(&repo.join("runs/diagnostics-pickplace-downstream"))
        );
        assert!(
            !d.study
                .components()
                .any(|c| c == std::path::Component::ParentDir)
        );
        let text = std::fs::read_to_string(&file).unwrap();
        let dir = tempfile::tempdir().unwrap();
        for (name, why) in [("bc-mlp", "lower-case letters"), ("bc", "is taken")] {
            let bad = dir.path().join("bad.toml");
            std::fs::write(
                &bad,
                text.replace("name = \"bc_mlp\"", &format!("name = \"{name}\"")),
            )
            .unwrap();
            let e = format!("{:#}", DiagnosticsSpec::load(&bad).unwrap_err());
            assert!(
                e.contains(&format!("downstream.name = '{name}'")) && e.contains(why),
                "{e}"
            );
        }
    }

    #[test]
    fn the_tfd_studies_label_the_store_before_fine_tuning_after_their_base() {
        use crate::diagnostics::jobs::plan;
        for name in ["tfd-pickplace-cpu", "tfd-pusht-cpu"] {
            let spec = DiagnosticsSpec::load(&studies().join(format!("{name}.toml"))).unwrap();
            assert!(spec.finetunes(), "{name}");
            let jobs = plan(&spec, Path::new("/s"), 1);
            assert_eq!(jobs[0].id, "annotate/tfd", "{name}");
            assert!(jobs[0].writes_store);
            let tuned = jobs
                .iter()
                .find(|j| j.id == "encoder/dp-tfd-space")
                .unwrap();
            assert_eq!(tuned.deps, ["encoder/dp", "annotate/tfd"], "{name}");
            let args = &tuned.steps[0].args;
            assert!(args.iter().any(|a| a == "finetune"), "{args:?}");
            assert!(args.iter().any(|a| a == "tasks=\"space\""), "{args:?}");
        }
        // The transfer study reads another study's checkpoint, and names it when it is absent.
        let dir = tempfile::tempdir().unwrap();
        let copy = dir.path().join("studies/tfd-transfer-cpu.toml");
        std::fs::create_dir_all(copy.parent().unwrap()).unwrap();
        std::fs::copy(studies().join("tfd-transfer-cpu.toml"), &copy).unwrap();
        let e = format!("{:#}", DiagnosticsSpec::load(&copy).unwrap_err());
        assert!(
            e.contains("encoder 'pusht-dp'") && e.contains("tfd-pusht-cpu/encoders/dp"),
            "{e}"
        );
        std::fs::create_dir_all(dir.path().join("runs/tfd-pusht-cpu/encoders/dp")).unwrap();
        let spec = DiagnosticsSpec::load(&copy).unwrap();
        assert_eq!(spec.encoders[1].base.as_deref(), Some("pusht-dp"));
        // A base that is not an earlier encoder is refused.
        let text = std::fs::read_to_string(studies().join("tfd-pusht-cpu.toml")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.toml");
        std::fs::write(&bad, text.replacen("base = \"dp\"", "base = \"nope\"", 1)).unwrap();
        let e = format!("{:#}", DiagnosticsSpec::load(&bad).unwrap_err());
        assert!(
            e.contains("base = 'nope' is not an encoder listed before it"),
            "{e}"
        );
    }

    #[test]
    fn the_gpu_preset_runs_every_stage_on_cuda_and_names_the_encoders_to_convert() {
        let file = studies().join("diagnostics-gpu.toml");
        let e = format!("{:#}", DiagnosticsSpec::load(&file).unwrap_err());
        assert!(
            e.contains("encoder 'r3m'") && e.contains("encoders/r3m.safetensors"),
            "{e}"
        );
        // With the converted files in place, every head, probe and rollout gets the device.
        let text = std::fs::read_to_string(&file).unwrap();
        let dir = tempfile::tempdir().unwrap();
        for f in ["r3m", "vip", "mocov3", "mae", "clip", "vgg16"] {
            std::fs::create_dir_all(dir.path().join("encoders")).unwrap();
            std::fs::write(dir.path().join(format!("encoders/{f}.safetensors")), "").unwrap();
        }
        let copy = dir.path().join("diagnostics-gpu.toml");
        std::fs::write(&copy, text).unwrap();
        let spec = DiagnosticsSpec::load(&copy).unwrap();
        assert_eq!(spec.device, manirep_nn::backend::DeviceKind::Cuda);
        let jobs = crate::diagnostics::jobs::plan(&spec, Path::new("/s"), 1);
        let cuda = |j: &&crate::diagnostics::jobs::Job| {
            j.steps[0]
                .args
                .windows(2)
                .any(|w| w[0] == "--device" && w[1] == "cuda")
        };
        let not_encoders: Vec<_> = jobs
            .iter()
            .filter(|j| !j.id.starts_with("encoder/"))
            .collect();
        assert!(not_encoders.iter().all(cuda));
        let recon = jobs.iter().find(|j| j.id == "recon/r3m").unwrap();
        assert!(recon.deps.contains(&"encoder/vgg16".to_string()));
        assert!(recon.steps[0].args.iter().any(|a| a == "--perceptual"));
        let random = jobs.iter().find(|j| j.id == "encoder/random").unwrap();
        assert!(
            random.steps[0]
                .args
                .windows(2)
                .any(|w| w[0] == "--crop" && w[1] == "216x216")
        );
        let spec = DiagnosticsSpec::load(&studies().join("diagnostics-cpu.toml")).unwrap();
        let jobs = crate::diagnostics::jobs::plan(&spec, Path::new("/s"), 1);
        assert!(!jobs.iter().any(|j| cuda(&j)));
    }

    fn load(text: &str) -> String {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.toml");
        std::fs::write(&path, text).unwrap();
        format!("{:#}", DiagnosticsSpec::load(&path).unwrap_err())
    }

    const BASE: &str = r#"kind = "diagnostics"
name = "t"
task = "pusht:48"
episodes = 20
camera = "top"
demos = [5]
seeds = [0]
[eval]
episodes = 2
[[method]]
head = "bc"
"#;

    #[test]
    fn bad_files_are_refused_naming_the_key() {
        let e = load(&format!(
            "{BASE}[[encoder]]\nname = \"a\"\nfrom = \"pretrain\"\n"
        ));
        assert!(e.contains("encoder 'a': objective is required"), "{e}");
        let e = load(&format!(
            "{BASE}[[encoder]]\nname = \"a\"\nfrom = \"init\"\nconfig = \"cpu-small\"\ncolour = 1\n"
        ));
        assert!(e.contains("unknown field `colour`"), "{e}");
        let e = load(&format!(
            "{BASE}[[encoder]]\nname = \"a\"\nfrom = \"init\"\nconfig = \"no-such-preset\"\n"
        ));
        assert!(e.contains("encoder 'a'"), "{e}");
        let two = "[[encoder]]\nname = \"a\"\nfrom = \"init\"\nconfig = \"cpu-small\"\n";
        let e = load(&format!("{BASE}{two}{two}"));
        assert!(e.contains("encoder 'a' appears twice"), "{e}");
        let e = load(&format!(
            "{}{two}",
            BASE.replace("pusht:48\"", "pusht:48\"\nood = [\"nowhere\"]")
        ));
        assert!(e.contains("task 'nowhere'"), "{e}");
    }
}
