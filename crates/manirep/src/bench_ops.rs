//! `manirep bench ops`: every operation of a training step's forward pass, at the shapes the
//! model actually runs (recorded by `manirep_nn::profile`), timed on its own: forward, input
//! gradient and weight gradient, with achieved GFLOP/s; convolutions on both oneDNN and burn's
//! kernels; then the optimiser, EMA and the loader's batch. With `--reference`, the same shapes
//! run in PyTorch (`tools/bench_ops.py`) in the same process tree, one after the other.

use crate::bench::{JointSetup, data_batch_ms, joint_setup, median, shapes, time};
use anyhow::{Context, Result, bail};
use manirep_nn::backend::{self, DeviceKind};
use manirep_nn::burn::module::Module;
use manirep_nn::burn::nn::{GroupNormConfig, LinearConfig};
use manirep_nn::burn::tensor::Distribution;
use manirep_nn::burn::tensor::module::interpolate;
use manirep_nn::burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use manirep_nn::conv::{conv_path, conv2d, force_burn_kernels};
use manirep_nn::norm::{force_burn_group_norm, group_norm};
use manirep_nn::profile::{self, OpShape};
use manirep_nn::temporal::{TemporalConv, Upsample1d};
use manirep_nn::{Device, Tensor, params};
use manirep_policy::RunConfig;
use manirep_policy::optim::{AdamState, adamw_step, ema_update};
use serde_json::{Value, json};
use std::path::Path;

/// Forward, input-gradient and weight-gradient milliseconds (gradients as the extra time of a
/// forward + backward over the forward alone; `None` where the operation has no weight).
#[derive(Clone, Copy, Debug)]
struct Passes {
    fwd: f64,
    dx: f64,
    dw: Option<f64>,
}

fn rand<const D: usize>(dims: [usize; D], d: &Device) -> Tensor<D> {
    Tensor::random(dims, Distribution::Uniform(-1.0, 1.0), d)
}

/// Time an operation three ways: inference, with the input tracked, with the weight tracked.
/// `setup(device, track_x, track_w)` builds inputs and modules once per way, outside the timing;
/// `run` is the timed part.
fn passes<S>(
    repeats: usize,
    has_weight: bool,
    setup: impl Fn(&Device, bool, bool) -> S,
    run: impl Fn(&S) -> Tensor<1>,
) -> Passes {
    let inference = backend::device(DeviceKind::Cpu).expect("cpu");
    let train = backend::train_device(DeviceKind::Cpu).expect("cpu");
    let s = setup(&inference, false, false);
    let fwd = median(time(repeats, || {
        let _ = run(&s);
    }));
    let with = |x: bool, w: bool| {
        let s = setup(&train, x, w);
        median(time(repeats, || {
            let _ = run(&s).backward();
        }))
    };
    Passes {
        fwd,
        dx: (with(true, false) - fwd).max(0.0),
        dw: has_weight.then(|| (with(false, true) - fwd).max(0.0)),
    }
}

fn rand_tracked<const D: usize>(dims: [usize; D], d: &Device, on: bool) -> Tensor<D> {
    let t = rand(dims, d);
    if on { t.require_grad() } else { t }
}

fn weights<M: Module>(m: M, tracked: bool) -> M {
    if tracked { m } else { m.no_grad() }
}

/// Forward + gradients of one recorded operation on the current convolution path.
fn time_op(op: &OpShape, repeats: usize) -> Passes {
    match op.clone() {
        OpShape::Conv2d {
            x,
            w,
            stride,
            padding,
        } => passes(
            repeats,
            true,
            |d, tx, tw| (rand_tracked(x, d, tx), rand_tracked(w, d, tw)),
            |(x, w)| conv2d(x.clone(), w.clone(), None, stride, padding).sum(),
        ),
        OpShape::Conv1d {
            x,
            w,
            stride,
            padding,
        } => passes(
            repeats,
            true,
            |d, tx, tw| {
                let m = TemporalConv::new(w[1], w[0], w[2], stride, padding, d);
                (rand_tracked(x, d, tx), weights(m, tw))
            },
            |(x, m)| m.forward(x.clone()).sum(),
        ),
        OpShape::ConvTranspose1d { x, w } => passes(
            repeats,
            true,
            |d, tx, tw| {
                (
                    rand_tracked(x, d, tx),
                    weights(Upsample1d::new(w[0], w[1], d), tw),
                )
            },
            |(x, m)| m.forward(x.clone()).sum(),
        ),
        OpShape::GroupNorm { x, groups } => {
            let norm = |d: &Device| GroupNormConfig::new(groups, x[1]).init(d).no_grad();
            match x[..] {
                [n, c, t] => passes(
                    repeats,
                    false,
                    |d, tx, _| (rand_tracked([n, c, t], d, tx), norm(d)),
                    |(x, m)| group_norm(m, x.clone()).sum(),
                ),
                [n, c, h, w] => passes(
                    repeats,
                    false,
                    |d, tx, _| (rand_tracked([n, c, h, w], d, tx), norm(d)),
                    |(x, m)| group_norm(m, x.clone()).sum(),
                ),
                _ => unreachable!("group norm is recorded on 3-D and 4-D inputs"),
            }
        }
        OpShape::Resize { x, out, bilinear } => {
            let mode = if bilinear {
                InterpolateMode::Bilinear
            } else {
                InterpolateMode::Nearest
            };
            let o = InterpolateOptions::new(mode)
                .with_align_corners(false)
                .with_output_size(out);
            passes(
                repeats,
                false,
                |d, tx, _| rand_tracked(x, d, tx),
                |x| interpolate(x.clone(), o.clone()).sum(),
            )
        }
        OpShape::Linear { x, w } => {
            let rows = x[..x.len() - 1].iter().product();
            passes(
                repeats,
                true,
                |d, tx, tw| {
                    let m = LinearConfig::new(w[0], w[1]).init(d);
                    (rand_tracked([rows, w[0]], d, tx), weights(m, tw))
                },
                |(x, m)| m.forward(x.clone()).sum(),
            )
        }
    }
}

/// Distinct shapes in first-seen order, with how often one forward pass runs each.
fn distinct(ops: Vec<OpShape>) -> Vec<(OpShape, usize)> {
    let mut out: Vec<(OpShape, usize)> = Vec::new();
    for op in ops {
        match out.iter_mut().find(|(o, _)| *o == op) {
            Some((_, n)) => *n += 1,
            None => out.push((op, 1)),
        }
    }
    out
}

fn gflops(flops: f64, ms: f64) -> Option<f64> {
    (flops > 0.0 && ms > 0.0).then(|| flops / ms / 1e6)
}

fn passes_json(p: Passes, flops: f64) -> Value {
    json!({
        "fwd_ms": p.fwd, "dx_ms": p.dx, "dw_ms": p.dw,
        "fwd_gflops": gflops(flops, p.fwd), "dx_gflops": gflops(flops, p.dx),
        "dw_gflops": p.dw.and_then(|dw| gflops(flops, dw)),
    })
}

/// The benchmark: recorded shapes of `preset` with auxiliary `tasks`, each timed.
pub fn ops_bench(
    preset: &str,
    tasks: &[String],
    batch: usize,
    repeats: usize,
    reference: Option<&Path>,
) -> Result<Value> {
    let mut sets = vec![format!("aux.tasks=[{}]", tasks.join(","))];
    if preset == "cpu-small" && !tasks.is_empty() {
        sets.push("aux.decoder_channels=64".into()); // as the pusht-* presets
    }
    let cfg = RunConfig::load(preset, &sets).map_err(anyhow::Error::msg)?;
    let p = &cfg.policy;
    let (side, _) = shapes(preset, &cfg);
    let JointSetup {
        dev,
        batch: b,
        dims,
        model,
    } = joint_setup(&cfg, preset, batch)?;
    let pass = manirep_policy::aux::StepPass {
        model: &model,
        cfg: &cfg,
        batch: &b,
        dims,
        device: &dev,
    };
    let (loss, recorded) = profile::record(|| pass.loss());
    drop(loss);
    let ops = distinct(recorded);
    let path = conv_path();
    let mut rows = Vec::new();
    for (op, count) in &ops {
        let flops = op.flops();
        let mut row = json!({ "shape": op, "count": count, "gflop": flops / 1e9 });
        row["manirep"] = passes_json(time_op(op, repeats), flops);
        // The same shape on burn's own kernels, where manirep replaces them.
        let switch: Option<fn(bool)> = match op {
            OpShape::Conv2d { .. } if path != "burn" => Some(force_burn_kernels),
            OpShape::GroupNorm { .. } => Some(force_burn_group_norm),
            _ => None,
        };
        if let Some(burn_kernels) = switch {
            burn_kernels(true);
            row["manirep_burn_kernels"] = passes_json(time_op(op, repeats), flops);
            burn_kernels(false);
        }
        rows.push(row);
    }
    let grads = params::collect_grads(&model, &pass.loss().total.backward());
    let oc = &cfg.train.optim;
    let mut adam = AdamState::default();
    let mut m = Some(model.clone());
    let adamw = median(time(repeats, || {
        let (m2, _) = adamw_step(m.take().expect("model"), grads.clone(), &mut adam, oc, 1e-4);
        m = Some(m2);
    }));
    let m = m.expect("model");
    let mut e = Some(m.valid());
    let ema = median(time(repeats, || {
        e = Some(ema_update(e.take().expect("ema"), &m, oc, 10));
    }));
    let data = median(data_batch_ms(
        repeats,
        batch,
        p.n_obs_steps,
        p.horizon,
        side,
        dims,
    ));
    let mut out = json!({
        "bench": "ops", "preset": preset, "aux_tasks": tasks, "batch": batch, "image": side,
        "conv_path": path, "params": params::count(&m), "ops": rows,
        "adamw_ms": adamw, "ema_ms": ema, "data_batch_ms": data,
    });
    if let Some(python) = reference {
        out["pytorch"] = pytorch(python, &out, repeats)?;
    }
    eprintln!("{}", table(&out));
    Ok(out)
}

/// Run `tools/bench_ops.py` on the recorded shapes.
fn pytorch(python: &Path, ours: &Value, repeats: usize) -> Result<Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tools/bench_ops.py");
    let shapes = std::env::temp_dir().join(format!("manirep-ops-{}.json", std::process::id()));
    std::fs::write(&shapes, serde_json::to_string(ours)?)?;
    let out = std::process::Command::new(python)
        .arg(&script)
        .arg("--shapes")
        .arg(&shapes)
        .args(["--repeats", &repeats.to_string()])
        .output();
    let _ = std::fs::remove_file(&shapes);
    let out = out.with_context(|| format!("running {} {}", python.display(), script.display()))?;
    if !out.status.success() {
        bail!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    serde_json::from_slice(&out.stdout).context("tools/bench_ops.py printed no JSON")
}

fn describe(op: &OpShape) -> String {
    let d = |v: &[usize]| {
        v.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join("x")
    };
    match op {
        OpShape::Conv2d {
            x,
            w,
            stride,
            padding,
        } => format!("conv2d {} k{} s{stride} p{padding} -> {}", d(x), w[2], w[0]),
        OpShape::Conv1d {
            x,
            w,
            stride,
            padding,
        } => format!("conv1d {} k{} s{stride} p{padding} -> {}", d(x), w[2], w[0]),
        OpShape::ConvTranspose1d { x, w } => format!("conv_transpose1d {} -> {}", d(x), w[1]),
        OpShape::GroupNorm { x, groups } => format!("group_norm {} g{groups}", d(x)),
        OpShape::Resize { x, out, bilinear } => format!(
            "resize {} -> {} {}",
            d(x),
            d(out),
            if *bilinear { "bilinear" } else { "nearest" }
        ),
        OpShape::Linear { x, w } => format!("linear {} -> {}", d(x), w[1]),
    }
}

/// Markdown: per operation, ms (and GFLOP/s) of manirep and PyTorch with the ratio of totals.
fn table(v: &Value) -> String {
    let f = |x: &Value| x.as_f64().map_or("-".into(), |x| format!("{x:.2}"));
    let g = |x: &Value| x.as_f64().map_or(String::new(), |x| format!(" ({x:.0})"));
    let total = |p: &Value| {
        p["fwd_ms"].as_f64().unwrap_or(0.0)
            + p["dx_ms"].as_f64().unwrap_or(0.0)
            + p["dw_ms"].as_f64().unwrap_or(0.0)
    };
    let torch = v["pytorch"]["ops"].as_array();
    let mut s = format!(
        "conv path: {}; ms per pass (GFLOP/s); totals x count per step forward\n\n| op | count | manirep fwd | dx | dw | burn kernels fwd / dx / dw | PyTorch fwd | dx | dw | PyTorch / manirep |\n|---|---|---|---|---|---|---|---|---|---|\n",
        v["conv_path"].as_str().unwrap_or("?")
    );
    let (mut ours_sum, mut theirs_sum) = (0.0, 0.0);
    for (i, row) in v["ops"].as_array().into_iter().flatten().enumerate() {
        let op: OpShape = serde_json::from_value(row["shape"].clone()).expect("recorded shape");
        let m = &row["manirep"];
        let burn = &row["manirep_burn_kernels"];
        let burn_cell = if burn.is_null() {
            String::new()
        } else {
            format!(
                "{} / {} / {}",
                f(&burn["fwd_ms"]),
                f(&burn["dx_ms"]),
                f(&burn["dw_ms"])
            )
        };
        let t = torch.and_then(|t| t.get(i)).cloned().unwrap_or(Value::Null);
        let count = row["count"].as_f64().unwrap_or(1.0);
        ours_sum += count * total(m);
        let ratio = if t.is_null() {
            String::new()
        } else {
            theirs_sum += count * total(&t);
            format!("{:.2}", total(&t) / total(m))
        };
        s += &format!(
            "| {} | {} | {}{} | {}{} | {}{} | {} | {} | {} | {} | {} |\n",
            describe(&op),
            row["count"],
            f(&m["fwd_ms"]),
            g(&m["fwd_gflops"]),
            f(&m["dx_ms"]),
            g(&m["dx_gflops"]),
            f(&m["dw_ms"]),
            g(&m["dw_gflops"]),
            burn_cell,
            f(&t["fwd_ms"]),
            f(&t["dx_ms"]),
            f(&t["dw_ms"]),
            ratio
        );
    }
    let pt = &v["pytorch"];
    s += &format!(
        "| all of the above, x count | | {ours_sum:.1} | | | | {} | | | {} |\n",
        if pt.is_null() {
            "-".into()
        } else {
            format!("{theirs_sum:.1}")
        },
        if pt.is_null() {
            String::new()
        } else {
            format!("{:.2}", theirs_sum / ours_sum)
        }
    );
    for (name, key) in [
        ("AdamW step", "adamw_ms"),
        ("EMA update", "ema_ms"),
        ("loader batch", "data_batch_ms"),
    ] {
        s += &format!(
            "| {name} | 1 | {} | | | | {} | | | |\n",
            f(&v[key]),
            f(&pt[key])
        );
    }
    s
}
