//! The configuration parser (TOML, `extends`, `--set`) on arbitrary and mutated input: every
//! input gives a configuration or a one-line error naming where, never a panic.

use manirep_policy::RunConfig;
use proptest::prelude::*;

/// Cases per property.
const CASES: u32 = 2048;

/// Keys of the resolved configuration (and some that are not), for overrides.
const KEYS: &[&str] = &[
    "name",
    "device",
    "extends",
    "data.store",
    "data.cameras",
    "data.low_dim",
    "data.low_dim_width",
    "data.val_ratio",
    "data.val_last",
    "data.max_train_episodes",
    "policy.kind",
    "policy.horizon",
    "policy.n_obs_steps",
    "policy.n_action_steps",
    "policy.crop",
    "policy.encoder.trunk",
    "policy.encoder.out_dim",
    "policy.encoder.keypoints",
    "policy.encoder.frozen",
    "policy.unet.down_dims",
    "policy.unet.kernel_size",
    "policy.unet.n_groups",
    "policy.noise.num_train_timesteps",
    "policy.inference.steps",
    "policy.mlp.hidden",
    "policy.mlp.chunk",
    "train.steps",
    "train.batch_size",
    "train.optim.lr",
    "train.optim.warmup_steps",
    "train.checkpoint_every",
    "train.log_every",
    "aux.tasks",
    "aux.weight",
    "aux.decoder_stages",
    "aux.decoder_channels",
    "aux.decoder_min_channels",
    "aux.interference_every",
    "nope",
    "policy.nope",
    "train.optim",
    "policy..horizon",
    "",
];

/// Values of every TOML kind, extremes included.
fn value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<i64>().prop_map(|v| v.to_string()),
        prop::sample::select(vec![
            "0", "1", "-1", "9223372036854775807", "18446744073709551615", "1e308", "-0.0",
            "nan", "inf", "true", "[]", "[0]", "[0, 0]", "[1, 1]", "[65535, 65535]",
            "[8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384, 32768, 65536, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63, 64, 65]",
            "[\"mask\", \"flow\"]", "\"bc-mlp\"", "\"x\"", "{}", "{ a = 1 }", "\"\"",
        ])
        .prop_map(str::to_string),
        "[ -~]{0,12}",
    ]
}

fn check(result: Result<RunConfig, String>) {
    if let Err(e) = result {
        assert!(!e.contains('\n'), "error spans lines: {e:?}");
        assert!(
            e.starts_with("config ") || e.starts_with("override "),
            "{e:?}"
        );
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
    fn overrides_of_any_key_with_any_value_never_panic(
        sets in prop::collection::vec((prop::sample::select(KEYS), value()), 1..5),
        preset in prop::sample::select(vec!["cpu-small", "pusht-mask", "pusht-bc-mlp", "reach", "paper"]),
    ) {
        let sets: Vec<String> = sets.into_iter().map(|(k, v)| format!("{k}={v}")).collect();
        check(RunConfig::load(preset, &sets));
    }

    #[test]
    fn arbitrary_text_never_panics(text in "[ -~\n]{0,200}") {
        check(RunConfig::from_toml(&text, "fuzz.toml", &[]));
    }

    #[test]
    fn mutated_presets_never_panic(
        edits in prop::collection::vec((any::<prop::sample::Index>(), "[ -~\n]{0,3}"), 1..6),
    ) {
        let mut text = include_str!("../../../configs/cpu-small.toml").to_string();
        for (at, insert) in edits {
            let mut i = at.index(text.len() + 1);
            while !text.is_char_boundary(i) {
                i -= 1;
            }
            let end = (i + insert.len()).min(text.len());
            let end = (end..=text.len()).find(|&e| text.is_char_boundary(e)).unwrap_or(text.len());
            text.replace_range(i..end, &insert);
        }
        check(RunConfig::from_toml(&text, "fuzz.toml", &[]));
    }
}

#[test]
fn extends_refuses_what_is_not_a_config_file() {
    let e = RunConfig::from_toml("extends = \"/dev/zero\"\n", "/tmp/x.toml", &[]).unwrap_err();
    assert!(e.contains("/dev/zero"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let e = RunConfig::from_toml(
        "extends = \".\"\n",
        dir.path().join("x.toml").to_str().unwrap(),
        &[],
    )
    .unwrap_err();
    assert!(!e.contains('\n'), "{e}");
}
