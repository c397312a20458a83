//! Linear keypoint probes: a target the embedding encodes linearly scores near 0, one it does
//! not encode near 1 (the mean's loss), and a constant target is reported as unscored.

use manirep_data::store::{ArrayData, Episode, EpisodeStore, StoreWriter, Values};
use manirep_nn::Device;
use manirep_policy::embedding::embedding_key;
use manirep_policy::frozen::HeadConfig;
use manirep_policy::probe::keypoint_probes;
use rand::{Rng, SeedableRng};

#[test]
fn probes_score_what_the_embedding_encodes() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("s.zarr");
    let mut attrs = serde_json::Map::new();
    attrs.insert("task".into(), "pusht".into());
    let mut w = StoreWriter::create(&path, attrs).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let (mut embeds, t) = (Vec::new(), 40);
    for _ in 0..10 {
        let (mut agent, mut block) = (Vec::new(), Vec::new());
        for _ in 0..t {
            let (ax, ay): (f32, f32) = (rng.random_range(0.0..512.0), rng.random_range(0.0..512.0));
            let (bx, by): (f32, f32) = (rng.random_range(0.0..512.0), rng.random_range(0.0..512.0));
            agent.extend([ax, ay]);
            block.extend([bx, by, 0.7]); // the block never turns
            // 8 values: the agent mixed linearly, the block not at all, noise.
            let noise = |r: &mut rand_chacha::ChaCha8Rng| r.random_range(-1.0f32..1.0);
            embeds.extend([
                ax + 0.5 * ay,
                ay - ax,
                2.0 * ax,
                noise(&mut rng),
                noise(&mut rng),
                0.1 * ay + noise(&mut rng),
                noise(&mut rng),
                noise(&mut rng),
            ]);
        }
        let ep = Episode::new()
            .with("agent_pos", ArrayData::new(vec![t, 2], Values::F32(agent)))
            .with("block_pose", ArrayData::new(vec![t, 3], Values::F32(block)))
            .with(
                "action",
                ArrayData::new(vec![t, 2], Values::F32(vec![0.0; 2 * t])),
            );
        w.append_episode(&ep).unwrap();
    }
    let n = embeds.len() / 8;
    w.add_array(
        &embedding_key("00112233aabbccdd", "image_top"),
        &ArrayData::new(vec![n, 8], Values::F32(embeds)),
    )
    .unwrap();
    drop(w);

    let store = EpisodeStore::open(&path).unwrap();
    let cfg = HeadConfig {
        steps: 1500,
        eval_every: 500,
        ..HeadConfig::linear_probe()
    };
    let scores = keypoint_probes(
        &store,
        "00112233aabbccdd",
        "top",
        0.2,
        &cfg,
        &Device::flex(),
    )
    .unwrap();
    let get = |name: &str| scores.iter().find(|s| s.target == name).unwrap();
    let agent = get("agent").val_loss.unwrap();
    let object = get("object").val_loss.unwrap();
    assert!(agent < 0.01, "agent is linear in the embedding: {agent}");
    assert!(object > 0.9, "the block is not in the embedding: {object}");
    assert!(
        get("object_rotation").val_loss.is_none(),
        "a constant rotation is not scored"
    );
    assert!(
        keypoint_probes(
            &store,
            "00112233aabbccdd",
            "side",
            0.2,
            &cfg,
            &Device::flex()
        )
        .is_err()
    );
}
