//! `meta/stats.json`: per-feature statistics that LeRobot's policies normalise with.
//!
//! The statistics LeRobot computes (min, max, mean, std, count, quantiles q01 q10 q50 q90
//! q99), here exact: population std, linearly interpolated quantiles (numpy's default), and
//! camera features per channel over every pixel of every frame, scaled to [0, 1] and shaped
//! (3, 1, 1) as LeRobot stores them.

use serde_json::{Value, json};

const QUANTILES: [(f64, &str); 5] = [
    (0.01, "q01"),
    (0.10, "q10"),
    (0.50, "q50"),
    (0.90, "q90"),
    (0.99, "q99"),
];

/// A numeric feature's element type, which its min and max keep (as numpy's do).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Leaf {
    Float,
    Integer,
    Boolean,
}

impl Leaf {
    /// The element type of a LeRobot dtype ("float32", "int64", "bool", ...).
    pub fn of(dtype: &str) -> Leaf {
        match dtype {
            "bool" => Leaf::Boolean,
            d if d.starts_with("int") || d.starts_with("uint") => Leaf::Integer,
            _ => Leaf::Float,
        }
    }
}

/// Statistics of one feature, accumulated frame by frame.
pub enum Stats {
    /// Every value of each dimension (exact quantiles need them all).
    Numbers { columns: Vec<Vec<f64>>, leaf: Leaf },
    /// A 256-bin histogram per channel.
    Pixels {
        histogram: Box<[[u64; 256]; 3]>,
        frames: u64,
    },
}

impl Stats {
    pub fn numbers(dims: usize, leaf: Leaf) -> Stats {
        Stats::Numbers {
            columns: vec![Vec::new(); dims],
            leaf,
        }
    }

    pub fn pixels() -> Stats {
        Stats::Pixels {
            histogram: Box::new([[0; 256]; 3]),
            frames: 0,
        }
    }

    /// Adds frames: `values` holds whole frames of this feature, one after another.
    pub fn add_numbers(&mut self, values: &[f64]) {
        let Stats::Numbers { columns, .. } = self else {
            panic!("numbers added to pixel statistics")
        };
        let dims = columns.len();
        for frame in values.chunks_exact(dims) {
            for (c, &v) in columns.iter_mut().zip(frame) {
                c.push(v);
            }
        }
    }

    /// Adds `frames` RGB frames, H x W x 3 each.
    pub fn add_pixels(&mut self, rgb: &[u8], frames: usize) {
        let Stats::Pixels {
            histogram,
            frames: n,
        } = self
        else {
            panic!("pixels added to numeric statistics")
        };
        for px in rgb.chunks_exact(3) {
            for (c, &v) in px.iter().enumerate() {
                histogram[c][v as usize] += 1;
            }
        }
        *n += frames as u64;
    }

    /// Adds what `other`, statistics of the same feature, accumulated.
    pub fn absorb(&mut self, other: &Stats) {
        match (self, other) {
            (Stats::Numbers { columns, .. }, Stats::Numbers { columns: more, .. }) => {
                for (c, m) in columns.iter_mut().zip(more) {
                    c.extend_from_slice(m);
                }
            }
            (
                Stats::Pixels { histogram, frames },
                Stats::Pixels {
                    histogram: more,
                    frames: more_frames,
                },
            ) => {
                for (h, m) in histogram.iter_mut().zip(more.iter()) {
                    for (a, b) in h.iter_mut().zip(m) {
                        *a += b;
                    }
                }
                *frames += more_frames;
            }
            _ => panic!("statistics of different kinds combined"),
        }
    }

    /// The statistics as stats.json holds them (sorts the accumulated values).
    pub fn summarise(&mut self) -> Value {
        match self {
            Stats::Numbers { columns, leaf } => {
                let count = columns.first().map_or(0, Vec::len);
                let per: Vec<[f64; 9]> = columns.iter_mut().map(|c| summary(c)).collect();
                let field = |i: usize| -> Value {
                    per.iter()
                        .map(|s| match (*leaf, i < 2) {
                            (Leaf::Boolean, true) => json!(s[i] != 0.0),
                            (Leaf::Integer, true) => json!(s[i] as i64),
                            _ => json!(s[i]),
                        })
                        .collect()
                };
                stats_object(field, count as u64)
            }
            Stats::Pixels { histogram, frames } => {
                let per: Vec<[f64; 9]> = histogram
                    .iter()
                    .map(|h| histogram_summary(h).map(|v| v / 255.0))
                    .collect();
                let field = |i: usize| -> Value { per.iter().map(|s| json!([[s[i]]])).collect() };
                stats_object(field, *frames)
            }
        }
    }
}

/// The statistics' names in LeRobot's order (stats.json and the episodes' `stats/*` columns).
pub fn names() -> impl Iterator<Item = &'static str> {
    ["min", "max", "mean", "std", "count"]
        .into_iter()
        .chain(QUANTILES.iter().map(|(_, name)| *name))
}

/// {min, max, mean, std, count, q..} from the nine summary fields.
fn stats_object(field: impl Fn(usize) -> Value, count: u64) -> Value {
    let mut m = serde_json::Map::new();
    for (i, name) in ["min", "max", "mean", "std"].iter().enumerate() {
        m.insert(name.to_string(), field(i));
    }
    m.insert("count".into(), json!([count]));
    for (i, (_, name)) in QUANTILES.iter().enumerate() {
        m.insert(name.to_string(), field(4 + i));
    }
    Value::Object(m)
}

/// min, max, mean, std, then the quantiles, of `v` (sorted in place).
fn summary(v: &mut [f64]) -> [f64; 9] {
    if v.is_empty() {
        return [0.0; 9];
    }
    v.sort_by(f64::total_cmp);
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    let mut out = [
        v[0],
        v[v.len() - 1],
        mean,
        var.sqrt(),
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    ];
    for (i, (q, _)) in QUANTILES.iter().enumerate() {
        out[4 + i] = quantile(v.len(), q, |k| v[k]);
    }
    out
}

fn histogram_summary(h: &[u64; 256]) -> [f64; 9] {
    let n: u64 = h.iter().sum();
    if n == 0 {
        return [0.0; 9];
    }
    let min = h.iter().position(|&c| c > 0).unwrap_or(0) as f64;
    let max = h.iter().rposition(|&c| c > 0).unwrap_or(0) as f64;
    let mean = h
        .iter()
        .enumerate()
        .map(|(v, &c)| v as f64 * c as f64)
        .sum::<f64>()
        / n as f64;
    let var = h
        .iter()
        .enumerate()
        .map(|(v, &c)| (v as f64 - mean).powi(2) * c as f64)
        .sum::<f64>()
        / n as f64;
    // The k-th smallest value: the first bin whose cumulative count passes k.
    let kth = |k: usize| -> f64 {
        let mut seen = 0u64;
        for (v, &c) in h.iter().enumerate() {
            seen += c;
            if seen > k as u64 {
                return v as f64;
            }
        }
        max
    };
    let mut out = [min, max, mean, var.sqrt(), 0.0, 0.0, 0.0, 0.0, 0.0];
    for (i, (q, _)) in QUANTILES.iter().enumerate() {
        out[4 + i] = quantile(n as usize, q, kth);
    }
    out
}

/// numpy's linear quantile of `n` sorted values read by `at`.
fn quantile(n: usize, q: &f64, at: impl Fn(usize) -> f64) -> f64 {
    let pos = q * (n - 1) as f64;
    let (lo, frac) = (pos.floor() as usize, pos - pos.floor());
    let hi = (lo + 1).min(n - 1);
    at(lo) + (at(hi) - at(lo)) * frac
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_match_numpy() {
        let mut s = Stats::numbers(2, Leaf::Float);
        s.add_numbers(&[1.0, 10.0, 2.0, 20.0, 3.0, 30.0, 4.0, 40.0]);
        let j = s.summarise();
        assert_eq!(j["min"], json!([1.0, 10.0]));
        assert_eq!(j["mean"], json!([2.5, 25.0]));
        // np.std([1, 2, 3, 4]) = 1.118..., np.quantile([1, 2, 3, 4], 0.1) = 1.3
        assert!((j["std"][0].as_f64().unwrap() - 1.118033988749895).abs() < 1e-12);
        assert!((j["q10"][0].as_f64().unwrap() - 1.3).abs() < 1e-12);
        assert_eq!(j["count"], json!([4]));
        // numpy's min and max keep an integer or boolean dtype; the mean does not.
        let mut ints = Stats::numbers(1, Leaf::Integer);
        ints.add_numbers(&[3.0, 4.0]);
        let j = ints.summarise();
        assert_eq!(
            (j["min"].clone(), j["mean"].clone()),
            (json!([3]), json!([3.5]))
        );
        let mut flags = Stats::numbers(1, Leaf::Boolean);
        flags.add_numbers(&[0.0, 1.0]);
        assert_eq!(flags.summarise()["max"], json!([true]));
    }

    #[test]
    fn pixels_are_per_channel_in_unit_range() {
        let mut s = Stats::pixels();
        s.add_pixels(&[0, 255, 51, 255, 255, 51], 1);
        let j = s.summarise();
        assert_eq!(j["min"], json!([[[0.0]], [[1.0]], [[0.2]]]));
        assert_eq!(j["mean"][0], json!([[0.5]]));
        assert_eq!(j["q50"][0], json!([[0.5]]));
        assert_eq!(j["count"], json!([1]));
    }

    #[test]
    fn absorbed_statistics_equal_those_accumulated_together() {
        let (a, b) = ([1.0, 10.0, 2.0, 20.0], [3.0, 30.0, 4.0, 40.0]);
        let mut together = Stats::numbers(2, Leaf::Float);
        together.add_numbers(&a);
        together.add_numbers(&b);
        let (mut total, mut second) = (
            Stats::numbers(2, Leaf::Float),
            Stats::numbers(2, Leaf::Float),
        );
        total.add_numbers(&a);
        second.add_numbers(&b);
        total.absorb(&second);
        assert_eq!(total.summarise(), together.summarise());
        let mut pixels = Stats::pixels();
        let mut more = Stats::pixels();
        pixels.add_pixels(&[0, 255, 51], 1);
        more.add_pixels(&[255, 255, 51], 1);
        pixels.absorb(&more);
        let mut both = Stats::pixels();
        both.add_pixels(&[0, 255, 51, 255, 255, 51], 2);
        assert_eq!(pixels.summarise(), both.summarise());
    }
}
