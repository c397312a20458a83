//! t-SNE maps of frame embeddings coloured by a frame label (seed 001 §5, Fig. 7: frames
//! before and after the state change), and how well the label is told apart in the embedding
//! itself: the leave-one-out accuracy of a 5-nearest-neighbour vote. The map runs in the
//! worker's Python (scikit-learn's TSNE) on files this module writes.

use anyhow::{Context, Result, bail};
use manirep_viz::{Chart, Point, Series, Style};
use std::path::Path;

/// Two-dimensional t-SNE coordinates of `rows` embeddings of `dim` values.
pub fn tsne(
    x: &[f32],
    rows: usize,
    dim: usize,
    perplexity: f64,
    seed: u64,
) -> Result<Vec<[f64; 2]>> {
    if rows < 5 || x.len() != rows * dim {
        bail!("t-SNE needs at least 5 embeddings of {dim} values ({rows} given)");
    }
    let dir = tempfile::tempdir().context("creating a temporary directory")?;
    let bytes: Vec<u8> = x.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(dir.path().join("x.f32"), bytes)?;
    let meta =
        serde_json::json!({"rows": rows, "dim": dim, "perplexity": perplexity, "seed": seed});
    std::fs::write(dir.path().join("meta.json"), meta.to_string())?;
    let stdout = manirep_bridge::python::run_module(
        "tsne",
        dir.path(),
        "t-SNE",
        " (scikit-learn comes with `manirep setup robosuite`)",
    )
    .map_err(anyhow::Error::msg)?;
    #[derive(serde::Deserialize)]
    struct Out {
        coords: Vec<[f64; 2]>,
    }
    let o: Out = serde_json::from_slice(&stdout).context("reading t-SNE's result")?;
    Ok(o.coords)
}

/// Leave-one-out accuracy of a `k`-nearest-neighbour vote (Euclidean) on `labels`.
pub fn knn_accuracy(x: &[f32], dim: usize, labels: &[bool], k: usize) -> f64 {
    let n = labels.len();
    let row = |i: usize| &x[i * dim..(i + 1) * dim];
    let right = (0..n)
        .filter(|&i| {
            let mut d: Vec<(f32, bool)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| {
                    let s: f32 = row(i)
                        .iter()
                        .zip(row(j))
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum();
                    (s, labels[j])
                })
                .collect();
            let k = k.min(d.len());
            d.select_nth_unstable_by(k.saturating_sub(1), |a, b| a.0.total_cmp(&b.0));
            let votes = d[..k].iter().filter(|p| p.1).count();
            (2 * votes > k) == labels[i]
        })
        .count();
    right as f64 / n.max(1) as f64
}

/// The map as a scatter chart, one series per label value.
pub fn chart(title: &str, coords: &[[f64; 2]], labels: &[bool], names: [&str; 2]) -> Chart {
    let series = [false, true]
        .into_iter()
        .map(|l| Series {
            label: names[usize::from(l)].into(),
            points: coords
                .iter()
                .zip(labels)
                .filter(|(_, m)| **m == l)
                .map(|(c, _)| Point {
                    x: c[0],
                    y: c[1],
                    interval: None,
                })
                .collect(),
            style: Style::Markers,
        })
        .collect();
    Chart {
        title: title.into(),
        x_label: "t-SNE 1".into(),
        y_label: "t-SNE 2".into(),
        series,
        ..Default::default()
    }
}

/// Write `stem.png` and `stem.svg` of [`chart`].
pub fn write(
    stem: &Path,
    title: &str,
    coords: &[[f64; 2]],
    labels: &[bool],
    names: [&str; 2],
) -> Result<()> {
    chart(title, coords, labels, names).write(stem)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_tells_apart_separated_groups() {
        // Two clusters on a line, labels by cluster: every vote right; labels alternating
        // within each cluster instead: at most half.
        let x: Vec<f32> = (0..20)
            .map(|i| {
                if i < 10 {
                    i as f32 * 0.01
                } else {
                    5.0 + i as f32 * 0.01
                }
            })
            .collect();
        let by_cluster: Vec<bool> = (0..20).map(|i| i >= 10).collect();
        assert_eq!(knn_accuracy(&x, 1, &by_cluster, 5), 1.0);
        let alternating: Vec<bool> = (0..20).map(|i| i % 2 == 0).collect();
        assert!(knn_accuracy(&x, 1, &alternating, 5) <= 0.5);
    }
}
