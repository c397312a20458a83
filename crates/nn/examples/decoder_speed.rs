//! Timing: forward + backward of one MapDecoder (MSE against a fixed target) on the flex CPU
//! backend, at the cpu-small shape (latent 64, batch 64, grid 2x2 -> 64x64 resized to 40x40)
//! for several widths, and at the paper's shape (latent 256, batch 64, grid 3x3 -> 96x96
//! resized to 76x76, 512 channels), each with bilinear and nearest x2 upsampling; then the x2
//! upsampling alone at the largest stage inputs those shapes see.
//!
//! `cargo run --example decoder_speed -p manirep-nn [-- REPEATS]`

use manirep_nn::burn::tensor::Distribution;
use manirep_nn::burn::tensor::module::interpolate;
use manirep_nn::burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use manirep_nn::decoders::{MapDecoderConfig, UpsampleKind, mse};
use manirep_nn::{Device, Tensor};
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Median ms of forward + backward, and of the forward alone (no autodiff graph).
fn time(cfg: &MapDecoderConfig, batch: usize, hw: [usize; 2], repeats: usize) -> (f64, f64) {
    let d = Device::flex().autodiff();
    let dec = cfg.init(3, &d);
    let z = Tensor::<2>::random([batch, cfg.latent], Distribution::Normal(0.0, 1.0), &d);
    let target = Tensor::<4>::random([batch, 3, hw[0], hw[1]], Distribution::Default, &d);
    let step = || {
        let t = Instant::now();
        let grads = mse(dec.forward(z.clone(), hw), target.clone()).backward();
        drop(grads);
        t.elapsed().as_secs_f64() * 1e3
    };
    step(); // warm-up
    let train = median((0..repeats).map(|_| step()).collect());
    let dev = Device::flex();
    let dec = cfg.init(3, &dev);
    let z = Tensor::<2>::random([batch, cfg.latent], Distribution::Normal(0.0, 1.0), &dev);
    let fwd = || {
        let t = Instant::now();
        let _: f32 = dec.forward(z.clone(), hw).sum().into_scalar();
        t.elapsed().as_secs_f64() * 1e3
    };
    fwd();
    let infer = median((0..repeats).map(|_| fwd()).collect());
    (train, infer)
}

/// Median ms of forward + backward of one x2 resize of a (B, C, H, W) input.
fn time_upsample(shape: [usize; 4], mode: InterpolateMode, repeats: usize) -> f64 {
    let d = Device::flex().autodiff();
    let x = Tensor::<4>::random(shape, Distribution::Default, &d).require_grad();
    let [_, _, h, w] = shape;
    let step = || {
        let t = Instant::now();
        let opts = InterpolateOptions::new(mode.clone())
            .with_align_corners(false)
            .with_output_size([2 * h, 2 * w]);
        let grads = interpolate(x.clone(), opts).sum().backward();
        drop(grads);
        t.elapsed().as_secs_f64() * 1e3
    };
    step();
    median((0..repeats).map(|_| step()).collect())
}

fn main() {
    let repeats: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().expect("REPEATS"))
        .unwrap_or(5);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("flex CPU, {threads} threads, median of {repeats} steps, batch 64, 3 output channels");
    let mut cases = Vec::new();
    for channels in [512, 128, 64] {
        cases.push((
            format!("cpu-small latent 64, grid 2x2 -> 40x40, channels {channels}"),
            MapDecoderConfig {
                latent: 64,
                channels,
                stages: 5,
                min_channels: 16,
                grid: [2, 2],
                upsample: UpsampleKind::Bilinear,
                group_norm: true,
            },
            [40, 40],
        ));
    }
    cases.push((
        "paper latent 256, grid 3x3 -> 76x76, channels 512".into(),
        MapDecoderConfig::paper([3, 3]),
        [76, 76],
    ));
    for (name, cfg, hw) in cases {
        for up in [UpsampleKind::Bilinear, UpsampleKind::Nearest] {
            let cfg = MapDecoderConfig {
                upsample: up,
                group_norm: true,
                ..cfg.clone()
            };
            let (train, infer) = time(&cfg, 64, hw, repeats);
            println!(
                "{name}, {up:?}: {train:.1} ms forward+backward, {infer:.1} ms forward, \
                 {} params",
                manirep_nn::params::count(&cfg.init(3, &Device::flex()))
            );
        }
    }
    for shape in [[64, 16, 32, 32], [64, 32, 48, 48], [64, 512, 2, 2]] {
        let b = time_upsample(shape, InterpolateMode::Bilinear, repeats);
        let n = time_upsample(shape, InterpolateMode::Nearest, repeats);
        println!(
            "x2 upsample of {shape:?}: bilinear {b:.1} ms, nearest {n:.1} ms forward+backward"
        );
    }
}
