//! Helpers shared by this crate's integration tests: tensors to and from host vectors,
//! deterministic numbers that do not depend on the global tensor RNG (which parallel tests
//! share), and a relative-tolerance comparison.
#![allow(dead_code)] // each test file uses its own subset

use manirep_nn::{Device, Tensor, TensorData};

/// Host copy of a tensor's values.
pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .as_slice::<f32>()
        .unwrap()
        .to_vec()
}

/// A tensor from host values.
pub fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D], d: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), d)
}

/// SplitMix64: uniform numbers in [0, 1).
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    }
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.next()
    }
    pub fn normal(&mut self) -> f32 {
        let (u, v) = (self.next().max(1e-7), self.next());
        (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
    }
}

/// `n` numbers uniform in [offset - scale, offset + scale).
pub fn numbers(n: usize, seed: u64, scale: f32, offset: f32) -> Vec<f32> {
    let mut rng = Rng(seed);
    (0..n)
        .map(|_| (rng.next() * 2.0 - 1.0) * scale + offset)
        .collect()
}

/// Element-wise `|a - b| <= tol * (1 + |b|)`, naming the first index that fails.
pub fn close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "{what}[{i}]: {x} vs {y}"
        );
    }
}
