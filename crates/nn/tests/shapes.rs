//! Shapes of every module, and parameter counts against the PyTorch model of
//! `tools/bench_torch.py` (its counts are in `tools/results/torch_*.json`): equal counts at
//! both presets mean the same layers with the same widths.

use manirep_nn::burn::module::Module;
use manirep_nn::burn::tensor::Distribution;
use manirep_nn::obs::ObsEncoder;
use manirep_nn::unet::{UnetConfig, sinusoidal_embedding};
use manirep_nn::vision::EncoderConfig;
use manirep_nn::{Device, Tensor};

fn images(n: usize, side: usize, d: &Device) -> Tensor<4> {
    Tensor::random([n, 3, side, side], Distribution::Uniform(0.0, 1.0), d)
}

#[test]
fn resnet18_reference_encoder_shapes() {
    let d = Device::flex();
    let enc = EncoderConfig::reference().init(&d);
    for side in [76, 84] {
        let (latent, fmap) = enc.forward_with_features(images(2, side, &d));
        assert_eq!(fmap.dims(), [2, 512, 3, 3], "feature map at {side}x{side}");
        assert_eq!(latent.dims(), [2, 64]);
    }
    let seed000 = EncoderConfig::seed000().init(&d);
    let (latent, fmap) = seed000.forward_with_features(images(1, 96, &d));
    assert_eq!(fmap.dims(), [1, 512, 3, 3]);
    assert_eq!(latent.dims(), [1, 256]);
}

#[test]
fn small_cnn_shapes() {
    let d = Device::flex();
    let enc = EncoderConfig::cpu_small().init(&d);
    let (latent, fmap) = enc.forward_with_features(images(3, 56, &d));
    assert_eq!(fmap.dims(), [3, 64, 7, 7]);
    assert_eq!(latent.dims(), [3, 64]);
    // The fine variant: 4x downsampling, same widths and parameters.
    let fine_cfg = EncoderConfig {
        trunk: manirep_nn::vision::TrunkKind::SmallCnnFine,
        ..EncoderConfig::cpu_small()
    };
    let fine = fine_cfg.init(&d);
    let (latent, fmap) = fine.forward_with_features(images(3, 40, &d));
    assert_eq!(fmap.dims(), [3, 64, 10, 10]);
    assert_eq!(latent.dims(), [3, 64]);
    assert_eq!(fine.num_params(), enc.num_params());
}

#[test]
fn obs_encoder_concatenates_cameras_and_state() {
    let d = Device::flex();
    let enc = ObsEncoder::new(&EncoderConfig::cpu_small(), 2, 5, &d);
    assert_eq!(enc.out_dim(), 2 * 64 + 5);
    let low = Tensor::<2>::zeros([4, 5], &d);
    let f = enc.forward(vec![images(4, 56, &d), images(4, 56, &d)], low);
    assert_eq!(f.dims(), [4, 133]);
}

#[test]
fn unet_keeps_the_action_shape() {
    let d = Device::flex();
    for (cfg, t) in [
        (UnetConfig::cpu_small(), 16),
        (
            UnetConfig {
                down_dims: vec![32, 64],
                ..UnetConfig::cpu_small()
            },
            8,
        ),
    ] {
        let net = cfg.init(3, 20, &d);
        let x = Tensor::<3>::zeros([2, t, 3], &d);
        let out = net.forward(
            x,
            Tensor::from_floats([0.0, 99.0], &d),
            Tensor::zeros([2, 20], &d),
        );
        assert_eq!(out.dims(), [2, t, 3]);
    }
}

#[test]
fn step_embedding_is_sin_then_cos() {
    let d = Device::flex();
    let e = sinusoidal_embedding(Tensor::from_floats([0.0, 2.0], &d), 8);
    assert_eq!(e.dims(), [2, 8]);
    let v = e
        .into_data()
        .convert::<f32>()
        .as_slice::<f32>()
        .unwrap()
        .to_vec();
    assert_eq!(&v[..8], &[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
    // freq_1 = exp(-ln(10000) / 3) for half = 4.
    let f1 = (-(10000f32).ln() / 3.0).exp();
    assert!((v[8 + 1] - (2.0 * f1).sin()).abs() < 1e-6);
    assert!((v[8 + 5] - (2.0 * f1).cos()).abs() < 1e-6);
}

#[test]
fn parameter_counts_match_pytorch() {
    let d = Device::flex();
    // cpu-small: obs feature per frame = 64 + 64 + 2, To = 2, action 2.
    let unet = UnetConfig::cpu_small().init(2, 2 * 130, &d);
    assert_eq!(unet.num_params(), 3_329_714);
    let enc = ObsEncoder::new(&EncoderConfig::cpu_small(), 2, 2, &d);
    assert_eq!(enc.num_params(), 134_208);
    // paper: two ResNet-18-GN encoders with spatial softmax.
    let enc = ObsEncoder::new(&EncoderConfig::reference(), 2, 9, &d);
    assert_eq!(enc.num_params(), 22_394_176);
}

#[test]
fn paper_unet_parameter_count_matches_pytorch() {
    let d = Device::flex();
    // obs feature per frame = 64 + 64 + 9, To = 2, action 10.
    let unet = UnetConfig::paper().init(10, 2 * 137, &d);
    assert_eq!(unet.num_params(), 255_612_042);
}
