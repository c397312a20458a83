//! Probe: flex matmul throughput at shapes the models use (prints GFLOP/s and CPU use).
use manirep_nn::burn::tensor::Distribution;
use manirep_nn::{Device, Tensor};
use std::time::Instant;

fn cpu_seconds() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap();
    let f: Vec<&str> = s.rsplit(')').next().unwrap().split_whitespace().collect();
    (f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap()) / 100.0
}

fn main() {
    let d = Device::flex();
    for (m, k, n) in [
        (16, 10240, 2048),
        (2048, 10240, 16),
        (2048, 10240, 4),
        (4, 10240, 2048),
        (1024, 320, 64),
        (1024, 1024, 1024),
    ] {
        let a = Tensor::<2>::random([m, k], Distribution::Normal(0.0, 1.0), &d);
        let b = Tensor::<2>::random([k, n], Distribution::Normal(0.0, 1.0), &d);
        let _ = a.clone().matmul(b.clone()).sum().into_scalar::<f32>();
        let (t, c) = (Instant::now(), cpu_seconds());
        let reps = 20;
        for _ in 0..reps {
            let _ = a.clone().matmul(b.clone()).sum().into_scalar::<f32>();
        }
        let s = t.elapsed().as_secs_f64() / reps as f64;
        let cpu = (cpu_seconds() - c) / (s * reps as f64);
        let gf = 2.0 * (m * n * k) as f64 / 1e9;
        println!(
            "{m}x{k} @ {k}x{n}: {:.2} ms = {:.1} GFLOP/s, {:.0}% CPU",
            s * 1e3,
            gf / s,
            cpu * 100.0
        );
    }
}
