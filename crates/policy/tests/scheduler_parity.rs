//! The DDPM and DDIM schedulers against diffusers: `tools/make_scheduler_fixture.py` ran the
//! real diffusers schedulers (Diffusion Policy's configuration) on fixed noise and fixed model
//! outputs and stored every intermediate; we replay the same trajectories and compare to 1e-5.

use manirep_nn::{Device, Tensor, TensorData};
use manirep_policy::scheduler::{NoiseConfig, NoiseSchedule};
use safetensors::{Dtype, SafeTensors};

const TOL: f32 = 1e-5;

struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    fn load() -> Self {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/schedulers.safetensors"
        );
        Self {
            bytes: std::fs::read(path).expect("fixture present"),
        }
    }

    fn get(&self, key: &str) -> (Vec<usize>, Vec<f64>) {
        let st = SafeTensors::deserialize(&self.bytes).expect("valid safetensors");
        let v = st
            .tensor(key)
            .unwrap_or_else(|_| panic!("fixture has no '{key}'"));
        let data: Vec<f64> = match v.dtype() {
            Dtype::F32 => v
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            Dtype::I64 => v
                .data()
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            other => panic!("unexpected dtype {other:?}"),
        };
        (v.shape().to_vec(), data)
    }

    /// Entry `i` of a stacked (K, B, T, D) tensor.
    fn slice(&self, key: &str, i: usize, device: &Device) -> Tensor<3> {
        let (mut shape, data) = self.get(key);
        if shape.len() == 3 {
            shape.insert(0, 1);
        }
        let n = shape[1] * shape[2] * shape[3];
        let v: Vec<f32> = data[i * n..(i + 1) * n].iter().map(|&x| x as f32).collect();
        Tensor::from_data(TensorData::new(v, [shape[1], shape[2], shape[3]]), device)
    }
}

fn max_diff(a: &Tensor<3>, b: &Tensor<3>) -> f32 {
    (a.clone() - b.clone()).abs().max().into_scalar()
}

fn assert_close_vec(name: &str, ours: &[f32], theirs: &[f64]) {
    assert_eq!(ours.len(), theirs.len(), "{name}: length");
    for (i, (a, b)) in ours.iter().zip(theirs).enumerate() {
        assert!(
            (*a as f64 - b).abs() <= TOL as f64,
            "{name}[{i}]: ours {a}, diffusers {b}"
        );
    }
}

#[test]
fn betas_and_alphas_cumprod_match() {
    let f = Fixture::load();
    let s = NoiseSchedule::new(NoiseConfig::default());
    assert_close_vec("betas", &s.betas, &f.get("betas").1);
    assert_close_vec(
        "alphas_cumprod",
        &s.alphas_cumprod,
        &f.get("alphas_cumprod").1,
    );
}

#[test]
fn add_noise_matches() {
    let f = Fixture::load();
    let s = NoiseSchedule::new(NoiseConfig::default());
    let (_, clean) = f.get("add_noise_clean");
    let (_, noise) = f.get("add_noise_noise");
    let (_, out) = f.get("add_noise_out");
    let (_, ts) = f.get("add_noise_timesteps");
    let per = clean.len() / ts.len();
    for (k, &t) in ts.iter().enumerate() {
        let (ca, cn) = s.noise_coefficients(t as usize);
        for j in k * per..(k + 1) * per {
            let ours = ca * clean[j] as f32 + cn * noise[j] as f32;
            assert!(
                (ours as f64 - out[j]).abs() <= TOL as f64,
                "add_noise t={t} elem {j}: {ours} vs {}",
                out[j]
            );
        }
    }
}

#[test]
fn ddpm_trajectory_matches() {
    let f = Fixture::load();
    let d = Device::flex();
    let s = NoiseSchedule::new(NoiseConfig::default());
    let ts: Vec<usize> = f
        .get("ddpm_timesteps")
        .1
        .iter()
        .map(|&t| t as usize)
        .collect();
    assert_eq!(s.timesteps(100), ts, "inference timesteps");
    let mut x = f.slice("ddpm_samples", 0, &d);
    assert_eq!(max_diff(&x, &f.slice("ddpm_x_init", 0, &d)), 0.0);
    for (i, &t) in ts.iter().enumerate() {
        let eps = f.slice("ddpm_model_outputs", i, &d);
        let z = f.slice("ddpm_variance_noise", i, &d);
        let out = s.ddpm_step(eps, t, x, z, 100);
        let x0_err = max_diff(&out.pred_original, &f.slice("ddpm_pred_original", i, &d));
        let err = max_diff(&out.prev_sample, &f.slice("ddpm_samples", i + 1, &d));
        assert!(
            x0_err <= TOL,
            "DDPM step {i} (t = {t}): pred_original differs by {x0_err}"
        );
        assert!(
            err <= TOL,
            "DDPM step {i} (t = {t}): sample differs by {err}"
        );
        x = out.prev_sample;
    }
}

fn ddim_trajectory_matches(steps: usize) {
    let f = Fixture::load();
    let d = Device::flex();
    let s = NoiseSchedule::new(NoiseConfig::default());
    let p = format!("ddim{steps}");
    let ts: Vec<usize> = f
        .get(&format!("{p}_timesteps"))
        .1
        .iter()
        .map(|&t| t as usize)
        .collect();
    assert_eq!(s.timesteps(steps), ts, "DDIM-{steps} timesteps");
    let mut x = f.slice(&format!("{p}_samples"), 0, &d);
    for (i, &t) in ts.iter().enumerate() {
        let eps = f.slice(&format!("{p}_model_outputs"), i, &d);
        let out = s.ddim_step(eps, t, x, steps);
        let x0_err = max_diff(
            &out.pred_original,
            &f.slice(&format!("{p}_pred_original"), i, &d),
        );
        let err = max_diff(
            &out.prev_sample,
            &f.slice(&format!("{p}_samples"), i + 1, &d),
        );
        assert!(
            x0_err <= TOL,
            "DDIM-{steps} step {i} (t = {t}): pred_original differs by {x0_err}"
        );
        assert!(
            err <= TOL,
            "DDIM-{steps} step {i} (t = {t}): sample differs by {err}"
        );
        x = out.prev_sample;
    }
}

#[test]
fn ddim16_trajectory_matches() {
    ddim_trajectory_matches(16);
}

#[test]
fn ddim10_trajectory_matches() {
    ddim_trajectory_matches(10);
}
