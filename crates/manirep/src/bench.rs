//! `manirep bench`: median wall time of a training step and of an action chunk, with peak
//! memory, on random inputs shaped like the preset's task. The same shapes are measured for
//! PyTorch by `tools/bench_torch.py`, so the two can run side by side on one machine.

use anyhow::Result;
use clap::Subcommand;
use manirep_data::loader::{Batch, BatchSpec, CameraFrames, Dataset, ImageBatch, make_batch};
use manirep_data::sampler::{BatchOrder, SequenceSampler};
use manirep_nn::backend::{self, DeviceKind};
use manirep_nn::burn;
use manirep_nn::burn::module::Module;
use manirep_nn::{Device, Tensor, TensorData, params};
use manirep_policy::RunConfig;
use manirep_policy::model::{
    DiffusionModel, Dims, diffusion_loss, image_tensor, randn, sample_actions, step_rng,
};
use manirep_policy::optim::{AdamState, adamw_step, ema_update};
use manirep_policy::scheduler::{NoiseSchedule, Sampler};
use manirep_policy::train::optimisation_step;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

/// Benchmarks.
#[derive(Subcommand)]
pub enum BenchCmd {
    /// Median ms per training step (forward, backward, AdamW, EMA) and a breakdown by component.
    Train {
        /// Preset: paper or cpu-small.
        #[arg(long, default_value = "cpu-small")]
        preset: String,
        /// Convolution arithmetic: f32 or bf16.
        #[arg(long, default_value = "f32")]
        precision: String,
        /// Timed repetitions (after one warm-up).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Batch size.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Write the results as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Environment steps per second with both cameras rendered, one thread and all threads;
    /// with --reference, the reference gym-pusht measured in the same run.
    Env {
        /// Task name.
        #[arg(long, default_value = "pusht")]
        task: String,
        /// Timed steps per measurement (random actions, reset when an episode ends).
        #[arg(long, default_value_t = 20_000)]
        steps: usize,
        /// Threads for the parallel measurement (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Repetitions; medians are reported.
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Python with gym-pusht installed: also run tools/bench_gym_pusht.py and report ratios.
        #[arg(long)]
        reference: Option<PathBuf>,
        /// Write the results as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The scripted expert's success rate over seeded scenarios (cameras not rendered for
    /// worker tasks), with steps and wall time per episode.
    Expert {
        /// Task name.
        #[arg(long)]
        task: String,
        /// Scenarios (seeds 0..N).
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Episodes run at a time.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Write the results as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Median ms per training step of the PushT baseline and of each auxiliary task
    /// (pusht-* presets, one run), with the overhead relative to the baseline.
    Aux {
        /// Timed repetitions (after one warm-up).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Batch size.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Write the results as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Every operation of a training step at the shapes the model runs: forward, input- and
    /// weight-gradient ms with GFLOP/s, convolutions on oneDNN and on burn's kernels, the
    /// optimiser, EMA and loader; with --reference, PyTorch on the same shapes in the same run.
    Ops {
        /// Preset: paper or cpu-small.
        #[arg(long, default_value = "cpu-small")]
        preset: String,
        /// Auxiliary tasks whose decoders join the step (comma-separated; empty for none).
        #[arg(long, default_value = "image", value_delimiter = ',')]
        aux: Vec<String>,
        /// Batch size.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Timed repetitions per measurement (after one warm-up).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Python with torch installed: also run tools/bench_ops.py on the same shapes.
        #[arg(long)]
        reference: Option<PathBuf>,
        /// Write the results as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Median ms per training step of one camera's ResNet-18-GN encoder (the paper preset's)
    /// and the auxiliary-task paper's image decoder (512 channels, five stages), L2
    /// reconstruction, AdamW: the convolution-bound benchmark, shared with
    /// `tools/bench_torch.py --what encdec`.
    Encdec {
        /// Batch size.
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// Image side.
        #[arg(long, default_value_t = 84)]
        side: usize,
        /// Convolution arithmetic: f32 or bf16.
        #[arg(long, default_value = "f32")]
        precision: String,
        /// Timed repetitions (after one warm-up).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Write the results as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Median ms per action chunk at batch 1, DDPM-100 and DDIM-16.
    Infer {
        /// Preset: paper or cpu-small.
        #[arg(long, default_value = "cpu-small")]
        preset: String,
        /// Timed repetitions (after one warm-up).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Write the results as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

/// Task shapes of a preset: (image side, dims). Images are the preset's crop size; the paper
/// preset uses robomimic's shapes instead (76 x 76 crops, 9-D proprioception, 10-D actions), as
/// REFERENCE.md §6 measured them and `tools/bench_torch.py` runs them.
pub(crate) fn shapes(preset: &str, cfg: &RunConfig) -> (usize, Dims) {
    if preset == "paper" {
        return (
            76,
            Dims {
                cameras: 2,
                low_dim: 9,
                action: 10,
            },
        );
    }
    let side = cfg.policy.crop.map_or(64, |[h, _]| h);
    (
        side,
        Dims {
            cameras: 2,
            low_dim: 2,
            action: 2,
        },
    )
}

pub(crate) fn random_batch(
    b: usize,
    to: usize,
    side: usize,
    dims: Dims,
    horizon: usize,
    rng: &mut ChaCha8Rng,
) -> Batch {
    let images = (0..dims.cameras)
        .map(|_| ImageBatch {
            n: b * to,
            height: side,
            width: side,
            data: randn(rng, b * to * 3 * side * side)
                .iter()
                .map(|v| v.abs().min(1.0))
                .collect(),
        })
        .collect();
    Batch {
        step: 0,
        size: b,
        indices: (0..b).collect(),
        crop_offsets: vec![vec![(0, 0); b * to]; dims.cameras],
        images,
        low_dim: randn(rng, b * to * dims.low_dim),
        actions: randn(rng, b * horizon * dims.action)
            .iter()
            .map(|v| v.clamp(-1.0, 1.0))
            .collect(),
        aux: Vec::new(),
    }
}

/// Peak resident memory of this process (MB), from /proc.
pub fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

pub(crate) use manirep_policy::train::median;

pub(crate) fn time<F: FnMut()>(repeats: usize, mut f: F) -> Vec<f64> {
    f(); // warm-up: first-touch allocations and kernel selection
    (0..repeats)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect()
}

pub(crate) fn stats(v: &[f64]) -> serde_json::Value {
    json!({ "median": median(v.to_vec()), "all": v })
}

/// Time the loader's work for one batch (windows, crops, u8 -> f32) on 20 synthetic episodes of
/// 100 frames rendered 8 pixels larger than the crop.
pub(crate) fn data_batch_ms(
    repeats: usize,
    batch: usize,
    to: usize,
    horizon: usize,
    side: usize,
    dims: Dims,
) -> Vec<f64> {
    let frames = 2000;
    let full = side + 8;
    let data = Dataset {
        episode_ends: (1..=20).map(|e| e * 100).collect(),
        cameras: (0..dims.cameras)
            .map(|c| CameraFrames {
                height: full,
                width: full,
                data: (0..frames * full * full * 3)
                    .map(|i| (i * 31 + c) as u8)
                    .collect(),
            })
            .collect(),
        low_dim: vec![0.0; frames * dims.low_dim],
        low_dim_dim: dims.low_dim,
        actions: vec![0.0; frames * dims.action],
        action_dim: dims.action,
        aux: Vec::new(),
    };
    let episodes: Vec<usize> = (0..20).collect();
    let sampler = SequenceSampler::new(&data.episode_ends, &episodes, horizon, to - 1, 7);
    let spec = BatchSpec {
        batch_size: batch,
        n_obs_steps: to,
        crop: Some((side, side)),
        random_crop: true,
        crop_per_window: false,
    };
    let mut order = BatchOrder::new(0, sampler.len(), batch);
    let mut step = 0;
    time(repeats, || {
        let _ = make_batch(&data, &sampler, &mut order, &spec, 0, step);
        step += 1;
    })
}

fn train_bench(preset: &str, repeats: usize, batch: usize) -> Result<serde_json::Value> {
    let cfg = RunConfig::load(preset, &[]).map_err(anyhow::Error::msg)?;
    let p = &cfg.policy;
    let (side, dims) = shapes(preset, &cfg);
    let dev = backend::train_device(DeviceKind::Cpu).map_err(anyhow::Error::msg)?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let b = random_batch(batch, p.n_obs_steps, side, dims, p.horizon, &mut rng);
    let schedule = NoiseSchedule::new(p.noise.clone());
    let mut model = Some(backend::seeded_module(&dev, 0, || {
        DiffusionModel::new(p, dims, &dev)
    }));
    let mut ema = Some(model.as_ref().expect("set").valid());
    let mut adam = AdamState::default();
    let oc = &cfg.train.optim;
    let loss_at = |m: &DiffusionModel, step: usize| {
        diffusion_loss(
            m,
            &schedule,
            &b,
            dims,
            p.horizon,
            &mut step_rng(0, step),
            &dev,
        )
    };
    let mut step = 0usize;
    let whole = time(repeats, || {
        let (m, e) = (model.take().expect("model"), ema.take().expect("ema"));
        let (m, e, _) = optimisation_step(m, e, &mut adam, &b, &cfg, dims, &dev, step, false)
            .expect("finite loss");
        (model, ema) = (Some(m), Some(e));
        step += 1;
    });
    // Components, each timed on its own with the same inputs.
    let m = model.take().expect("model");
    let imgs = |b: &Batch| {
        b.images
            .iter()
            .map(|i| image_tensor(i, &dev))
            .collect::<Vec<Tensor<4>>>()
    };
    let low = Tensor::<2>::from_data(
        TensorData::new(b.low_dim.clone(), [batch * p.n_obs_steps, dims.low_dim]),
        &dev,
    );
    let encoders = time(repeats, || {
        let f = m.obs_encoder.forward(imgs(&b), low.clone());
        let _ = f.mean().backward();
    });
    let cond_dim = m.obs_encoder.out_dim() * p.n_obs_steps;
    let cond = Tensor::<2>::from_data(
        TensorData::new(randn(&mut rng, batch * cond_dim), [batch, cond_dim]),
        &dev,
    );
    let x = Tensor::<3>::from_data(
        TensorData::new(
            randn(&mut rng, batch * p.horizon * dims.action),
            [batch, p.horizon, dims.action],
        ),
        &dev,
    );
    let t = Tensor::<1>::from_floats(vec![10.0; batch].as_slice(), &dev);
    let unet = time(repeats, || {
        let _ = m
            .unet
            .forward(x.clone(), t.clone(), cond.clone().require_grad())
            .mean()
            .backward();
    });
    let grads = params::collect_grads(&m, &loss_at(&m, 0).backward());
    let mut m_opt = Some(m);
    let optimiser = time(repeats, || {
        let (m2, _) = adamw_step(
            m_opt.take().expect("model"),
            grads.clone(),
            &mut adam,
            oc,
            1e-4,
        );
        m_opt = Some(m2);
    });
    let m = m_opt.expect("model");
    let mut e = ema.take();
    let ema_ms = time(repeats, || {
        e = Some(ema_update(e.take().expect("ema"), &m, oc, 10))
    });
    let data_ms = data_batch_ms(repeats, batch, p.n_obs_steps, p.horizon, side, dims);
    Ok(json!({
        "preset": preset, "batch": batch, "image": side, "dims": dims,
        "params": params::count(&m), "params_unet": m.unet.num_params(), "params_encoders": m.obs_encoder.num_params(),
        "train_step_ms": stats(&whole),
        "breakdown_ms": {
            "encoders_fwd_bwd": median(encoders), "unet_fwd_bwd": median(unet),
            "adamw": median(optimiser), "ema": median(ema_ms),
            "data_batch_on_loader_thread": median(data_ms),
        },
        "peak_rss_mb": peak_rss_mb(),
    }))
}

fn infer_bench(preset: &str, repeats: usize) -> Result<serde_json::Value> {
    let cfg = RunConfig::load(preset, &[]).map_err(anyhow::Error::msg)?;
    let p = &cfg.policy;
    let (side, dims) = shapes(preset, &cfg);
    let dev: Device = backend::device(DeviceKind::Cpu).map_err(anyhow::Error::msg)?;
    let model = backend::seeded_module(&dev, 0, || DiffusionModel::new(p, dims, &dev));
    let schedule = NoiseSchedule::new(p.noise.clone());
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let b = random_batch(1, p.n_obs_steps, side, dims, p.horizon, &mut rng);
    let low = Tensor::<2>::from_data(
        TensorData::new(b.low_dim.clone(), [p.n_obs_steps, dims.low_dim]),
        &dev,
    );
    let mut chunk = |sampler: Sampler| {
        let images = b.images.iter().map(|i| image_tensor(i, &dev)).collect();
        let cond = model.condition(images, low.clone(), 1);
        let x = sample_actions(
            &model,
            &schedule,
            cond,
            sampler,
            p.horizon,
            dims.action,
            &mut rng,
        );
        let _ = params::to_vec(&x.reshape([p.horizon * dims.action]));
    };
    let ddpm = time(repeats, || chunk(Sampler::Ddpm { steps: 100 }));
    let ddim = time(repeats, || chunk(Sampler::Ddim { steps: 16 }));
    Ok(json!({
        "preset": preset, "image": side, "dims": dims, "params": params::count(&model),
        "ddpm100_ms": stats(&ddpm), "ddim16_ms": stats(&ddim), "peak_rss_mb": peak_rss_mb(),
    }))
}

/// Steps per second of `threads` environments stepping `steps` random actions each (`task`
/// must be a valid task name). Making the environments (for worker tasks: starting Python
/// and building the model) is not timed.
fn env_rate(task: &str, steps: usize, threads: usize) -> f64 {
    let ready = std::sync::Barrier::new(threads + 1);
    let (ready, start) = (&ready, std::cell::Cell::new(Instant::now()));
    std::thread::scope(|s| {
        for t in 0..threads {
            s.spawn(move || {
                let mut env = manirep_bridge::make(task).unwrap_or_else(|e| panic!("{e}"));
                ready.wait();
                let mut rng = ChaCha8Rng::seed_from_u64(t as u64);
                let (lo, hi) = (
                    env.spec().action_low.clone(),
                    env.spec().action_high.clone(),
                );
                let mut seed = t as u64 * 1_000_000;
                env.reset(seed);
                for _ in 0..steps {
                    let a: Vec<f32> = lo
                        .iter()
                        .zip(&hi)
                        .map(|(l, h)| rand::Rng::random_range(&mut rng, *l..*h))
                        .collect();
                    if env.step(&a).done {
                        seed += 1;
                        env.reset(seed);
                    }
                }
            });
        }
        ready.wait();
        start.set(Instant::now());
    });
    (steps * threads) as f64 / start.get().elapsed().as_secs_f64()
}

/// The expert's success rate on seeds 0..episodes, `threads` workers or environments at once.
fn expert_bench(task: &str, episodes: usize, threads: usize) -> Result<serde_json::Value> {
    let env = manirep_bridge::make(task).map_err(anyhow::Error::msg)?;
    if !manirep_eval::has_expert(env.as_ref()) {
        anyhow::bail!("{task}: the task has no expert to measure (docs/SUITES.md)");
    }
    drop(env);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(Vec::new());
    let start = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..threads.min(episodes) {
            s.spawn(|| {
                let remote = manirep_bridge::is_remote(task);
                let mut worker = remote.then(|| {
                    let config = manirep_bridge::remote_config(task).expect("checked above");
                    manirep_bridge::RemoteEnv::start(config)
                        .unwrap_or_else(|e| panic!("{task}: {e}"))
                });
                let mut native = (!remote).then(|| manirep_sim::make(task).expect("checked above"));
                loop {
                    let seed = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if seed >= episodes {
                        break;
                    }
                    let t0 = Instant::now();
                    let (success, steps) = match (&mut worker, &mut native) {
                        (Some(w), _) => remote_expert_episode(w, seed as u64),
                        (_, Some(env)) => native_expert_episode(env.as_mut(), seed as u64),
                        _ => unreachable!("one of the two"),
                    };
                    let secs = t0.elapsed().as_secs_f64();
                    results
                        .lock()
                        .expect("results")
                        .push((seed, success, steps, secs));
                }
            });
        }
    });
    let mut rows = results.into_inner().expect("results");
    rows.sort_by_key(|r| r.0);
    let solved = rows.iter().filter(|r| r.1).count();
    let failed: Vec<usize> = rows.iter().filter(|r| !r.1).map(|r| r.0).collect();
    let steps: Vec<f64> = rows.iter().filter(|r| r.1).map(|r| r.2 as f64).collect();
    let secs: Vec<f64> = rows.iter().map(|r| r.3).collect();
    Ok(json!({
        "task": task, "episodes": episodes, "threads": threads,
        "success_rate": solved as f64 / episodes.max(1) as f64, "solved": solved,
        "failed_seeds": failed,
        "median_steps_when_solved": if steps.is_empty() { f64::NAN } else { median(steps) },
        "median_s_per_episode": median(secs),
        "wall_s": start.elapsed().as_secs_f64(),
    }))
}

fn remote_expert_episode(env: &mut manirep_bridge::RemoteEnv, seed: u64) -> (bool, usize) {
    let fail = |e: manirep_bridge::WorkerError| -> ! { panic!("seed {seed}: {e}") };
    env.try_reset(seed).unwrap_or_else(|e| fail(e));
    let limit = manirep_sim::Env::spec(env).max_steps;
    for t in 1..=limit {
        let a = env.try_expert_action().unwrap_or_else(|e| fail(e));
        let step = env.try_step(&a, false).unwrap_or_else(|e| fail(e));
        if step.done {
            return (step.success, t);
        }
    }
    (false, limit)
}

fn native_expert_episode(env: &mut dyn manirep_sim::Env, seed: u64) -> (bool, usize) {
    env.reset(seed);
    let limit = env.spec().max_steps;
    for t in 1..=limit {
        let a = env.expert_action();
        let step = env.step(&a);
        if step.done {
            return (step.success, t);
        }
    }
    (false, limit)
}

/// PushT physics and coverage alone (no rendering), steps per second on one thread.
fn physics_rate(steps: usize) -> f64 {
    use manirep_sim::pusht::{geometry, physics, sample_scenario};
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut p = physics::Physics::new(physics::PhysicsConfig::default());
    let start = Instant::now();
    let mut seed = 0;
    for i in 0..steps {
        if i % 300 == 0 {
            p = physics::Physics::new(physics::PhysicsConfig::default());
            let (a, b) = sample_scenario(seed);
            p.set_state(a, b);
            seed += 1;
        }
        let a = [0, 1].map(|_| rand::Rng::random_range(&mut rng, 0.0..512.0));
        p.step(a);
        std::hint::black_box(geometry::coverage(&p.block_pose(), &geometry::GOAL));
    }
    steps as f64 / start.elapsed().as_secs_f64()
}

fn env_bench(
    task: &str,
    steps: usize,
    threads: usize,
    repeats: usize,
    reference: Option<&std::path::Path>,
) -> Result<serde_json::Value> {
    let cameras = manirep_bridge::make(task)
        .map_err(anyhow::Error::msg)?
        .spec()
        .cameras
        .clone();
    let pusht = task.starts_with("pusht");
    // The reference first, so neither measurement runs while the other's threads are busy.
    let reference = match reference {
        Some(py) => {
            let out =
                std::env::temp_dir().join(format!("manirep-gym-pusht-{}.json", std::process::id()));
            let status = std::process::Command::new(py)
                .args(["tools/bench_gym_pusht.py", "--steps", "3000", "--procs"])
                .arg(threads.to_string())
                .args(["--repeats", &repeats.to_string(), "--out"])
                .arg(&out)
                .stdout(std::process::Stdio::null())
                .status()
                .map_err(|e| anyhow::anyhow!("--reference {}: cannot run it: {e}", py.display()))?;
            if !status.success() {
                anyhow::bail!(
                    "--reference {}: tools/bench_gym_pusht.py failed ({status}); is gym-pusht installed there?",
                    py.display()
                );
            }
            let text = std::fs::read_to_string(&out)?;
            let _ = std::fs::remove_file(&out);
            Some(serde_json::from_str::<serde_json::Value>(&text)?)
        }
        None => None,
    };
    let mut single = Vec::new();
    let mut parallel = Vec::new();
    let mut physics = Vec::new();
    for _ in 0..repeats {
        single.push(env_rate(task, steps, 1));
        parallel.push(env_rate(task, steps, threads));
        if pusht {
            physics.push(physics_rate(steps));
        }
    }
    let (s, p, ph) = (
        median(single.clone()),
        median(parallel.clone()),
        if pusht {
            median(physics.clone())
        } else {
            f64::NAN
        },
    );
    let mut v = json!({
        "task": task, "steps": steps, "threads": threads, "repeats": repeats,
        "cameras_rendered": cameras,
        "steps_per_s_1_thread": s, "steps_per_s_all_threads": p, "physics_only_steps_per_s": ph,
        "runs": { "single": single, "parallel": parallel, "physics": physics },
    });
    if let Some(r) = reference {
        let rs = r["pixels_single"]["steps_per_s_median"]
            .as_f64()
            .unwrap_or(f64::NAN);
        let rp = r["pixels_parallel"]["steps_per_s_median"]
            .as_f64()
            .unwrap_or(f64::NAN);
        let rst = r["state_single"]["steps_per_s_median"]
            .as_f64()
            .unwrap_or(f64::NAN);
        v["reference"] = r;
        v["ratio_1_thread"] = json!(s / rs);
        v["ratio_all_threads"] = json!(p / rp);
        v["ratio_physics_only"] = json!(ph / rst);
    }
    Ok(v)
}

/// Random auxiliary targets for every camera of `b`.
pub(crate) fn random_aux(b: &mut Batch, rng: &mut ChaCha8Rng) {
    let (n, h, w) = (b.size, b.images[0].height, b.images[0].width);
    b.aux = (0..b.images.len())
        .map(|_| {
            use manirep_data::ground_truth::{GroundTruth, TruthBatch};
            let values = |values| TruthBatch {
                values,
                valid: None,
            };
            let mask = randn(rng, n * h * w)
                .iter()
                .map(|v| (*v > 0.0) as u8 as f32)
                .collect();
            let flow = randn(rng, n * 2 * h * w);
            let points = randn(rng, n * 8)
                .iter()
                .map(|v| v.clamp(-1.0, 1.0))
                .collect();
            manirep_data::loader::AuxBatch::from([
                (GroundTruth::Mask, values(mask)),
                (GroundTruth::Flow, values(flow)),
                (
                    GroundTruth::Keypoints,
                    TruthBatch {
                        values: points,
                        valid: Some(vec![1.0; n * 4]),
                    },
                ),
            ])
        })
        .collect();
}

/// A joint training step's inputs on random data shaped like `shapes_of`'s task.
pub(crate) struct JointSetup {
    pub dev: Device,
    pub batch: Batch,
    pub dims: Dims,
    pub model: DiffusionModel,
}

pub(crate) fn joint_setup(cfg: &RunConfig, shapes_of: &str, batch: usize) -> Result<JointSetup> {
    let p = &cfg.policy;
    let (side, dims) = shapes(shapes_of, cfg);
    let dev = backend::train_device(DeviceKind::Cpu).map_err(anyhow::Error::msg)?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut b = random_batch(batch, p.n_obs_steps, side, dims, p.horizon, &mut rng);
    random_aux(&mut b, &mut rng);
    Ok(JointSetup {
        model: backend::seeded_module(&dev, 0, || {
            DiffusionModel::with_aux(p, &cfg.aux, dims, &dev)
        }),
        dev,
        batch: b,
        dims,
    })
}

/// One joint training step (forward, backward, AdamW, EMA) per preset, timed side by side.
fn aux_bench(repeats: usize, batch: usize) -> Result<serde_json::Value> {
    let presets = [
        "pusht-baseline",
        "pusht-image",
        "pusht-mask",
        "pusht-keypoints",
        "pusht-flow",
    ];
    let mut rows = Vec::new();
    let mut base_ms = f64::NAN;
    for preset in presets {
        let cfg = RunConfig::load(preset, &[]).map_err(anyhow::Error::msg)?;
        let JointSetup {
            dev,
            batch: b,
            dims,
            model,
        } = joint_setup(&cfg, "cpu-small", batch)?;
        let mut state = Some((model.valid(), model));
        let mut adam = AdamState::default();
        let ms = time(repeats, || {
            let (ema, m) = state.take().expect("model");
            let (m, ema, _) = optimisation_step(m, ema, &mut adam, &b, &cfg, dims, &dev, 0, false)
                .expect("finite loss");
            state = Some((ema, m));
        });
        let med = median(ms.clone());
        if preset == "pusht-baseline" {
            base_ms = med;
        }
        let m = state.expect("model").1;
        rows.push(json!({
            "preset": preset, "tasks": cfg.aux.tasks, "step_ms": stats(&ms),
            "overhead": med / base_ms - 1.0, "params": params::count(&m),
        }));
    }
    Ok(
        json!({ "bench": "aux", "batch": batch, "image": 40, "runs": rows, "peak_rss_mb": peak_rss_mb() }),
    )
}

fn set_precision(name: &str) -> Result<()> {
    let p: manirep_nn::conv::ConvPrecision = serde_json::from_value(json!(name))
        .map_err(|_| anyhow::anyhow!("--precision: expected f32 or bf16, got '{name}'"))?;
    manirep_nn::conv::set_conv_precision(p).map_err(|e| anyhow::anyhow!("--precision {name}: {e}"))
}

/// ResNet-18-GN encoder + image decoder, one camera.
#[derive(Module, Debug)]
struct EncDec {
    encoder: manirep_nn::vision::VisionEncoder,
    decoder: manirep_nn::decoders::MapDecoder,
}

fn encdec_bench(batch: usize, side: usize, repeats: usize) -> Result<serde_json::Value> {
    let cfg = RunConfig::load("paper", &[]).map_err(anyhow::Error::msg)?;
    let dev = backend::train_device(DeviceKind::Cpu).map_err(anyhow::Error::msg)?;
    let enc = &cfg.policy.encoder;
    let grid = side.div_ceil(32);
    let decoder = manirep_nn::decoders::MapDecoderConfig {
        latent: enc.out_dim,
        ..manirep_nn::decoders::MapDecoderConfig::paper([grid, grid])
    };
    let mut model = Some(backend::seeded_module(&dev, 0, || EncDec {
        encoder: enc.init(&dev),
        decoder: decoder.init(3, &dev),
    }));
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let images = Tensor::<4>::from_data(
        TensorData::new(
            randn(&mut rng, batch * 3 * side * side)
                .iter()
                .map(|v| v.abs().min(1.0))
                .collect(),
            [batch, 3, side, side],
        ),
        &dev,
    );
    let target = images.clone().mul_scalar(2.0).sub_scalar(1.0);
    let mut adam = AdamState::default();
    let oc = &cfg.train.optim;
    let ms = time(repeats, || {
        let m = model.take().expect("model");
        let latent = m.encoder.forward(images.clone());
        let recon = m.decoder.forward(latent, [side, side]);
        let loss = (recon - target.clone()).powi_scalar(2).mean();
        let g = params::collect_grads(&m, &loss.backward());
        model = Some(adamw_step(m, g, &mut adam, oc, 1e-4).0);
    });
    let m = model.expect("model");
    Ok(json!({
        "bench": "encdec", "batch": batch, "image": side, "decoder": decoder,
        "params": params::count(&m), "train_step_ms": stats(&ms),
        "conv_path": manirep_nn::conv::conv_path(), "peak_rss_mb": peak_rss_mb(),
    }))
}

/// Run a benchmark and print (and optionally write) its JSON.
pub fn run(cmd: BenchCmd) -> Result<()> {
    let (mut value, out) = match cmd {
        BenchCmd::Encdec {
            batch,
            side,
            precision,
            repeats,
            out,
        } => {
            set_precision(&precision)?;
            let mut v = encdec_bench(batch, side, repeats.max(1))?;
            v["precision"] = json!(precision);
            (v, out)
        }
        BenchCmd::Train {
            preset,
            precision,
            repeats,
            batch,
            out,
        } => {
            set_precision(&precision)?;
            let mut v = train_bench(&preset, repeats.max(1), batch)?;
            v["precision"] = json!(precision);
            v["conv_path"] = json!(manirep_nn::conv::conv_path());
            (v, out)
        }
        BenchCmd::Infer {
            preset,
            repeats,
            out,
        } => (infer_bench(&preset, repeats.max(1))?, out),
        BenchCmd::Aux {
            repeats,
            batch,
            out,
        } => (aux_bench(repeats.max(1), batch)?, out),
        BenchCmd::Ops {
            preset,
            aux,
            batch,
            repeats,
            reference,
            out,
        } => {
            let aux: Vec<String> = aux.into_iter().filter(|t| !t.is_empty()).collect();
            let v = crate::bench_ops::ops_bench(
                &preset,
                &aux,
                batch,
                repeats.max(1),
                reference.as_deref(),
            )?;
            (v, out)
        }
        BenchCmd::Expert {
            task,
            episodes,
            threads,
            out,
        } => (expert_bench(&task, episodes.max(1), threads.max(1))?, out),
        BenchCmd::Env {
            task,
            steps,
            threads,
            repeats,
            reference,
            out,
        } => {
            let threads = threads
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let v = env_bench(
                &task,
                steps.max(1),
                threads.max(1),
                repeats.max(1),
                reference.as_deref(),
            )?;
            (v, out)
        }
    };
    value["cpu"] = json!(manirep_nn::cpu::report());
    let text = serde_json::to_string_pretty(&value)?;
    println!("{text}");
    if let Some(path) = out {
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d)?;
        }
        std::fs::write(&path, text)?;
    }
    Ok(())
}
