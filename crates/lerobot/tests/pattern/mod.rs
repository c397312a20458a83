//! The weights of the policy fixtures (tools/lerobot_policy_fixture.py,
//! tools/diffusion_policy_fixture.py): the scripts saved the tensors' names and shapes
//! (`model.keys.json`) instead of 45 MB of ResNet-18, and their `fill` is reproduced here bit
//! for bit, so that a test can write the `model.safetensors` they saved.
#![allow(dead_code)] // each test file uses its own subset

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Value i of tensor k (in sorted-name order): offset + scale * v, v in [-1, 1] from integer
/// arithmetic, as the script's `pattern`.
fn pattern(n: usize, k: usize, scale: f64, offset: f64) -> Vec<f32> {
    (0..n as i64)
        .map(|i| {
            let v = ((i * 7919 + k as i64 * 104729) % 23 - 11) as f64 / 11.0;
            (offset + scale * v) as f32
        })
        .collect()
}

/// The script's `fill`: kernels and Linear weights scaled by their fan-in, 1-D weights (norm
/// gains) about 0.5, biases small.
fn fill(keys: &BTreeMap<String, Vec<usize>>) -> BTreeMap<String, (Vec<usize>, Vec<f32>)> {
    keys.iter()
        .enumerate()
        .map(|(k, (name, shape))| {
            let n = shape.iter().product();
            let v = if shape.len() >= 2 {
                let fan_in: usize = shape[1..].iter().product();
                pattern(n, k, (3.0 / fan_in as f64).sqrt(), 0.0)
            } else if name.ends_with(".weight") {
                pattern(n, k, 0.2, 0.5)
            } else {
                pattern(n, k, 0.1, 0.0)
            };
            (name.clone(), (shape.clone(), v))
        })
        .collect()
}

/// The fixture `name` as lerobot saved it: a copy in `into` with its `model.safetensors`.
pub fn saved_policy(name: &str, into: &Path) -> PathBuf {
    let src = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../lerobot/tests/fixtures")
        .join(name);
    let dir = into.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(&src).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, dir.join(path.file_name().unwrap())).unwrap();
    }
    let keys: BTreeMap<String, Vec<usize>> =
        serde_json::from_str(&std::fs::read_to_string(src.join("model.keys.json")).unwrap())
            .unwrap();
    let mut tensors = fill(&keys);
    // The tensors the pattern does not fill (normalisers, buffers), where a fixture has them.
    let buffers = dir.join("model.buffers.safetensors");
    if buffers.exists() {
        tensors.extend(manirep_policy::checkpoint::read_safetensors(&buffers).unwrap());
        std::fs::remove_file(&buffers).unwrap();
    }
    let bytes = manirep_policy::checkpoint::to_safetensors(&tensors).unwrap();
    std::fs::write(dir.join("model.safetensors"), bytes).unwrap();
    dir
}
