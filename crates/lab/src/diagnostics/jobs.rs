//! The diagnostics study as a graph of jobs, each one or more `manirep` commands: an
//! encoder into the study's zoo, its embeddings, its probes, each head on it, each rollout of
//! each head. Where every job's output lies is fixed here; the report reads the same paths.

use super::spec::{DiagnosticsSpec, EncoderSpec, Head, Source};
use std::ffi::OsString;
use std::path::{Path, PathBuf};

/// One `manirep` invocation of a job.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// Arguments after the executable.
    pub args: Vec<OsString>,
    /// Append `--resume` when this file exists at the time the step starts (a training run
    /// killed halfway continues from its latest checkpoint).
    pub resume_if: Option<PathBuf>,
}

/// One unit of work: done when its marker exists and names the same steps.
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    /// Unique id, path-like (`encoder/mae`, `head/mae/bc-d40-s0`, ...).
    pub id: String,
    /// Ids of the jobs whose outputs it reads.
    pub deps: Vec<String>,
    /// The commands, in order.
    pub steps: Vec<Step>,
    /// The last step's standard output is kept here (written whole after success).
    pub stdout: Option<PathBuf>,
    /// Removed before the job starts: partial outputs of an interrupted run that its
    /// commands would refuse to overwrite.
    pub clean: Vec<PathBuf>,
    /// Writes into the shared store (at most one such job runs at a time).
    pub writes_store: bool,
}

/// Where a study's outputs lie.
#[derive(Clone, Debug)]
pub struct Layout {
    /// Study directory.
    pub out: PathBuf,
    /// The episode store.
    pub store: PathBuf,
}

/// A task name as a directory name (`pusht:48:clutter` -> `pusht_48_clutter`).
pub fn task_dir(task: &str) -> String {
    task.replace(':', "_")
}

/// A head's directory name.
pub fn head_name(head: Head, demos: usize, seed: u64) -> String {
    format!("{}-d{demos}-s{seed}", head.name())
}

impl Layout {
    /// The layout of study directory `out`.
    pub fn new(spec: &DiagnosticsSpec, out: &Path) -> Self {
        Self {
            out: out.to_path_buf(),
            store: spec.store_path(out),
        }
    }
    /// The study's own encoder zoo.
    pub fn zoo(&self) -> PathBuf {
        self.out.join("zoo")
    }
    /// Training runs of pretrained and policy encoders.
    pub fn encoder_run(&self, name: &str) -> PathBuf {
        self.out.join("encoders").join(name)
    }
    /// A fine-tuning's run (`scores.json`, `metrics.jsonl`): the study's own, else a published
    /// copy's `finetune/<name>` (docs/results keeps them there, without the encoders).
    pub fn finetune_run(&self, name: &str) -> PathBuf {
        let own = self.encoder_run(name);
        if own.is_dir() {
            own
        } else {
            self.out.join("finetune").join(name)
        }
    }
    /// Keypoint probe scores (JSON lines).
    pub fn keypoints(&self, enc: &str) -> PathBuf {
        self.out.join("probes").join(enc).join("keypoints.jsonl")
    }
    /// Reconstruction probe scores (JSON lines).
    pub fn recon(&self, enc: &str) -> PathBuf {
        self.out.join("probes").join(enc).join("recon.jsonl")
    }
    /// Action-modality results of one method (one JSON line).
    pub fn modality(&self, enc: &str, method: &str) -> PathBuf {
        self.out
            .join("probes")
            .join(enc)
            .join(format!("modality-{method}.json"))
    }
    /// Reconstruction pictures (Fig. 9).
    pub fn pictures(&self) -> PathBuf {
        self.out.join("figures").join("reconstructions")
    }
    /// A frozen-encoder policy directory.
    pub fn head(&self, enc: &str, head: &str) -> PathBuf {
        self.out.join("heads").join(enc).join(head)
    }
    /// Its training summary (one JSON line).
    pub fn head_summary(&self, enc: &str, head: &str) -> PathBuf {
        self.out
            .join("heads")
            .join(enc)
            .join(format!("{head}.json"))
    }
    /// A rollout's directory (`results.jsonl` inside).
    pub fn eval(&self, enc: &str, head: &str, task: &str) -> PathBuf {
        self.out
            .join("evals")
            .join(enc)
            .join(head)
            .join(task_dir(task))
    }
    /// Job markers and logs.
    pub fn jobs(&self) -> PathBuf {
        self.out.join("jobs")
    }
}

/// `--device cuda` where the study runs on the GPU (nothing on the CPU, the default).
fn device(spec: &DiagnosticsSpec) -> Vec<OsString> {
    match spec.device {
        manirep_nn::backend::DeviceKind::Cpu => Vec::new(),
        manirep_nn::backend::DeviceKind::Cuda => os(&["--device", "cuda"]),
    }
}

fn os(args: &[&str]) -> Vec<OsString> {
    args.iter().map(OsString::from).collect()
}

fn path(p: &Path) -> OsString {
    p.as_os_str().to_owned()
}

/// The job that adds seed 001's labels to the store, before any fine-tuning.
const TFD_LABELS: &str = "annotate/tfd";

/// The jobs that make encoder `e` a zoo entry.
fn encoder_job(spec: &DiagnosticsSpec, l: &Layout, e: &EncoderSpec) -> Job {
    let zoo = l.zoo();
    let mut zoo_cmd = vec![OsString::from("encoder"), "--zoo".into(), path(&zoo)];
    let extract = |from: &Path| {
        let mut a = zoo_cmd.clone();
        a.extend([OsString::from("extract"), path(from)]);
        a.extend(os(&["--camera", &spec.camera, "--name", &e.name]));
        Step {
            args: a,
            resume_if: None,
        }
    };
    let run = l.encoder_run(&e.name);
    let steps = match e.from {
        Source::Init => {
            zoo_cmd.extend(os(&[
                "init",
                "--config",
                e.config.as_deref().unwrap_or_default(),
            ]));
            zoo_cmd.extend(os(&["--seed", &e.seed.to_string(), "--name", &e.name]));
            // Overrides reach `init` as the crop they give (the only part of a configuration
            // beyond its encoder that an initialisation reads).
            let crop = e.run_config().ok().flatten().and_then(|c| c.policy.crop);
            if let (false, Some([h, w])) = (e.set.is_empty(), crop) {
                zoo_cmd.extend(os(&["--crop", &format!("{h}x{w}")]));
            }
            vec![Step {
                args: zoo_cmd,
                resume_if: None,
            }]
        }
        Source::Import => {
            zoo_cmd.extend([OsString::from("import"), path(e.path.as_deref().unwrap())]);
            zoo_cmd.extend(os(&["--name", &e.name]));
            vec![Step {
                args: zoo_cmd,
                resume_if: None,
            }]
        }
        Source::Checkpoint => vec![extract(e.path.as_deref().unwrap())],
        Source::Pretrain => {
            let mut a = os(&["pretrain", "--objective", e.objective.as_deref().unwrap()]);
            a.extend([OsString::from("--store"), path(&l.store)]);
            a.extend([OsString::from("--out"), path(&run)]);
            a.extend([OsString::from("--zoo"), path(&zoo)]);
            a.extend(os(&["--name", &e.name, "--camera", &spec.camera]));
            a.extend(os(&["--seed", &e.seed.to_string(), "--quiet"]));
            if let Some(s) = e.steps {
                a.extend(os(&["--steps", &s.to_string()]));
            }
            if let Some(c) = &e.config {
                a.extend(os(&["--config", c]));
            }
            for s in &e.set {
                a.extend(os(&["--set", s]));
            }
            vec![Step {
                args: a,
                resume_if: None,
            }]
        }
        Source::Finetune => {
            let mut a = os(&["finetune", "--base", e.base.as_deref().unwrap()]);
            a.extend([OsString::from("--store"), path(&l.store)]);
            a.extend([OsString::from("--out"), path(&run)]);
            a.extend([OsString::from("--zoo"), path(&zoo)]);
            a.extend(os(&["--name", &e.name, "--quiet"]));
            a.extend(os(&["--set", &format!("camera=\"{}\"", spec.camera)]));
            a.extend(os(&["--set", &format!("seed={}", e.seed)]));
            if let Some(s) = e.steps {
                a.extend(os(&["--set", &format!("steps={s}")]));
            }
            for s in &e.set {
                a.extend(os(&["--set", s]));
            }
            a.extend(device(spec));
            vec![Step {
                args: a,
                resume_if: None,
            }]
        }
        Source::Policy => {
            let mut a = os(&["train", "--config", e.config.as_deref().unwrap()]);
            a.extend([OsString::from("--store"), path(&l.store)]);
            a.extend([OsString::from("--out"), path(&run), "--quiet".into()]);
            a.extend(os(&["--set", &format!("train.seed={}", e.seed)]));
            if let Some(s) = e.steps {
                a.extend(os(&["--set", &format!("train.steps={s}")]));
            }
            for s in &e.set {
                a.extend(os(&["--set", s]));
            }
            vec![
                Step {
                    args: a,
                    resume_if: Some(run.join("checkpoints").join("latest.json")),
                },
                extract(&run),
            ]
        }
    };
    let deps = match &e.base {
        Some(b) if e.from == Source::Finetune => vec![format!("encoder/{b}"), TFD_LABELS.into()],
        _ => Vec::new(),
    };
    Job {
        id: format!("encoder/{}", e.name),
        deps,
        steps,
        stdout: None,
        clean: vec![zoo.join(&e.name)],
        writes_store: false,
    }
}

/// Every job of the study, dependencies before dependents: the encoders first (the longest
/// jobs, and any encoder's probes may need another's network), then per encoder its
/// embeddings, probes, heads and rollouts.
pub fn plan(spec: &DiagnosticsSpec, out: &Path, threads: usize) -> Vec<Job> {
    let l = Layout::new(spec, out);
    let zoo = path(&l.zoo());
    let mut jobs: Vec<Job> = Vec::new();
    if spec.finetunes() {
        // Replacing: a killed annotation leaves some of its keys, which a rerun rewrites.
        let args = vec![
            OsString::from("annotate"),
            path(&l.store),
            "--aux".into(),
            "tfd".into(),
            "--replace".into(),
        ];
        jobs.push(Job {
            id: TFD_LABELS.into(),
            deps: Vec::new(),
            steps: vec![Step {
                args,
                resume_if: None,
            }],
            stdout: None,
            clean: Vec::new(),
            writes_store: true,
        });
    }
    jobs.extend(spec.encoders.iter().map(|e| encoder_job(spec, &l, e)));
    let mut previous_embed: Option<String> = None;
    for e in &spec.encoders {
        let embed_id = format!("embed/{}", e.name);
        let mut embed = vec![OsString::from("encoder"), "--zoo".into(), zoo.clone()];
        embed.extend([OsString::from("embed"), path(&l.store)]);
        embed.extend(os(&[
            "--encoder",
            &e.name,
            "--cameras",
            &spec.camera,
            "--quiet",
        ]));
        embed.extend(device(spec));
        // Embeddings are written into the store one encoder at a time.
        let mut deps = vec![format!("encoder/{}", e.name)];
        deps.extend(previous_embed.replace(embed_id.clone()));
        jobs.push(Job {
            id: embed_id.clone(),
            deps,
            steps: vec![Step {
                args: embed,
                resume_if: None,
            }],
            stdout: None,
            clean: Vec::new(),
            writes_store: true,
        });
        let on = |sub: &str| {
            let mut a = os(&["frozen", sub, "--encoder", &e.name]);
            a.extend([OsString::from("--store"), path(&l.store)]);
            a.extend([OsString::from("--zoo"), zoo.clone()]);
            a.extend(device(spec));
            a
        };
        if spec.probes.keypoint_steps > 0 {
            let mut a = on("probe");
            a.extend(os(&["--camera", &spec.camera]));
            a.extend(os(&["--steps", &spec.probes.keypoint_steps.to_string()]));
            jobs.push(one_step(
                format!("probe/{}", e.name),
                &embed_id,
                a,
                l.keypoints(&e.name),
            ));
        }
        if !spec.probes.recon_offsets.is_empty() {
            let offsets: Vec<String> = spec
                .probes
                .recon_offsets
                .iter()
                .map(usize::to_string)
                .collect();
            let mut a = on("recon");
            a.extend(os(&[
                "--camera",
                &spec.camera,
                "--offsets",
                &offsets.join(","),
            ]));
            a.extend(os(&["--steps", &spec.probes.recon_steps.to_string()]));
            a.extend([OsString::from("--pictures"), path(&l.pictures())]);
            if let Some(p) = &spec.probes.perceptual {
                a.extend(os(&["--perceptual", p]));
            }
            let mut recon = one_step(format!("recon/{}", e.name), &embed_id, a, l.recon(&e.name));
            if let Some(p) = &spec.probes.perceptual {
                recon.deps.push(format!("encoder/{p}"));
            }
            jobs.push(recon);
        }
        for method in &spec.probes.modality {
            let mut a = on("modality");
            a.extend(os(&["--camera", &spec.camera, "--method", method]));
            a.extend(os(&["--frames", &spec.probes.modality_frames.to_string()]));
            jobs.push(one_step(
                format!("modality/{}/{method}", e.name),
                &embed_id,
                a,
                l.modality(&e.name, method),
            ));
        }
        for m in &spec.methods {
            let largest = *m.demos(spec).iter().max().unwrap();
            for &k in m.demos(spec) {
                for &seed in m.seeds(spec) {
                    let name = head_name(m.head, k, seed);
                    let dir = l.head(&e.name, &name);
                    let mut a = on(m.head.name());
                    a.extend([OsString::from("--out"), path(&dir)]);
                    a.extend(os(&["--cameras", &spec.camera, "--demos", &k.to_string()]));
                    a.extend(os(&["--seed", &seed.to_string()]));
                    a.extend(os(&["--steps", &m.steps.to_string()]));
                    let mut head = one_step(
                        format!("head/{}/{name}", e.name),
                        &embed_id,
                        a,
                        l.head_summary(&e.name, &name),
                    );
                    head.clean.push(dir.clone());
                    let head_id = head.id.clone();
                    jobs.push(head);
                    let tasks = if k == largest {
                        spec.tasks()
                    } else {
                        vec![spec.task.as_str()]
                    };
                    for task in tasks {
                        jobs.push(eval_job(spec, &l, &e.name, &name, &head_id, task, threads));
                    }
                }
            }
        }
    }
    jobs
}

/// A job of one command whose standard output is its result.
fn one_step(id: String, dep: &str, args: Vec<OsString>, stdout: PathBuf) -> Job {
    Job {
        id,
        deps: vec![dep.to_string()],
        steps: vec![Step {
            args,
            resume_if: None,
        }],
        stdout: Some(stdout),
        clean: Vec::new(),
        writes_store: false,
    }
}

fn eval_job(
    spec: &DiagnosticsSpec,
    l: &Layout,
    enc: &str,
    head: &str,
    head_id: &str,
    task: &str,
    threads: usize,
) -> Job {
    let dir = l.eval(enc, head, task);
    let mut a = os(&["eval", "--checkpoint"]);
    a.push(path(&l.head(enc, head)));
    a.extend(os(&[
        "--task",
        task,
        "--episodes",
        &spec.eval.episodes.to_string(),
    ]));
    a.extend(os(&["--seed", &spec.eval.first_seed.to_string()]));
    a.extend(os(&["--threads", &threads.to_string()]));
    a.extend(device(spec));
    a.extend([OsString::from("--out"), path(&dir)]);
    Job {
        id: format!("eval/{enc}/{head}/{}", task_dir(task)),
        deps: vec![head_id.to_string()],
        steps: vec![Step {
            args: a,
            resume_if: None,
        }],
        stdout: None,
        clean: vec![dir],
        writes_store: false,
    }
}
