//! The worker protocol's decoder on arbitrary and on mutated bytes: every input gives a
//! message or an error, never a panic, a hang or an allocation the input does not back.

use manirep_bridge::protocol::{Array, Message};
use proptest::prelude::*;
use serde_json::json;

/// Cases per property (each is a decode of up to a few kilobytes).
const CASES: u32 = 4096;

fn valid_message() -> Vec<u8> {
    let m = Message::command("step", json!({"seed": 3, "render": ["top", "wrist"]}))
        .with_array("action", Array::from_f32(vec![2], &[0.5, -1.0]))
        .with_array("state", Array::from_f64(vec![1, 3], &[1.0, 2.0, 3.0]));
    let mut bytes = Vec::new();
    m.write_to(&mut bytes).unwrap();
    bytes
}

/// Decode every message of `bytes` until the end or the first error.
fn decode_all(bytes: &[u8]) {
    let mut input = bytes;
    for _ in 0..64 {
        match Message::read_from(&mut input) {
            Ok(Some(_)) => continue,
            Ok(None) | Err(_) => return,
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: CASES,
        // Nothing written: a failing case is printed, not saved.
        failure_persistence: None,
        // The same cases on every run, so that CI cannot pass by luck.
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x6d61_6e69),
        ..ProptestConfig::default()
    })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        decode_all(&bytes);
    }

    #[test]
    fn mutated_messages_never_panic(
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
        cut in any::<prop::sample::Index>(),
    ) {
        let mut bytes = valid_message();
        for (at, b) in edits {
            let i = at.index(bytes.len());
            bytes[i] = b;
        }
        bytes.truncate(cut.index(bytes.len() + 1));
        decode_all(&bytes);
    }

    #[test]
    fn any_header_is_decoded_or_refused(
        dtype in prop::sample::select(vec!["f32", "f64", "u8", "i64", "x", ""]),
        shape in prop::collection::vec(any::<u64>(), 0..4),
        body in prop::collection::vec(any::<u8>(), 0..64),
    ) {
        let header = json!({"cmd": "x", "arrays": [{"name": "a", "dtype": dtype, "shape": shape}]});
        let text = serde_json::to_vec(&header).unwrap();
        let mut bytes = (text.len() as u32).to_le_bytes().to_vec();
        bytes.extend(text);
        bytes.extend(body);
        decode_all(&bytes);
    }
}

#[test]
fn a_valid_message_round_trips() {
    let bytes = valid_message();
    let m = Message::read_from(&mut &bytes[..]).unwrap().unwrap();
    assert_eq!(
        m.array("action").unwrap().to_f32().unwrap(),
        vec![0.5, -1.0]
    );
}

#[test]
fn a_huge_declared_array_is_refused_without_allocating_it() {
    for shape in [vec![1u64 << 40], vec![u64::MAX, 2], vec![1 << 33, 1 << 33]] {
        let header = json!({"arrays": [{"name": "a", "dtype": "f64", "shape": shape}]});
        let text = serde_json::to_vec(&header).unwrap();
        let mut bytes = (text.len() as u32).to_le_bytes().to_vec();
        bytes.extend(text);
        let e = Message::read_from(&mut &bytes[..]).unwrap_err();
        assert!(e.to_string().contains("'a'"), "{e}");
    }
}
