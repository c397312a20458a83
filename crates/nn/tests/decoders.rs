//! Seed 000's decoders: output shapes, parameter counts pinned by formula, the loss helpers
//! against naive formulas and hand-derived gradients, and each decoder overfitting a fixed
//! batch of four samples under a small Adam loop written here over `manirep_nn::params`.

use manirep_nn::burn::module::Module;
use manirep_nn::burn::tensor::{Distribution, Gradients};
use manirep_nn::decoders::{
    KeypointDecoderConfig, MapDecoderConfig, UncertaintyWeights, UpsampleKind, bce_with_logits,
    group_count, masked_mse, mse,
};
use manirep_nn::params;
use manirep_nn::{Device, Tensor};
use std::collections::HashMap;

mod common;
use common::{Rng, tensor, values};

fn scalar(t: Tensor<1>) -> f32 {
    t.into_scalar::<f32>()
}

// ---------------------------------------------------------------------------------------------
// Shapes and parameter counts
// ---------------------------------------------------------------------------------------------

#[test]
fn map_decoder_output_shapes() {
    let d = Device::flex();
    let small = |stages, grid| MapDecoderConfig {
        latent: 16,
        channels: 32,
        stages,
        min_channels: 16,
        grid,
        upsample: UpsampleKind::Bilinear,
        group_norm: true,
    };
    // (config, out channels, batch, target)
    let cases = [
        (small(3, [2, 2]), 3, 2, [40, 40]),
        (small(3, [2, 2]), 2, 3, [16, 16]), // the native size: no resize
        (small(4, [3, 4]), 1, 2, [76, 100]),
        (small(2, [3, 2]), 3, 1, [7, 5]), // downsampling to an odd size
        (
            MapDecoderConfig {
                upsample: UpsampleKind::Nearest,
                group_norm: true,
                ..small(3, [2, 3])
            },
            2,
            2,
            [30, 41],
        ),
    ];
    for (cfg, out, b, hw) in cases {
        let dec = cfg.init(out, &d);
        let z = Tensor::<2>::random([b, cfg.latent], Distribution::Normal(0.0, 1.0), &d);
        let y = dec.forward(z, hw);
        assert_eq!(y.dims(), [b, out, hw[0], hw[1]], "{cfg:?} -> {hw:?}");
        assert_eq!(dec.head_hw(hw), cfg.head_hw(hw));
        let finite = values(y).iter().all(|v| v.is_finite());
        assert!(finite, "non-finite output for {cfg:?}");
    }
    // Three doublings of 2 x 3, stopped at the target: no stage runs above it, and a target
    // beyond the stages' reach is met by the final resize.
    assert_eq!(small(3, [2, 3]).head_hw([100, 100]), [16, 24]);
    assert_eq!(small(3, [2, 3]).head_hw([12, 20]), [12, 20]);
    assert_eq!(small(3, [5, 5]).head_hw([40, 40]), [40, 40]);
}

#[test]
fn stages_reach_the_target_by_doublings() {
    use manirep_nn::decoders::stages_to;
    // cpu-small at a 40 x 40 crop: 5 -> 10 -> 20 -> 40.
    assert_eq!(stages_to([5, 5], [40, 40]), 3);
    // ResNet-18 at 84 x 84: 3 -> 6 -> 12 -> 24 -> 48 -> 84 (capped from 96).
    assert_eq!(stages_to([3, 3], [84, 84]), 5);
    assert_eq!(MapDecoderConfig::paper([3, 3]).head_hw([84, 84]), [84, 84]);
    // The larger axis decides; a grid that covers the target needs none.
    assert_eq!(stages_to([2, 4], [16, 17]), 3);
    assert_eq!(stages_to([8, 8], [8, 8]), 0);
}

#[test]
fn paper_decoder_maps_84_from_a_3x3_grid() {
    let d = Device::flex();
    // ResNet-18 turns 84x84 into 3x3 (ceil(84 / 32)); the last stage lands on 84x84.
    let cfg = MapDecoderConfig::paper([3, 3]);
    assert_eq!(cfg.head_hw([84, 84]), [84, 84]);
    assert_eq!(cfg.stage_channels(), vec![256, 128, 64, 32, 16]);
    let z = Tensor::<2>::random([1, 256], Distribution::Normal(0.0, 1.0), &d);
    for (out, hw) in [(3, [84, 84]), (2, [84, 84]), (1, [76, 76])] {
        let y = cfg.init(out, &d).forward(z.clone(), hw);
        assert_eq!(y.dims(), [1, out, hw[0], hw[1]]);
    }
    let k = KeypointDecoderConfig::paper().init(&d);
    assert_eq!(
        k.forward(Tensor::zeros([5, 256], &d)).dims(),
        [5, 4, 2],
        "keypoints are (B, 4, 2)"
    );
}

#[test]
fn group_counts() {
    for (c, g) in [
        (512, 8),
        (16, 8),
        (24, 8),
        (12, 6),
        (8, 4),
        (4, 2),
        (2, 1),
        (1, 1),
    ] {
        assert_eq!(group_count(c), g, "{c} channels");
    }
    // The small presets' widths all divide.
    let cfg = MapDecoderConfig::cpu_small([2, 2]);
    assert_eq!(cfg.stage_channels(), vec![32, 16, 16, 16, 16]);
}

/// Parameters of a MapDecoder by formula: linear (bias), then per stage conv 3x3 (bias) and
/// GroupNorm (affine), then the conv 3x3 head (bias).
fn map_decoder_params(cfg: &MapDecoderConfig, out: usize) -> usize {
    let [gh, gw] = cfg.grid;
    let conv = |cin: usize, cout: usize| cin * cout * 9 + cout;
    let mut n = cfg.latent * gh * gw * cfg.channels + gh * gw * cfg.channels;
    let mut cin = cfg.channels;
    for i in 0..cfg.stages {
        let cout = (cfg.channels >> (i + 1)).max(cfg.min_channels);
        n += conv(cin, cout) + 2 * cout;
        cin = cout;
    }
    n + conv(cin, out)
}

#[test]
fn paper_decoder_parameter_counts() {
    let d = Device::flex();
    let cfg = MapDecoderConfig::paper([3, 3]);
    for (out, pinned) in [(3, 2_757_507), (2, 2_757_362), (1, 2_757_217)] {
        let dec = cfg.init(out, &d);
        assert_eq!(
            map_decoder_params(&cfg, out),
            pinned,
            "formula, {out} channels"
        );
        assert_eq!(dec.num_params(), pinned, "module, {out} channels");
        assert_eq!(params::count(&dec), pinned);
    }
    // cpu-small on a 2x2 grid, and an odd configuration whose widths hit the floor early.
    for cfg in [
        MapDecoderConfig::cpu_small([2, 2]),
        MapDecoderConfig {
            latent: 10,
            channels: 48,
            stages: 4,
            min_channels: 8,
            grid: [3, 2],
            upsample: UpsampleKind::Nearest,
            group_norm: true,
        },
    ] {
        assert_eq!(
            cfg.init(2, &d).num_params(),
            map_decoder_params(&cfg, 2),
            "{cfg:?}"
        );
    }
    // Keypoint MLP: 256*128+128 + 128*64+64 + 64*8+8.
    let k = KeypointDecoderConfig::paper().init(&d);
    assert_eq!(k.num_params(), 41_672);
    assert_eq!(
        KeypointDecoderConfig {
            latent: 16,
            hidden: [20, 10]
        }
        .init(&d)
        .num_params(),
        16 * 20 + 20 + 20 * 10 + 10 + 10 * 8 + 8
    );
}

// ---------------------------------------------------------------------------------------------
// Losses
// ---------------------------------------------------------------------------------------------

#[test]
fn mse_is_the_mean_square() {
    let d = Device::flex();
    let p = tensor(vec![1.0, 2.0, 3.0, 4.0], [2, 2], &d);
    let t = tensor(vec![0.0, 2.0, 5.0, 3.0], [2, 2], &d);
    assert!((scalar(mse(p, t)) - (1.0 + 0.0 + 4.0 + 1.0) / 4.0).abs() < 1e-6);
}

#[test]
fn masked_mse_ignores_masked_entries() {
    let d = Device::flex().autodiff();
    // B = 2, K = 4, C = 2; the invalid keypoints hold garbage, NaN included.
    let mut pred = vec![0.0f32; 16];
    let mut target = vec![0.0f32; 16];
    let mask = vec![1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let mut rng = Rng(7);
    let mut sum = 0.0f64;
    for i in 0..16 {
        let valid = mask[i / 2] > 0.5;
        pred[i] = if valid { rng.range(-1.0, 1.0) } else { 1e6 };
        target[i] = if valid {
            rng.range(-1.0, 1.0)
        } else {
            f32::NAN
        };
        if valid {
            sum += ((pred[i] - target[i]) as f64).powi(2);
        }
    }
    let expected = sum / (3.0 * 2.0);
    let p = tensor(pred.clone(), [2, 4, 2], &d).require_grad();
    let loss = masked_mse(
        p.clone(),
        tensor(target.clone(), [2, 4, 2], &d),
        tensor(mask.clone(), [2, 4], &d),
    );
    let got = scalar(loss.clone());
    assert!((got as f64 - expected).abs() < 1e-5, "{got} vs {expected}");
    let g = values(p.grad(&loss.backward()).unwrap());
    for i in 0..16 {
        let want = if mask[i / 2] > 0.5 {
            2.0 * (pred[i] - target[i]) / 6.0
        } else {
            0.0
        };
        assert!((g[i] - want).abs() < 1e-5, "grad {i}: {} vs {want}", g[i]);
    }

    // No valid entry: 0, not NaN, with a zero gradient.
    let p = tensor(vec![3.0; 16], [2, 4, 2], &d).require_grad();
    let loss = masked_mse(
        p.clone(),
        tensor(vec![-1.0; 16], [2, 4, 2], &d),
        Tensor::zeros([2, 4], &d),
    );
    assert_eq!(scalar(loss.clone()), 0.0);
    let g = values(p.grad(&loss.backward()).unwrap());
    assert!(g.iter().all(|&v| v == 0.0), "{g:?}");

    // All valid: plain MSE.
    let a = Tensor::<3>::random([3, 4, 2], Distribution::Normal(0.0, 1.0), &d);
    let b = Tensor::<3>::random([3, 4, 2], Distribution::Normal(0.0, 1.0), &d);
    let all = masked_mse(a.clone(), b.clone(), Tensor::ones([3, 4], &d));
    assert!((scalar(all) - scalar(mse(a, b))).abs() < 1e-6);
}

#[test]
fn bce_with_logits_matches_the_naive_formula_and_stays_finite() {
    let d = Device::flex().autodiff();
    let mut rng = Rng(11);
    let n = 64;
    let x: Vec<f32> = (0..n).map(|_| rng.range(-8.0, 8.0)).collect();
    // Binary targets and soft ones.
    let t: Vec<f32> = (0..n)
        .map(|i| {
            if i % 3 == 0 {
                rng.next()
            } else {
                (rng.next() > 0.5) as u8 as f32
            }
        })
        .collect();
    let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
    let naive: f64 = x
        .iter()
        .zip(&t)
        .map(|(&x, &t)| {
            let s = sig(x as f64);
            -(t as f64 * s.ln() + (1.0 - t as f64) * (1.0 - s).ln())
        })
        .sum::<f64>()
        / n as f64;
    let xt = tensor(x.clone(), [8, 8], &d).require_grad();
    let loss = bce_with_logits(xt.clone(), tensor(t.clone(), [8, 8], &d));
    let got = scalar(loss.clone()) as f64;
    assert!((got - naive).abs() < 1e-5, "{got} vs {naive}");
    // d/dx = (sigmoid(x) - t) / n.
    let g = values(xt.grad(&loss.backward()).unwrap());
    for i in 0..n {
        let want = (sig(x[i] as f64) - t[i] as f64) / n as f64;
        assert!((g[i] as f64 - want).abs() < 1e-6, "grad {i}");
    }

    // Logits of +-100: finite, and the right values (0 when confident and right, 100 when
    // confident and wrong); the naive formula would take ln(0) here.
    let x = tensor(vec![100.0, 100.0, -100.0, -100.0], [4], &d).require_grad();
    let loss = bce_with_logits(x.clone(), tensor(vec![1.0, 0.0, 0.0, 1.0], [4], &d));
    let v = scalar(loss.clone());
    assert!(v.is_finite() && (v - 50.0).abs() < 1e-3, "{v}");
    let g = values(x.grad(&loss.backward()).unwrap());
    assert!(g.iter().all(|v| v.is_finite()), "{g:?}");
    assert!((g[1] - 0.25).abs() < 1e-6 && (g[3] + 0.25).abs() < 1e-6);
}

#[test]
fn uncertainty_weights_value_and_gradient() {
    let d = Device::flex().autodiff();
    let s = [0.5f32, -0.3, 1.2];
    let l = [2.0f32, 0.7, 3.0];
    let w = UncertaintyWeights::new(3, &d);
    assert_eq!(values(w.weights()), vec![1.0, 1.0, 1.0]);
    // Replacements are plain (inner) tensors; `replace` restores the autodiff association.
    let w = params::replace(w, |_, _| params::from_vec(s.to_vec(), &Device::flex()));
    let losses: Vec<Tensor<1>> = l
        .iter()
        .map(|&v| Tensor::<1>::from_floats([v], &d).require_grad())
        .collect();
    let total = w.combine(losses.clone());
    let want: f32 = s.iter().zip(&l).map(|(s, l)| (-s).exp() * l + s).sum();
    assert!((scalar(total.clone()) - want).abs() < 1e-5);
    let grads = total.backward();
    let gs = params::collect_grads(&w, &grads);
    assert_eq!(gs.len(), 1);
    let gs = params::to_vec(&gs[0].value);
    for i in 0..3 {
        let want = 1.0 - (-s[i]).exp() * l[i];
        assert!(
            (gs[i] - want).abs() < 1e-5,
            "dL/ds_{i}: {} vs {want}",
            gs[i]
        );
        let gl = values(losses[i].grad(&grads).unwrap())[0];
        assert!((gl - (-s[i]).exp()).abs() < 1e-5, "dL/dL_{i}");
    }
}

// ---------------------------------------------------------------------------------------------
// Overfitting a fixed batch
// ---------------------------------------------------------------------------------------------

/// Plain Adam (no weight decay) over every float parameter.
struct Adam {
    lr: f32,
    t: i32,
    m: HashMap<String, Tensor<1>>,
    v: HashMap<String, Tensor<1>>,
}

impl Adam {
    fn new(lr: f32) -> Self {
        Self {
            lr,
            t: 0,
            m: HashMap::new(),
            v: HashMap::new(),
        }
    }

    fn step<M: Module>(&mut self, module: M, grads: &Gradients) -> M {
        let mut g: HashMap<String, Tensor<1>> = params::collect_grads(&module, grads)
            .into_iter()
            .map(|n| (n.path, n.value))
            .collect();
        self.t += 1;
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        let bc1 = 1.0 - b1.powi(self.t);
        let bc2 = 1.0 - b2.powi(self.t);
        let (lr, m, v) = (self.lr, &mut self.m, &mut self.v);
        params::replace(module, |path, p| {
            let Some(g) = g.remove(path) else {
                return p;
            };
            let mi = match m.remove(path) {
                Some(x) => x.mul_scalar(b1) + g.clone().mul_scalar(1.0 - b1),
                None => g.clone().mul_scalar(1.0 - b1),
            };
            let g2 = g.powi_scalar(2).mul_scalar(1.0 - b2);
            let vi = match v.remove(path) {
                Some(x) => x.mul_scalar(b2) + g2,
                None => g2,
            };
            let denom = vi.clone().div_scalar(bc2).sqrt().add_scalar(eps);
            let new = p - (mi.clone().div_scalar(bc1) / denom).mul_scalar(lr);
            m.insert(path.to_string(), mi);
            v.insert(path.to_string(), vi);
            new
        })
    }
}

/// Train `model` on `loss` for `steps` Adam steps with a cosine decay of the learning rate
/// from `lr` to 0 (without it, Adam's late loss spikes make the final value noisy); returns
/// (initial loss, loss after the last step).
fn fit<M: Module>(
    mut model: M,
    steps: usize,
    lr: f32,
    loss: impl Fn(&M) -> Tensor<1>,
) -> (f32, f32) {
    let mut adam = Adam::new(lr);
    let mut first = None;
    for step in 0..steps {
        let progress = step as f32 / steps as f32;
        adam.lr = lr * 0.5 * (1.0 + (std::f32::consts::PI * progress).cos());
        let l = loss(&model);
        first.get_or_insert(scalar(l.clone()));
        let grads = l.backward();
        model = adam.step(model, &grads);
    }
    (first.unwrap(), scalar(loss(&model)))
}

const BATCH: usize = 4;
const LATENT: usize = 16;

fn latents(seed: u64, d: &Device) -> Tensor<2> {
    let mut rng = Rng(seed);
    let v = (0..BATCH * LATENT).map(|_| rng.normal()).collect();
    tensor(v, [BATCH, LATENT], d)
}

fn small_cfg(stages: usize, grid: [usize; 2]) -> MapDecoderConfig {
    MapDecoderConfig {
        latent: LATENT,
        channels: 32,
        stages,
        min_channels: 16,
        grid,
        upsample: UpsampleKind::default(),
        group_norm: true,
    }
}

/// Coordinates in [-1, 1] of pixel (i, j) on an h x w grid.
fn coords(i: usize, j: usize, h: usize, w: usize) -> (f32, f32) {
    (
        2.0 * (j as f32 + 0.5) / w as f32 - 1.0,
        2.0 * (i as f32 + 0.5) / h as f32 - 1.0,
    )
}

/// Each overfit test asks for a final loss under 10% of the initial one; over repeated runs
/// (random initialisations) the final/initial ratios seen were about 0.004 (image), 0.001
/// (flow), 0.005 (mask, BCE) and 1e-12 (keypoints), so the bound leaves a wide margin while a
/// broken gradient path (the loss barely moving) still fails it.
const STEPS: usize = 300;

#[test]
fn image_decoder_overfits() {
    let d = Device::flex().autodiff();
    // 3 stages: 16x16 native, upsampled to 20x20.
    let (h, w) = (20, 20);
    let mut rng = Rng(1);
    let mut target = Vec::with_capacity(BATCH * 3 * h * w);
    for _ in 0..BATCH * 3 {
        let (fx, fy) = (rng.range(0.5, 2.0), rng.range(0.5, 2.0));
        let (px, py, a) = (
            rng.range(0.0, 6.3),
            rng.range(0.0, 6.3),
            rng.range(0.4, 0.9),
        );
        for i in 0..h {
            for j in 0..w {
                let (x, y) = coords(i, j, h, w);
                target.push(a * (fx * x * 3.0 + px).sin() * (fy * y * 3.0 + py).cos());
            }
        }
    }
    let target = tensor(target, [BATCH, 3, h, w], &d);
    let z = latents(2, &d);
    let dec = small_cfg(3, [2, 2]).init(3, &d);
    let (first, last) = fit(dec, STEPS, 3e-3, |m| {
        mse(m.forward(z.clone(), [h, w]), target.clone())
    });
    assert!(last < 0.1 * first, "image mse {first} -> {last}");
}

#[test]
fn mask_decoder_overfits_with_bce() {
    let d = Device::flex().autodiff();
    // 3 stages: 16x16 native, resized down to 14x14.
    let (h, w) = (14, 14);
    let mut rng = Rng(3);
    let mut target = Vec::with_capacity(BATCH * h * w);
    for _ in 0..BATCH {
        let blobs: Vec<(f32, f32, f32)> = (0..2)
            .map(|_| {
                (
                    rng.range(-0.6, 0.6),
                    rng.range(-0.6, 0.6),
                    rng.range(0.2, 0.45),
                )
            })
            .collect();
        for i in 0..h {
            for j in 0..w {
                let (x, y) = coords(i, j, h, w);
                let inside = blobs
                    .iter()
                    .any(|&(cx, cy, r)| (x - cx).powi(2) + (y - cy).powi(2) < r * r);
                target.push(inside as u8 as f32);
            }
        }
    }
    let target = tensor(target, [BATCH, 1, h, w], &d);
    let z = latents(4, &d);
    // Bilinear stages here, the default (nearest) in the other tests.
    let cfg = MapDecoderConfig {
        upsample: UpsampleKind::Bilinear,
        group_norm: true,
        ..small_cfg(3, [2, 2])
    };
    let dec = cfg.init(1, &d);
    let (first, last) = fit(dec, STEPS, 1e-2, |m| {
        bce_with_logits(m.forward(z.clone(), [h, w]), target.clone())
    });
    assert!(last < 0.1 * first, "mask bce {first} -> {last}");
}

#[test]
fn flow_decoder_overfits() {
    let d = Device::flex().autodiff();
    // 3 stages on a non-square 3x2 grid: 24x16 native, resized to 21x14.
    let (h, w) = (21, 14);
    let mut rng = Rng(5);
    let mut target = vec![0.0f32; BATCH * 2 * h * w];
    for b in 0..BATCH {
        // Translation + rotation + divergence, in pixels-ish units.
        let (tx, ty) = (rng.range(-2.0, 2.0), rng.range(-2.0, 2.0));
        let (rot, div) = (rng.range(-2.0, 2.0), rng.range(-1.0, 1.0));
        for i in 0..h {
            for j in 0..w {
                let (x, y) = coords(i, j, h, w);
                let base = b * 2 * h * w + i * w + j;
                target[base] = tx + div * x - rot * y;
                target[base + h * w] = ty + rot * x + div * y;
            }
        }
    }
    let target = tensor(target, [BATCH, 2, h, w], &d);
    let z = latents(6, &d);
    let dec = small_cfg(3, [3, 2]).init(2, &d);
    let (first, last) = fit(dec, STEPS, 3e-3, |m| {
        mse(m.forward(z.clone(), [h, w]), target.clone())
    });
    assert!(last < 0.1 * first, "flow mse {first} -> {last}");
}

#[test]
fn keypoint_decoder_overfits() {
    let d = Device::flex().autodiff();
    let mut rng = Rng(8);
    let target: Vec<f32> = (0..BATCH * 8).map(|_| rng.range(-1.0, 1.0)).collect();
    let target = tensor(target, [BATCH, 4, 2], &d);
    let z = latents(9, &d);
    let dec = KeypointDecoderConfig {
        latent: LATENT,
        hidden: [128, 64],
    }
    .init(&d);
    let (first, last) = fit(dec, STEPS, 3e-3, |m| {
        mse(m.forward(z.clone()), target.clone())
    });
    assert!(last < 0.1 * first, "keypoint mse {first} -> {last}");
}
