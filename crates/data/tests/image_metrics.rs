//! Grey, Sobel and SSIM against scikit-image (`tools/make_diagnostics_fixtures.py`).

use manirep_data::image_metrics::{edge_scores, gray, sobel, ssim};
use serde_json::Value;

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

#[test]
fn metrics_match_scikit_image() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/image_metrics.json"
    ))
    .unwrap();
    let f: Value = serde_json::from_str::<Value>(&text).unwrap()["value"].clone();
    let (h, w) = (
        f["h"].as_u64().unwrap() as usize,
        f["w"].as_u64().unwrap() as usize,
    );
    let (frame, recon) = (floats(&f["frame"]), floats(&f["recon"]));

    let g = gray(&frame, h, w);
    let max_diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    };
    assert!(max_diff(&g, &floats(&f["gray_frame"])) < 1e-6, "rgb2gray");
    let e = sobel(&g, h, w);
    assert!(max_diff(&e, &floats(&f["sobel_frame"])) < 1e-6, "sobel");
    let got = ssim(&g, &gray(&recon, h, w), h, w, 1.0);
    assert!(
        (got - f["ssim_gray"].as_f64().unwrap()).abs() < 1e-5,
        "ssim {got}"
    );

    let s = edge_scores(&frame, &recon, h, w);
    for (got, key) in [
        (s.pixel_mse, "pixel_mse"),
        (s.edge_mse, "edge_mse"),
        (s.edge_ssim, "edge_ssim"),
    ] {
        let want = f[key].as_f64().unwrap();
        assert!(
            (got - want).abs() < 1e-5 * (1.0 + want.abs()),
            "{key}: {got} vs scikit-image {want}"
        );
    }
    assert!(
        s.edge_ssim < 0.95 && s.edge_ssim > 0.0,
        "the blurred copy loses edges: {}",
        s.edge_ssim
    );
}
