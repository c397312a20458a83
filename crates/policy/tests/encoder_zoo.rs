//! The encoder zoo: torchvision-layout ResNets and VGG-16, and timm / CLIP ViT-B/16s converted from
//! PyTorch by `tools/convert_encoder.py` embed images as PyTorch does (fixtures written by its
//! `--fixture` mode from patterned weights), a policy checkpoint's camera encoder extracts
//! into an encoder that embeds as the policy's own, and bad input is refused whole.

use manirep_nn::{Device, Tensor, TensorData, params};
use manirep_policy::DiffusionPolicy;
use manirep_policy::zoo::{self, Encoder, Origin};
use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The converted fixture of `stem`, decompressed into `dir`.
fn converted(stem: &str, dir: &Path) -> PathBuf {
    let packed =
        std::fs::read(fixtures().join(format!("encoders/{stem}.safetensors.zst"))).unwrap();
    let out = dir.join(format!("{stem}.safetensors"));
    std::fs::write(&out, zstd::decode_all(packed.as_slice()).unwrap()).unwrap();
    out
}

/// The converter's pattern images: 2 x 3 x 64 x 80, pixel ((7c + 13y + 29x + 31b) mod 256) / 255.
fn pattern_images() -> Vec<f32> {
    let mut v = Vec::new();
    for b in 0..2 {
        for c in 0..3 {
            for y in 0..64 {
                for x in 0..80 {
                    v.push(((7 * c + 13 * y + 29 * x + 31 * b) % 256) as f32 / 255.0);
                }
            }
        }
    }
    v
}

fn check_import(stem: &str, dim: usize) {
    let tmp = tempfile::tempdir().unwrap();
    let file = converted(stem, tmp.path());
    let zoo_dir = tmp.path().join("zoo");
    let device = Device::flex();
    let card = zoo::import(&file, &zoo_dir, stem, &device).unwrap();
    assert_eq!(card.embedding_dim, dim);
    let enc = Encoder::open(&zoo_dir.join(stem), &device).unwrap();
    let got = enc.embed(&pattern_images(), 2, 64, 80).unwrap();

    let want: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixtures().join(format!("encoders/{stem}.json"))).unwrap(),
    )
    .unwrap();
    let want: Vec<f32> = want["embedding"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    assert_eq!(got.len(), want.len());
    let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    eprintln!("{stem}: max |manirep - PyTorch| = {worst:.2e} (largest |value| {scale:.3})");
    assert!(
        worst <= 1e-4 * scale,
        "{stem}: max |manirep - PyTorch| = {worst} (scale {scale})"
    );
    // The two images differ, so a layout error cannot hide behind a constant embedding.
    let diff = (0..dim)
        .map(|i| (want[i] - want[dim + i]).abs())
        .fold(0.0f32, f32::max);
    assert!(
        diff > 100.0 * worst.max(1e-6),
        "{stem}: the fixture's two embeddings barely differ"
    );
}

#[test]
fn torchvision_resnet18_embeds_as_pytorch() {
    check_import("resnet18_torchvision", 512);
}

#[test]
fn r3m_resnet50_embeds_as_pytorch() {
    check_import("resnet50_r3m", 2048);
}

#[test]
fn torchvision_vgg16_embeds_as_pytorch() {
    check_import("vgg16_torchvision", 512);
}

#[test]
fn timm_vit_b16_embeds_as_pytorch() {
    check_import("vit_timm", 768);
}

#[test]
fn dinov2_vit_s14_with_layer_scale_and_resampled_positions_embeds_as_pytorch() {
    check_import("vit_dinov2", 384);
}

#[test]
fn clip_vit_b16_visual_tower_embeds_as_pytorch() {
    check_import("vit_clip", 512);
    // CLIP's own normalisation, not ImageNet's.
    let tmp = tempfile::tempdir().unwrap();
    let file = converted("vit_clip", tmp.path());
    let card = zoo::import(&file, &tmp.path().join("zoo"), "clip", &Device::flex()).unwrap();
    assert_eq!(
        card.preprocess.mean,
        [0.481_454_66, 0.457_827_5, 0.408_210_73]
    );
    assert_eq!(card.preprocess.resize, Some([224, 224]));
}

#[test]
fn imports_are_listed_and_refused_whole() {
    let tmp = tempfile::tempdir().unwrap();
    let file = converted("resnet18_torchvision", tmp.path());
    let zoo_dir = tmp.path().join("zoo");
    let device = Device::flex();
    let card = zoo::import(&file, &zoo_dir, "rn18", &device).unwrap();
    assert!(matches!(&card.origin, Origin::Import { source, .. } if source == "torchvision"));
    assert_eq!(card.id.len(), 16);
    let again = zoo::import(&file, &zoo_dir, "rn18", &device)
        .unwrap_err()
        .to_string();
    assert!(again.contains("already exists"), "{again}");

    // A converted file missing one BatchNorm tensor names it and leaves nothing behind.
    let bytes = std::fs::read(&file).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let kept: Vec<_> = st
        .tensors()
        .into_iter()
        .filter(|(k, _)| k != "layer3.1.bn2.running_var")
        .collect();
    let broken = tmp.path().join("broken.safetensors");
    std::fs::write(
        &broken,
        safetensors::tensor::serialize(kept, meta.metadata().clone()).unwrap(),
    )
    .unwrap();
    let err = zoo::import(&broken, &zoo_dir, "broken", &device)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no tensor 'layer3.1.bn2.running_var'"),
        "{err}"
    );
    assert!(!zoo_dir.join("broken").exists());

    let names: Vec<String> = zoo::list(&zoo_dir)
        .unwrap()
        .into_iter()
        .map(|c| c.name)
        .collect();
    assert_eq!(names, vec!["rn18"]);
    assert!(zoo::import(&file, &zoo_dir, "bad/name", &device).is_err());
}

#[test]
fn an_extracted_camera_embeds_as_the_policy_does() {
    let ckpt = fixtures().join("torch_checkpoint/step_00000000.json");
    let tmp = tempfile::tempdir().unwrap();
    let zoo_dir = tmp.path().join("zoo");
    let card = zoo::extract(&ckpt, Some("image_wrist"), false, &zoo_dir, "wrist").unwrap();
    assert!(
        matches!(&card.origin, Origin::Extract { camera, weights, .. } if camera == "image_wrist" && weights == "ema")
    );
    let err = zoo::extract(&ckpt, Some("nope"), false, &zoo_dir, "x")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no camera 'nope'") && err.contains("image_top"),
        "{err}"
    );

    let device = Device::flex();
    let enc = Encoder::open(&zoo_dir.join("wrist"), &device).unwrap();
    // 48 x 48 frames: the encoder takes the policy's 40 x 40 centre crop itself.
    let (b, full, crop) = (2, 48, 40);
    let frames: Vec<f32> = (0..b * 3 * full * full)
        .map(|i| ((i * 37) % 101) as f32 / 100.0)
        .collect();
    let got = enc.embed(&frames, b, full, full).unwrap();

    let policy = DiffusionPolicy::load(&ckpt, true, &device).unwrap();
    let mut cropped = Vec::new();
    for p in 0..b * 3 {
        for y in 4..4 + crop {
            let row = p * full * full + y * full + 4;
            cropped.extend_from_slice(&frames[row..row + crop]);
        }
    }
    let x = Tensor::<4>::from_data(TensorData::new(cropped, [b, 3, crop, crop]), &device);
    let want = params::to_vec(&policy.model.obs_encoder.camera(1).forward(x));
    assert_eq!(got, want);
}

#[test]
fn random_encoders_are_reproducible_by_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let zoo_dir = tmp.path().join("zoo");
    let config = manirep_nn::vision::EncoderConfig::cpu_small();
    let a = zoo::init_random(&config, Some([40, 40]), 3, &zoo_dir, "a").unwrap();
    let b = zoo::init_random(&config, Some([40, 40]), 3, &zoo_dir, "b").unwrap();
    let c = zoo::init_random(&config, Some([40, 40]), 4, &zoo_dir, "c").unwrap();
    assert_eq!(a.id, b.id, "same seed, same weights");
    assert_ne!(a.id, c.id);
    assert!(matches!(a.origin, Origin::Random { seed: 3 }));
    let enc = Encoder::open(&zoo_dir.join("a"), &Device::flex()).unwrap();
    assert_eq!(
        enc.embed(&vec![0.5; 3 * 48 * 48], 1, 48, 48).unwrap().len(),
        64
    );
    assert!(
        enc.embed(&vec![0.5; 3 * 32 * 32], 1, 32, 32)
            .unwrap_err()
            .to_string()
            .contains("40 x 40 crop")
    );
}
