//! The manirep command-line program: parses arguments and calls the library crates.
//! Errors travel up as one readable line and a non-zero exit status.

mod bench;
mod bench_ops;
mod commands;
mod film;
mod onednn;
mod view;

use clap::{Parser, Subcommand};
use manirep_nn::backend::DeviceKind;
use std::path::PathBuf;

/// Train visuomotor Diffusion Policies and measure the representations behind them.
#[derive(Parser)]
#[command(name = "manirep", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The main job on the embedded default task: demos, training, evaluation, a report.
    Quickstart {
        /// Output directory.
        #[arg(long, default_value = "runs/quickstart")]
        out: PathBuf,
        /// Task: pickplace (the default), pusht (Diffusion Policy's benchmark, which needs
        /// far more training than a quickstart gives it) or reach (a one-minute check of the
        /// whole stack).
        #[arg(long, default_value = "pickplace")]
        task: String,
        /// Training steps (default: the study's, 3000 for pickplace, 1000 for pusht, 600
        /// for reach).
        #[arg(long)]
        steps: Option<usize>,
    },
    /// Collect scripted-expert demonstrations into a new episode store.
    Demos {
        /// Task name: pusht[:shadow][:clutter][:light][:ood-object][:ood-dim][:SIZE], pickplace[:SIZE], reach[:SIZE].
        #[arg(long)]
        task: String,
        /// Successful episodes to keep.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// First scenario seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Store path: a new one, or an unfinished collection of the same task and seed to resume.
        #[arg(long)]
        out: PathBuf,
        /// Episodes simulated at a time (the store's content does not depend on it).
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Train a policy.
    Train {
        /// Config file or preset name (paper, cpu-small, reach).
        #[arg(long)]
        config: String,
        /// Episode store (overrides data.store).
        #[arg(long)]
        store: Option<PathBuf>,
        /// Run directory.
        #[arg(long)]
        out: PathBuf,
        /// Dotted overrides, e.g. --set train.batch_size=32.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Continue from the run directory's latest checkpoint.
        #[arg(long)]
        resume: bool,
        /// Also checkpoint the initial weights (step 0) of a new run, to evaluate the
        /// untrained policy or start another trainer from the same weights.
        #[arg(long)]
        checkpoint_initial: bool,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Evaluate a checkpoint on seeded scenarios in parallel; writes results.jsonl.
    Eval {
        /// Checkpoint sidecar, tensor file, or run directory.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Task name.
        #[arg(long)]
        task: String,
        /// Episodes (scenario seeds seed, seed+1, ...).
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// First scenario seed (the reference uses 100000 for test scenarios).
        #[arg(long, default_value_t = 100_000)]
        seed: u64,
        /// Parallel episodes.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Sampler override, e.g. ddim-16 or ddpm-100.
        #[arg(long)]
        sampler: Option<String>,
        /// Actions executed per predicted chunk, instead of the checkpoint's
        /// `policy.n_action_steps` (re-plan more or less often).
        #[arg(long)]
        action_steps: Option<usize>,
        /// Device the policy runs on: cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: DeviceKind,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
    },
    /// Inspect checkpoints.
    Policy {
        #[command(subcommand)]
        what: PolicyCmd,
    },
    /// Inspect and validate episode stores.
    Data {
        #[command(subcommand)]
        what: DataCmd,
    },
    /// Add auxiliary-task ground truth to a store: active-object masks (Algorithm 1), keypoints
    /// (Algorithm 2), optical flow (kept when the simulator wrote it, else global matching).
    Annotate {
        /// Store path.
        store: PathBuf,
        /// Comma-separated: mask, keypoints, flow, and tfd (seed 001's state-change and box
        /// labels).
        #[arg(long, default_value = "mask,keypoints,flow")]
        aux: String,
        /// Algorithm 2's threshold on the gripper (PushT: contact) trace [default: the task's,
        /// from the store's task_info; PushT 0.5].
        #[arg(long)]
        epsilon: Option<f64>,
        /// Overwrite keys the store already has (exact simulator flow is never overwritten).
        #[arg(long)]
        replace: bool,
    },
    /// Write a filmstrip PNG of an episode: live from a task's expert, or a stored episode.
    Render {
        /// Task whose expert plays scenario --seed (e.g. pusht:shadow).
        #[arg(long, conflicts_with = "store", required_unless_present = "store")]
        task: Option<String>,
        /// Scenario seed (with --task).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Episode store to read instead of a live episode.
        #[arg(long)]
        store: Option<PathBuf>,
        /// Stored episode index (with --store).
        #[arg(long, default_value_t = 0)]
        episode: usize,
        /// Camera to show (default: the task's first camera).
        #[arg(long)]
        camera: Option<String>,
        /// Frames shown, spread evenly over the episode.
        #[arg(long, default_value_t = 10)]
        frames: usize,
        /// Extra rows, comma-separated: ids (instance ids), mask (active objects), flow.
        #[arg(long, default_value = "")]
        overlay: String,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// Log an episode to rerun: every camera's frames, instance ids (with the task's object
    /// names), active-object masks, optical flow, keypoints, and the action and state over a
    /// `frame` timeline; a stored episode, or a live rollout of a checkpoint or the expert.
    /// Saved as an .rrd file (`rerun FILE` opens it) or streamed to a running viewer, by
    /// rerun's SDK in the worker environment (`manirep setup robosuite`).
    View {
        /// Episode store to read.
        #[arg(long, conflicts_with = "task", required_unless_present = "task")]
        store: Option<PathBuf>,
        /// Stored episode index (with --store).
        #[arg(long, default_value_t = 0)]
        episode: usize,
        /// Task to roll out live instead (e.g. pusht, robosuite:square).
        #[arg(long)]
        task: Option<String>,
        /// Scenario seed (with --task).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Roll this checkpoint's policy out (with --task) instead of the scripted expert.
        #[arg(long, requires = "task")]
        checkpoint: Option<PathBuf>,
        /// Write the recording here (.rrd).
        #[arg(long, conflicts_with = "connect", required_unless_present = "connect")]
        out: Option<PathBuf>,
        /// Stream to a running viewer (`rerun` alone listens at the default URL).
        #[arg(long, num_args = 0..=1, default_missing_value = "rerun+http://127.0.0.1:9876/proxy")]
        connect: Option<String>,
    },
    /// Run (or resume) a study: settings x methods x demonstration counts x seeds, each cell
    /// trained, its last checkpoints evaluated; then results.jsonl, tables, plots and report.md.
    /// A file with `kind = "diagnostics"` runs seed 003's frozen-encoder study instead:
    /// encoders x heads x demonstration counts x seeds, probes, rollouts in and out of
    /// distribution, correlations.
    #[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
    Study {
        #[command(subcommand)]
        what: Option<StudyCmd>,
        /// Study file (see studies/).
        #[arg(required = true)]
        study: Option<PathBuf>,
        /// Study directory (default: runs/<study name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Cells run at once (overrides the file's workers; local executor).
        #[arg(long)]
        workers: Option<usize>,
        /// Where cells run: `local` (child processes here) or `slurm` (submitted as a job
        /// array with `sbatch`; the study directory must be on a filesystem the nodes share).
        #[arg(long, default_value = "local", value_parser = ["local", "slurm"])]
        executor: String,
        #[command(flatten)]
        slurm: SlurmArgs,
    },
    /// Collect and annotate a study's demonstration stores, alone (the Slurm executor's first
    /// job).
    #[command(hide = true)]
    StudyPrepare {
        /// Study directory holding study.json.
        dir: PathBuf,
    },
    /// Rewrite a study's results.jsonl, tables, plots and report.md from its cells.
    Report {
        /// Study directory.
        dir: PathBuf,
    },
    /// Run one study cell in this process (the study runner starts these).
    #[command(hide = true)]
    StudyCell {
        /// Cell directory holding plan.json.
        dir: PathBuf,
        /// On an error, write the cell's failed.json (a Slurm task has no runner to do it).
        #[arg(long)]
        record_failure: bool,
    },
    /// The encoder zoo: visual encoders imported from PyTorch or extracted from policy
    /// checkpoints, each with its preprocessing and identity.
    Encoder {
        #[command(subcommand)]
        what: EncoderCmd,
        /// Zoo directory (default: the data directory's `encoders`).
        #[arg(long, global = true)]
        zoo: Option<PathBuf>,
    },
    /// Fine-tune a zoo encoder with seed 001's Task Fusion Decoder on clips of a store (its
    /// labels from `manirep annotate STORE --aux tfd`): object state change, the point of no
    /// return and hand / object boxes, balanced by learnable uncertainties; the first two
    /// thirds of the encoder stay frozen. The result enters the zoo (docs/FINETUNE.md).
    Finetune {
        /// Episode store of the clips.
        #[arg(long)]
        store: PathBuf,
        /// The zoo encoder fine-tuned (a name or a directory).
        #[arg(long)]
        base: String,
        /// Name of the fine-tuned encoder in the zoo.
        #[arg(long)]
        name: String,
        /// Run directory: metrics.jsonl, scores.json, the state a rerun resumes.
        #[arg(long)]
        out: PathBuf,
        /// Zoo directory (default: the data directory's `encoders`).
        #[arg(long)]
        zoo: Option<PathBuf>,
        /// `key=value` settings (camera, frames, stride, positive_ratio, batch, steps, lr,
        /// weight_decay, warmup_steps, freeze, tasks = time | space | both, dim, layers, heads,
        /// ffn, val_ratio, eval_every, eval_clips, checkpoint_every, epsilon, seed).
        #[arg(long)]
        set: Vec<String>,
        /// cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: DeviceKind,
        /// No progress lines.
        #[arg(long)]
        quiet: bool,
    },
    /// Pretrain an encoder by representation objectives alone (the action loss weighted 0),
    /// then add its camera encoder to the zoo: image (holistic reconstruction), mask and
    /// keypoints (supervised from the simulator's ground truth; `manirep annotate` first),
    /// time-contrastive (a window's consecutive frames as positives), contrastive (a frame
    /// and an augmented copy as positives).
    Pretrain {
        /// Comma-separated objectives: image, mask, keypoints, flow, time-contrastive,
        /// contrastive.
        #[arg(long)]
        objective: String,
        /// Episode store of the frames (and their ground truth).
        #[arg(long)]
        store: PathBuf,
        /// The network and training recipe: a preset or TOML file (its policy.encoder is the
        /// encoder trained) [default: the objective's PushT preset, `pusht-<objective>`, with
        /// its CPU-sized decoders, where there is one; else `pusht-baseline`].
        #[arg(long)]
        config: Option<String>,
        /// The camera whose encoder enters the zoo (default: the config's first).
        #[arg(long)]
        camera: Option<String>,
        /// Optimisation steps.
        #[arg(long, default_value_t = 5_000)]
        steps: usize,
        /// Training seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Run directory (a rerun resumes it).
        #[arg(long)]
        out: PathBuf,
        /// Name in the zoo.
        #[arg(long)]
        name: String,
        /// Zoo directory (default: the data directory's `encoders`).
        #[arg(long)]
        zoo: Option<PathBuf>,
        /// Further `section.key=value` overrides.
        #[arg(long)]
        set: Vec<String>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Heads on a frozen encoder's cached embeddings (seed 003): behaviour cloning and probes.
    Frozen {
        #[command(subcommand)]
        what: FrozenCmd,
    },
    /// Prepare the simulators' Python environment (robosuite, MetaWorld, Fetch, Kitchen) and check it.
    Setup {
        #[command(subcommand)]
        what: SetupCmd,
    },
    /// Benchmarks (median times, peak memory).
    Bench {
        #[command(subcommand)]
        what: bench::BenchCmd,
    },
}

/// `sbatch` settings of `manirep study --executor slurm`.
#[derive(clap::Args)]
struct SlurmArgs {
    /// Slurm partition (default: the cluster's default).
    #[arg(long)]
    partition: Option<String>,
    /// Time limit of each cell's task, in sbatch's format (e.g. 4:00:00).
    #[arg(long)]
    time: Option<String>,
    /// Cores per cell's task: also the cell's thread count.
    #[arg(long, default_value_t = 4)]
    cpus_per_task: usize,
    /// Memory per cell's task, in sbatch's format (e.g. 16G).
    #[arg(long)]
    mem: Option<String>,
    /// Generic resources per cell's task, e.g. gpu:1 for cells that train on a GPU.
    #[arg(long)]
    gres: Option<String>,
    /// Another sbatch argument, given as is (repeatable), e.g. --sbatch-arg=--account=lab.
    #[arg(long = "sbatch-arg", allow_hyphen_values = true)]
    sbatch_args: Vec<String>,
}

#[derive(Subcommand)]
enum StudyCmd {
    /// Where each cell of a study stands: done, queued or running on Slurm, failed (with its
    /// error), started or not started.
    Status {
        /// Study directory.
        dir: PathBuf,
    },
}

#[derive(Subcommand)]
enum SetupCmd {
    /// Create a virtual environment with robosuite 1.5.2, metaworld 3.1.1, gymnasium-robotics
    /// 1.4.2 and mujoco 3.3.0 (about 1.5 GB), make every robosuite task and one task of each
    /// other suite in a worker, and record the interpreter for later commands.
    #[command(visible_alias = "suites")]
    Robosuite {
        /// Use this existing interpreter (with robosuite installed) instead of creating one.
        #[arg(long)]
        python: Option<PathBuf>,
        /// Where to create the environment (default: ~/.local/share/manirep/venv-robosuite).
        #[arg(long, conflicts_with = "python")]
        venv: Option<PathBuf>,
    },
    /// Say which oneDNN convolutions run on; where the system has no libdnnl.so.2, fetch
    /// oneDNN 2.6 from PyPI (Intel's onednn-cpu-gomp 2022.2.1 wheel, checksum-pinned) into the
    /// data directory, no root needed. The quickstart does this on its own.
    Onednn {
        /// Fetch again even if a copy exists.
        #[arg(long)]
        force: bool,
    },
}

#[derive(Subcommand)]
pub(crate) enum EncoderCmd {
    /// One line per encoder of the zoo: name, architecture, embedding width, origin, identity.
    List,
    /// Print an encoder's card (JSON).
    Info {
        /// Encoder name in the zoo, or an encoder directory.
        name: String,
    },
    /// Add an encoder converted by `tools/convert_encoder.py`: a torchvision-layout ResNet-18 /
    /// 50 (torchvision, R3M, VIP, MoCo-v3) or a ViT (timm's layout: DINOv2, MAE, MVP, VC-1,
    /// iBOT; CLIP's visual tower).
    Import {
        /// The converted .safetensors file.
        file: PathBuf,
        /// Name in the zoo.
        #[arg(long)]
        name: String,
    },
    /// Encode every frame (and goal frame) of a store once with an encoder, into the store
    /// (`embed_<id>_<camera>`); resumable, and a second run skips what is there.
    Embed {
        /// Store path.
        store: PathBuf,
        /// Encoder name in the zoo, or an encoder directory.
        #[arg(long)]
        encoder: String,
        /// Comma-separated cameras (default: every camera's frames and goal frames).
        #[arg(long)]
        cameras: Option<String>,
        /// Device the encoder runs on: cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: DeviceKind,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Add a manirep encoder with freshly drawn weights (the random-initialisation baseline).
    Init {
        /// The architecture: a preset's `policy.encoder` (cpu-small, paper, ...) or a config file.
        #[arg(long, default_value = "cpu-small")]
        config: String,
        /// Centre crop HxW the encoder reads (default: the config's `policy.crop`).
        #[arg(long)]
        crop: Option<String>,
        /// Initialisation seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Name in the zoo.
        #[arg(long)]
        name: String,
    },
    /// Grad-CAM of encoders' last convolutional feature maps (a ViT's attention rollout) on
    /// the same frames (seed 001 §5): each episode's first state-change frame, for episodes
    /// spread over the store; one PNG grid, a row per encoder.
    Gradcam {
        /// Store path.
        store: PathBuf,
        /// Comma-separated encoder names (or directories), e.g. the base and its fine-tuning.
        #[arg(long)]
        encoders: String,
        /// Camera whose frames are shown.
        #[arg(long, default_value = "top")]
        camera: String,
        /// Frames shown.
        #[arg(long, default_value_t = 8)]
        frames: usize,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// t-SNE maps of encoders' frame embeddings coloured by before / after the episode's
    /// first state change (seed 001 §5), with the 5-nearest-neighbour accuracy of that label
    /// in the embedding; `<out>/tsne_<encoder>.png` and `.svg`, and one JSON line each.
    Tsne {
        /// Store path.
        store: PathBuf,
        /// Comma-separated encoder names (or directories).
        #[arg(long)]
        encoders: String,
        /// Camera whose frames are embedded.
        #[arg(long, default_value = "top")]
        camera: String,
        /// Frames mapped, evenly spaced over the store.
        #[arg(long, default_value_t = 1500)]
        frames: usize,
        /// t-SNE's seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
    },
    /// Add one camera's encoder of a policy checkpoint.
    Extract {
        /// Checkpoint sidecar, tensor file, or run directory.
        checkpoint: PathBuf,
        /// Camera name (default: the checkpoint's first).
        #[arg(long)]
        camera: Option<String>,
        /// The raw training weights instead of the EMA weights.
        #[arg(long)]
        raw: bool,
        /// Name in the zoo.
        #[arg(long)]
        name: String,
    },
}

#[derive(Subcommand)]
pub(crate) enum FrozenCmd {
    /// Linear keypoint probes: agent, object, object rotation and goal from one camera's
    /// cached embeddings, scored by validation loss (one JSON line per target).
    Probe {
        #[command(flatten)]
        on: EmbeddingsArgs,
        /// Camera whose embeddings the probes read.
        #[arg(long)]
        camera: String,
        /// Gradient steps per probe.
        #[arg(long, default_value_t = 10_000)]
        steps: usize,
        /// Seed of the split, initialisation and batches.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Reconstruction probes: four transposed convolutions draw the frame `offset` steps
    /// ahead from one camera's cached embedding; pixel MSE, Sobel-edge MSE and edge SSIM on
    /// held-out episodes (one JSON line per offset).
    Recon {
        #[command(flatten)]
        on: EmbeddingsArgs,
        /// Camera whose embeddings and frames the probes read.
        #[arg(long)]
        camera: String,
        /// Comma-separated frame offsets (the seed's 0, 5 and 20).
        #[arg(long, default_value = "0,5,20")]
        offsets: String,
        /// Write each offset's picture (frames, reconstructions, error and edge maps) here as
        /// `recon_<encoder>_<camera>_<offset>.png`.
        #[arg(long)]
        pictures: Option<PathBuf>,
        /// Add the perceptual loss of this VGG-16 encoder of the zoo (imported from
        /// torchvision's weights) to the pixel MSE, as seed 003 trains its probes.
        #[arg(long)]
        perceptual: Option<String>,
        /// Weight of the perceptual loss.
        #[arg(long, default_value_t = 1.0)]
        perceptual_weight: f64,
        /// Gradient steps per probe.
        #[arg(long, default_value_t = 3_000)]
        steps: usize,
        /// Seed of the split, initialisation and batches.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Action modality (seed 003, Appendix F): cluster one camera's embeddings (UMAP + HDBSCAN,
    /// or OPTICS), then each state cluster's actions; one JSON line with the modes per cluster
    /// and their mean. Runs in the worker's Python (umap-learn, scikit-learn).
    Modality {
        #[command(flatten)]
        on: EmbeddingsArgs,
        /// Camera whose embeddings are the states.
        #[arg(long)]
        camera: String,
        /// umap-hdbscan (the seed's Table 10) or optics (Table 11, no reduction).
        #[arg(long, default_value = "umap-hdbscan")]
        method: String,
        /// Frames analysed, evenly spaced over the store.
        #[arg(long, default_value_t = 4000)]
        frames: usize,
        /// Smallest state cluster.
        #[arg(long, default_value_t = 40)]
        state_min_size: usize,
        /// Smallest action cluster.
        #[arg(long, default_value_t = 10)]
        action_min_size: usize,
    },
    /// Correlate every score of a table of encoders (JSON lines, one object per encoder with an
    /// `encoder` name and numeric columns) with an outcome column: Pearson and Spearman with
    /// p-values, the fitted line, leave-one-out and DFBETAS; a Markdown table on stdout.
    Correlate {
        /// The table (JSON lines).
        table: PathBuf,
        /// The outcome column (e.g. a success rate).
        #[arg(long)]
        outcome: String,
        /// Also write every association with its influence rows here (JSON).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Behaviour cloning: an MLP [256, 128, 64] from the scene (and goal) embeddings to the
    /// action, 10,000 steps of 256 frames at lr 8e-4; `manirep eval --checkpoint OUT` rolls it out.
    Bc(FrozenTrainArgs),
    /// Reward-free IQL: critics by IQ-Learn from the expert transitions, V by expectile 0.7,
    /// an advantage-weighted actor (beta 3), 10,000 steps of 256; evaluated like `bc`.
    Iql(FrozenTrainArgs),
}

/// The store and encoder whose cached embeddings a frozen head reads.
#[derive(clap::Args)]
pub(crate) struct EmbeddingsArgs {
    /// Store whose frames `manirep encoder embed` encoded.
    #[arg(long)]
    pub store: PathBuf,
    /// Encoder name in the zoo, or an encoder directory.
    #[arg(long)]
    pub encoder: String,
    /// Zoo directory (default: the data directory's `encoders`).
    #[arg(long)]
    pub zoo: Option<PathBuf>,
    /// Device the head trains on: cpu or cuda.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceKind,
}

/// What `manirep frozen bc` and `frozen iql` read and write.
#[derive(clap::Args)]
pub(crate) struct FrozenTrainArgs {
    #[command(flatten)]
    pub on: EmbeddingsArgs,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Comma-separated cameras (default: every camera with embeddings).
    #[arg(long)]
    pub cameras: Option<String>,
    /// Ignore the store's goal frames.
    #[arg(long)]
    pub no_goal: bool,
    /// Training episodes kept after the validation split (5, 10, 40 in seed 003).
    #[arg(long)]
    pub demos: Option<usize>,
    /// Gradient steps.
    #[arg(long, default_value_t = 10_000)]
    pub steps: usize,
    /// Seed of the split, initialisation and batches.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Subcommand)]
enum PolicyCmd {
    /// Print what a checkpoint holds.
    Info {
        /// Checkpoint sidecar, tensor file, or run directory.
        checkpoint: PathBuf,
    },
    /// Score a checkpoint's EMA weights on its run's validation episodes: the validation loss
    /// and the open-loop action error, as the trainer logs them (one JSON line).
    Validate {
        /// Checkpoint sidecar, tensor file, or run directory.
        checkpoint: PathBuf,
        /// Episode store (default: the one it was trained on).
        #[arg(long)]
        store: Option<PathBuf>,
    },
    /// Write the random draws of a run's training steps (windows, crops, noise, diffusion
    /// steps; safetensors) as its trainer makes them, for `tools/train_torch.py --replay`.
    Draws {
        /// Checkpoint sidecar, tensor file, or run directory of the run.
        checkpoint: PathBuf,
        /// Output file (.safetensors).
        #[arg(long)]
        out: PathBuf,
        /// Steps to write (default: the run's train.steps).
        #[arg(long)]
        steps: Option<usize>,
        /// Episode store (default: the one it was trained on).
        #[arg(long)]
        store: Option<PathBuf>,
    },
    /// Convert a policy trained by another tool into a manirep checkpoint.
    Import {
        #[command(subcommand)]
        what: PolicyImportCmd,
    },
}

#[derive(Subcommand)]
enum PolicyImportCmd {
    /// A Diffusion Policy saved by LeRobot >= 0.4 (`save_pretrained`: config.json,
    /// model.safetensors, the processor pipelines and their statistics), written as a
    /// checkpoint under OUT/checkpoints that `eval` and `policy info` read
    /// (docs/LEROBOT.md).
    Lerobot {
        /// The policy's directory (a downloaded Hub snapshot, or a training run's
        /// `checkpoints/<step>/pretrained_model`).
        dir: PathBuf,
        /// New run directory.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        names: CameraNames,
    },
    /// A checkpoint of Diffusion Policy's own training code (real-stanford/diffusion_policy,
    /// the CNN image policy) after tools/convert_diffusion_policy.py made it a directory of
    /// config.json and model.safetensors; written as a checkpoint under OUT/checkpoints that
    /// `eval` and `policy info` read (docs/LEARNING.md).
    DiffusionPolicy {
        /// The converted checkpoint's directory.
        dir: PathBuf,
        /// New run directory.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        names: CameraNames,
    },
}

#[derive(Subcommand)]
enum DataCmd {
    /// Summarise a store.
    Info {
        /// Store path.
        store: PathBuf,
    },
    /// Validate shapes, dtypes, episode bounds and NaNs; names the first problem.
    Check {
        /// Store path.
        store: PathBuf,
    },
    /// Convert a dataset from another tool into an episode store.
    Import {
        #[command(subcommand)]
        what: ImportCmd,
    },
    /// Write an episode store in another tool's format.
    Export {
        #[command(subcommand)]
        what: ExportCmd,
    },
}

#[derive(Subcommand)]
enum ExportCmd {
    /// A LeRobot v3 dataset that `lerobot`'s `LeRobotDataset` loads (docs/LEROBOT.md): cameras
    /// as AV1 videos (FFmpeg with SVT-AV1), or PNG images in the Parquet files (`--images`),
    /// every other array as a feature, `meta/stats.json` for LeRobot's normalisation.
    Lerobot {
        /// Store path.
        store: PathBuf,
        /// New dataset directory.
        #[arg(long)]
        out: PathBuf,
        /// Cameras as lossless PNG images inside the Parquet files instead of videos.
        #[arg(long)]
        images: bool,
        /// Frames per second (default: the store's `fps`, which imported stores record).
        #[arg(long)]
        fps: Option<f64>,
        /// The task string of every episode (default: the store's tasks, else its task name).
        #[arg(long)]
        task: Option<String>,
        /// info.json's robot_type.
        #[arg(long)]
        robot_type: Option<String>,
        /// Only these keys, comma-separated (`action` always; default: every key).
        #[arg(long, value_delimiter = ',')]
        keys: Option<Vec<String>>,
        /// No progress lines.
        #[arg(long)]
        quiet: bool,
    },
}

#[derive(Subcommand)]
enum ImportCmd {
    /// Ego4D's hand-object interaction clips (FHO): the state change / PNR file's clips as
    /// episodes of frames sampled from `<videos>/<video_uid>.mp4`, with the state change
    /// and, from the detection file, the hand and object boxes, as `annotate --aux tfd`
    /// writes them (camera `ego`), for `manirep finetune` (docs/FINETUNE.md). A rerun
    /// appends the clips the store lacks.
    Ego4d {
        /// fho_oscc-pnr_<split>.json.
        #[arg(long)]
        oscc: PathBuf,
        /// fho_scod_<split>.json (the boxes; without it none are valid).
        #[arg(long)]
        scod: Option<PathBuf>,
        /// Directory of the full-scale videos, `<video_uid>.mp4`.
        #[arg(long)]
        videos: PathBuf,
        /// New store directory.
        #[arg(long)]
        out: PathBuf,
        /// Frames sampled per clip.
        #[arg(long, default_value_t = 16)]
        frames: usize,
        /// Side of the square frames stored (shorter side resized, centre cropped).
        #[arg(long, default_value_t = 96)]
        size: usize,
        /// At most this many clips, in file order.
        #[arg(long)]
        limit: Option<usize>,
        /// No progress lines.
        #[arg(long)]
        quiet: bool,
    },
    /// A LeRobot dataset directory, format v3.0 or v2.x (meta/info.json, Parquet data, MP4
    /// videos decoded by FFmpeg): every feature, episode by episode, in frame order
    /// (docs/LEROBOT.md). A killed import resumes.
    Lerobot {
        /// The dataset's root directory.
        dir: PathBuf,
        /// New store directory.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        names: CameraNames,
        /// No progress lines.
        #[arg(long)]
        quiet: bool,
    },
    /// A robomimic HDF5 dataset (image or low-dim): images, proprioception, actions, rewards,
    /// MuJoCo states and filter masks, with the keys `manirep demos` writes for robosuite.
    Robomimic {
        /// The .hdf5 file.
        file: PathBuf,
        /// New store directory.
        #[arg(long)]
        out: PathBuf,
        /// Keep image rows as stored (default: flip robosuite's bottom-up rows to top-down).
        #[arg(long)]
        keep_rows: bool,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
}

/// How a policy or dataset import names its cameras.
#[derive(clap::Args)]
struct CameraNames {
    /// Name camera feature FEATURE's camera NAME (stored as `image_NAME`), e.g.
    /// `observation.image=top` for the camera of `--task pusht`; repeatable. Default: the
    /// feature name's last part.
    #[arg(long, value_name = "FEATURE=NAME", value_parser = feature_camera)]
    camera: Vec<(String, String)>,
}

impl From<CameraNames> for manirep_lerobot::ImportOptions {
    fn from(names: CameraNames) -> Self {
        Self {
            cameras: names.camera,
        }
    }
}

/// `FEATURE=NAME` of `--camera`.
fn feature_camera(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((f, c))
            if !f.is_empty()
                && !c.is_empty()
                && c.chars().all(|ch| ch.is_ascii_alphanumeric() || ch == '_') =>
        {
            Ok((f.to_string(), c.to_string()))
        }
        _ => Err(format!(
            "'{s}': expected FEATURE=NAME, NAME of letters, digits and '_'"
        )),
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    // A cap oneDNN would silently ignore is refused before any kernel runs.
    manirep_nn::cpu::isa_cap().map_err(anyhow::Error::msg)?;
    match cli.command {
        Command::Quickstart { out, task, steps } => {
            onednn::ensure();
            commands::quickstart(&out, &task, steps)
        }
        Command::Demos {
            task,
            episodes,
            seed,
            out,
            threads,
            quiet,
        } => commands::demos(&task, episodes, seed, &out, threads, !quiet),
        Command::Train {
            config,
            store,
            out,
            set,
            resume,
            checkpoint_initial,
            quiet,
        } => commands::train(
            &config,
            store,
            &out,
            &set,
            resume,
            checkpoint_initial,
            !quiet,
        )
        .map(|_| ()),
        Command::Eval {
            checkpoint,
            task,
            episodes,
            seed,
            threads,
            sampler,
            action_steps,
            device,
            out,
        } => commands::eval(
            &checkpoint,
            &task,
            seed..seed + episodes as u64,
            threads,
            commands::inference(sampler.as_deref(), action_steps)?,
            device,
            &out,
        )
        .map(|_| ()),
        Command::Policy {
            what: PolicyCmd::Info { checkpoint },
        } => commands::policy_info(&checkpoint),
        Command::Policy {
            what:
                PolicyCmd::Import {
                    what: PolicyImportCmd::Lerobot { dir, out, names },
                },
        } => commands::import_lerobot_policy(&dir, &out, &names.into()),
        Command::Policy {
            what:
                PolicyCmd::Import {
                    what: PolicyImportCmd::DiffusionPolicy { dir, out, names },
                },
        } => commands::import_diffusion_policy(&dir, &out, &names.into()),
        Command::Policy {
            what:
                PolicyCmd::Draws {
                    checkpoint,
                    out,
                    steps,
                    store,
                },
        } => manirep_policy::draws::record_checkpoint_draws(
            &checkpoint,
            store.as_deref(),
            steps,
            &out,
        ),
        Command::Policy {
            what: PolicyCmd::Validate { checkpoint, store },
        } => {
            let score =
                manirep_policy::validation::validate_checkpoint(&checkpoint, store.as_deref())?;
            println!("{}", serde_json::to_string(&score)?);
            Ok(())
        }
        Command::Data {
            what: DataCmd::Info { store },
        } => {
            println!("{}", manirep_data::store::info(&store)?);
            Ok(())
        }
        Command::Data {
            what:
                DataCmd::Import {
                    what:
                        ImportCmd::Robomimic {
                            file,
                            out,
                            keep_rows,
                            quiet,
                        },
                },
        } => commands::import_robomimic(&file, &out, !keep_rows, !quiet),
        Command::Data {
            what:
                DataCmd::Import {
                    what:
                        ImportCmd::Ego4d {
                            oscc,
                            scod,
                            videos,
                            out,
                            frames,
                            size,
                            limit,
                            quiet,
                        },
                },
        } => {
            let opts = manirep_bridge::ego4d::Ego4dOptions {
                frames,
                size,
                limit,
            };
            let (now, total) = manirep_bridge::ego4d::import(
                &oscc,
                scod.as_deref(),
                &videos,
                &out,
                &opts,
                &mut |done, all| {
                    if !quiet && (done % 50 == 0 || done == all) {
                        eprintln!("ego4d: {done}/{all} clips");
                    }
                },
            )
            .map_err(anyhow::Error::msg)?;
            println!(
                "{}: {now} clips imported now, {total} in all",
                out.display()
            );
            Ok(())
        }
        Command::Data {
            what:
                DataCmd::Import {
                    what:
                        ImportCmd::Lerobot {
                            dir,
                            out,
                            names,
                            quiet,
                        },
                },
        } => {
            let opts = names.into();
            commands::import_lerobot(&dir, &out, &opts, !quiet)
        }
        Command::Data {
            what:
                DataCmd::Export {
                    what:
                        ExportCmd::Lerobot {
                            store,
                            out,
                            images,
                            fps,
                            task,
                            robot_type,
                            keys,
                            quiet,
                        },
                },
        } => {
            let images = if images {
                manirep_lerobot::ImageStorage::Png
            } else {
                manirep_lerobot::ImageStorage::Video
            };
            let opts = manirep_lerobot::ExportOptions {
                images,
                fps,
                task,
                robot_type,
                keys,
            };
            commands::export_lerobot(&store, &out, &opts, !quiet)
        }
        Command::Data {
            what: DataCmd::Check { store },
        } => {
            let r = manirep_data::store::check(&store)?;
            println!(
                "ok: {} episodes, {} frames, {} keys",
                r.episodes,
                r.frames,
                r.keys.len()
            );
            Ok(())
        }
        Command::Annotate {
            store,
            aux,
            epsilon,
            replace,
        } => commands::annotate(&store, &aux, epsilon, replace),
        Command::Render {
            task,
            seed,
            store,
            episode,
            camera,
            frames,
            overlay,
            out,
        } => {
            let source = match (&task, &store) {
                (Some(task), _) => film::Source::Live { task, seed },
                (None, Some(store)) => film::Source::Stored { store, episode },
                (None, None) => anyhow::bail!("render: give --task or --store"),
            };
            let overlays = film::Overlays::parse(&overlay)?;
            film::render(source, camera.as_deref(), frames, overlays, &out)
        }
        Command::View {
            store,
            episode,
            task,
            seed,
            checkpoint,
            out,
            connect,
        } => view(
            store.as_deref(),
            episode,
            task.as_deref(),
            seed,
            checkpoint.as_deref(),
            out,
            connect,
        ),
        Command::Study {
            what: Some(StudyCmd::Status { dir }),
            ..
        } => commands::study_status(&dir),
        Command::Study {
            what: None,
            study,
            out,
            workers,
            executor,
            slurm,
        } => {
            let study = anyhow::Context::context(study, "study: give a study file")?;
            if executor == "slurm" {
                let opts = manirep_lab::slurm::SlurmOptions {
                    exe: anyhow::Context::context(
                        std::env::current_exe(),
                        "finding the manirep executable",
                    )?,
                    partition: slurm.partition,
                    time: slurm.time,
                    cpus_per_task: slurm.cpus_per_task,
                    mem: slurm.mem,
                    gres: slurm.gres,
                    extra: slurm.sbatch_args,
                };
                commands::study_slurm(&study, out, &opts)
            } else {
                commands::study(&study, out, workers)
            }
        }
        Command::StudyPrepare { dir } => commands::study_prepare(&dir),
        Command::Report { dir } => commands::report(&dir),
        Command::StudyCell {
            dir,
            record_failure,
        } => commands::study_cell(&dir, record_failure),
        Command::Setup {
            what: SetupCmd::Robosuite { python, venv },
        } => {
            let py = manirep_bridge::setup::robosuite(python.as_deref(), venv.as_deref())
                .map_err(anyhow::Error::msg)?;
            println!("robosuite worker Python: {}", py.display());
            Ok(())
        }
        Command::Setup {
            what: SetupCmd::Onednn { force },
        } => commands::setup_onednn(force),
        Command::Encoder { what, zoo } => commands::encoder(what, zoo),
        Command::Frozen { what } => commands::frozen(what),
        Command::Pretrain {
            objective,
            store,
            config,
            camera,
            steps,
            seed,
            out,
            name,
            zoo,
            set,
            quiet,
        } => {
            let mut set = set;
            set.extend([
                format!("aux.tasks=[{objective}]"),
                "aux.action_weight=0".into(),
                "aux.weight=1".into(),
                format!("train.steps={steps}"),
                format!("train.seed={seed}"),
            ]);
            let resume = out.join("checkpoints").join("latest.json").is_file();
            let config = config.unwrap_or_else(|| {
                let own = format!("pusht-{objective}");
                let shipped = manirep_policy::config::PRESETS
                    .iter()
                    .any(|(n, _)| *n == own);
                if shipped {
                    own
                } else {
                    "pusht-baseline".into()
                }
            });
            commands::train(&config, Some(store), &out, &set, resume, false, !quiet)?;
            let card = manirep_policy::zoo::extract(
                &out,
                camera.as_deref(),
                false,
                &commands::zoo_dir(zoo),
                &name,
            )?;
            println!("{}\t{}-d\t{}", card.name, card.embedding_dim, card.id);
            Ok(())
        }
        Command::Finetune {
            store,
            base,
            name,
            out,
            zoo,
            set,
            device,
            quiet,
        } => commands::finetune(&store, &base, &name, &out, zoo, &set, device, quiet),
        Command::Bench { what } => bench::run(what),
    }
}

/// Exit when the process that started this one is gone. The study runner sets
/// `MANIREP_EXIT_WITH_PARENT` for its children, so a killed study leaves no orphan writing
/// into its directory.
fn exit_with_parent() {
    #[cfg(unix)]
    if std::env::var_os(manirep_lab::schedule::EXIT_WITH_PARENT).is_some() {
        let parent = std::os::unix::process::parent_id();
        std::thread::spawn(move || {
            loop {
                std::thread::sleep(std::time::Duration::from_millis(500));
                if std::os::unix::process::parent_id() != parent {
                    eprintln!("error: the study process that started this one is gone");
                    std::process::exit(130);
                }
            }
        });
    }
}

/// oneDNN runs its kernels on OpenMP threads, everything else on rayon's: two pools on the
/// same cores. libgomp's threads spin for a while after each parallel region by default (14 %
/// of an encdec step's samples under `perf`), taking the cores from the rayon work that
/// follows. A short spin keeps back-to-back convolutions quick and hands the cores over soon
/// after (`bench encdec`: about 1,065 ms against 1,125-1,140 with the default spin). Set before
/// any thread exists and before oneDNN (and with it libgomp) is loaded; a user's own OpenMP
/// settings win.
fn short_openmp_spin() {
    if std::env::var_os("OMP_WAIT_POLICY").is_none() && std::env::var_os("GOMP_SPINCOUNT").is_none()
    {
        // SAFETY: the first statement of `main`, while this is the only thread.
        unsafe { std::env::set_var("GOMP_SPINCOUNT", "10000") };
    }
}

/// Holds the caller's `GLIBC_TUNABLES` while the program runs itself again with ours.
const TUNABLES_BEFORE: &str = "MANIREP_GLIBC_TUNABLES_BEFORE";

/// glibc's allocator settings for training (name, value): blocks up to 256 MB from the heap
/// instead of their own mappings, and no heap trimming below 4 GB free.
const MALLOC_TUNABLES: [(&str, &str); 2] = [
    ("glibc.malloc.mmap_threshold", "268435456"),
    ("glibc.malloc.trim_threshold", "4294967296"),
];

/// Training frees and allocates activations and gradients of tens of MB at every step. glibc
/// gives each block above its mmap threshold (128 KB, rising to at most 32 MB) a mapping of its
/// own and unmaps it at `free`, so every step faulted the same memory in again, zeroed by the
/// kernel 4 KB at a time: 564,000 page faults in a 5-step `bench encdec`. With the blocks on
/// the heap and the heap kept, memory freed in one step serves the next without the kernel
/// (1,400-2,200 faults; `manirep bench encdec` 876 / 886 against 984 / 970 ms in two
/// alternations, peak RSS 529 against 552 MB; docs/bench/HISTORY.md). Transparent huge pages
/// (`glibc.malloc.hugetlb=1`) are not set: once the heap is reused they do not speed up a step
/// (median of steps 2-9 541 against 536 ms in five alternations), and a process that takes its
/// huge pages fresh spends 15-23 s in the kernel at its first steps (sys time of a 9-step
/// `bench encdec` 14.6-22.7 s against 0.23-0.27 s). glibc reads
/// tunables only as a process starts, so the program starts itself again once with them added
/// (same process id, arguments and streams), then gives its children (the Python workers) the
/// caller's setting back. A tunable the caller set wins; if the exec fails the run goes on
/// with glibc's defaults.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn tune_malloc() {
    use std::os::unix::process::CommandExt;
    if let Some(before) = std::env::var_os(TUNABLES_BEFORE) {
        // The second start: glibc has read the tunables; children get the caller's value.
        // SAFETY: the first statements of `main`, while this is the only thread.
        unsafe {
            std::env::remove_var(TUNABLES_BEFORE);
            match before.is_empty() {
                true => std::env::remove_var("GLIBC_TUNABLES"),
                false => std::env::set_var("GLIBC_TUNABLES", before),
            }
        }
        return;
    }
    let before = std::env::var_os("GLIBC_TUNABLES").unwrap_or_default();
    let set_by_caller = before.to_string_lossy().into_owned();
    let ours: Vec<String> = MALLOC_TUNABLES
        .iter()
        .filter(|(name, _)| !set_by_caller.contains(&format!("{name}=")))
        .map(|(name, value)| format!("{name}={value}"))
        .collect();
    if ours.is_empty() {
        return;
    }
    let Ok(exe) = std::env::current_exe() else {
        return;
    };
    let mut tunables = before.clone();
    for t in ours {
        if !tunables.is_empty() {
            tunables.push(":");
        }
        tunables.push(t);
    }
    let mut args = std::env::args_os();
    let mut again = std::process::Command::new(exe);
    if let Some(arg0) = args.next() {
        again.arg0(arg0);
    }
    // `exec` returns only if it failed; then this process goes on as it is.
    let _ = again
        .args(args)
        .env("GLIBC_TUNABLES", tunables)
        .env(TUNABLES_BEFORE, before)
        .exec();
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn tune_malloc() {}

/// `manirep view`.
fn view(
    store: Option<&std::path::Path>,
    episode: usize,
    task: Option<&str>,
    seed: u64,
    checkpoint: Option<&std::path::Path>,
    out: Option<PathBuf>,
    connect: Option<String>,
) -> anyhow::Result<()> {
    let source = match (store, task) {
        (Some(store), _) => view::Source::Stored { store, episode },
        (None, Some(task)) => view::Source::Live {
            task,
            seed,
            checkpoint,
        },
        (None, None) => anyhow::bail!("view: give --store or --task"),
    };
    let sink = match (out, connect) {
        (Some(path), _) => view::Sink::File(path),
        (None, Some(url)) => view::Sink::Viewer(url),
        (None, None) => anyhow::bail!("view: give --out FILE.rrd or --connect"),
    };
    let (entities, frames) = view::view(source, &sink)?;
    match sink {
        view::Sink::File(p) => println!(
            "{}: {entities} entities over {frames} frames (open it with `rerun {}`)",
            p.display(),
            p.display()
        ),
        view::Sink::Viewer(url) => println!("{url}: {entities} entities over {frames} frames"),
    }
    Ok(())
}

fn main() {
    manirep_dnnl::set_fallback(onednn::fetched_lib());
    tune_malloc();
    short_openmp_spin();
    exit_with_parent();
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        let msg = format!("{e:#}");
        eprintln!(
            "error: {}",
            msg.split_whitespace().collect::<Vec<_>>().join(" ")
        );
        std::process::exit(1);
    }
}

impl EmbeddingsArgs {
    /// The device of `--device`.
    pub(crate) fn device(&self) -> anyhow::Result<manirep_nn::Device> {
        manirep_nn::backend::device(self.device).map_err(anyhow::Error::msg)
    }
}
