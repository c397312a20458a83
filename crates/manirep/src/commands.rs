//! The commands behind the CLI, each a short composition of library calls.

use anyhow::{Context, Result, bail};
use manirep_data::store::StoreWriter;
use manirep_eval::{EpisodeResult, collect_demos, evaluate_trained, summarize, write_results};
use manirep_nn::backend;
use manirep_policy::checkpoint;
use manirep_policy::train::{TrainOptions, TrainSummary};
use manirep_policy::{ChunkPolicy, RunConfig, load_policy};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// `manirep demos`: scripted demonstrations into a new store, or, when `out` already holds
/// an unfinished collection of the same task and seed, the rest of it (a killed collection
/// resumes where it stopped; finished episodes are never redone).
pub fn demos(
    task: &str,
    episodes: usize,
    seed: u64,
    out: &Path,
    threads: usize,
    progress: bool,
) -> Result<()> {
    let env = manirep_bridge::make(task).map_err(anyhow::Error::msg)?;
    if !manirep_eval::has_expert(env.as_ref()) {
        bail!("{task}: the task has no expert to demonstrate it (docs/SUITES.md)");
    }
    let (mut writer, have, from) = if out.join("zarr.json").exists() {
        let w = StoreWriter::open_append(out)?;
        let same = |k: &str, v: serde_json::Value| w.attrs().get(k) == Some(&v);
        if !same("task", task.into()) || !same("seed", seed.into()) {
            bail!(
                "{}: holds a collection of another task or seed (attributes task={:?}, seed={:?}); choose a new --out",
                out.display(),
                w.attrs().get("task"),
                w.attrs().get("seed")
            );
        }
        let next = w
            .attrs()
            .get("next_seed")
            .and_then(|v| v.as_u64())
            .unwrap_or(seed);
        let have = w.num_episodes();
        (w, have, next)
    } else {
        let mut attrs = serde_json::Map::new();
        attrs.insert("task".into(), task.into());
        attrs.insert("seed".into(), seed.into());
        attrs.insert("spec".into(), serde_json::to_value(env.spec())?);
        attrs.insert("task_info".into(), env.describe());
        attrs.insert(
            "writer".into(),
            format!("manirep {}", env!("CARGO_PKG_VERSION")).into(),
        );
        (StoreWriter::create(out, attrs)?, 0, seed)
    };
    drop(env);
    let want = episodes.saturating_sub(have);
    let bar = manirep_policy::train::progress_bar(progress, episodes, have, "demonstrations");
    let make_env = || manirep_bridge::make(task).unwrap_or_else(|e| panic!("{e}"));
    let max_tries = (want * 10).max(10);
    let done = collect_demos(make_env, &mut writer, want, from, max_tries, threads, |c| {
        if let Some(b) = &bar {
            b.set_position((have + c.kept) as u64);
            b.set_message(format!("{} scenarios tried", c.tried));
        }
    })?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let kept = have + done.kept;
    println!(
        "{}: {kept} successful demonstrations ({} of {} scenarios this run succeeded)",
        out.display(),
        done.kept,
        done.tried
    );
    if kept < episodes {
        bail!(
            "the expert succeeded only {} times in {} tries",
            done.kept,
            done.tried
        );
    }
    Ok(())
}

/// `manirep data import robomimic`: the file's demonstrations, in order, into a new store.
/// The store is built beside `out` (`<out>.partial`) and renamed into place when complete, so
/// `out` never holds half an import; a killed import resumes from the partial store.
pub fn import_robomimic(file: &Path, out: &Path, flip: bool, progress: bool) -> Result<()> {
    if out.exists() {
        bail!("{}: exists; choose a new --out", out.display());
    }
    let mut source =
        manirep_bridge::robomimic::RobomimicFile::open(file).map_err(anyhow::Error::msg)?;
    let info = source.info.clone();
    let partial = PathBuf::from(format!("{}.partial", out.display()));
    let origin = serde_json::json!({
        "format": "robomimic",
        "file": std::fs::canonicalize(file)?.display().to_string(),
        "env_args": info.env_args,
        "task": info.task(),
    });
    let mut writer = if partial.join("zarr.json").exists() {
        let w = StoreWriter::open_append(&partial)?;
        if w.attrs().get("source") != Some(&origin) {
            bail!(
                "{}: a partial import of another file; remove it or choose a new --out",
                partial.display()
            );
        }
        w
    } else {
        let mut attrs = serde_json::Map::new();
        attrs.insert("source".into(), origin);
        attrs.insert("cameras".into(), serde_json::to_value(info.cameras())?);
        attrs.insert("images_flipped".into(), flip.into());
        attrs.insert(
            "filters".into(),
            serde_json::to_value(info.filter_episodes())?,
        );
        attrs.insert("demos".into(), serde_json::to_value(&info.demos)?);
        attrs.insert(
            "writer".into(),
            format!("manirep {}", env!("CARGO_PKG_VERSION")).into(),
        );
        StoreWriter::create(&partial, attrs)?
    };
    let total = info.demos.len();
    let bar = manirep_policy::train::progress_bar(
        progress,
        total,
        writer.num_episodes(),
        "demonstrations",
    );
    for i in writer.num_episodes()..total {
        let ep = source.episode(i, flip).map_err(anyhow::Error::msg)?;
        writer.append_episode(&ep)?;
        if let Some(b) = &bar {
            b.set_position(i as u64 + 1);
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    source.close();
    drop(writer);
    std::fs::rename(&partial, out)
        .with_context(|| format!("moving {} to {}", partial.display(), out.display()))?;
    let frames: usize = info.lengths.iter().sum();
    println!(
        "{}: {total} demonstrations, {frames} steps, cameras {:?} from {}",
        out.display(),
        info.cameras(),
        file.display()
    );
    Ok(())
}

/// Progress lines on stderr, about one per 5 % of `total`.
fn episode_progress(on: bool, what: &'static str) -> impl FnMut(usize, usize) {
    move |done, total| {
        if on && (done % (total / 20).max(1) == 0 || done == total) {
            eprintln!("{what}: {done}/{total} episodes");
        }
    }
}

/// `manirep data import lerobot`.
pub fn import_lerobot(
    dir: &Path,
    out: &Path,
    opts: &manirep_lerobot::ImportOptions,
    progress: bool,
) -> Result<()> {
    let s = manirep_lerobot::import(dir, out, opts, &mut episode_progress(progress, "import"))?;
    println!(
        "{}: {} episodes, {} frames, cameras {:?} from {}",
        out.display(),
        s.episodes,
        s.frames,
        s.cameras,
        dir.display()
    );
    for (feature, key) in &s.keys {
        println!("  {feature} -> {key}");
    }
    Ok(())
}

/// `manirep policy import lerobot`.
pub fn import_lerobot_policy(
    dir: &Path,
    out: &Path,
    opts: &manirep_lerobot::ImportOptions,
) -> Result<()> {
    let s = manirep_lerobot::import_policy(dir, out, opts)?;
    print_policy_import(&s, "LeRobot Diffusion Policy", dir);
    Ok(())
}

/// `manirep policy import diffusion-policy`.
pub fn import_diffusion_policy(
    dir: &Path,
    out: &Path,
    opts: &manirep_lerobot::ImportOptions,
) -> Result<()> {
    let s = manirep_lerobot::import_diffusion_policy(dir, out, opts)?;
    print_policy_import(&s, "Diffusion Policy", dir);
    Ok(())
}

fn print_policy_import(s: &manirep_lerobot::PolicyImportSummary, what: &str, dir: &Path) {
    println!(
        "{}: {what} from {}, {} parameters, cameras {:?}, low-dim {:?}, sampler {}",
        s.sidecar.display(),
        dir.display(),
        s.params,
        s.cameras,
        s.low_dim,
        s.sampler
    );
}

/// `manirep data export lerobot`.
pub fn export_lerobot(
    store: &Path,
    out: &Path,
    opts: &manirep_lerobot::ExportOptions,
    progress: bool,
) -> Result<()> {
    let s = manirep_lerobot::export(store, out, opts, &mut episode_progress(progress, "export"))?;
    println!(
        "{}: {} episodes, {} frames from {}",
        out.display(),
        s.episodes,
        s.frames,
        store.display()
    );
    for (key, feature) in &s.features {
        println!("  {key} -> {feature}");
    }
    Ok(())
}

/// `manirep train`.
pub fn train(
    config: &str,
    store: Option<PathBuf>,
    out: &Path,
    set: &[String],
    resume: bool,
    checkpoint_initial: bool,
    progress: bool,
) -> Result<TrainSummary> {
    let mut cfg = RunConfig::load(config, set).map_err(anyhow::Error::msg)?;
    if let Some(s) = store {
        cfg.data.store = s;
    }
    let opts = TrainOptions {
        out_dir: out.to_path_buf(),
        resume,
        progress,
        stop_after: None,
        checkpoint_initial,
    };
    let s = manirep_policy::train::train(&cfg, &opts)?;
    println!(
        "{}: {} steps, final loss {:.5}, median step {:.1} ms, data wait {:.1}% of step time, {} parameters",
        out.display(),
        s.steps,
        s.final_loss,
        s.median_step_ms,
        100.0 * s.data_wait_fraction,
        s.num_params
    );
    Ok(s)
}

/// The evaluation-time overrides of `manirep eval`'s flags.
pub fn inference(
    sampler: Option<&str>,
    action_steps: Option<usize>,
) -> Result<manirep_policy::Inference> {
    let sampler = sampler
        .map(|s| s.parse().map_err(anyhow::Error::msg))
        .transpose()?;
    Ok(manirep_policy::Inference {
        sampler,
        action_steps,
    })
}

/// `manirep eval`.
pub fn eval(
    ckpt: &Path,
    task: &str,
    seeds: std::ops::Range<u64>,
    threads: usize,
    inference: manirep_policy::Inference,
    device: manirep_nn::backend::DeviceKind,
    out: &Path,
) -> Result<Vec<EpisodeResult>> {
    let device = backend::device(device).map_err(anyhow::Error::msg)?;
    let policy = load_policy(ckpt, true, inference, &device)?;
    evaluate_policy(policy, task, seeds, threads, out)
}

/// Roll `policy` out on scenarios `seeds` and write `out/results.jsonl`.
fn evaluate_policy(
    policy: Arc<dyn ChunkPolicy>,
    task: &str,
    seeds: std::ops::Range<u64>,
    threads: usize,
    out: &Path,
) -> Result<Vec<EpisodeResult>> {
    let seeds: Vec<u64> = seeds.collect();
    let results = evaluate_trained(policy, task, &seeds, threads)?;
    write_results(&out.join("results.jsonl"), &results)?;
    let (success, reward) = summarize(&results);
    println!(
        "{}: {} episodes, success {:.3}, mean max reward {:.3}",
        out.display(),
        seeds.len(),
        success,
        reward
    );
    Ok(results)
}

/// `manirep policy info`.
pub fn policy_info(ckpt: &Path) -> Result<()> {
    let side_path = checkpoint::resolve(ckpt)?;
    let side = checkpoint::read_sidecar(&side_path)?;
    let tensors = checkpoint::read_safetensors(&side_path.with_file_name(&side.tensors))?;
    let p = &side.config.policy;
    println!("checkpoint   {}", side_path.display());
    println!(
        "written by   manirep {} (format {})",
        side.manirep_version, side.format
    );
    println!("class        {}", p.kind.name());
    println!("step         {} of {}", side.step, side.config.train.steps);
    println!("parameters   {}", side.num_params);
    println!(
        "cameras      {:?} -> encoder {:?}/{:?} -> {}{}",
        side.config.data.cameras,
        p.encoder.trunk,
        p.encoder.pool,
        p.encoder.out_dim,
        if p.encoder.keypoint_relu {
            " -> ReLU"
        } else {
            ""
        }
    );
    let all = p.encoder.standardise.len() == 1;
    for (c, s) in p.encoder.standardise.iter().enumerate() {
        let which = if all {
            "every camera".into()
        } else {
            format!("camera {c}")
        };
        println!("standardise  {which}: mean {:?} std {:?}", s.mean, s.std);
    }
    println!(
        "low-dim      {:?} ({} values)",
        side.config.data.low_dim, side.dims.low_dim
    );
    println!(
        "actions      {} values, horizon {}, obs steps {}, action steps {}",
        side.dims.action, p.horizon, p.n_obs_steps, p.n_action_steps
    );
    println!(
        "u-net        down_dims {:?}, kernel {}",
        p.unet.down_dims, p.unet.kernel_size
    );
    println!(
        "sampler      {} (trained with {} steps)",
        p.inference, p.noise.num_train_timesteps
    );
    println!(
        "normalisers  action min {:?} max {:?}",
        side.normalizers.action.min, side.normalizers.action.max
    );
    let groups: std::collections::BTreeMap<&str, usize> =
        tensors.keys().fold(Default::default(), |mut m, k| {
            *m.entry(k.split('/').next().unwrap_or("")).or_default() += 1;
            m
        });
    println!("tensors      {groups:?}");
    Ok(())
}

/// The study `manirep quickstart` runs for a task.
fn quick_study(task: &str) -> Result<(&'static str, &'static str)> {
    Ok(match task {
        "pickplace" => (
            "quickstart.toml",
            include_str!("../../../studies/quickstart.toml"),
        ),
        "pusht" => (
            "quickstart-pusht.toml",
            include_str!("../../../studies/quickstart-pusht.toml"),
        ),
        "reach" => (
            "quickstart-reach.toml",
            include_str!("../../../studies/quickstart-reach.toml"),
        ),
        other => bail!("quickstart: unknown task '{other}' (pickplace, pusht or reach)"),
    })
}

/// `manirep quickstart`: a small study (demonstrations, training of each method, evaluation
/// of the last checkpoints, tables, plots, `report.md`) in `out`. Rerunning resumes.
/// `steps` replaces the study's training length (checkpoints at its halves).
pub fn quickstart(out: &Path, task: &str, steps: Option<usize>) -> Result<()> {
    let (name, text) = quick_study(task)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let file = out.join(name);
    let mut spec: toml::Table = toml::from_str(text).context("embedded quickstart study")?;
    if let Some(n) = steps {
        if n < 2 {
            bail!("--steps must be at least 2 (two checkpoints are evaluated)");
        }
        let set = spec.entry("set").or_insert(toml::Value::Array(Vec::new()));
        if let toml::Value::Array(a) = set {
            a.push(format!("train.steps={n}").into());
        }
        if let Some(toml::Value::Table(e)) = spec.get_mut("eval") {
            e.insert("checkpoint_every".into(), ((n / 2) as i64).into());
        }
    }
    std::fs::write(&file, toml::to_string(&spec)?)
        .with_context(|| format!("writing {}", file.display()))?;
    study(&file, Some(out.to_path_buf()), None)
}

/// `manirep study`.
pub fn study(file: &Path, out: Option<PathBuf>, workers: Option<usize>) -> Result<()> {
    if manirep_lab::diagnostics::spec::is_diagnostics(file)? {
        return diagnostics_study(file, out, workers);
    }
    let mut spec = manirep_lab::StudySpec::load(file)?;
    if let Some(w) = workers {
        spec.workers = w;
        spec.validate()?;
    }
    let out = out.unwrap_or_else(|| PathBuf::from("runs").join(&spec.name));
    let (backend, started) = (study_backend(spec.workers)?, std::time::Instant::now());
    let threads = backend.threads;
    let progress = progress_since(started);
    let o = manirep_lab::run_study(&spec, &out, &backend, threads, &progress)?;
    println!(
        "{}: {} cells ({} finished before, {} now, {} failed) in {}",
        o.report.display(),
        o.cells,
        o.skipped,
        o.ran,
        o.failed.len(),
        manirep_lab::schedule::duration(o.seconds)
    );
    if let Some(f) = o.failed.first() {
        bail!(
            "{} of {} cells failed (first: {}: {}); rerun to retry them",
            o.failed.len(),
            o.cells,
            f.cell,
            f.error
        );
    }
    Ok(())
}

/// A study's progress lines on stderr, each with the time since `started`.
fn progress_since(started: std::time::Instant) -> impl Fn(&str) + Sync {
    move |line: &str| {
        let t = manirep_lab::schedule::duration(started.elapsed().as_secs_f64());
        eprintln!("[{t}] {line}");
    }
}

/// Child processes of this executable, the cores shared by `workers`. Loading oneDNN here
/// puts its warning, if it is missing, on the terminal: the cells' own go to their logs.
fn study_backend(workers: usize) -> Result<manirep_lab::ProcessBackend> {
    eprintln!("convolutions: {}", manirep_nn::conv::conv_path());
    Ok(manirep_lab::ProcessBackend {
        exe: std::env::current_exe().context("finding the manirep executable")?,
        threads: manirep_lab::schedule::threads_per_worker(workers),
        collect_threads: manirep_lab::schedule::threads_per_worker(1),
    })
}

/// `manirep study` on a diagnostics study file.
fn diagnostics_study(file: &Path, out: Option<PathBuf>, workers: Option<usize>) -> Result<()> {
    let mut spec = manirep_lab::DiagnosticsSpec::load(file)?;
    if let Some(w) = workers {
        spec.workers = w;
        spec.validate()?;
    }
    let out = out.unwrap_or_else(|| PathBuf::from("runs").join(&spec.name));
    let (backend, started) = (study_backend(spec.workers)?, std::time::Instant::now());
    let threads = backend.threads;
    let progress = progress_since(started);
    let (o, report) =
        manirep_lab::diagnostics::run_study(&spec, &out, &backend, &backend, threads, &progress)?;
    println!(
        "{}: {} jobs ({} finished before, {} now, {} failed, {} blocked by a failure) in {}",
        report.display(),
        o.jobs,
        o.skipped,
        o.ran,
        o.failed.len(),
        o.blocked,
        manirep_lab::schedule::duration(started.elapsed().as_secs_f64())
    );
    if let Some((job, e)) = o.failed.first() {
        bail!(
            "{} of {} jobs failed (first: {job}: {e}); rerun to retry them",
            o.failed.len(),
            o.jobs
        );
    }
    Ok(())
}

/// `manirep report`: the outputs of a study directory, rebuilt from its cells.
pub fn report(dir: &Path) -> Result<()> {
    let diag = dir.join(manirep_lab::diagnostics::SPEC_FILE);
    if let Some(spec) = manirep_lab::cell::read_json_opt::<manirep_lab::DiagnosticsSpec>(&diag)? {
        let report = manirep_lab::diagnostics::report::write(&spec, dir, &[])?;
        println!("{}", report.display());
        return Ok(());
    }
    let path = dir.join("study.json");
    let spec: manirep_lab::StudySpec = manirep_lab::cell::read_json_opt(&path)?
        .with_context(|| format!("{}: not a study directory (no study.json)", dir.display()))?;
    let threads = manirep_lab::schedule::threads_per_worker(spec.workers);
    let plans = manirep_lab::schedule::plans(&spec, dir, threads);
    let info = manirep_lab::cell::read_json_opt(&dir.join("last_run.json"))?.unwrap_or_default();
    let report = manirep_lab::report::write(&spec, dir, &plans, &info)?;
    if manirep_lab::report::results_only(dir) {
        println!(
            "{}: no cells/, so the plots drawn from results.jsonl were redrawn and {} was kept (its learning-signal and interference plots need the cells)",
            dir.display(),
            report.display()
        );
    } else {
        println!("{}", report.display());
    }
    Ok(())
}

/// `manirep setup onednn`: fetch oneDNN where the system lacks it (or `force`), then name the
/// library convolutions load.
pub fn setup_onednn(force: bool) -> Result<()> {
    if force || crate::onednn::chosen().is_none() {
        let (a, b, c) = crate::onednn::fetch()?;
        let fetched = crate::onednn::fetched_lib();
        println!("fetched oneDNN {a}.{b}.{c} into {}", fetched.display());
    }
    let used = crate::onednn::chosen().context("no oneDNN library to load")?;
    let (a, b, c) = manirep_dnnl::probe(&used).map_err(anyhow::Error::msg)?;
    println!("convolutions load oneDNN {a}.{b}.{c} from {used}");
    Ok(())
}

/// `manirep study FILE --executor slurm`: submit the unfinished cells that are not queued.
pub fn study_slurm(
    file: &Path,
    out: Option<PathBuf>,
    opts: &manirep_lab::slurm::SlurmOptions,
) -> Result<()> {
    if manirep_lab::diagnostics::spec::is_diagnostics(file)? {
        bail!(
            "{}: --executor slurm runs sample-efficiency studies; diagnostics studies run on the local executor",
            file.display()
        );
    }
    let spec = manirep_lab::StudySpec::load(file)?;
    let out = out.unwrap_or_else(|| PathBuf::from("runs").join(&spec.name));
    let s = manirep_lab::slurm::submit(&spec, &out, opts)?;
    let head = format!(
        "study {}: {} cells, {} finished, {} queued or running",
        spec.name, s.cells, s.finished, s.queued
    );
    match &s.submission {
        None => println!("{head}; nothing to submit"),
        Some(j) => {
            let prepare = j
                .prepare
                .as_ref()
                .map_or(String::new(), |p| format!(" after store preparation {p},"));
            println!(
                "{head}; submitted {} as job array {}{prepare} report job {} (`manirep study status {}` to follow)",
                j.cells.len(),
                j.array,
                j.report,
                out.display()
            );
        }
    }
    Ok(())
}

/// `manirep study status DIR`.
pub fn study_status(dir: &Path) -> Result<()> {
    use manirep_lab::slurm::CellState;
    let cells = manirep_lab::slurm::status(dir)?;
    let mut counts: Vec<(&str, usize)> = Vec::new();
    for (_, st) in &cells {
        match counts.iter_mut().find(|(w, _)| *w == st.word()) {
            Some((_, n)) => *n += 1,
            None => counts.push((st.word(), 1)),
        }
    }
    let summary: Vec<String> = counts.iter().map(|(w, n)| format!("{n} {w}")).collect();
    println!(
        "{}: {} cells: {}",
        dir.display(),
        cells.len(),
        summary.join(", ")
    );
    for (id, st) in &cells {
        let detail = match st {
            CellState::Done | CellState::Started | CellState::NotStarted => continue,
            CellState::Queued(j) | CellState::Running(j) => j.clone(),
            CellState::Failed(e) => e.clone(),
        };
        println!("  {id}: {}: {detail}", st.word());
    }
    Ok(())
}

/// `manirep study-prepare DIR`: the stores of a study's unfinished cells.
pub fn study_prepare(dir: &Path) -> Result<()> {
    let path = dir.join("study.json");
    let spec: manirep_lab::StudySpec = manirep_lab::cell::read_json_opt(&path)?
        .with_context(|| format!("{}: not a study directory (no study.json)", dir.display()))?;
    let backend = study_backend(1)?;
    let progress = progress_since(std::time::Instant::now());
    manirep_lab::schedule::prepare(&spec, dir, &backend, &progress)
}

/// `manirep study-cell`: one cell, in this process; with `record_failure`, an error is also
/// written to the cell's failed.json.
pub fn study_cell(dir: &Path, record_failure: bool) -> Result<()> {
    let r = manirep_lab::cell::run(dir, &mut |line| println!("{line}"));
    let done = match r {
        Ok(d) => d,
        Err(e) if record_failure => {
            let cell = manirep_lab::cell::CellDir(dir.to_path_buf());
            let id = cell
                .read_plan()
                .ok()
                .flatten()
                .map_or_else(|| dir.display().to_string(), |p| p.id());
            let failure = manirep_lab::schedule::CellFailure {
                cell: id,
                error: manirep_lab::schedule::one_line(&e),
            };
            manirep_lab::cell::write_json(&cell.failed(), &failure)?;
            return Err(e);
        }
        Err(e) => return Err(e),
    };
    println!(
        "done: {} steps ({:.0} ms median step), checkpoints {:?} evaluated",
        done.steps, done.median_step_ms, done.evaluated
    );
    Ok(())
}

/// `manirep annotate`: ground truth for the auxiliary tasks. Worker tasks (robosuite) first
/// replay their recorded simulator states for what only the simulator knows (instance ids,
/// camera matrices, exact flow); every store then gets Algorithms 1-2 and global-matching flow
/// where those arrays are still missing.
pub fn annotate(store: &Path, aux: &str, epsilon: Option<f64>, replace: bool) -> Result<()> {
    use manirep_data::ground_truth::GroundTruth;
    use manirep_data::keys::CameraArray;
    let names: Vec<&str> = aux
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .collect();
    // Seed 001's perceptual-task labels: not a joint-training objective, labels of clips.
    let tfd = names.contains(&TFD);
    let tasks = names
        .iter()
        .filter(|&&t| t != TFD)
        .map(|t| {
            t.parse()
                .map_err(|e: String| anyhow::anyhow!("--aux: {e} or tfd"))
        })
        .collect::<anyhow::Result<Vec<manirep_policy::config::AuxTask>>>()?;
    let mut kinds: Vec<GroundTruth> = Vec::new();
    for t in &tasks {
        match t.ground_truth() {
            Some(k) if !kinds.contains(&k) => kinds.push(k),
            Some(_) => {}
            None => println!("{t}: needs no ground truth"),
        }
    }
    // Worker tasks: instance ids (masks), camera matrices (keypoints) and exact flow
    // come from replaying the recorded simulator states.
    let opened = manirep_data::store::EpisodeStore::open(store)?;
    let opened_keys: Vec<String> = opened.keys().iter().map(|k| k.name.clone()).collect();
    if manirep_bridge::replay::replayable(&opened).is_some() {
        drop(opened);
        use manirep_bridge::replay::{camera_projections, exact_flow, instance_ids};
        type Replay =
            fn(&Path, bool, &mut dyn FnMut(&str, usize, usize)) -> Result<Vec<String>, String>;
        let passes: [(GroundTruth, Replay); 3] = [
            (GroundTruth::Mask, instance_ids),
            (GroundTruth::Keypoints, camera_projections),
            (GroundTruth::Flow, exact_flow),
        ];
        let has_ids = opened_keys.iter().any(|k| CameraArray::Ids.matches(k));
        for (kind, pass) in passes {
            let ids_for_tfd = tfd && kind == GroundTruth::Mask && !has_ids;
            if !kinds.contains(&kind) && !ids_for_tfd {
                continue;
            }
            let written = pass(store, replace, &mut |key, done, all| {
                if done == all || done % 10 == 0 {
                    eprintln!("replay {key}: {done}/{all} episodes");
                }
            })
            .map_err(anyhow::Error::msg)?;
            if !written.is_empty() {
                println!(
                    "replayed the simulator states: wrote {}",
                    written.join(", ")
                );
            }
        }
    }
    let opts = manirep_data::annotate::AnnotateOptions {
        epsilon,
        replace,
        ..Default::default()
    };
    if !kinds.is_empty() {
        let report =
            manirep_data::annotate::annotate_store_with(store, &kinds, &opts, &mut |_, _, _| {})?;
        println!("{report}");
    }
    if tfd {
        println!(
            "{}",
            manirep_data::annotate::annotate_tfd(store, epsilon, replace)?
        );
    }
    Ok(())
}

/// `annotate --aux` name of seed 001's labels.
const TFD: &str = "tfd";

/// `manirep encoder ...`.
pub(crate) fn encoder(what: crate::EncoderCmd, zoo: Option<PathBuf>) -> Result<()> {
    use crate::EncoderCmd;
    use manirep_nn::Device;
    use manirep_policy::zoo::{self, Architecture, Origin};
    use serde_json::json;
    let zoo_dir = zoo_dir(zoo);
    let summary = |c: &zoo::Card| {
        let arch = match &c.architecture {
            Architecture::Imagenet { depth } => depth.name().to_string(),
            Architecture::Vgg16 => "vgg16".into(),
            Architecture::Vit { config } => format!(
                "vit-{}x{} patch {} ({} px, {})",
                config.depth,
                config.width,
                config.patch,
                config.image,
                json!(config.flavour).as_str().unwrap_or_default()
            ),
            Architecture::Manirep { config } => {
                let name = |v: serde_json::Value| v.as_str().unwrap_or_default().to_string();
                let (trunk, pool) = (json!(config.trunk), json!(config.pool));
                format!("manirep {}/{}", name(trunk), name(pool))
            }
        };
        let origin = match &c.origin {
            Origin::Import { source, .. } => format!("import ({source})"),
            Origin::Random { seed } => format!("random (seed {seed})"),
            Origin::Extract {
                checkpoint,
                step,
                camera,
                ..
            } => format!("extract {checkpoint} step {step} camera {camera}"),
            Origin::Finetune {
                base, tasks, steps, ..
            } => format!(
                "finetune of {base} by {} for {steps} steps",
                tasks.join("+")
            ),
        };
        format!(
            "{}\t{arch}\t{}-d\t{origin}\t{}",
            c.name, c.embedding_dim, c.id
        )
    };
    match what {
        EncoderCmd::List => {
            let cards = zoo::list(&zoo_dir)?;
            if cards.is_empty() {
                eprintln!("no encoders in {}", zoo_dir.display());
            }
            for c in &cards {
                println!("{}", summary(c));
            }
        }
        EncoderCmd::Info { name } => {
            let card = zoo::read_card(&zoo::resolve(&zoo_dir, &name))?;
            println!("{}", serde_json::to_string_pretty(&card)?);
        }
        EncoderCmd::Import { file, name } => {
            let device = Device::flex();
            let card = zoo::import(&file, &zoo_dir, &name, &device)?;
            println!("{}", summary(&card));
        }
        EncoderCmd::Embed {
            store,
            encoder,
            cameras,
            device,
            quiet,
        } => {
            let device = backend::device(device).map_err(anyhow::Error::msg)?;
            let enc = zoo::Encoder::open(&zoo::resolve(&zoo_dir, &encoder), &device)?;
            let cams: Option<Vec<String>> =
                cameras.map(|c| c.split(',').map(|s| s.trim().to_string()).collect());
            for done in
                manirep_policy::embedding::embed_store(&store, &enc, cams.as_deref(), !quiet)?
            {
                println!("{}", serde_json::to_string(&done)?);
            }
        }
        EncoderCmd::Init {
            config,
            crop,
            seed,
            name,
        } => {
            let cfg = RunConfig::load(&config, &[]).map_err(anyhow::Error::msg)?;
            let crop = match crop {
                Some(c) => Some(parse_hw(&c)?),
                None => cfg.policy.crop,
            };
            let card = zoo::init_random(&cfg.policy.encoder, crop, seed, &zoo_dir, &name)?;
            println!("{}", summary(&card));
        }
        EncoderCmd::Gradcam {
            store,
            encoders,
            camera,
            frames,
            out,
        } => gradcam(&store, &zoo_dir, &encoders, &camera, frames, &out)?,
        EncoderCmd::Tsne {
            store,
            encoders,
            camera,
            frames,
            seed,
            out,
        } => tsne(&store, &zoo_dir, &encoders, &camera, frames, seed, &out)?,
        EncoderCmd::Extract {
            checkpoint,
            camera,
            raw,
            name,
        } => {
            let card = zoo::extract(&checkpoint, camera.as_deref(), raw, &zoo_dir, &name)?;
            println!("{}", summary(&card));
        }
    }
    Ok(())
}

/// The zoo directory: `--zoo`, else the data directory's `encoders`.
pub(crate) fn zoo_dir(zoo: Option<PathBuf>) -> PathBuf {
    zoo.unwrap_or_else(|| manirep_bridge::python::data_dir().join("encoders"))
}

/// "HxW" as [height, width].
fn parse_hw(text: &str) -> Result<[usize; 2]> {
    let parse = |s: &str| s.trim().parse::<usize>().ok().filter(|&v| v > 0);
    match text.split_once('x').map(|(h, w)| (parse(h), parse(w))) {
        Some((Some(h), Some(w))) => Ok([h, w]),
        _ => bail!("'{text}': expected HxW, e.g. 40x40"),
    }
}

/// `manirep frozen ...`.
pub(crate) fn frozen(what: crate::FrozenCmd) -> Result<()> {
    match what {
        crate::FrozenCmd::Probe {
            on,
            camera,
            steps,
            seed,
        } => frozen_probe(&on, &camera, steps, seed),
        crate::FrozenCmd::Recon {
            on,
            camera,
            offsets,
            pictures,
            perceptual,
            perceptual_weight,
            steps,
            seed,
        } => {
            use manirep_policy::recon_probe;
            let (card, reader) = open_embeddings(&on)?;
            let perceptual =
                perceptual.map(|p| manirep_policy::zoo::resolve(&zoo_dir(on.zoo.clone()), &p));
            for o in offsets.split(',') {
                let offset = o
                    .trim()
                    .parse()
                    .with_context(|| format!("--offsets: '{o}' is not a frame count"))?;
                let cfg = recon_probe::ReconConfig {
                    offset,
                    steps,
                    seed,
                    perceptual: perceptual.clone(),
                    perceptual_weight,
                    ..Default::default()
                };
                let (score, rows) = recon_probe::reconstruction_probe(
                    &reader,
                    &card.id,
                    &camera,
                    0.1,
                    &cfg,
                    &on.device()?,
                )?;
                if let Some(dir) = &pictures {
                    let title = format!(
                        "{} {camera} +{offset}: pixel MSE {:.4}, edge SSIM {:.3}",
                        card.name, score.probe.pixel_mse, score.probe.edge_ssim
                    );
                    let path = dir.join(format!("recon_{}_{camera}_{offset}.png", card.name));
                    std::fs::create_dir_all(dir)
                        .with_context(|| format!("creating {}", dir.display()))?;
                    manirep_viz::write_png(&path, &manirep_viz::grid(&title, &rows, 3))?;
                }
                let mut line = serde_json::to_value(&score)?;
                line["encoder"] = card.name.clone().into();
                println!("{line}");
            }
            Ok(())
        }
        crate::FrozenCmd::Modality {
            on,
            camera,
            method,
            frames,
            state_min_size,
            action_min_size,
        } => {
            let (card, reader) = open_embeddings(&on)?;
            let cfg = manirep_lab::modality::ModalityConfig {
                method,
                frames,
                state_min_size,
                action_min_size,
                ..Default::default()
            };
            let m = manirep_lab::modality::modality(&reader, &card.id, &camera, &cfg)?;
            let mut line = serde_json::to_value(&m)?;
            line["encoder"] = card.name.clone().into();
            println!("{line}");
            Ok(())
        }
        crate::FrozenCmd::Correlate {
            table,
            outcome,
            out,
        } => correlate(&table, &outcome, out.as_deref()),
        crate::FrozenCmd::Bc(args) => {
            let mut cfg = manirep_policy::frozen::HeadConfig::bc();
            (cfg.steps, cfg.seed) = (args.steps, args.seed);
            frozen_train(args, manirep_policy::frozen_policy::Method::Bc(cfg))
        }
        crate::FrozenCmd::Iql(args) => {
            let mut cfg = manirep_policy::iql::IqlConfig::default();
            (cfg.steps, cfg.seed) = (args.steps, args.seed);
            frozen_train(args, manirep_policy::frozen_policy::Method::Iql(cfg))
        }
    }
}

/// The encoder's card and the store of a frozen head's arguments.
fn open_embeddings(
    on: &crate::EmbeddingsArgs,
) -> Result<(manirep_policy::zoo::Card, manirep_data::store::EpisodeStore)> {
    let dir = manirep_policy::zoo::resolve(&zoo_dir(on.zoo.clone()), &on.encoder);
    Ok((
        manirep_policy::zoo::read_card(&dir)?,
        manirep_data::store::EpisodeStore::open(&on.store)?,
    ))
}

/// `manirep frozen probe`: one JSON line per target.
fn frozen_probe(on: &crate::EmbeddingsArgs, camera: &str, steps: usize, seed: u64) -> Result<()> {
    use manirep_policy::{frozen::HeadConfig, probe};
    let (card, reader) = open_embeddings(on)?;
    let mut cfg = HeadConfig::linear_probe();
    (cfg.steps, cfg.seed) = (steps, seed);
    let device = on.device()?;
    for s in probe::keypoint_probes(&reader, &card.id, camera, 0.1, &cfg, &device)? {
        let mut line = serde_json::to_value(&s)?;
        line["encoder"] = card.name.clone().into();
        println!("{line}");
    }
    Ok(())
}

/// `manirep frozen bc` / `iql`: trains, then one JSON line with the last curve point.
fn frozen_train(
    args: crate::FrozenTrainArgs,
    method: manirep_policy::frozen_policy::Method,
) -> Result<()> {
    let spec = manirep_policy::frozen_policy::TrainSpec {
        cameras: args
            .cameras
            .map(|c| c.split(',').map(|s| s.trim().to_string()).collect()),
        goal: args.no_goal.then_some(false),
        demos: args.demos,
        method,
        ..Default::default()
    };
    let dir = manirep_policy::zoo::resolve(&zoo_dir(args.on.zoo.clone()), &args.on.encoder);
    let t0 = std::time::Instant::now();
    let card = manirep_policy::frozen_policy::train(
        &args.on.store,
        &dir,
        &args.out,
        &spec,
        &args.on.device()?,
    )?;
    let last = card.curve.last().expect("at least one curve point");
    println!(
        "{}",
        serde_json::json!({
            "out": args.out, "encoder": card.encoder_name, "method": card.method.name(),
            "train_episodes": card.train_episodes, "val_episodes": card.val_episodes,
            "steps": last.step, "train_loss": last.train_loss, "val_loss": last.val_loss,
            "seconds": t0.elapsed().as_secs_f64(),
        })
    );
    Ok(())
}

/// `manirep frozen correlate`.
fn correlate(table: &Path, outcome: &str, out: Option<&Path>) -> Result<()> {
    use manirep_lab::correlation::{associate_columns, markdown};
    let text =
        std::fs::read_to_string(table).with_context(|| format!("table {}", table.display()))?;
    let rows: Vec<serde_json::Value> = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("table {} line {}: not JSON", table.display(), i + 1))
        })
        .collect::<Result<_>>()?;
    let cols = associate_columns(&rows, outcome)
        .map_err(|e| anyhow::anyhow!("table {}: {e}", table.display()))?;
    print!("{}", markdown(&cols));
    if let Some(path) = out {
        checkpoint::write_atomic(path, serde_json::to_string_pretty(&cols)?.as_bytes())?;
    }
    Ok(())
}

/// `manirep finetune`: seed 001's fine-tuning of zoo encoder `base` into `name`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn finetune(
    store: &Path,
    base: &str,
    name: &str,
    out: &Path,
    zoo: Option<PathBuf>,
    set: &[String],
    device: backend::DeviceKind,
    quiet: bool,
) -> Result<()> {
    use manirep_policy::finetune::{FinetuneConfig, Run, finetune};
    let cfg: FinetuneConfig = with_overrides(&FinetuneConfig::default(), set)?;
    let device = backend::device(device).map_err(anyhow::Error::msg)?;
    let clock = std::time::Instant::now();
    let zoo = zoo_dir(zoo);
    let run = Run {
        store,
        zoo: &zoo,
        base,
        name,
        out,
    };
    let report = finetune(&run, &cfg, &device, &mut |step, steps, loss| {
        if !quiet && (step % 50 == 0 || step == steps) {
            let s = clock.elapsed().as_secs_f64();
            eprintln!("finetune step {step}/{steps}  loss {loss:.4}  {s:.0} s");
        }
        std::ops::ControlFlow::Continue(())
    })?;
    let s = &report.scores;
    println!(
        "{}\t{}-d\t{}",
        report.encoder.name, report.encoder.embedding_dim, report.encoder.id
    );
    println!(
        "held-out ({} clips): {}",
        s.eval_clips,
        serde_json::to_string(&s.held_out)?
    );
    println!(
        "trivial baselines: {}",
        serde_json::to_string(&s.baselines)?
    );
    Ok(())
}

/// `value` with `section.key=value` overrides applied through TOML, so that an unknown key
/// or a wrong type is refused by the struct's own deserialiser, naming the key.
fn with_overrides<T: serde::Serialize + serde::de::DeserializeOwned>(
    value: &T,
    set: &[String],
) -> Result<T> {
    let mut table = toml::Value::try_from(value)?;
    for kv in set {
        let (path, raw) = kv
            .split_once('=')
            .with_context(|| format!("--set {kv}: expected key=value"))?;
        let parsed: toml::Value = format!("v = {raw}")
            .parse::<toml::Table>()
            .map(|mut t| t.remove("v").expect("parsed"))
            .or_else(|_| Ok::<_, anyhow::Error>(toml::Value::String(raw.to_string())))?;
        let mut at = &mut table;
        let keys: Vec<&str> = path.split('.').collect();
        for k in &keys[..keys.len() - 1] {
            at = at
                .get_mut(*k)
                .with_context(|| format!("--set {kv}: no section '{k}'"))?;
        }
        let last = keys[keys.len() - 1];
        at.as_table_mut()
            .with_context(|| format!("--set {kv}: '{path}' is not in a table"))?
            .insert(last.to_string(), parsed);
    }
    table
        .try_into()
        .map_err(|e: toml::de::Error| anyhow::anyhow!("--set: {}", e.message()))
}

/// Every frame of `camera` at `idx` of a store, planar (N, 3, H, W) in [0, 1], and (H, W).
fn store_frames(
    store: &manirep_data::store::EpisodeStore,
    camera: &str,
    idx: &[usize],
) -> Result<(Vec<f32>, [usize; 2])> {
    use manirep_data::keys::CameraArray;
    use manirep_data::store::Values;
    let key = CameraArray::Image.key(manirep_data::keys::camera_name(camera));
    let info = store
        .key(&key)
        .with_context(|| format!("store {}: no '{key}'", store.path().display()))?;
    let (h, w) = (info.shape[1], info.shape[2]);
    let mut out = Vec::with_capacity(idx.len() * 3 * h * w);
    for &f in idx {
        let Values::U8(px) = store.read(&key, f..f + 1)?.values else {
            bail!("store {}: '{key}' is not u8 frames", store.path().display());
        };
        manirep_data::loader::crop_to_planar(&px, w, 0, 0, h, w, &mut out);
    }
    Ok((out, [h, w]))
}

fn encoder_list(encoders: &str) -> Vec<&str> {
    encoders
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .collect()
}

/// `manirep encoder gradcam`.
fn gradcam(
    store: &Path,
    zoo_dir: &Path,
    encoders: &str,
    camera: &str,
    frames: usize,
    out: &Path,
) -> Result<()> {
    use manirep_policy::finetune::analysis::grad_cam;
    use manirep_policy::zoo;
    let st = manirep_data::store::EpisodeStore::open(store)?;
    let changes = manirep_data::annotate::stored_transitions(&st)?;
    let with: Vec<usize> = (0..st.num_episodes())
        .filter(|&e| !changes[e].is_empty())
        .collect();
    if with.is_empty() {
        bail!(
            "store {}: no episode has a state change to show",
            store.display()
        );
    }
    let n = frames.clamp(1, with.len());
    let idx: Vec<usize> = (0..n)
        .map(|i| with[i * with.len() / n])
        .map(|e| st.episode_range(e).start + changes[e][0])
        .collect();
    let (px, [h, w]) = store_frames(&st, camera, &idx)?;
    let device = manirep_nn::Device::flex().autodiff();
    let mut rows = Vec::new();
    for name in encoder_list(encoders) {
        let enc = zoo::Encoder::open(&zoo::resolve(zoo_dir, name), &device)?;
        let cams = grad_cam(&enc, &px, n, h, w)?;
        if rows.is_empty() {
            rows.push(("frame".to_string(), (0..n).map(|i| cams.frame(i)).collect()));
        }
        rows.push((name.to_string(), (0..n).map(|i| cams.overlay(i)).collect()));
    }
    let title = format!("Grad-CAM at each episode's first state change ({camera})");
    manirep_viz::write_png(out, &manirep_viz::grid(&title, &rows, 4))?;
    println!("wrote {}", out.display());
    Ok(())
}

/// `manirep encoder tsne`.
fn tsne(
    store: &Path,
    zoo_dir: &Path,
    encoders: &str,
    camera: &str,
    frames: usize,
    seed: u64,
    out: &Path,
) -> Result<()> {
    use manirep_policy::finetune::analysis::phases;
    use manirep_policy::zoo;
    let st = manirep_data::store::EpisodeStore::open(store)?;
    let changes = manirep_data::annotate::stored_transitions(&st)?;
    let lengths: Vec<usize> = (0..st.num_episodes())
        .map(|e| st.episode_range(e).len())
        .collect();
    let phase = phases(&lengths, &changes);
    let total = st.num_frames();
    let n = frames.clamp(5, total);
    let idx: Vec<usize> = (0..n).map(|i| i * total / n).collect();
    let labels: Vec<bool> = idx.iter().map(|&f| phase[f]).collect();
    let (px, [h, w]) = store_frames(&st, camera, &idx)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let device = manirep_nn::Device::flex();
    for name in encoder_list(encoders) {
        let enc = zoo::Encoder::open(&zoo::resolve(zoo_dir, name), &device)?;
        let plane = 3 * h * w;
        let mut x = Vec::new();
        for chunk in px.chunks(256 * plane) {
            x.extend(enc.embed(chunk, chunk.len() / plane, h, w)?);
        }
        let dim = enc.card.embedding_dim;
        let knn = manirep_lab::tsne::knn_accuracy(&x, dim, &labels, 5);
        let coords = manirep_lab::tsne::tsne(&x, n, dim, 30.0, seed)?;
        let title = format!("{name}: t-SNE of {n} frames ({camera})");
        let names = ["before the first state change", "after"];
        manirep_lab::tsne::write(
            &out.join(format!("tsne_{name}")),
            &title,
            &coords,
            &labels,
            names,
        )?;
        let after = labels.iter().filter(|&&l| l).count();
        println!(
            "{}",
            serde_json::json!({"encoder": name, "frames": n, "after_share": after as f64 / n as f64, "knn5_phase_accuracy": knn})
        );
    }
    Ok(())
}
