//! The study file (`studies/*.toml`): settings x methods x demonstration counts x training
//! seeds, the evaluation protocol and the statistics. Unknown keys are errors that name them.

use anyhow::{Context, Result, bail};
use manirep_policy::RunConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A whole study.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudySpec {
    /// Short name (directory-safe).
    pub name: String,
    /// One paragraph for the report: what the grid is and why it has this size.
    #[serde(default)]
    pub description: String,
    /// Training config (preset name or path relative to the study file) of every method that
    /// does not name its own.
    pub config: String,
    /// Dotted overrides applied to every cell before the setting's and the method's.
    #[serde(default)]
    pub set: Vec<String>,
    /// Demonstration counts: each cell trains on the first k demonstrations of its store.
    pub demos: Vec<usize>,
    /// Demonstrations collected beyond the largest count and held out from every cell, on
    /// which each checkpoint's learning signals are scored (`data.val_last`).
    #[serde(default = "d_validation")]
    pub validation: usize,
    /// Training seeds.
    pub seeds: Vec<u64>,
    /// Cells trained at once (each gets cores / workers threads).
    #[serde(default = "one")]
    pub workers: usize,
    /// Environments and their demonstration stores (the paper's three settings).
    #[serde(rename = "setting")]
    pub settings: Vec<Setting>,
    /// Baseline and joint-training variants.
    #[serde(rename = "method")]
    pub methods: Vec<Method>,
    /// How checkpoints are evaluated.
    pub eval: EvalSpec,
    /// Intervals and significance.
    #[serde(default)]
    pub stats: StatsSpec,
}

fn one() -> usize {
    1
}

/// One environment setting.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Setting {
    /// Short name (directory-safe).
    pub name: String,
    /// Table caption, e.g. "PushT, 48 x 48".
    #[serde(default)]
    pub label: String,
    /// Task for demonstrations and evaluation, e.g. `pusht:48`.
    pub task: String,
    /// An existing store of at least max(demos) demonstrations (relative to the study file);
    /// absent: the study collects them into `stores/<name>.zarr` with the scripted expert.
    #[serde(default)]
    pub store: Option<PathBuf>,
    /// First scenario seed of the collection.
    #[serde(default)]
    pub demo_seed: u64,
    /// Overrides for this setting's cells (applied after the study's).
    #[serde(default)]
    pub set: Vec<String>,
}

impl Setting {
    /// The table caption: the label, else the name.
    pub fn caption(&self) -> &str {
        if self.label.is_empty() {
            &self.name
        } else {
            &self.label
        }
    }
}

/// One method (a row of the tables).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Method {
    /// Short name (directory-safe), e.g. `mask-w0.5`.
    pub name: String,
    /// Row label, e.g. "+ Mask Extraction (w = 0.5)"; derived from the config when absent.
    #[serde(default)]
    pub label: Option<String>,
    /// Training config of this method (default: the study's).
    #[serde(default)]
    pub config: Option<String>,
    /// Overrides applied last, e.g. `["aux.tasks=[mask]", "aux.weight=0.5"]`.
    #[serde(default)]
    pub set: Vec<String>,
}

/// The evaluation protocol (the paper: last 10 checkpoints, 25 scenarios each).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    /// Checkpoint every this many training steps (overrides train.checkpoint_every).
    pub checkpoint_every: usize,
    /// Evaluate the last this many checkpoints of each cell.
    pub last_checkpoints: usize,
    /// Scenarios per checkpoint: seeds first_seed, first_seed + 1, ...
    pub scenarios: usize,
    /// First scenario seed (the same scenarios for every checkpoint and method).
    #[serde(default = "d_first")]
    pub first_seed: u64,
    /// Sampler override, e.g. `ddim-16`.
    #[serde(default)]
    pub sampler: Option<String>,
    /// Also evaluate the untrained policy (each baseline cell's initial weights, at the largest
    /// demonstration count) on the same scenarios: the floor a trained policy must clear.
    #[serde(default)]
    pub untrained: bool,
}

fn d_validation() -> usize {
    4
}

fn d_first() -> u64 {
    100_000
}

/// Interval kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IntervalKind {
    /// Percentile bootstrap over training seeds and scenarios (scenarios resampled jointly
    /// across a seed's checkpoints, which share them).
    #[default]
    Bootstrap,
    /// Wilson score interval with n = seeds x scenarios (checkpoints of one seed are not
    /// independent trials, so they do not add to n).
    Wilson,
}

/// Statistics settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StatsSpec {
    /// Two-sided confidence level.
    #[serde(default = "d_conf")]
    pub confidence: f64,
    /// Interval on every rate.
    #[serde(default)]
    pub interval: IntervalKind,
    /// Bootstrap resamples.
    #[serde(default = "d_resamples")]
    pub resamples: usize,
}

fn d_conf() -> f64 {
    0.95
}
fn d_resamples() -> usize {
    2000
}

impl Default for StatsSpec {
    fn default() -> Self {
        Self {
            confidence: d_conf(),
            interval: IntervalKind::default(),
            resamples: d_resamples(),
        }
    }
}

pub(crate) fn safe_name(kind: &str, s: &str) -> Result<()> {
    if s.is_empty()
        || !s
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
    {
        bail!("{kind} name '{s}' must be non-empty ASCII letters, digits, '-', '_' or '.'");
    }
    Ok(())
}

/// Parse a study file, its TOML errors on one line naming the file.
pub(crate) fn read_toml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("study {}", path.display()))?;
    toml::from_str(&text).map_err(|e| {
        let msg = e
            .to_string()
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ");
        anyhow::anyhow!("study {}: {msg}", path.display())
    })
}

impl StudySpec {
    /// Read and check a study file. Relative config and store paths become relative to the
    /// file's directory.
    pub fn load(path: &Path) -> Result<Self> {
        let mut spec: StudySpec = read_toml(path)?;
        let base = path.parent().unwrap_or(Path::new("."));
        spec.rebase(base);
        spec.validate()
            .with_context(|| format!("study {}", path.display()))?;
        Ok(spec)
    }

    /// Make relative config file and store paths relative to `dir` (presets stay names).
    fn rebase(&mut self, dir: &Path) {
        let fix = |c: &mut String| {
            let p = Path::new(c.as_str());
            if p.extension().is_some_and(|e| e == "toml") && p.is_relative() {
                *c = dir.join(p).display().to_string();
            }
        };
        fix(&mut self.config);
        for m in &mut self.methods {
            if let Some(c) = &mut m.config {
                fix(c);
            }
        }
        for s in &mut self.settings {
            if let Some(p) = &mut s.store
                && p.is_relative()
            {
                *p = dir.join(&*p);
            }
        }
    }

    /// Consistency checks, each naming the key at fault.
    pub fn validate(&self) -> Result<()> {
        safe_name("study", &self.name)?;
        let nonempty = |n: usize, key: &str| -> Result<()> {
            if n == 0 {
                bail!("{key} must not be empty");
            }
            Ok(())
        };
        nonempty(self.demos.len(), "demos")?;
        nonempty(self.seeds.len(), "seeds")?;
        nonempty(self.settings.len(), "setting")?;
        nonempty(self.methods.len(), "method")?;
        if self.demos.contains(&0) {
            bail!("demos: every count must be at least 1");
        }
        let unique = |names: Vec<&str>, kind: &str| -> Result<()> {
            for (i, n) in names.iter().enumerate() {
                safe_name(kind, n)?;
                if names[..i].contains(n) {
                    bail!("{kind} '{n}' appears twice");
                }
            }
            Ok(())
        };
        unique(
            self.settings.iter().map(|s| s.name.as_str()).collect(),
            "setting",
        )?;
        unique(
            self.methods.iter().map(|m| m.name.as_str()).collect(),
            "method",
        )?;
        let e = &self.eval;
        if e.checkpoint_every == 0 || e.last_checkpoints == 0 || e.scenarios == 0 {
            bail!("eval: checkpoint_every, last_checkpoints and scenarios must be at least 1");
        }
        if !(self.stats.confidence > 0.0 && self.stats.confidence < 1.0) {
            bail!(
                "stats.confidence = {} must lie in (0, 1)",
                self.stats.confidence
            );
        }
        if self.workers == 0 {
            bail!("workers must be at least 1");
        }
        for s in &self.settings {
            manirep_bridge::check_task(&s.task)
                .map_err(|e| anyhow::anyhow!("setting '{}': {e}", s.name))?;
        }
        // Every method's configuration must resolve (a typo fails now, not an hour in).
        for m in &self.methods {
            for s in &self.settings {
                self.run_config(s, m, self.demos[0], self.seeds[0])
                    .with_context(|| format!("method '{}', setting '{}'", m.name, s.name))?;
            }
        }
        Ok(())
    }

    /// The overrides of one cell, in the order they apply.
    pub fn cell_overrides(&self, s: &Setting, m: &Method, demos: usize, seed: u64) -> Vec<String> {
        // The first k demonstrations exactly, validated on the store's last ones.
        let mut set = vec![
            "data.val_ratio=0".to_string(),
            format!("data.val_last={}", self.validation),
        ];
        set.extend(self.set.iter().cloned());
        set.extend(s.set.iter().cloned());
        set.extend(m.set.iter().cloned());
        set.push(format!("data.max_train_episodes={demos}"));
        set.push(format!("train.seed={seed}"));
        set.push(format!(
            "train.checkpoint_every={}",
            self.eval.checkpoint_every
        ));
        set
    }

    /// The config a method's cells start from.
    pub fn method_config<'a>(&'a self, m: &'a Method) -> &'a str {
        m.config.as_deref().unwrap_or(&self.config)
    }

    /// The resolved training configuration of one cell (store not yet filled in).
    pub fn run_config(
        &self,
        s: &Setting,
        m: &Method,
        demos: usize,
        seed: u64,
    ) -> Result<RunConfig> {
        let set = self.cell_overrides(s, m, demos, seed);
        let cfg = RunConfig::load(self.method_config(m), &set).map_err(anyhow::Error::msg)?;
        let needed = self.checkpoints_needed();
        let have = cfg.train.steps / self.eval.checkpoint_every;
        if have < needed {
            bail!(
                "train.steps = {} with eval.checkpoint_every = {} gives {have} checkpoints; eval.last_checkpoints wants {needed}",
                cfg.train.steps,
                self.eval.checkpoint_every
            );
        }
        Ok(cfg)
    }

    fn checkpoints_needed(&self) -> usize {
        self.eval.last_checkpoints
    }

    /// The method's row label.
    pub fn method_label(&self, m: &Method, cfg: &RunConfig) -> String {
        if let Some(l) = &m.label {
            return l.clone();
        }
        if cfg.aux.tasks.is_empty() {
            // Several methods without auxiliary tasks (e.g. a learning-rate sweep) keep names.
            return if m.name == "baseline" {
                "Baseline".into()
            } else {
                m.name.clone()
            };
        }
        let names: Vec<&str> = cfg.aux.tasks.iter().map(|t| t.title()).collect();
        let mut l = format!("+ {}", names.join(" + "));
        if (cfg.aux.weight - 0.2).abs() > 1e-12 {
            l.push_str(&format!(" (w = {})", cfg.aux.weight));
        }
        l
    }

    /// The store of a setting.
    pub fn store_path(&self, s: &Setting, out: &Path) -> PathBuf {
        s.store
            .clone()
            .unwrap_or_else(|| out.join("stores").join(format!("{}.zarr", s.name)))
    }

    /// Demonstrations a setting's store must hold.
    pub fn demos_needed(&self) -> usize {
        self.demos.iter().copied().max().unwrap_or(0)
    }

    /// Demonstrations each setting's store holds: the largest count and the held-out ones.
    pub fn demos_to_collect(&self) -> usize {
        self.demos_needed() + self.validation
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STUDY: &str = r#"
name = "t"
config = "pusht-baseline"
set = ["train.steps=40"]
demos = [2, 4]
seeds = [0]
[[setting]]
name = "pusht"
task = "pusht:48"
[[method]]
name = "baseline"
[[method]]
name = "mask"
set = ["aux.tasks=[mask]", "aux.weight=0.5"]
[eval]
checkpoint_every = 10
last_checkpoints = 2
scenarios = 3
"#;

    fn write(text: &str) -> (tempfile::TempDir, PathBuf) {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("s.toml");
        std::fs::write(&p, text).unwrap();
        (d, p)
    }

    #[test]
    fn loads_resolves_cells_and_labels() {
        let (_d, p) = write(STUDY);
        let s = StudySpec::load(&p).unwrap();
        let cfg = s.run_config(&s.settings[0], &s.methods[1], 4, 0).unwrap();
        assert_eq!(cfg.data.max_train_episodes, Some(4));
        assert_eq!(cfg.data.val_ratio, 0.0);
        assert_eq!(cfg.data.val_last, 4, "the default held-out demonstrations");
        assert_eq!(s.demos_to_collect(), 8);
        assert_eq!(cfg.train.checkpoint_every, 10);
        assert_eq!(
            s.method_label(&s.methods[1], &cfg),
            "+ Mask Extraction (w = 0.5)"
        );
        let base = s.run_config(&s.settings[0], &s.methods[0], 2, 0).unwrap();
        assert_eq!(s.method_label(&s.methods[0], &base), "Baseline");
        assert_eq!(s.demos_needed(), 4);
    }

    #[test]
    fn bad_studies_name_the_key() {
        let cases = [
            (
                STUDY.replace("scenarios = 3", "scenarios = 3\nbogus = 1"),
                "bogus",
            ),
            (
                STUDY.replace("demos = [2, 4]", "demos = []"),
                "demos must not be empty",
            ),
            (
                STUDY.replace("task = \"pusht:48\"", "task = \"nope\""),
                "unknown task",
            ),
            (
                STUDY.replace("last_checkpoints = 2", "last_checkpoints = 5"),
                "last_checkpoints",
            ),
            (
                STUDY.replace("name = \"mask\"", "name = \"baseline\""),
                "appears twice",
            ),
            (STUDY.replace("aux.weight=0.5", "aux.wieght=0.5"), "wieght"),
        ];
        for (text, want) in cases {
            let (_d, p) = write(&text);
            let e = format!("{:#}", StudySpec::load(&p).unwrap_err());
            assert!(e.contains(want), "{want:?} not in {e:?}");
        }
    }
}
