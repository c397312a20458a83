//! Joint training with auxiliary tasks: w = 0 changes nothing, the interference metric means
//! what it says, and a joint run logs its parts and draws its pictures.

use manirep_data::store::EpisodeStore;
use manirep_nn::{Tensor, TensorData, backend, params};
use manirep_policy::RunConfig;
use manirep_policy::aux::gradient_cosine;
use manirep_policy::config::AuxTask;
use manirep_policy::train::{metrics, train};
use std::path::PathBuf;

mod common;
use common::{aux_store, config, opts, policy_tensors, run};

#[test]
fn weight_zero_equals_the_baseline_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let store = aux_store(dir.path(), true);
    let base = run(&config(&store, &[]), &dir.path().join("base"));
    let joint = run(
        &config(
            &store,
            &[
                "aux.tasks=[image,mask,keypoints,flow]",
                "aux.weight=0.0",
                "aux.decoder_channels=16",
                "aux.interference_every=2",
            ],
        ),
        &dir.path().join("joint"),
    );
    let (a, b) = (metrics(&base).unwrap(), metrics(&joint).unwrap());
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(
            x.loss.to_bits(),
            y.loss.to_bits(),
            "step {}: {} vs {}",
            x.step,
            x.loss,
            y.loss
        );
        assert_eq!(
            x.grad_norm.to_bits(),
            y.grad_norm.to_bits(),
            "step {}",
            x.step
        );
    }
    // The joint run did compute its auxiliary losses (and they are not zero).
    assert!(
        b.iter()
            .all(|r| r.aux_losses.len() == 4 && r.aux_losses.values().all(|&l| l > 0.0))
    );
    let (pa, pb) = (policy_tensors(&base), policy_tensors(&joint));
    assert_eq!(pa.len(), pb.len());
    for ((ka, va), (kb, vb)) in pa.iter().zip(&pb) {
        assert_eq!(ka, kb);
        assert!(
            va.iter().zip(vb).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{ka} differs"
        );
    }
}

#[test]
fn joint_run_logs_losses_interference_and_pictures() {
    let dir = tempfile::tempdir().unwrap();
    let store = aux_store(dir.path(), true);
    let out = run(
        &config(
            &store,
            &[
                "aux.tasks=[mask,flow]",
                "aux.weight=0.5",
                "aux.decoder_channels=16",
                "aux.interference_every=3",
            ],
        ),
        &dir.path().join("joint"),
    );
    let rows = metrics(&out).unwrap();
    let with_cos: Vec<_> = rows.iter().filter(|r| r.grad_cos.is_some()).collect();
    assert_eq!(
        with_cos.iter().map(|r| r.step).collect::<Vec<_>>(),
        vec![3, 6]
    );
    for r in &with_cos {
        let c = r.grad_cos.unwrap();
        assert!(
            (-1.0..=1.0).contains(&c)
                && r.grad_norm_action.unwrap() > 0.0
                && r.grad_norm_aux.unwrap() > 0.0,
            "{r:?}"
        );
    }
    // total = w * (mask + flow) + action
    let r = rows.last().unwrap();
    let aux: f64 = r.aux_losses.values().sum();
    let total = 0.5 * aux + r.action_loss.unwrap();
    assert!(
        (total - r.loss).abs() < 1e-4 * r.loss.abs().max(1.0),
        "{total} vs {}",
        r.loss
    );
    for name in ["mask_top", "mask_wrist", "flow_top", "flow_wrist"] {
        let png = out.join(format!("aux/step_00000006_{name}.png"));
        assert!(png.exists(), "{} missing", png.display());
    }
    // Every task and camera scored against the constant prediction on the held-out windows.
    let scores: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(out.join("aux/step_00000006_scores.json")).unwrap())
            .unwrap();
    assert_eq!(scores.len(), 4, "{scores:?}");
    for s in &scores {
        let (loss, constant) = (s["loss"].as_f64().unwrap(), s["constant"].as_f64().unwrap());
        let skill = s["skill"].as_f64().unwrap();
        assert!(loss > 0.0 && constant >= 0.0, "{s}");
        assert!((skill - (1.0 - loss / constant)).abs() < 1e-9, "{s}");
    }
    // Resuming a joint run is refused under a different auxiliary configuration.
    let cfg = config(&store, &["aux.tasks=[mask]", "aux.decoder_channels=16"]);
    let e = train(&cfg, &opts(&out, true)).unwrap_err().to_string();
    assert!(e.contains("configuration differs"), "{e}");
}

/// Whatever the registry holds: each objective trains jointly under its name, draws its picture
/// for every camera and is scored against the constant prediction, its name parses back and
/// the ground truth it reads is what the store holds.
#[test]
fn every_registered_objective_trains_shows_and_scores_itself() {
    let dir = tempfile::tempdir().unwrap();
    let store = aux_store(dir.path(), true);
    let names: Vec<&str> = AuxTask::ALL.iter().map(|t| t.name()).collect();
    let tasks = format!("aux.tasks=[{}]", names.join(","));
    let out = run(
        &config(&store, &[&tasks, "aux.decoder_channels=16"]),
        &dir.path().join("all"),
    );
    let last = metrics(&out).unwrap().pop().unwrap();
    let opened = EpisodeStore::open(&store).unwrap();
    for &t in AuxTask::ALL {
        assert_eq!(t.name().parse::<AuxTask>().unwrap(), t);
        assert!(!t.title().is_empty());
        assert!(
            last.aux_losses[t.name()] > 0.0,
            "{t}: {:?}",
            last.aux_losses
        );
        if let Some(kind) = t.ground_truth() {
            assert!(
                kind.present(&opened),
                "{t} reads {kind}, absent from the store"
            );
        }
        for cam in ["top", "wrist"] {
            let png = out.join(format!("aux/step_00000006_{t}_{cam}.png"));
            assert!(png.exists(), "{} missing", png.display());
        }
    }
    let scores: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(out.join("aux/step_00000006_scores.json")).unwrap())
            .unwrap();
    assert_eq!(scores.len(), 2 * AuxTask::ALL.len(), "{scores:?}");
    assert!(
        scores
            .iter()
            .all(|s| s["skill"].as_f64().unwrap().is_finite()),
        "{scores:?}"
    );
}

#[test]
fn missing_ground_truth_names_the_key_and_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let store = aux_store(dir.path(), false);
    let cfg = config(&store, &["aux.tasks=[flow]"]);
    let e = format!(
        "{:#}",
        train(&cfg, &opts(&dir.path().join("r"), false)).unwrap_err()
    );
    assert!(
        e.contains("'flow_top'") && e.contains("manirep annotate"),
        "{e}"
    );
    assert!(
        !dir.path().join("r").exists(),
        "a failed run left a directory"
    );
    let bad = RunConfig::load("reach", &["aux.tasks=[depth]".to_string()]).unwrap_err();
    assert!(bad.contains("depth"), "{bad}");
}

#[test]
fn interference_metric_is_plus_one_for_identical_and_minus_one_for_opposed_objectives() {
    // A toy model: one linear layer; objectives L, L and -L.
    let device = backend::train_device(backend::DeviceKind::Cpu).unwrap();
    let layer = backend::seeded_module(&device, 3, || {
        manirep_nn::burn::nn::LinearConfig::new(5, 3).init(&device)
    });
    let x = Tensor::<2>::from_data(
        TensorData::new((0..20).map(|i| i as f32 / 7.0).collect::<Vec<_>>(), [4, 5]),
        &device,
    );
    let loss = || layer.forward(x.clone()).powi_scalar(2).mean();
    let g = |l: Tensor<1>| params::collect_grads(&layer, &l.backward());
    let (same, _, _) = gradient_cosine(&g(loss()), &g(loss()));
    let (opposed, na, nb) = gradient_cosine(&g(loss()), &g(loss() * -1.0));
    assert!((same - 1.0).abs() < 1e-9, "{same}");
    assert!((opposed + 1.0).abs() < 1e-9, "{opposed}");
    assert!((na - nb).abs() < 1e-9 * na);
    // Orthogonal gradients: two objectives on disjoint outputs of the layer's weight rows.
    let first = || layer.forward(x.clone()).slice([0..4, 0..1]).sum();
    let second = || layer.forward(x.clone()).slice([0..4, 1..2]).sum();
    let w_only = |l: Tensor<1>| {
        params::collect_grads(&layer, &l.backward())
            .into_iter()
            .filter(|n| n.path.contains("weight"))
            .collect::<Vec<_>>()
    };
    let (orth, _, _) = gradient_cosine(&w_only(first()), &w_only(second()));
    assert!(orth.abs() < 1e-9, "{orth}");
}

#[test]
fn pcgrad_trains_and_measures_every_interference_step() {
    let dir = tempfile::tempdir().unwrap();
    let store = aux_store(dir.path(), true);
    let out = run(
        &config(
            &store,
            &[
                "aux.tasks=[mask,keypoints]",
                "aux.gradients=pcgrad",
                "aux.weighting=uncertainty",
                "aux.decoder_channels=16",
                "aux.interference_every=2",
            ],
        ),
        &dir.path().join("pc"),
    );
    let rows = metrics(&out).unwrap();
    assert_eq!(
        rows.iter()
            .filter(|r| r.grad_cos.is_some())
            .map(|r| r.step)
            .collect::<Vec<_>>(),
        vec![2, 4, 6]
    );
    assert!(rows.iter().all(|r| r.loss.is_finite() && r.grad_norm > 0.0));
    // The same run with summed gradients differs (the projection did something, or at least
    // the second pass did not leave the step unchanged) but starts from the same loss.
    let sum = run(
        &config(
            &store,
            &[
                "aux.tasks=[mask,keypoints]",
                "aux.weighting=uncertainty",
                "aux.decoder_channels=16",
                "aux.interference_every=2",
            ],
        ),
        &dir.path().join("sum"),
    );
    let srows = metrics(&sum).unwrap();
    assert_eq!(rows[0].loss.to_bits(), srows[0].loss.to_bits());
    let projected = rows
        .iter()
        .zip(&srows)
        .any(|(a, b)| a.grad_cos.is_some_and(|c| c < 0.0) && a.grad_norm != b.grad_norm);
    let conflicted = rows.iter().any(|r| r.grad_cos.is_some_and(|c| c < 0.0));
    assert!(
        !conflicted || projected,
        "a conflicting step was not projected"
    );
}

#[test]
fn an_image_only_run_scores_its_reconstructions() {
    // Image reconstruction needs no auxiliary targets: its batches carry none.
    let dir = tempfile::tempdir().unwrap();
    let store = aux_store(dir.path(), false);
    let cfg = config(&store, &["aux.tasks=[image]", "aux.decoder_channels=16"]);
    let out = run(&cfg, &dir.path().join("image"));
    let scores: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(out.join("aux/step_00000006_scores.json")).unwrap())
            .unwrap();
    assert_eq!(scores.len(), 2, "{scores:?}");
    assert!(
        scores
            .iter()
            .all(|s| s["task"] == "image" && s["constant"].as_f64().unwrap() > 0.0)
    );
}

/// Runs trained at once on several threads of one process (as tests and library users do)
/// give the numbers of the same run trained alone. Before models drew their parameters while
/// holding burn's process-wide random generator (`backend::seeded_module`), 4 of 6 threads
/// started together got another first loss than the run alone (and CI once failed the two
/// tests above that way).
#[test]
fn runs_on_concurrent_threads_match_a_run_alone() {
    let dir = tempfile::tempdir().unwrap();
    let store = aux_store(dir.path(), true);
    let cfg = config(&store, &["aux.tasks=[mask]", "aux.decoder_channels=16"]);
    let curve = |d: PathBuf| -> Vec<(u64, u64)> {
        let rows = metrics(&run(&cfg, &d)).unwrap();
        rows.iter()
            .map(|r| (r.loss.to_bits(), r.grad_norm.to_bits()))
            .collect()
    };
    let alone = curve(dir.path().join("alone"));
    let start = std::sync::Barrier::new(6);
    let together: Vec<_> = std::thread::scope(|s| {
        let runs: Vec<_> = (0..6)
            .map(|i| {
                let (start, curve, dir) = (&start, &curve, dir.path());
                s.spawn(move || {
                    start.wait();
                    curve(dir.join(format!("t{i}")))
                })
            })
            .collect();
        runs.into_iter().map(|r| r.join().unwrap()).collect()
    });
    for (i, c) in together.iter().enumerate() {
        assert_eq!(c, &alone, "thread {i}");
    }
}
