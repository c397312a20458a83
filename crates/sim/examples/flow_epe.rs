//! How close global-matching flow (seed 000 eqs. (1)-(4), `manirep_data::annotate`, on patch
//! features) comes to PushT's exact flow: end-point error on the pixels of the moving objects
//! (block and agent, by the ids of the first frame), on textured pixels (non-zero radius-1
//! patch features) and over all pixels, per camera, patch radius and temperature, beside the
//! error of predicting no motion.
//!
//! `cargo run -p manirep-sim --example flow_epe -- [EPISODES] [STRIDE] [SIZE]`
//! (defaults 3 episodes of the scripted expert, every 3rd frame pair, 48 x 48).

use std::time::Instant;

use manirep_data::annotate::{endpoint_error, global_matching_flow, patch_features};
use manirep_sim::env::Env;
use manirep_sim::pusht::{PushT, PushTConfig, ids};

const RADII: [usize; 2] = [1, 2];
const TEMPERATURES: [f32; 5] = [1.0, 0.01, 0.002, 0.001, 0.0005];
const CAMERAS: [&str; 2] = ["top", "wrist"];

/// Sums of per-pixel errors (via `endpoint_error` means times counts) over three pixel sets.
#[derive(Clone, Copy, Default)]
struct Acc {
    sums: [f64; 3],
    counts: [usize; 3],
    seconds: f64,
    calls: usize,
}

impl Acc {
    fn add(&mut self, pred: &[f32], truth: &[f32], masks: &[Vec<u8>; 3]) {
        for (k, m) in masks.iter().enumerate() {
            let count = m.iter().filter(|&&x| x != 0).count();
            if count > 0 {
                self.sums[k] += endpoint_error(pred, truth, Some(m)) * count as f64;
                self.counts[k] += count;
            }
        }
    }

    fn mean(&self, k: usize) -> f64 {
        self.sums[k] / self.counts[k].max(1) as f64
    }
}

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("EPISODES STRIDE SIZE are numbers"))
        .collect();
    let episodes = args.first().copied().unwrap_or(3);
    let stride = args.get(1).copied().unwrap_or(3).max(1);
    let size = args.get(2).copied().unwrap_or(48);
    let (h, w) = (size, size);

    let mut env = PushT::new(PushTConfig {
        resolution: size,
        ..PushTConfig::default()
    });
    // Per camera: [radius][temperature], the zero-flow baseline, and flow magnitudes.
    let mut acc = [[[Acc::default(); TEMPERATURES.len()]; RADII.len()]; 2];
    let mut zero = [Acc::default(); 2];
    let mut magnitude = [Acc::default(); 2];
    let mut pairs = 0;
    let t0 = Instant::now();
    for seed in 0..episodes as u64 {
        env.reset(seed);
        let mut t = 0;
        loop {
            let before: Vec<(Vec<u8>, Vec<u8>)> = env
                .frames()
                .iter()
                .map(|f| (f.rgb.data.clone(), f.ids.clone()))
                .collect();
            let action = env.expert_action();
            let step = env.step(&action);
            if t % stride == 0 {
                pairs += 1;
                for c in 0..2 {
                    let exact = env.flow(c);
                    let (rgb1, ids1) = &before[c];
                    let rgb2 = &env.frames()[c].rgb.data;
                    let moving: Vec<u8> = ids1
                        .iter()
                        .map(|&i| u8::from(i == ids::BLOCK || i == ids::AGENT))
                        .collect();
                    // Textured: radius-1 patch features not all zero (the same set for
                    // every row of the table).
                    let (f, d) = patch_features(rgb1, h, w, 1);
                    let textured: Vec<u8> = f
                        .chunks_exact(d)
                        .map(|f| u8::from(f.iter().any(|&x| x != 0.0)))
                        .collect();
                    let masks = [moving, textured, vec![1u8; h * w]];
                    let none = vec![0.0f32; h * w * 2];
                    zero[c].add(&none, &exact, &masks);
                    magnitude[c].add(&exact, &none, &masks);
                    for (ri, &r) in RADII.iter().enumerate() {
                        let (f1, d) = patch_features(rgb1, h, w, r);
                        let (f2, _) = patch_features(rgb2, h, w, r);
                        for (ti, &temp) in TEMPERATURES.iter().enumerate() {
                            let start = Instant::now();
                            let flow = global_matching_flow(&f1, &f2, h, w, d, temp);
                            let a = &mut acc[c][ri][ti];
                            a.seconds += start.elapsed().as_secs_f64();
                            a.calls += 1;
                            a.add(&flow, &exact, &masks);
                        }
                    }
                }
            }
            t += 1;
            if step.done {
                break;
            }
        }
        eprintln!("seed {seed}: {t} steps ({pairs} pairs so far)");
    }

    println!(
        "PushT {h}x{w}, {episodes} expert episodes (seeds 0..{episodes}), one frame pair in {stride}: {pairs} pairs, {:.0} s",
        t0.elapsed().as_secs_f64()
    );
    println!("EPE in pixels (mean Euclidean end-point error against the exact flow)");
    for (c, cam) in CAMERAS.iter().enumerate() {
        let m = &magnitude[c];
        println!(
            "\ncamera {cam}: pixels per pair: moving {:.0}, textured (r=1) {:.0}, all {}; mean |exact flow|: moving {:.3}, all {:.3}",
            m.counts[0] as f64 / pairs as f64,
            m.counts[1] as f64 / pairs as f64,
            h * w,
            m.mean(0),
            m.mean(2)
        );
        println!(
            "{:>6} {:>6} {:>10} {:>10} {:>10} {:>10}",
            "radius", "temp", "moving", "textured", "all", "ms/pair"
        );
        let z = &zero[c];
        println!(
            "{:>6} {:>6} {:>10.3} {:>10.3} {:>10.3} {:>10}",
            "-",
            "zero",
            z.mean(0),
            z.mean(1),
            z.mean(2),
            "-"
        );
        for (ri, r) in RADII.iter().enumerate() {
            for (ti, temp) in TEMPERATURES.iter().enumerate() {
                let a = &acc[c][ri][ti];
                println!(
                    "{:>6} {:>6} {:>10.3} {:>10.3} {:>10.3} {:>10.1}",
                    r,
                    temp,
                    a.mean(0),
                    a.mean(1),
                    a.mean(2),
                    1e3 * a.seconds / a.calls.max(1) as f64
                );
            }
        }
    }
}
