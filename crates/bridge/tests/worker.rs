//! The worker protocol and process management against the pure-Python toy environment shipped
//! in the worker package (needs only `python3`, no numpy).

use manirep_bridge::protocol::{Array, DType, Message};
use manirep_bridge::{RemoteConfig, RemoteEnv, Worker, WorkerError, WorkerSpec, python};
use manirep_sim::Env;
use serde_json::json;
use std::time::{Duration, Instant};

fn spec() -> WorkerSpec {
    WorkerSpec {
        python: python::plain_python(),
        env: Vec::new(),
        start_timeout: Duration::from_secs(30),
    }
}

fn toy(options: serde_json::Value) -> RemoteConfig {
    RemoteConfig {
        task: "toy".into(),
        options,
        worker: spec(),
        make_timeout: Duration::from_secs(30),
        step_timeout: Duration::from_secs(10),
        max_restarts: 3,
    }
}

const T: Duration = Duration::from_secs(10);

#[test]
fn arrays_of_every_dtype_round_trip() {
    let mut w = Worker::spawn(&spec()).unwrap();
    assert_eq!(w.hello.get("protocol").and_then(|v| v.as_u64()), Some(1));
    let mut msg = Message::command("echo", json!({"note": "héllo", "n": 3}));
    for (i, dtype) in DType::ALL.into_iter().enumerate() {
        let shape = vec![2, 3, i % 3 + 1];
        let n: usize = shape.iter().product::<usize>() * dtype.size();
        // Every byte pattern the dtype allows (bools only 0/1), including NaN payloads.
        let bytes: Vec<u8> = (0..n)
            .map(|k| {
                if dtype == DType::Bool {
                    (k % 2) as u8
                } else {
                    (k * 37 + i * 11) as u8
                }
            })
            .collect();
        msg = msg.with_array(dtype.name(), Array::new(dtype, shape, bytes).unwrap());
    }
    msg = msg.with_array("empty", Array::from_f32(vec![0, 5], &[]));
    let reply = w.call(&msg, T).unwrap();
    assert_eq!(reply.get("note").and_then(|v| v.as_str()), Some("héllo"));
    assert_eq!(reply.arrays, msg.arrays);
    w.close();
}

#[test]
fn command_errors_leave_the_worker_alive() {
    let mut w = Worker::spawn(&spec()).unwrap();
    let err = w.command("no-such-command", json!({}), T).unwrap_err();
    assert!(!err.is_fatal());
    assert!(
        err.to_string()
            .contains("unknown command 'no-such-command'"),
        "{err}"
    );
    let err = w.command("reset", json!({"seed": 1}), T).unwrap_err();
    assert!(err.to_string().contains("send 'make' first"), "{err}");
    assert!(w.is_alive());
    w.command("echo", json!({}), T).unwrap();
}

#[test]
fn a_crash_is_reported_with_the_stderr_tail() {
    let mut w = Worker::spawn(&spec()).unwrap();
    let err = w.command("crash", json!({"code": 5}), T).unwrap_err();
    let text = err.to_string();
    assert!(matches!(err, WorkerError::Died { .. }), "{text}");
    assert!(text.contains("crashing on request"), "{text}");
    assert!(text.contains("exit status: 5"), "{text}");
    assert!(!w.is_alive());
    // A dead worker answers at once, with the same kind of error.
    assert!(w.command("echo", json!({}), T).unwrap_err().is_fatal());
}

#[test]
fn a_hang_times_out_and_kills_the_worker() {
    let mut w = Worker::spawn(&spec()).unwrap();
    let start = Instant::now();
    let err = w
        .command("sleep", json!({"seconds": 30}), Duration::from_millis(300))
        .unwrap_err();
    assert!(matches!(err, WorkerError::Timeout { .. }), "{err}");
    assert!(start.elapsed() < Duration::from_secs(5));
    assert!(!w.is_alive());
}

#[test]
fn a_missing_interpreter_is_a_clear_error() {
    let mut s = spec();
    s.python = "/nonexistent/python3".into();
    let err = Worker::spawn(&s).err().expect("no interpreter");
    assert!(err.to_string().contains("/nonexistent/python3"), "{err}");
}

fn rollout(env: &mut RemoteEnv, seed: u64, steps: usize) -> Vec<Vec<f32>> {
    let mut lows = vec![env.try_reset(seed).unwrap().low_dim];
    for _ in 0..steps {
        let a = env.try_expert_action().unwrap();
        let a: Vec<f32> = a.iter().map(|v| v * 0.3).collect();
        let step = env.try_step(&a, true).unwrap();
        lows.push(step.obs.low_dim);
    }
    lows
}

#[test]
fn remote_env_steps_like_an_env() {
    let mut env = RemoteEnv::start(toy(json!({"size": 6}))).unwrap();
    assert_eq!(env.spec().cameras, ["top"]);
    assert_eq!(env.spec().image_size, (6, 6));
    let obs = Env::reset(&mut env, 4);
    assert_eq!(obs.images[0].data.len(), 6 * 6 * 3);
    assert_eq!(env.state().len(), 4);
    // Seeded: the same seed gives the same scenario; another seed another one.
    let a = rollout(&mut env, 4, 5);
    let b = rollout(&mut env, 4, 5);
    let c = rollout(&mut env, 5, 5);
    assert_eq!(a, b);
    assert_ne!(a, c);
    // State save and restore reproduce the observation.
    let state = env.get_state().unwrap();
    let here = env.try_step(&[0.05, 0.0], true).unwrap().obs;
    env.set_state(&state, true).unwrap();
    let again = env.try_step(&[0.05, 0.0], true).unwrap().obs;
    assert_eq!(here, again);
    // A wrong action width is refused before it reaches the worker.
    let err = env.try_step(&[0.0; 3], true).unwrap_err();
    assert!(err.to_string().contains("3 values"), "{err}");
    let seg = env.render(&[], true, true).unwrap();
    assert_eq!(seg.array("segmentation/top").unwrap().shape, [6, 6]);
    assert_eq!(env.restarts(), 0);
}

#[test]
fn a_worker_that_dies_mid_episode_is_restarted_and_the_episode_replayed() {
    let clean = rollout(&mut RemoteEnv::start(toy(json!({}))).unwrap(), 9, 8);
    let dir = tempfile::tempdir().unwrap();
    for hook in ["crash_at_step", "hang_at_step"] {
        let marker = dir.path().join(hook);
        let mut cfg = toy(json!({hook: 5, "marker": marker}));
        cfg.step_timeout = Duration::from_secs(2);
        let mut env = RemoteEnv::start(cfg).unwrap();
        let got = rollout(&mut env, 9, 8);
        assert_eq!(env.restarts(), 1, "{hook}");
        assert!(marker.exists());
        assert_eq!(got, clean, "{hook}: the replayed episode diverged");
    }
}

#[test]
fn restarts_are_bounded() {
    let mut cfg = toy(json!({"crash_at_step": 2}));
    cfg.max_restarts = 2;
    let mut env = RemoteEnv::start(cfg).unwrap();
    env.try_reset(0).unwrap();
    env.try_step(&[0.0, 0.0], false).unwrap();
    env.try_step(&[0.0, 0.0], false).unwrap();
    let err = env.try_step(&[0.0, 0.0], false).unwrap_err();
    assert!(err.to_string().contains("crash_at_step 2"), "{err}");
    assert_eq!(env.restarts(), 2);
}
