//! Seed 001's fine-tuning end to end on a small constructed store: the labels, a run that
//! stops and resumes into the same encoder as an uninterrupted one, the frozen units that do
//! not move, and the encoder's card.

use manirep_data::annotate::annotate_tfd;
use manirep_data::store::{ArrayData, Episode, StoreWriter, Values};
use manirep_nn::Device;
use manirep_nn::vision::EncoderConfig;
use manirep_policy::checkpoint::read_safetensors;
use manirep_policy::finetune::{FinetuneConfig, Run, finetune};
use manirep_policy::zoo::{self, Origin};
use serde_json::json;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

const SIDE: usize = 16;
const FRAMES: usize = 30;

/// An agent square (id 4) that walks right into a block (id 3), touching it from frame
/// `10 + e` on: one contact transition per episode.
fn store(dir: &Path) -> PathBuf {
    let path = dir.join("s.zarr");
    let info = json!({"task_info": {
        "ids": [[3, "block"], [4, "agent"]], "active_ids": [3],
        "cameras": {"top": {"width": SIDE, "height": SIDE}},
    }});
    let attrs = info.as_object().unwrap().clone();
    let mut w = StoreWriter::create(&path, attrs).unwrap();
    w.set_sync(false);
    for e in 0..6 {
        let touch = 10 + e;
        let (mut ids, mut img, mut contact) = (Vec::new(), Vec::new(), Vec::new());
        for t in 0..FRAMES {
            let x = (t.min(touch) * 8 / touch).min(8);
            for i in 0..SIDE {
                for j in 0..SIDE {
                    let id = if (6..10).contains(&i) && (x..x + 3).contains(&j) {
                        4
                    } else if (5..11).contains(&i) && (11..15).contains(&j) {
                        3
                    } else {
                        0
                    };
                    ids.push(id);
                    img.extend([id * 60, 255 - id * 50, (i * 9 + j * 5) as u8]);
                }
            }
            contact.push(if t >= touch { 1.0 } else { 0.0 });
        }
        let ep = Episode::new()
            .with(
                "ids_top",
                ArrayData::new(vec![FRAMES, SIDE, SIDE], Values::U8(ids)),
            )
            .with(
                "image_top",
                ArrayData::new(vec![FRAMES, SIDE, SIDE, 3], Values::U8(img)),
            )
            .with(
                "agent_contact",
                ArrayData::new(vec![FRAMES, 1], Values::F32(contact)),
            )
            .with(
                "agent_pos",
                ArrayData::new(vec![FRAMES, 2], Values::F32(vec![0.0; FRAMES * 2])),
            );
        w.append_episode(&ep).unwrap();
    }
    path
}

fn config() -> FinetuneConfig {
    FinetuneConfig {
        frames: 4,
        stride: 2,
        batch: 4,
        steps: 12,
        warmup_steps: 2,
        dim: 16,
        layers: 1,
        heads: 2,
        ffn: 32,
        val_ratio: 0.34,
        eval_every: 6,
        eval_clips: 8,
        checkpoint_every: 5,
        ..FinetuneConfig::default()
    }
}

#[test]
fn an_interrupted_run_resumes_into_the_uninterrupted_runs_encoder() {
    let tmp = tempfile::tempdir().unwrap();
    let store = store(tmp.path());
    let report = annotate_tfd(&store, None, false).unwrap();
    assert_eq!(report.changes_per_episode, vec![1; 6]);
    let zoo_dir = tmp.path().join("zoo");
    let base = zoo::init_random(&EncoderConfig::cpu_small(), None, 3, &zoo_dir, "base").unwrap();
    let cfg = config();
    let device = Device::default();
    let go = |name: &str, out: &str, stop: Option<usize>| {
        let out = tmp.path().join(out);
        let run = Run {
            store: &store,
            zoo: &zoo_dir,
            base: "base",
            name,
            out: &out,
        };
        finetune(&run, &cfg, &device, &mut |s, _, _| {
            if Some(s) == stop {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
    };
    let whole = go("whole", "run-whole", None).unwrap();
    let err = go("resumed", "run-resumed", Some(7))
        .unwrap_err()
        .to_string();
    assert!(err.contains("stopped at step 7"), "{err}");
    assert!(tmp.path().join("run-resumed/state.json").is_file());
    assert!(
        !zoo_dir.join("resumed").exists(),
        "nothing half-written in the zoo"
    );
    let resumed = go("resumed", "run-resumed", None).unwrap();
    assert_eq!(
        whole.encoder.id, resumed.encoder.id,
        "the resumed run's weights differ"
    );
    assert!(!tmp.path().join("run-resumed/state.json").exists());
    // One metrics line per 25 steps is absent at 12 steps except the last; the held-out
    // lines at 6 and 12 appear once each after the resume.
    let metrics = std::fs::read_to_string(tmp.path().join("run-resumed/metrics.jsonl")).unwrap();
    let held: Vec<&str> = metrics.lines().filter(|l| l.contains("held_out")).collect();
    assert_eq!(held.len(), 2, "{metrics}");

    // The card, and the frozen units (2 of the small CNN's 4) unchanged.
    let Origin::Finetune {
        base: b,
        frozen_units,
        units,
        tasks,
        ..
    } = &whole.encoder.origin
    else {
        panic!("{:?}", whole.encoder.origin)
    };
    assert_eq!((b.as_str(), *frozen_units, *units), ("base", 2, 4));
    assert_eq!(tasks, &["oscc", "pnr", "scod"]);
    let before = read_safetensors(&zoo_dir.join("base").join(zoo::WEIGHTS)).unwrap();
    let after = read_safetensors(&zoo_dir.join("whole").join(zoo::WEIGHTS)).unwrap();
    let moved = |k: &str| before[k].1 != after[k].1;
    let convs: Vec<&String> = before.keys().filter(|k| k.contains("convs.")).collect();
    assert!(!convs.is_empty(), "{:?}", before.keys().collect::<Vec<_>>());
    for k in convs {
        let unit: usize = k.split("convs.").nth(1).unwrap()[..1].parse().unwrap();
        assert_eq!(moved(k), unit >= 2, "{k}");
    }
    assert_ne!(base.id, whole.encoder.id);
    let scores = whole.scores;
    assert!(scores.held_out.state_change_accuracy.is_some() && scores.baselines.map50.is_some());

    // Another run's state in the directory is refused, naming it.
    let other = FinetuneConfig {
        lr: 1e-3,
        ..cfg.clone()
    };
    go("x", "run-x", Some(6)).unwrap_err();
    let out = tmp.path().join("run-x");
    let run = Run {
        store: &store,
        zoo: &zoo_dir,
        base: "base",
        name: "x",
        out: &out,
    };
    let err = finetune(&run, &other, &device, &mut |_, _, _| {
        ControlFlow::Continue(())
    })
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("state.json") && err.contains("other settings"),
        "{err}"
    );
}

#[test]
fn grad_cam_maps_cover_the_feature_grid_and_peak_at_one() {
    let tmp = tempfile::tempdir().unwrap();
    let zoo_dir = tmp.path().join("zoo");
    zoo::init_random(&EncoderConfig::cpu_small(), None, 1, &zoo_dir, "e").unwrap();
    let device = Device::default().autodiff();
    let enc = zoo::Encoder::open(&zoo_dir.join("e"), &device).unwrap();
    let frames: Vec<f32> = (0..2 * 3 * SIDE * SIDE)
        .map(|i| ((i * 37) % 101) as f32 / 100.0)
        .collect();
    let cams = manirep_policy::finetune::analysis::grad_cam(&enc, &frames, 2, SIDE, SIDE).unwrap();
    // The small CNN downsamples 8x: a 2 x 2 grid at 16 x 16.
    assert_eq!(cams.map_hw, [2, 2]);
    assert_eq!(cams.frame_hw, [SIDE, SIDE]);
    for m in cams.maps.chunks(4) {
        assert!(m.iter().all(|v| (0.0..=1.0).contains(v)), "{m:?}");
        let hi = m.iter().copied().fold(0.0f32, f32::max);
        assert!(hi == 0.0 || (hi - 1.0).abs() < 1e-6, "{m:?}");
    }
    let img = cams.overlay(1);
    assert_eq!(
        (img.height, img.width, img.data.len()),
        (SIDE, SIDE, SIDE * SIDE * 3)
    );
}

/// The converted fixture `stem` (tools/convert_encoder.py's patterned weights), decompressed.
fn converted(stem: &str, dir: &Path) -> PathBuf {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/encoders");
    let packed = std::fs::read(fixtures.join(format!("{stem}.safetensors.zst"))).unwrap();
    let out = dir.join(format!("{stem}.safetensors"));
    std::fs::write(&out, zstd::decode_all(packed.as_slice()).unwrap()).unwrap();
    out
}

#[test]
fn imported_resnets_and_vits_fine_tune_their_last_third() {
    let tmp = tempfile::tempdir().unwrap();
    let store = store(tmp.path());
    annotate_tfd(&store, None, false).unwrap();
    let zoo_dir = tmp.path().join("zoo");
    let cfg = FinetuneConfig {
        frames: 2,
        stride: 4,
        batch: 1,
        steps: 2,
        eval_clips: 2,
        ..config()
    };
    // (fixture, units: the stem and each block, or a ViT's patch embedding and each block,
    // and a parameter of the first unit and one of the last).
    for (stem, units, first, last) in [
        (
            "resnet18_torchvision",
            9,
            "conv1.weight",
            "layers.3.1.conv2.weight",
        ),
        (
            "resnet50_r3m",
            17,
            "conv1.weight",
            "layers.3.2.conv3.weight",
        ),
        ("vit_timm", 13, "patch_embed.weight", "blocks.11.fc2.weight"),
    ] {
        zoo::import(
            &converted(stem, tmp.path()),
            &zoo_dir,
            stem,
            &Device::flex(),
        )
        .unwrap();
        let out = tmp.path().join(format!("run-{stem}"));
        let name = format!("{stem}-tfd");
        let run = Run {
            store: &store,
            zoo: &zoo_dir,
            base: stem,
            name: &name,
            out: &out,
        };
        let report = finetune(&run, &cfg, &Device::default(), &mut |_, _, _| {
            ControlFlow::Continue(())
        })
        .unwrap();
        let Origin::Finetune {
            frozen_units,
            units: u,
            ..
        } = report.encoder.origin
        else {
            panic!("{stem}: {:?}", report.encoder.origin)
        };
        assert_eq!((u, frozen_units), (units, units * 2 / 3), "{stem}");
        let before = read_safetensors(&zoo_dir.join(stem).join(zoo::WEIGHTS)).unwrap();
        let after = read_safetensors(&zoo_dir.join(&name).join(zoo::WEIGHTS)).unwrap();
        let key = |p: &str| format!("encoder/{p}");
        assert_eq!(
            before[&key(first)].1,
            after[&key(first)].1,
            "{stem}: {first} moved"
        );
        assert_ne!(
            before[&key(last)].1,
            after[&key(last)].1,
            "{stem}: {last} did not move"
        );
        // Grad-CAM, or a ViT's attention rollout over its 14 x 14 patches.
        let enc = zoo::Encoder::open(&zoo_dir.join(&name), &Device::default().autodiff()).unwrap();
        let frames = vec![0.5f32; 3 * SIDE * SIDE];
        let cams =
            manirep_policy::finetune::analysis::grad_cam(&enc, &frames, 1, SIDE, SIDE).unwrap();
        let grid = if stem.starts_with("vit") {
            [14, 14]
        } else {
            [7, 7]
        };
        assert_eq!(cams.map_hw, grid, "{stem}");
        let hi = cams.maps.iter().copied().fold(0.0f32, f32::max);
        assert!(cams.maps.iter().all(|&v| v >= 0.0), "{stem}");
        assert!(hi == 0.0 || (hi - 1.0).abs() < 1e-5, "{stem}: max {hi}");
    }
}
