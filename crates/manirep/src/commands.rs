//! The commands behind the CLI, each a short composition of library calls.

use anyhow::{Context, Result, bail};
use manirep_data::store::StoreWriter;
use manirep_eval::{EpisodeResult, collect_demos, evaluate_diffusion, summarize, write_results};
use manirep_nn::backend;
use manirep_policy::checkpoint;
use manirep_policy::train::{TrainOptions, TrainSummary};
use manirep_policy::{DiffusionPolicy, RunConfig};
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
    let env = manirep_sim::make(task).map_err(anyhow::Error::msg)?;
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
    let make_env = || manirep_sim::make(task).expect("made above");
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

/// `manirep train`.
pub fn train(
    config: &str,
    store: Option<PathBuf>,
    out: &Path,
    set: &[String],
    resume: bool,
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

/// `manirep eval`.
pub fn eval(
    ckpt: &Path,
    task: &str,
    episodes: usize,
    seed: u64,
    threads: usize,
    sampler: Option<&str>,
    out: &Path,
) -> Result<Vec<EpisodeResult>> {
    let mut policy = DiffusionPolicy::load(ckpt, true, &cpu()?)?;
    if let Some(s) = sampler {
        policy.sampler = s.parse().map_err(anyhow::Error::msg)?;
    }
    evaluate_policy(Arc::new(policy), task, episodes, seed, threads, out)
}

/// The CPU inference device.
fn cpu() -> Result<manirep_nn::Device> {
    backend::device(manirep_nn::backend::DeviceKind::Cpu).map_err(anyhow::Error::msg)
}

/// Roll `policy` out on scenarios `seed..seed + episodes` and write `out/results.jsonl`.
fn evaluate_policy(
    policy: Arc<DiffusionPolicy>,
    task: &str,
    episodes: usize,
    seed: u64,
    threads: usize,
    out: &Path,
) -> Result<Vec<EpisodeResult>> {
    let seeds: Vec<u64> = (seed..seed + episodes as u64).collect();
    let results = evaluate_diffusion(policy, task, &seeds, threads)?;
    write_results(&out.join("results.jsonl"), &results)?;
    let (success, reward) = summarize(&results);
    println!(
        "{}: {episodes} episodes, success {:.3}, mean max reward {:.3}",
        out.display(),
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
    println!("step         {} of {}", side.step, side.config.train.steps);
    println!("parameters   {}", side.num_params);
    println!(
        "cameras      {:?} -> encoder {:?}/{:?} -> {}",
        side.config.data.cameras, p.encoder.trunk, p.encoder.pool, p.encoder.out_dim
    );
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

/// What `manirep quickstart` runs for one of its tasks.
struct QuickPlan {
    /// Task name as environments know it.
    env_task: &'static str,
    /// Training preset.
    preset: &'static str,
    demos: usize,
    default_steps: usize,
    eval_episodes: usize,
    description: &'static str,
}

fn quick_plan(task: &str) -> Result<QuickPlan> {
    Ok(match task {
        "pusht" => QuickPlan {
            // cpu-small crops 40 x 40 from 48 x 48 renders.
            env_task: "pusht:48",
            preset: "cpu-small",
            demos: 100,
            default_steps: 1000,
            eval_episodes: 50,
            description: "PushT (push the T block onto the goal; reward = goal coverage / 0.95, success above 95 % coverage), 48 x 48 top and wrist cameras",
        },
        "reach" => QuickPlan {
            env_task: "reach",
            preset: "reach",
            demos: 60,
            default_steps: 600,
            eval_episodes: 50,
            description: "synthetic reach (a point must move onto a dot that only the images show)",
        },
        other => bail!("quickstart: unknown task '{other}' (pusht or reach)"),
    })
}

/// `manirep quickstart`: demonstrations, a short training run, evaluation of the trained
/// policy against the same network untrained, and `report.md`. Rerunning resumes.
pub fn quickstart(out: &Path, task: &str, steps: Option<usize>) -> Result<()> {
    let plan = quick_plan(task)?;
    let steps = steps.unwrap_or(plan.default_steps);
    let store = out.join(format!("{task}.zarr"));
    demos(plan.env_task, plan.demos, 0, &store, 2, true)?;
    let run = out.join("run");
    let resume = checkpoint::latest(&run.join("checkpoints"))?.is_some();
    let set = vec![format!("train.steps={steps}")];
    train(plan.preset, Some(store.clone()), &run, &set, resume, true).context("training")?;
    let (n, first) = (plan.eval_episodes, 100_000);
    let trained = eval(&run, plan.env_task, n, first, 2, None, &out.join("eval"))?;
    // The same network untrained (same normalisers), so the report shows what training bought.
    let side = checkpoint::read_sidecar(&checkpoint::resolve(&run)?)?;
    let device = cpu()?;
    device.seed(side.config.train.seed + 1);
    let fresh = manirep_policy::model::DiffusionModel::new(&side.config.policy, side.dims, &device);
    let untrained = Arc::new(DiffusionPolicy::from_parts(fresh, &side, device));
    let untrained = evaluate_policy(
        untrained,
        plan.env_task,
        n,
        first,
        2,
        &out.join("eval-untrained"),
    )?;
    let ((s, r), (s0, r0)) = (summarize(&trained), summarize(&untrained));
    let report = format!(
        "# manirep quickstart\n\nTask: {}.\n\n\
         - demonstrations: `{}` ({} scripted-expert episodes)\n- run: `{}` ({steps} steps, preset `{}`)\n\
         - evaluation: {n} scenarios (seeds {first}..{}), results in `eval/results.jsonl`\n\n\
         | metric | trained (EMA weights) | untrained |\n|---|---|---|\n| success rate | {s:.3} | {s0:.3} |\n| mean max reward | {r:.3} | {r0:.3} |\n",
        plan.description,
        store.display(),
        plan.demos,
        run.display(),
        plan.preset,
        first + n as u64 - 1,
    );
    std::fs::write(out.join("report.md"), &report)?;
    println!("report: {}", out.join("report.md").display());
    Ok(())
}

/// `manirep study`.
pub fn study(file: &Path, out: Option<PathBuf>, workers: Option<usize>) -> Result<()> {
    let mut spec = manirep_lab::StudySpec::load(file)?;
    if let Some(w) = workers {
        spec.workers = w;
        spec.validate()?;
    }
    let out = out.unwrap_or_else(|| PathBuf::from("runs").join(&spec.name));
    let threads = manirep_lab::schedule::threads_per_worker(spec.workers);
    let backend = manirep_lab::ProcessBackend {
        exe: std::env::current_exe().context("finding the manirep executable")?,
        threads,
        collect_threads: manirep_lab::schedule::threads_per_worker(1),
    };
    let started = std::time::Instant::now();
    let progress = |line: &str| {
        let t = manirep_lab::schedule::duration(started.elapsed().as_secs_f64());
        eprintln!("[{t}] {line}");
    };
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

/// `manirep report`: the outputs of a study directory, rebuilt from its cells.
pub fn report(dir: &Path) -> Result<()> {
    let path = dir.join("study.json");
    let spec: manirep_lab::StudySpec = manirep_lab::cell::read_json_opt(&path)?
        .with_context(|| format!("{}: not a study directory (no study.json)", dir.display()))?;
    let threads = manirep_lab::schedule::threads_per_worker(spec.workers);
    let plans = manirep_lab::schedule::plans(&spec, dir, threads);
    let info = manirep_lab::cell::read_json_opt(&dir.join("last_run.json"))?.unwrap_or_default();
    let report = manirep_lab::report::write(&spec, dir, &plans, &info)?;
    println!("{}", report.display());
    Ok(())
}

/// `manirep study-cell`: one cell, in this process.
pub fn study_cell(dir: &Path) -> Result<()> {
    let done = manirep_lab::cell::run(dir, &mut |line| println!("{line}"))?;
    println!(
        "done: {} steps ({:.0} ms median step), checkpoints {:?} evaluated",
        done.steps, done.median_step_ms, done.evaluated
    );
    Ok(())
}
