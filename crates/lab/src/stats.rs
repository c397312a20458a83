//! Success-rate statistics: the paper's and Diffusion Policy's aggregation conventions, Wilson
//! and bootstrap intervals, and the paired bootstrap that decides whether a method differs
//! from the baseline by more than the noise.
//!
//! A group holds one value per (training seed, checkpoint, scenario): 0/1 for success, or a
//! reward. Every seed of a group is evaluated on the same scenarios at every checkpoint, so
//! checkpoints of one seed are not independent trials; the bootstrap resamples training seeds
//! and scenarios (one scenario resample shared by every seed and checkpoint), never
//! checkpoints.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Values indexed `[seed][checkpoint][scenario]`.
pub type Group = Vec<Vec<Vec<f64>>>;

/// How the last checkpoints of a seed are reduced.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Convention {
    /// Seed 000: the mean over the last K checkpoints (then over seeds). Diffusion Policy's
    /// "average of the last 10" is the same number.
    MeanOfLast,
    /// Diffusion Policy's "max": the best of the last K checkpoints (then the mean over seeds).
    MaxOfLast,
}

fn mean(v: impl IntoIterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x;
        n += 1;
    }
    if n == 0 { f64::NAN } else { s / n as f64 }
}

/// The statistic of a group under `conv`, with seeds and scenarios picked by index (the
/// bootstrap's resample; the identity gives the point estimate).
fn statistic(g: &Group, conv: Convention, seeds: &[usize], scenarios: &[usize]) -> f64 {
    mean(seeds.iter().map(|&s| {
        let per_ckpt = g[s].iter().map(|c| mean(scenarios.iter().map(|&i| c[i])));
        match conv {
            Convention::MeanOfLast => mean(per_ckpt),
            Convention::MaxOfLast => per_ckpt.fold(f64::NEG_INFINITY, f64::max),
        }
    }))
}

/// Seeds and scenarios of a group (the scenario count of its first checkpoint).
fn shape(g: &Group) -> (usize, usize) {
    let scenarios = g.first().and_then(|s| s.first()).map_or(0, |c| c.len());
    (g.len(), scenarios)
}

/// Check that every checkpoint of every seed has the same number of scenarios.
pub fn check(g: &Group) -> Result<(), String> {
    let (seeds, n) = shape(g);
    if seeds == 0 || n == 0 || g.iter().any(|s| s.is_empty()) {
        return Err("a group needs at least one seed, checkpoint and scenario".into());
    }
    for (si, s) in g.iter().enumerate() {
        for (ci, c) in s.iter().enumerate() {
            if c.len() != n {
                return Err(format!(
                    "seed {si}, checkpoint {ci}: {} scenarios, expected {n}",
                    c.len()
                ));
            }
        }
    }
    Ok(())
}

/// The point estimate of a group.
pub fn estimate(g: &Group, conv: Convention) -> f64 {
    let (s, n) = shape(g);
    statistic(
        g,
        conv,
        &(0..s).collect::<Vec<_>>(),
        &(0..n).collect::<Vec<_>>(),
    )
}

/// The standard normal quantile function (Acklam's rational approximation, relative error
/// below 1.2e-9).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    const LOW: f64 = 0.02425;
    if p <= 0.0 {
        return f64::NEG_INFINITY;
    }
    if p >= 1.0 {
        return f64::INFINITY;
    }
    if p < LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// Wilson score interval of a rate `p` observed over `n` independent trials.
pub fn wilson(p: f64, n: usize, confidence: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = normal_quantile(0.5 + confidence / 2.0);
    let n = n as f64;
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// The Wilson interval of a group's estimate with n = seeds x scenarios.
pub fn wilson_group(g: &Group, conv: Convention, confidence: f64) -> (f64, f64) {
    let (s, n) = shape(g);
    wilson(estimate(g, conv), s * n, confidence)
}

/// Percentile of sorted values (linear interpolation).
fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (i, f) = (pos.floor() as usize, pos - pos.floor());
    let j = (i + 1).min(sorted.len() - 1);
    sorted[i] + (sorted[j] - sorted[i]) * f
}

/// Resample indices 0..n with replacement.
fn resample(rng: &mut ChaCha8Rng, n: usize) -> Vec<usize> {
    (0..n).map(|_| rng.random_range(0..n)).collect()
}

/// Percentile bootstrap interval of `f(seeds, scenarios)` over `resamples` draws.
fn bootstrap_with(
    seeds: usize,
    scenarios: usize,
    resamples: usize,
    confidence: f64,
    seed: u64,
    f: impl Fn(&[usize], &[usize]) -> f64,
) -> (f64, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut values: Vec<f64> = (0..resamples.max(1))
        .map(|_| {
            let s = resample(&mut rng, seeds);
            let i = resample(&mut rng, scenarios);
            f(&s, &i)
        })
        .collect();
    values.sort_by(f64::total_cmp);
    let a = (1.0 - confidence) / 2.0;
    (percentile(&values, a), percentile(&values, 1.0 - a))
}

/// Bootstrap interval of a group's estimate; `seed` makes it reproducible.
pub fn bootstrap(
    g: &Group,
    conv: Convention,
    resamples: usize,
    confidence: f64,
    seed: u64,
) -> (f64, f64) {
    let (s, n) = shape(g);
    bootstrap_with(s, n, resamples, confidence, seed, |si, ii| {
        statistic(g, conv, si, ii)
    })
}

/// The difference `estimate(a) - estimate(b)` with its paired bootstrap interval: both groups
/// share the scenario resample (they are evaluated on the same scenarios) and the seed
/// resample by position. `significant` when the interval excludes zero.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Difference {
    /// Point difference.
    pub delta: f64,
    /// Interval low.
    pub lo: f64,
    /// Interval high.
    pub hi: f64,
    /// The interval excludes zero.
    pub significant: bool,
}

/// Paired bootstrap of a difference between two groups of equal shape.
pub fn difference(
    a: &Group,
    b: &Group,
    conv: Convention,
    resamples: usize,
    confidence: f64,
    seed: u64,
) -> Result<Difference, String> {
    if shape(a) != shape(b) {
        return Err(format!(
            "groups of different shape (seeds, scenarios) {:?} and {:?}",
            shape(a),
            shape(b)
        ));
    }
    let (s, n) = shape(a);
    let delta = estimate(a, conv) - estimate(b, conv);
    let (lo, hi) = bootstrap_with(s, n, resamples, confidence, seed, |si, ii| {
        statistic(a, conv, si, ii) - statistic(b, conv, si, ii)
    });
    Ok(Difference {
        delta,
        lo,
        hi,
        significant: lo > 0.0 || hi < 0.0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `seeds` x `ckpts` checkpoints whose scenario i succeeds when `f(seed, ckpt, i)`.
    fn group(
        seeds: usize,
        ckpts: usize,
        n: usize,
        f: impl Fn(usize, usize, usize) -> bool,
    ) -> Group {
        (0..seeds)
            .map(|s| {
                (0..ckpts)
                    .map(|c| (0..n).map(|i| f(s, c, i) as u8 as f64).collect())
                    .collect()
            })
            .collect()
    }

    #[test]
    fn quantiles_and_wilson_match_tables() {
        assert!((normal_quantile(0.975) - 1.959_963_985).abs() < 1e-8);
        assert!((normal_quantile(0.5)).abs() < 1e-12);
        assert!((normal_quantile(0.005) + 2.575_829_304).abs() < 1e-8);
        // Wilson, 95 %: 50/100 -> [0.4038, 0.5962]; 0/10 -> [0, 0.2775]; 10/10 -> [0.7225, 1].
        let (lo, hi) = wilson(0.5, 100, 0.95);
        assert!(
            (lo - 0.403_8).abs() < 1e-4 && (hi - 0.596_2).abs() < 1e-4,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson(0.0, 10, 0.95);
        assert!(lo == 0.0 && (hi - 0.277_5).abs() < 1e-4, "{hi}");
        let (lo, hi) = wilson(1.0, 10, 0.95);
        assert!((lo - 0.722_5).abs() < 1e-4 && hi == 1.0, "{lo}");
    }

    #[test]
    fn conventions_on_known_checkpoints() {
        // Seed 0: checkpoints succeed on 1, 2, 3 of 4 scenarios; seed 1: 0, 0, 4 of 4.
        let counts = [[1, 2, 3], [0, 0, 4]];
        let g = group(2, 3, 4, |s, c, i| i < counts[s][c]);
        let mean_last = (6.0 / 12.0 + 4.0 / 12.0) / 2.0;
        assert!((estimate(&g, Convention::MeanOfLast) - mean_last).abs() < 1e-12);
        assert!((estimate(&g, Convention::MaxOfLast) - (0.75 + 1.0) / 2.0).abs() < 1e-12);
        // Wilson uses n = seeds x scenarios = 8.
        assert_eq!(
            wilson_group(&g, Convention::MeanOfLast, 0.95),
            wilson(mean_last, 8, 0.95)
        );
        check(&g).unwrap();
        let mut bad = g.clone();
        bad[1][2].pop();
        assert!(check(&bad).unwrap_err().contains("seed 1, checkpoint 2"));
    }

    #[test]
    fn bootstrap_is_degenerate_on_constant_groups_and_covers_the_estimate() {
        let ones = group(2, 3, 10, |_, _, _| true);
        assert_eq!(
            bootstrap(&ones, Convention::MeanOfLast, 500, 0.95, 1),
            (1.0, 1.0)
        );
        let half = group(1, 2, 40, |_, _, i| i % 2 == 0);
        let (lo, hi) = bootstrap(&half, Convention::MeanOfLast, 2000, 0.95, 7);
        assert!(lo < 0.5 && hi > 0.5 && lo > 0.25 && hi < 0.75, "{lo} {hi}");
        // Same seed, same interval.
        assert_eq!(
            (lo, hi),
            bootstrap(&half, Convention::MeanOfLast, 2000, 0.95, 7)
        );
        // About the binomial interval for 40 independent scenarios (Wilson: 0.352-0.648).
        assert!(
            (lo - 0.35).abs() < 0.06 && (hi - 0.65).abs() < 0.06,
            "{lo} {hi}"
        );
    }

    #[test]
    fn paired_differences_are_significant_only_outside_the_noise() {
        let good = group(2, 2, 25, |_, _, i| i < 22);
        let bad = group(2, 2, 25, |_, _, i| i < 5);
        let d = difference(&good, &bad, Convention::MeanOfLast, 1000, 0.95, 3).unwrap();
        assert!(d.significant && d.lo > 0.0 && (d.delta - 17.0 / 25.0).abs() < 1e-12);
        // One scenario apart out of 25: inside the noise.
        let near = group(2, 2, 25, |_, _, i| i < 21);
        let d = difference(&good, &near, Convention::MeanOfLast, 1000, 0.95, 3).unwrap();
        assert!(!d.significant && d.lo <= 0.0 && d.hi >= 0.0, "{d:?}");
        // Identical groups: zero with a zero-width interval, not significant.
        let d = difference(&good, &good, Convention::MeanOfLast, 200, 0.95, 3).unwrap();
        assert_eq!((d.delta, d.lo, d.hi, d.significant), (0.0, 0.0, 0.0, false));
        let other = group(1, 2, 25, |_, _, _| true);
        assert!(difference(&good, &other, Convention::MeanOfLast, 10, 0.95, 3).is_err());
    }
}
