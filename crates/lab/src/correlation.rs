//! Correlation across encoders: how strongly a probe's score predicts a policy's success
//! (seed 003 §5), and how much any one encoder drives that.
//!
//! Pearson's r and Spearman's rho with two-sided p-values (the t test with n - 2 degrees of
//! freedom, as scipy's `pearsonr` and `spearmanr` compute them), the least-squares line the
//! scatter plots draw, the correlation with each point left out, and each point's DFBETAS
//! (its standardised influence on the line's intercept and slope, as statsmodels defines
//! it). With a handful of encoders one point can make or break a correlation; the last two
//! say whether it does.

use serde::Serialize;
use statrs::distribution::{ContinuousCDF, StudentsT};

/// A correlation coefficient and its two-sided p-value for zero correlation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Correlation {
    /// The coefficient, in [-1, 1] (NaN when either variable is constant).
    pub r: f64,
    /// The two-sided p-value (NaN with fewer than three points or a NaN coefficient).
    pub p: f64,
    /// Points used.
    pub n: usize,
}

/// Pearson's r of paired values.
pub fn pearson(x: &[f64], y: &[f64]) -> Correlation {
    let r = pearson_r(x, y);
    Correlation {
        r,
        p: t_test_p(r, x.len()),
        n: x.len(),
    }
}

/// Spearman's rho: Pearson's r of the ranks, ties sharing their mean rank.
pub fn spearman(x: &[f64], y: &[f64]) -> Correlation {
    let r = pearson_r(&ranks(x), &ranks(y));
    Correlation {
        r,
        p: t_test_p(r, x.len()),
        n: x.len(),
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn pearson_r(x: &[f64], y: &[f64]) -> f64 {
    assert_eq!(x.len(), y.len(), "paired values of different lengths");
    if x.len() < 2 {
        return f64::NAN;
    }
    let (mx, my) = (mean(x), mean(y));
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (&a, &b) in x.iter().zip(y) {
        let (dx, dy) = (a - mx, b - my);
        sxy += dx * dy;
        sxx += dx * dx;
        syy += dy * dy;
    }
    if sxx == 0.0 || syy == 0.0 {
        return f64::NAN;
    }
    (sxy / (sxx * syy).sqrt()).clamp(-1.0, 1.0)
}

/// Two-sided p-value of r under zero correlation: t = r sqrt((n-2) / (1-r^2)), n - 2 dof.
fn t_test_p(r: f64, n: usize) -> f64 {
    if n < 3 || r.is_nan() {
        return f64::NAN;
    }
    if r.abs() >= 1.0 {
        return 0.0;
    }
    let dof = (n - 2) as f64;
    let t = r * (dof / (1.0 - r * r)).sqrt();
    let dist = StudentsT::new(0.0, 1.0, dof).expect("positive degrees of freedom");
    (2.0 * dist.cdf(-t.abs())).min(1.0)
}

/// Ranks from 1, tied values sharing the mean of the ranks they span.
pub fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut out = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i + 1;
        while j < order.len() && v[order[j]] == v[order[i]] {
            j += 1;
        }
        let shared = (i + j + 1) as f64 / 2.0; // mean of ranks i+1 ..= j
        for &k in &order[i..j] {
            out[k] = shared;
        }
        i = j;
    }
    out
}

/// The least-squares line y = intercept + slope * x.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Line {
    /// The value at x = 0.
    pub intercept: f64,
    /// dy / dx.
    pub slope: f64,
}

/// Fit the least-squares line (None with fewer than two distinct x).
pub fn fit_line(x: &[f64], y: &[f64]) -> Option<Line> {
    assert_eq!(x.len(), y.len(), "paired values of different lengths");
    if x.is_empty() {
        return None;
    }
    let (mx, my) = (mean(x), mean(y));
    let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    if sxx == 0.0 {
        return None;
    }
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let slope = sxy / sxx;
    Some(Line {
        intercept: my - slope * mx,
        slope,
    })
}

/// One point's influence on the fitted line.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Influence {
    /// Pearson's r of the other points.
    pub r_without: f64,
    /// Spearman's rho of the other points.
    pub rho_without: f64,
    /// DFBETA: the intercept and slope with every point minus those without this one.
    pub dfbeta: [f64; 2],
    /// DFBETAS: DFBETA over the standard error of each coefficient, with the residual
    /// variance estimated without this point.
    pub dfbetas: [f64; 2],
}

impl Influence {
    /// Belsley, Kuh and Welsch's size-adjusted cut-off, |DFBETAS| > 2 / sqrt(n).
    pub fn is_influential(&self, n: usize) -> bool {
        let cut = 2.0 / (n as f64).sqrt();
        self.dfbetas.iter().any(|d| d.abs() > cut)
    }
}

/// Each point's influence, by refitting without it (None for fewer than four points or
/// points whose removal leaves a constant x: the standardised change needs two residual
/// degrees of freedom).
pub fn influence(x: &[f64], y: &[f64]) -> Option<Vec<Influence>> {
    let n = x.len();
    if n < 4 {
        return None;
    }
    let full = fit_line(x, y)?;
    let mx = mean(x);
    let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    // (X'X)^-1's diagonal for the columns [1, x].
    let var_unit = [1.0 / n as f64 + mx * mx / sxx, 1.0 / sxx];
    (0..n)
        .map(|i| {
            let xo: Vec<f64> = (0..n).filter(|&j| j != i).map(|j| x[j]).collect();
            let yo: Vec<f64> = (0..n).filter(|&j| j != i).map(|j| y[j]).collect();
            let without = fit_line(&xo, &yo)?;
            let rss: f64 = xo
                .iter()
                .zip(&yo)
                .map(|(a, b)| (b - without.intercept - without.slope * a).powi(2))
                .sum();
            let sigma = (rss / (n - 3) as f64).sqrt();
            let dfbeta = [
                full.intercept - without.intercept,
                full.slope - without.slope,
            ];
            Some(Influence {
                r_without: pearson_r(&xo, &yo),
                rho_without: pearson_r(&ranks(&xo), &ranks(&yo)),
                dfbeta,
                dfbetas: [
                    dfbeta[0] / (sigma * var_unit[0].sqrt()),
                    dfbeta[1] / (sigma * var_unit[1].sqrt()),
                ],
            })
        })
        .collect()
}

/// Everything the report says about one (score, success) pairing across encoders.
#[derive(Clone, Debug, Serialize)]
pub struct Association {
    /// Pearson's r.
    pub pearson: Correlation,
    /// Spearman's rho.
    pub spearman: Correlation,
    /// The scatter plot's line.
    pub line: Option<Line>,
    /// Per point, in input order.
    pub influence: Option<Vec<Influence>>,
}

/// Correlate paired values, skipping pairs where either is NaN.
pub fn associate(x: &[f64], y: &[f64]) -> Association {
    let (xs, ys): (Vec<f64>, Vec<f64>) = x
        .iter()
        .zip(y)
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .map(|(&a, &b)| (a, b))
        .unzip();
    Association {
        pearson: pearson(&xs, &ys),
        spearman: spearman(&xs, &ys),
        line: fit_line(&xs, &ys),
        influence: influence(&xs, &ys),
    }
}

/// One column of a table of encoders correlated with the outcome column.
#[derive(Clone, Debug, Serialize)]
pub struct ColumnAssociation {
    /// The score's column.
    pub score: String,
    /// The outcome's column.
    pub outcome: String,
    /// Encoders, in table order, with both values finite.
    pub encoders: Vec<String>,
    /// The association.
    #[serde(flatten)]
    pub association: Association,
}

/// Correlate every numeric column of `rows` (one JSON object per encoder, named by its
/// `"encoder"` field) with column `outcome`; a row without a finite value in a column is left
/// out of that column's association.
pub fn associate_columns(
    rows: &[serde_json::Value],
    outcome: &str,
) -> Result<Vec<ColumnAssociation>, String> {
    let name = |i: usize, r: &serde_json::Value| {
        r.get("encoder")
            .and_then(|e| e.as_str())
            .map(String::from)
            .unwrap_or_else(|| format!("row {i}"))
    };
    let value =
        |r: &serde_json::Value, k: &str| r.get(k).and_then(|v| v.as_f64()).unwrap_or(f64::NAN);
    if !rows.iter().any(|r| value(r, outcome).is_finite()) {
        return Err(format!("no row has a numeric '{outcome}'"));
    }
    let mut columns: Vec<String> = rows
        .iter()
        .filter_map(|r| r.as_object())
        .flat_map(|o| {
            o.iter()
                .filter(|(_, v)| v.is_number())
                .map(|(k, _)| k.clone())
        })
        .filter(|k| k != outcome)
        .collect();
    columns.sort();
    columns.dedup();
    Ok(columns
        .into_iter()
        .map(|score| {
            let kept: Vec<(String, f64, f64)> = rows
                .iter()
                .enumerate()
                .map(|(i, r)| (name(i, r), value(r, &score), value(r, outcome)))
                .filter(|(_, x, y)| x.is_finite() && y.is_finite())
                .collect();
            let (xs, ys): (Vec<f64>, Vec<f64>) = kept.iter().map(|(_, x, y)| (*x, *y)).unzip();
            ColumnAssociation {
                outcome: outcome.to_string(),
                encoders: kept.into_iter().map(|(n, _, _)| n).collect(),
                association: associate(&xs, &ys),
                score,
            }
        })
        .collect())
}

/// A Markdown table of associations: r and rho with p-values, n, and the encoder whose removal
/// moves the slope most (its DFBETAS).
pub fn markdown(cols: &[ColumnAssociation]) -> String {
    let mut out = String::from(
        "| score | vs | n | Pearson r (p) | Spearman rho (p) | most influential (DFBETAS slope) |\n| --- | --- | --- | --- | --- | --- |\n",
    );
    for c in cols {
        let a = &c.association;
        let top = a.influence.as_ref().and_then(|inf| {
            inf.iter()
                .enumerate()
                .max_by(|x, y| x.1.dfbetas[1].abs().total_cmp(&y.1.dfbetas[1].abs()))
                .map(|(i, p)| match p.dfbetas[1] {
                    // Without it the others lie exactly on a line (e.g. it alone is non-zero).
                    d if d.is_infinite() => format!("{} (the rest fit exactly)", c.encoders[i]),
                    d => format!("{} ({d:+.2})", c.encoders[i]),
                })
        });
        out.push_str(&format!(
            "| {} | {} | {} | {:+.3} ({:.3}) | {:+.3} ({:.3}) | {} |\n",
            c.score,
            c.outcome,
            a.pearson.n,
            a.pearson.r,
            a.pearson.p,
            a.spearman.r,
            a.spearman.p,
            top.unwrap_or_else(|| "-".into())
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranks_share_ties() {
        assert_eq!(ranks(&[3.0, 1.0, 3.0, 2.0]), vec![3.5, 1.0, 3.5, 2.0]);
    }

    #[test]
    fn columns_against_an_outcome() {
        let rows: Vec<serde_json::Value> = serde_json::from_str(
            r#"[{"encoder": "a", "edge": 0.1, "kp": 3, "success": 0.9},
                {"encoder": "b", "edge": 0.2, "kp": 1, "success": 0.7},
                {"encoder": "c", "edge": 0.3, "success": 0.4},
                {"encoder": "d", "edge": 0.4, "kp": 2, "success": 0.1}]"#,
        )
        .unwrap();
        let cols = associate_columns(&rows, "success").unwrap();
        let names: Vec<&str> = cols.iter().map(|c| c.score.as_str()).collect();
        assert_eq!(names, vec!["edge", "kp"]);
        assert!(cols[0].association.pearson.r < -0.99);
        assert_eq!(cols[1].encoders, vec!["a", "b", "d"], "c has no kp");
        assert!(markdown(&cols).contains("| edge | success | 4 |"));
        assert!(associate_columns(&rows, "nope").is_err());
    }

    #[test]
    fn an_outcome_only_one_encoder_reaches_names_it_without_an_infinite_influence() {
        let rows: Vec<serde_json::Value> = (0..6)
            .map(|i| serde_json::json!({"encoder": format!("e{i}"), "kp": i as f64 * 0.3 + (i % 2) as f64, "success": if i == 5 { 0.2 } else { 0.0 }}))
            .collect();
        let md = markdown(&associate_columns(&rows, "success").unwrap());
        assert!(md.contains("e5 (the rest fit exactly)"), "{md}");
        assert!(!md.contains("inf)"), "{md}");
    }

    #[test]
    fn perfect_and_constant() {
        let x = [1.0, 2.0, 3.0, 4.0];
        let c = pearson(&x, &[2.0, 4.0, 6.0, 8.0]);
        assert_eq!((c.r, c.p), (1.0, 0.0));
        assert!(pearson(&x, &[1.0; 4]).r.is_nan());
        assert!(pearson(&x[..2], &x[..2]).p.is_nan());
    }
}
