//! How close a reconstruction is to its frame: pixel MSE, Sobel edges and SSIM, as seed 003's
//! reconstruction probes score them (§5.2: MSE and SSIM between the Sobel edge maps of the
//! original and the reconstructed scene).
//!
//! Each follows scikit-image's definition so that scores compare with theirs: `rgb2gray`'s
//! luminance weights, `filters.sobel` (the [1, 2, 1] / 4 smoothing times the [1, 0, -1]
//! difference per axis, the root mean square of the two responses, edges reflected), and
//! `metrics.structural_similarity`'s defaults (a 7 x 7 uniform window, K1 = 0.01, K2 = 0.03,
//! sample covariances, the mean over the pixels whose window lies inside the image).
//! Images are planar f32, (C, H, W) or one (H, W) plane, in [0, 1].

/// scikit-image's `rgb2gray` weights (ITU-R 709 luma).
const LUMA: [f32; 3] = [0.2125, 0.7154, 0.0721];

/// The luminance plane (H, W) of a planar RGB image (3, H, W).
pub fn gray(rgb: &[f32], h: usize, w: usize) -> Vec<f32> {
    assert_eq!(rgb.len(), 3 * h * w, "gray: expected a (3, {h}, {w}) image");
    let (r, rest) = rgb.split_at(h * w);
    let (g, b) = rest.split_at(h * w);
    (0..h * w)
        .map(|i| LUMA[0] * r[i] + LUMA[1] * g[i] + LUMA[2] * b[i])
        .collect()
}

/// Mean squared difference of two images of equal size.
pub fn mse(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "mse: images of different sizes");
    let sum: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| ((x - y) as f64).powi(2))
        .sum();
    sum / a.len().max(1) as f64
}

/// Index `i` (possibly outside 0..n) reflected about the edges, the edge pixel repeated
/// (scipy.ndimage's "reflect": d c b a | a b c d | d c b a).
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    let period = 2 * n;
    let m = i.rem_euclid(period);
    (if m < n { m } else { period - 1 - m }) as usize
}

/// The Sobel edge magnitude of a plane (H, W).
pub fn sobel(plane: &[f32], h: usize, w: usize) -> Vec<f32> {
    assert_eq!(plane.len(), h * w, "sobel: expected a ({h}, {w}) plane");
    let at = |y: isize, x: isize| plane[reflect(y, h) * w + reflect(x, w)] as f64;
    let mut out = vec![0.0f32; h * w];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let mut gy = 0.0; // difference along rows, smoothing along columns
            let mut gx = 0.0;
            for (d, s) in [(-1isize, 1.0), (0, 2.0), (1, 1.0)] {
                gy += s / 4.0 * (at(y - 1, x + d) - at(y + 1, x + d));
                gx += s / 4.0 * (at(y + d, x - 1) - at(y + d, x + 1));
            }
            out[(y as usize) * w + x as usize] = ((gx * gx + gy * gy) / 2.0).sqrt() as f32;
        }
    }
    out
}

/// The side of SSIM's window.
const WINDOW: usize = 7;

/// Sums over every WINDOW x WINDOW window lying inside the plane, (H - 6) x (W - 6) of them.
fn window_sums(v: &[f64], h: usize, w: usize) -> Vec<f64> {
    let (oh, ow) = (h + 1 - WINDOW, w + 1 - WINDOW);
    let mut rows = vec![0.0; h * ow]; // horizontal sums
    for y in 0..h {
        for x in 0..ow {
            rows[y * ow + x] = v[y * w + x..y * w + x + WINDOW].iter().sum();
        }
    }
    let mut out = vec![0.0; oh * ow];
    for y in 0..oh {
        for x in 0..ow {
            out[y * ow + x] = (0..WINDOW).map(|k| rows[(y + k) * ow + x]).sum();
        }
    }
    out
}

/// The structural similarity of two planes (H, W) whose values span `data_range`.
pub fn ssim(a: &[f32], b: &[f32], h: usize, w: usize, data_range: f64) -> f64 {
    assert_eq!(a.len(), h * w, "ssim: expected a ({h}, {w}) plane");
    assert_eq!(b.len(), h * w, "ssim: planes of different sizes");
    assert!(
        h >= WINDOW && w >= WINDOW,
        "ssim: a plane needs at least {WINDOW} x {WINDOW} pixels, got {h} x {w}"
    );
    let a: Vec<f64> = a.iter().map(|&v| v as f64).collect();
    let b: Vec<f64> = b.iter().map(|&v| v as f64).collect();
    let prod = |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(x, y)| x * y).collect::<Vec<_>>();
    let np = (WINDOW * WINDOW) as f64;
    let [sa, sb, saa, sbb, sab] = [
        window_sums(&a, h, w),
        window_sums(&b, h, w),
        window_sums(&prod(&a, &a), h, w),
        window_sums(&prod(&b, &b), h, w),
        window_sums(&prod(&a, &b), h, w),
    ];
    let c1 = (0.01 * data_range).powi(2);
    let c2 = (0.03 * data_range).powi(2);
    let cov_norm = np / (np - 1.0);
    let mut total = 0.0;
    for i in 0..sa.len() {
        let (ua, ub) = (sa[i] / np, sb[i] / np);
        let va = cov_norm * (saa[i] / np - ua * ua);
        let vb = cov_norm * (sbb[i] / np - ub * ub);
        let vab = cov_norm * (sab[i] / np - ua * ub);
        total +=
            (2.0 * ua * ub + c1) * (2.0 * vab + c2) / ((ua * ua + ub * ub + c1) * (va + vb + c2));
    }
    total / sa.len() as f64
}

/// The edge scores of a reconstruction against its frame, both planar RGB (3, H, W).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct EdgeScores {
    /// Pixel MSE of the RGB images.
    pub pixel_mse: f64,
    /// MSE of the Sobel edge maps of their luminance.
    pub edge_mse: f64,
    /// SSIM of the Sobel edge maps (data range 1: a unit step's edge response).
    pub edge_ssim: f64,
}

/// Score `recon` against `frame`.
pub fn edge_scores(frame: &[f32], recon: &[f32], h: usize, w: usize) -> EdgeScores {
    let ef = sobel(&gray(frame, h, w), h, w);
    let er = sobel(&gray(recon, h, w), h, w);
    EdgeScores {
        pixel_mse: mse(frame, recon),
        edge_mse: mse(&ef, &er),
        edge_ssim: ssim(&ef, &er, h, w, 1.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflect_repeats_the_edge() {
        let got: Vec<usize> = (-3..7).map(|i| reflect(i, 4)).collect();
        assert_eq!(got, vec![2, 1, 0, 0, 1, 2, 3, 3, 2, 1]);
    }

    #[test]
    fn identical_planes() {
        let p: Vec<f32> = (0..100).map(|i| (i % 7) as f32 / 7.0).collect();
        assert!((ssim(&p, &p, 10, 10, 1.0) - 1.0).abs() < 1e-12);
        assert!(sobel(&[0.5; 64], 8, 8).iter().all(|&v| v == 0.0));
    }
}
