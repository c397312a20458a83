//! The embedding cache: every frame of a store embedded once per encoder, under a key named
//! by the encoder's identity, equal to embedding the frames directly; goal frames once per
//! episode; a cut-off run resumes from its staging file; a second run skips the key.

use manirep_data::store::{ArrayData, Episode, EpisodeStore, StoreWriter, Values};
use manirep_nn::Device;
use manirep_policy::embedding::{embed_store, embedding_key, read_embeddings};
use manirep_policy::zoo::{self, Encoder};
use std::path::{Path, PathBuf};

const LENGTHS: [usize; 3] = [20, 45, 9];
const SIDE: usize = 48;

fn frame(e: usize, t: usize) -> Vec<u8> {
    (0..SIDE * SIDE * 3)
        .map(|i| ((i * 31 + e * 7 + t * 3) % 251) as u8)
        .collect()
}

fn store(dir: &Path) -> PathBuf {
    let path = dir.join("s.zarr");
    let mut w = StoreWriter::create(&path, Default::default()).unwrap();
    for (e, &t) in LENGTHS.iter().enumerate() {
        let img: Vec<u8> = (0..t).flat_map(|i| frame(e, i)).collect();
        let goal: Vec<u8> = (0..t).flat_map(|_| frame(e, 1000)).collect();
        let ep = Episode::new()
            .with(
                "image_top",
                ArrayData::new(vec![t, SIDE, SIDE, 3], Values::U8(img)),
            )
            .with(
                "goal_top",
                ArrayData::new(vec![t, SIDE, SIDE, 3], Values::U8(goal)),
            )
            .with(
                "action",
                ArrayData::new(vec![t, 2], Values::F32(vec![0.0; 2 * t])),
            );
        w.append_episode(&ep).unwrap();
    }
    path
}

fn planar(px: &[u8]) -> Vec<f32> {
    (0..3)
        .flat_map(|c| px.iter().skip(c).step_by(3).map(|&v| v as f32 / 255.0))
        .collect()
}

#[test]
fn frames_and_goals_embed_once_and_resume() {
    let tmp = tempfile::tempdir().unwrap();
    let path = store(tmp.path());
    let zoo_dir = tmp.path().join("zoo");
    let ckpt = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/torch_checkpoint");
    zoo::extract(&ckpt, None, false, &zoo_dir, "dp").unwrap();
    let device = Device::flex();
    let enc = Encoder::open(&zoo_dir.join("dp"), &device).unwrap();
    let id = enc.card.id.clone();
    let dim = enc.card.embedding_dim;

    // A run cut off after two whole frames and a torn third: the staging file a killed
    // process leaves. The resumed run must keep those frames and finish the rest.
    let key = embedding_key(&id, "image_top");
    let first = enc
        .embed(
            &[planar(&frame(0, 0)), planar(&frame(0, 1))].concat(),
            2,
            SIDE,
            SIDE,
        )
        .unwrap();
    let mut staged: Vec<u8> = first.iter().flat_map(|v| v.to_le_bytes()).collect();
    staged.extend_from_slice(&[1, 2, 3, 4, 5]);
    std::fs::write(path.join(format!(".{key}.partial")), &staged).unwrap();

    let done = embed_store(&path, &enc, None, false).unwrap();
    let n: usize = LENGTHS.iter().sum();
    let by_key = |k: &str| done.iter().find(|d| d.key == k).unwrap().encoded;
    assert_eq!(by_key(&key), n - 2);
    assert_eq!(by_key(&embedding_key(&id, "goal_top")), n);
    assert!(!path.join(format!(".{key}.partial")).exists());

    let reader = EpisodeStore::open(&path).unwrap();
    let (cached, d) = read_embeddings(&reader, &id, "image_top").unwrap();
    assert_eq!((cached.len(), d), (n * dim, dim));
    let (goals, _) = read_embeddings(&reader, &id, "goal_top").unwrap();
    let mut f = 0;
    for (e, &t) in LENGTHS.iter().enumerate() {
        for i in [0, t / 2, t - 1] {
            let direct = enc.embed(&planar(&frame(e, i)), 1, SIDE, SIDE).unwrap();
            let row = &cached[(f + i) * dim..(f + i + 1) * dim];
            let worst = row
                .iter()
                .zip(&direct)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(
                worst < 1e-5,
                "episode {e} frame {i}: cached differs by {worst}"
            );
        }
        let goal = enc.embed(&planar(&frame(e, 1000)), 1, SIDE, SIDE).unwrap();
        for i in 0..t {
            let row = &goals[(f + i) * dim..(f + i + 1) * dim];
            assert!(
                row.iter().zip(&goal).all(|(a, b)| (a - b).abs() < 1e-5),
                "goal of episode {e}"
            );
        }
        f += t;
    }
    assert!(reader.attrs()["embeddings"][&id]["name"] == "dp");

    // A second run finds both keys and encodes nothing.
    let again = embed_store(&path, &enc, Some(&["top".to_string()]), false).unwrap();
    assert!(again.iter().all(|d| d.encoded == 0));
    let err = embed_store(&path, &enc, Some(&["side".to_string()]), false).unwrap_err();
    assert!(
        err.to_string().contains("no frames of camera 'side'"),
        "{err}"
    );
}
