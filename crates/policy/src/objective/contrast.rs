//! What the contrastive objectives share: InfoNCE at one temperature on pairs of projections,
//! its held-out score beside projections that tell nothing apart, and the retrieval picture.

use super::Truth;
use super::picture::rgb;
use manirep_data::Image;
use manirep_nn::decoders::info_nce;
use manirep_nn::{Tensor, params};

/// InfoNCE's temperature (SimCLR's and R3M's order of magnitude).
pub const TEMPERATURE: f64 = 0.1;

/// The training loss of positive pairs (row i of `a`, row i of `b`).
pub fn loss(a: Tensor<2>, b: Tensor<2>) -> Tensor<1> {
    info_nce(a, b, TEMPERATURE)
}

/// The held-out InfoNCE beside that of projections with every similarity equal (ln B).
pub fn held_out(a: &Tensor<2>, b: &Tensor<2>, truth: &Truth) -> (f64, f64) {
    let l: f32 = loss(a.clone(), b.clone()).into_scalar();
    (l as f64, (truth.batch.size as f64).ln())
}

/// For each of the first `count` windows, camera `c`'s frame `back` steps before the current
/// one of the window whose `b` projection is nearest its `a` projection: the retrieved
/// partner, which a working head draws from the same window.
pub fn retrieved(
    a: &Tensor<2>,
    b: &Tensor<2>,
    truth: &Truth,
    c: usize,
    back: usize,
    count: usize,
) -> Vec<Image> {
    let [h, w] = truth.hw();
    let n = truth.batch.size;
    let sim = params::to_vec(&a.clone().matmul(b.clone().transpose()));
    (0..count.min(n))
        .map(|i| {
            let row = &sim[i * n..(i + 1) * n];
            let best = (0..n)
                .max_by(|&x, &y| row[x].total_cmp(&row[y]))
                .unwrap_or(i);
            rgb(truth.frame(c, best, truth.to - 1 - back), h, w, |x| x)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use manirep_nn::{Device, TensorData};

    #[test]
    fn info_nce_of_orthogonal_pairs() {
        // Three orthonormal pairs: the positive's logit is 1 / T = 10, the negatives' 0, so
        // each row's cross-entropy is ln(e^10 + 2) - 10 in both directions.
        let device = Device::flex();
        let eye = |n: usize| {
            Tensor::<2>::from_data(
                TensorData::new(
                    (0..n * n)
                        .map(|i| if i % (n + 1) == 0 { 1.0f32 } else { 0.0 })
                        .collect(),
                    [n, n],
                ),
                &device,
            )
        };
        let got: f32 = info_nce(eye(3), eye(3), TEMPERATURE).into_scalar();
        let want = ((10f64).exp() + 2.0).ln() - 10.0;
        assert!((got as f64 - want).abs() < 1e-5, "{got} vs {want}");
        // Swapping two rows of one side makes those pairs negatives: the loss rises.
        let swapped = Tensor::<2>::from_data(
            TensorData::new(vec![0.0f32, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0], [3, 3]),
            &device,
        );
        let worse: f32 = info_nce(eye(3), swapped, TEMPERATURE).into_scalar();
        assert!(worse > 5.0, "{worse}");
    }
}
