//! Min-max normalisation to [-1, 1], fitted per dimension on the training set.

use serde::{Deserialize, Serialize};

/// Dimensions whose range is below this are treated as constant (mapped to 0).
const RANGE_EPS: f32 = 1e-4;

/// Per-dimension affine map `y = x * scale + offset` taking [min, max] to [-1, 1].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MinMax {
    /// Minimum seen per dimension.
    pub min: Vec<f32>,
    /// Maximum seen per dimension.
    pub max: Vec<f32>,
    /// Multiplier per dimension.
    pub scale: Vec<f32>,
    /// Offset per dimension.
    pub offset: Vec<f32>,
}

impl MinMax {
    /// Fit on `values`, a row-major (n, dim) buffer.
    pub fn fit(values: &[f32], dim: usize) -> Self {
        assert!(
            dim > 0 && values.len().is_multiple_of(dim),
            "values are not (n, {dim})"
        );
        let mut min = vec![f32::INFINITY; dim];
        let mut max = vec![f32::NEG_INFINITY; dim];
        for row in values.chunks_exact(dim) {
            for (j, &v) in row.iter().enumerate() {
                min[j] = min[j].min(v);
                max[j] = max[j].max(v);
            }
        }
        let (mut scale, mut offset) = (vec![0.0; dim], vec![0.0; dim]);
        for j in 0..dim {
            let range = max[j] - min[j];
            if range < RANGE_EPS {
                // A constant dimension: centre it instead of dividing by ~0.
                scale[j] = 1.0;
                offset[j] = -min[j];
            } else {
                scale[j] = 2.0 / range;
                offset[j] = -1.0 - scale[j] * min[j];
            }
        }
        Self {
            min,
            max,
            scale,
            offset,
        }
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    /// Normalise a row-major buffer in place.
    pub fn normalize(&self, values: &mut [f32]) {
        let d = self.dim();
        for (i, v) in values.iter_mut().enumerate() {
            *v = *v * self.scale[i % d] + self.offset[i % d];
        }
    }

    /// Undo [`normalize`](Self::normalize) in place.
    pub fn unnormalize(&self, values: &mut [f32]) {
        let d = self.dim();
        for (i, v) in values.iter_mut().enumerate() {
            *v = (*v - self.offset[i % d]) / self.scale[i % d];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_range_to_unit_interval_and_back() {
        let data = [0.0, 10.0, 5.0, 10.0, 10.0, 10.0];
        let n = MinMax::fit(&data, 2);
        let mut x = data.to_vec();
        n.normalize(&mut x);
        assert_eq!(&x[..], &[-1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        n.unnormalize(&mut x);
        for (a, b) in x.iter().zip(data) {
            assert!((a - b).abs() < 1e-5);
        }
    }
}
