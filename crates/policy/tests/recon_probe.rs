//! Reconstruction probes: from an embedding that says where a square is, the decoder draws
//! the frame better than the mean image does; from one that says nothing, it does not.

use manirep_data::store::{ArrayData, Episode, EpisodeStore, StoreWriter, Values};
use manirep_nn::Device;
use manirep_policy::embedding::embedding_key;
use manirep_policy::recon_probe::{ReconConfig, reconstruction_probe};

const SIDE: usize = 16;

fn store(dir: &std::path::Path) -> EpisodeStore {
    let path = dir.join("s.zarr");
    let mut w = StoreWriter::create(&path, Default::default()).unwrap();
    let (mut informative, mut blind) = (Vec::new(), Vec::new());
    for e in 0..8 {
        let t = 16;
        let mut img = Vec::new();
        for i in 0..t {
            let col = (i + 3 * e) % (SIDE - 4);
            let mut px = vec![10u8; SIDE * SIDE * 3];
            for y in 4..12 {
                for x in col..col + 4 {
                    px[(y * SIDE + x) * 3..(y * SIDE + x) * 3 + 3]
                        .copy_from_slice(&[250, 250, 250]);
                }
            }
            img.extend(px);
            informative.extend((0..SIDE - 4).map(|c| if c == col { 1.0f32 } else { 0.0 }));
            blind.extend((0..SIDE - 4).map(|c| ((c * 7 + i * 3 + e) % 5) as f32));
        }
        let ep = Episode::new()
            .with(
                "image_top",
                ArrayData::new(vec![t, SIDE, SIDE, 3], Values::U8(img)),
            )
            .with(
                "action",
                ArrayData::new(vec![t, 1], Values::F32(vec![0.0; t])),
            );
        w.append_episode(&ep).unwrap();
    }
    let n = informative.len() / (SIDE - 4);
    for (id, v) in [
        ("1111111111111111", informative),
        ("2222222222222222", blind),
    ] {
        w.add_array(
            &embedding_key(id, "image_top"),
            &ArrayData::new(vec![n, SIDE - 4], Values::F32(v)),
        )
        .unwrap();
    }
    drop(w);
    EpisodeStore::open(&path).unwrap()
}

#[test]
fn the_probe_draws_what_the_embedding_encodes() {
    let tmp = tempfile::tempdir().unwrap();
    let s = store(tmp.path());
    let cfg = ReconConfig {
        channels: 32,
        steps: 400,
        batch: 32,
        lr: 3e-3,
        scored: 32,
        ..Default::default()
    };
    let device = Device::flex();
    let (good, rows) =
        reconstruction_probe(&s, "1111111111111111", "top", 0.25, &cfg, &device).unwrap();
    let (blind, _) =
        reconstruction_probe(&s, "2222222222222222", "top", 0.25, &cfg, &device).unwrap();
    assert_eq!(rows.len(), 5);
    assert!(
        rows.iter()
            .all(|(_, r)| r.len() == 8 && r[0].height == SIDE && r[0].width == SIDE)
    );
    assert!(
        good.probe.pixel_mse < 0.5 * good.mean_image.pixel_mse,
        "informative: {:?} vs mean image {:?}",
        good.probe,
        good.mean_image
    );
    assert!(
        good.probe.edge_ssim > blind.probe.edge_ssim,
        "{:?} vs {:?}",
        good.probe,
        blind.probe
    );
    assert!(
        blind.probe.pixel_mse > 0.8 * blind.mean_image.pixel_mse,
        "blind: {:?}",
        blind.probe
    );
}

#[test]
fn an_imported_vgg16_adds_its_perceptual_loss() {
    let tmp = tempfile::tempdir().unwrap();
    let s = store(tmp.path());
    let packed = std::fs::read(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/encoders/vgg16_torchvision.safetensors.zst"),
    )
    .unwrap();
    let file = tmp.path().join("vgg.safetensors");
    std::fs::write(&file, zstd::decode_all(packed.as_slice()).unwrap()).unwrap();
    let device = Device::flex();
    let zoo = tmp.path().join("zoo");
    manirep_policy::zoo::import(&file, &zoo, "vgg", &device).unwrap();
    let cfg = |perceptual, w| ReconConfig {
        channels: 16,
        steps: 3,
        batch: 8,
        scored: 8,
        perceptual,
        perceptual_weight: w,
        ..Default::default()
    };
    let id = "1111111111111111";
    let plain = reconstruction_probe(&s, id, "top", 0.25, &cfg(None, 1.0), &device).unwrap();
    let with = cfg(Some(zoo.join("vgg")), 1e3);
    let (perceptual, _) = reconstruction_probe(&s, id, "top", 0.25, &with, &device).unwrap();
    // The same first steps, now with a large perceptual term on top of the pixel MSE.
    assert!(
        perceptual.train_loss > plain.0.train_loss,
        "{} vs {}",
        perceptual.train_loss,
        plain.0.train_loss
    );
    // A network that is not a VGG-16 is refused by name.
    manirep_policy::zoo::init_random(
        &manirep_nn::vision::EncoderConfig::cpu_small(),
        None,
        0,
        &zoo,
        "small",
    )
    .unwrap();
    let e = reconstruction_probe(
        &s,
        id,
        "top",
        0.25,
        &cfg(Some(zoo.join("small")), 1.0),
        &device,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("needs a VGG-16"), "{e}");
}
