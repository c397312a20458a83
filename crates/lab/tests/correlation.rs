//! Correlations, lines and influence against scipy / numpy
//! (`tools/make_diagnostics_fixtures.py` wrote the fixture).

use manirep_lab::correlation::{associate, influence};
use serde_json::Value;

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn close(got: f64, want: f64, tol: f64, what: &str) {
    assert!(
        (got - want).abs() <= tol * (1.0 + want.abs()),
        "{what}: got {got}, scipy {want}"
    );
}

fn cases() -> Vec<Value> {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/correlations.json"
    ))
    .unwrap();
    let v: Value = serde_json::from_str(&text).unwrap();
    v["value"].as_array().unwrap().clone()
}

#[test]
fn correlations_and_p_values_match_scipy() {
    for c in cases() {
        let name = c["name"].as_str().unwrap();
        let (x, y) = (floats(&c["x"]), floats(&c["y"]));
        let a = associate(&x, &y);
        for (got, key) in [(a.pearson, "pearson"), (a.spearman, "spearman")] {
            close(
                got.r,
                c[key]["r"].as_f64().unwrap(),
                1e-12,
                &format!("{name} {key} r"),
            );
            close(
                got.p,
                c[key]["p"].as_f64().unwrap(),
                1e-9,
                &format!("{name} {key} p"),
            );
        }
        let line = a.line.unwrap();
        close(
            line.slope,
            c["line"]["slope"].as_f64().unwrap(),
            1e-10,
            name,
        );
        close(
            line.intercept,
            c["line"]["intercept"].as_f64().unwrap(),
            1e-10,
            name,
        );
        let inf = a.influence.unwrap();
        for (i, p) in inf.iter().enumerate() {
            close(p.r_without, floats(&c["r_without"])[i], 1e-12, name);
            close(p.rho_without, floats(&c["rho_without"])[i], 1e-12, name);
            for j in 0..2 {
                close(
                    p.dfbeta[j],
                    floats(&c["dfbeta"][i])[j],
                    1e-9,
                    &format!("{name} dfbeta {i}"),
                );
                close(
                    p.dfbetas[j],
                    floats(&c["dfbetas"][i])[j],
                    1e-9,
                    &format!("{name} dfbetas {i}"),
                );
            }
        }
    }
}

#[test]
fn the_constructed_outlier_is_the_influential_point() {
    let c = cases()
        .into_iter()
        .find(|c| c["name"] == "constructed outlier")
        .unwrap();
    let (x, y) = (floats(&c["x"]), floats(&c["y"]));
    let inf = influence(&x, &y).unwrap();
    // The last point (y = 15 beside a y = x line) moves the line 20x more than any other.
    assert!(inf[5].is_influential(x.len()));
    let size = |i: usize| inf[i].dfbetas[0].abs().max(inf[i].dfbetas[1].abs());
    assert!((0..5).all(|i| 20.0 * size(i) < size(5)));
    // Without it the other five lie close to y = x.
    assert!(inf[5].r_without > 0.99 && inf[0].r_without < 0.95);
}

#[test]
fn nan_pairs_are_left_out() {
    let a = associate(&[1.0, 2.0, f64::NAN, 3.0], &[2.0, 4.0, 1.0, 7.0]);
    assert_eq!(a.pearson.n, 3);
    assert!(a.pearson.r > 0.9);
}
