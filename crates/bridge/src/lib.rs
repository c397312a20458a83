//! Environments in Python worker processes: robosuite's tasks (and a pure-Python test task)
//! behind the same [`Env`] trait as the native ones.
//!
//! Owns: the worker protocol ([`protocol`], `docs/WORKER.md`), worker processes with timeouts,
//! stderr tails and restarts ([`worker`]), [`RemoteEnv`], the embedded Python package and the
//! interpreters it runs in ([`python`]), robosuite failure modes ([`failure`]), and [`make`],
//! which builds any task by name.
//!
//! Must not know: policies, training or stores. A worker only steps a simulator.

pub mod ego4d;
pub mod failure;
pub mod protocol;
pub mod python;
pub mod remote;
pub mod replay;
pub mod robomimic;
pub mod setup;
pub mod worker;

pub use remote::{Camera, RemoteConfig, RemoteEnv};
pub use worker::{Worker, WorkerError, WorkerSpec};

use manirep_sim::Env;
use serde_json::json;
use std::time::Duration;

/// The robosuite tasks of seed 000: name, robosuite environment, shadows, clutter.
pub const ROBOSUITE_TASKS: [&str; 3] = [
    "robosuite:square",
    "robosuite:square:shadow",
    "robosuite:can:clutter-shadow",
];

/// MetaWorld v3's 50 tasks (metaworld 3.1.1), as `metaworld:<task>` names them (MetaWorld's
/// own names without `-v3`).
pub const METAWORLD_TASKS: [&str; 50] = [
    "assembly",
    "basketball",
    "bin-picking",
    "box-close",
    "button-press-topdown",
    "button-press-topdown-wall",
    "button-press",
    "button-press-wall",
    "coffee-button",
    "coffee-pull",
    "coffee-push",
    "dial-turn",
    "disassemble",
    "door-close",
    "door-lock",
    "door-open",
    "door-unlock",
    "hand-insert",
    "drawer-close",
    "drawer-open",
    "faucet-open",
    "faucet-close",
    "hammer",
    "handle-press-side",
    "handle-press",
    "handle-pull-side",
    "handle-pull",
    "lever-pull",
    "pick-place-wall",
    "pick-out-of-hole",
    "pick-place",
    "plate-slide",
    "plate-slide-side",
    "plate-slide-back",
    "plate-slide-back-side",
    "peg-insert-side",
    "peg-unplug-side",
    "soccer",
    "stick-push",
    "stick-pull",
    "push",
    "push-wall",
    "push-back",
    "reach",
    "reach-wall",
    "shelf-place",
    "sweep-into",
    "sweep",
    "window-open",
    "window-close",
];

/// Fetch's tasks (gymnasium-robotics 1.4.2), as `fetch:<task>` names them.
pub const FETCH_TASKS: [&str; 2] = ["push", "pick-and-place"];

/// Fetch's views: the model's cameras and `default`, the view of Fetch's own `render()`.
pub const FETCH_CAMERAS: [&str; 5] = [
    "default",
    "head_camera_rgb",
    "gripper_camera_rgb",
    "lidar",
    "external_camera_0",
];

/// Franka Kitchen's subtasks (gymnasium-robotics 1.4.2), as `kitchen:<subtask>` names them.
pub const KITCHEN_SUBTASKS: [&str; 6] = [
    "sliding-door",
    "hinge-door",
    "left-door",
    "light",
    "microwave",
    "knob",
];

/// Franka Kitchen's views: free cameras from the front (`default`, gymnasium-robotics' own
/// view), the left and the right, and the model's two cameras.
pub const KITCHEN_VIEWS: [&str; 5] = ["left", "right", "default", "left_cap", "right_cap"];

/// Adroit's hand tasks (gymnasium-robotics 1.4.2), as `adroit:<task>` names them.
pub const ADROIT_TASKS: [&str; 4] = ["door", "hammer", "pen", "relocate"];

/// Adroit's views: the model's cameras (`view_1`..`view_5` are the pen's) and `default`, the
/// view of gymnasium-robotics' own `render()`.
pub const ADROIT_VIEWS: [&str; 8] = [
    "fixed",
    "vil_camera",
    "default",
    "view_1",
    "view_2",
    "view_3",
    "view_4",
    "view_5",
];

/// Whether `task` runs in a worker.
pub fn is_remote(task: &str) -> bool {
    task.starts_with("robosuite:")
        || suite_of(task).is_some()
        || task == "toy"
        || task.starts_with("toy:")
}

/// The worker configuration for a remote task name, with default timeouts, on the
/// interpreter its family uses (`python3` for the toy task, the robosuite environment else).
pub fn remote_config(task: &str) -> Result<RemoteConfig, String> {
    if task == "toy" || task.starts_with("toy:") {
        return Ok(remote_config_on(task, python::plain_python()));
    }
    if let Some(suite) = suite_of(task) {
        if !suite.knows(task) {
            return Err(suite.unknown(task));
        }
    } else if !is_robosuite_task(task) {
        return Err(format!(
            "unknown task '{task}' (robosuite tasks: {}, each optionally :SIZE for SIZE x SIZE renders, 16-512)",
            ROBOSUITE_TASKS.join(", ")
        ));
    }
    // The suites run in the robosuite worker's environment (one set of pins, mujoco 3.3.0).
    Ok(remote_config_on(task, python::robosuite_python()?))
}

/// A name and an optional render size `:SIZE` (16-512) after it.
fn sized(task: &str, known: impl Fn(&str) -> bool) -> bool {
    let base = task.rsplit_once(':').and_then(|(base, size)| {
        let size: usize = size.parse().ok()?;
        (16..=512).contains(&size).then_some(base)
    });
    known(task) || base.is_some_and(known)
}

/// The out-of-distribution knobs of the MuJoCo suites, as task suffixes: a nuisance object at a
/// random place and the light's intensity, drawn per scenario (`docs/SUITES.md`).
pub const OOD_KNOBS: [&str; 2] = ["ood-object", "ood-light"];

/// `<family>:<task>[:<view>+<view>...][:ood-...]` for one of `tasks` and views among `views`
/// (the render size already taken off).
fn named_task(t: &str, family: &str, tasks: &[&str], views: &[&str]) -> bool {
    let Some(rest) = t.strip_prefix(family).and_then(|r| r.strip_prefix(':')) else {
        return false;
    };
    let mut parts = rest.split(':');
    let name = parts.next().unwrap_or_default();
    let mut rest: Vec<&str> = parts.collect();
    while rest.last().is_some_and(|p| OOD_KNOBS.contains(p)) {
        rest.pop();
    }
    let cameras = match rest[..] {
        [] => None,
        [views] => Some(views),
        _ => return false,
    };
    tasks.contains(&name) && cameras.is_none_or(|c| c.split('+').all(|v| views.contains(&v)))
}

/// MetaWorld's cameras, as `metaworld:<task>:<camera>+<camera>` names them.
pub const METAWORLD_CAMERAS: [&str; 7] = [
    "topview",
    "corner",
    "corner2",
    "corner3",
    "corner4",
    "behindGripper",
    "gripperPOV",
];

/// A benchmark suite of the worker: `<family>:<task>[:<view>+<view>...][:ood-...][:SIZE]`.
pub struct Suite {
    pub family: &'static str,
    /// What a task is called in the names' error message (`task`, `subtask`).
    pub unit: &'static str,
    pub tasks: &'static [&'static str],
    pub views: &'static [&'static str],
}

/// The MuJoCo suites the worker hosts besides robosuite (`docs/SUITES.md`).
pub const SUITES: [Suite; 4] = [
    Suite {
        family: "metaworld",
        unit: "task",
        tasks: &METAWORLD_TASKS,
        views: &METAWORLD_CAMERAS,
    },
    Suite {
        family: "fetch",
        unit: "task",
        tasks: &FETCH_TASKS,
        views: &FETCH_CAMERAS,
    },
    Suite {
        family: "kitchen",
        unit: "subtask",
        tasks: &KITCHEN_SUBTASKS,
        views: &KITCHEN_VIEWS,
    },
    Suite {
        family: "adroit",
        unit: "task",
        tasks: &ADROIT_TASKS,
        views: &ADROIT_VIEWS,
    },
];

/// The suite whose family prefixes `task`.
pub fn suite_of(task: &str) -> Option<&'static Suite> {
    let family = task.split(':').next()?;
    SUITES
        .iter()
        .find(|s| s.family == family && task.len() > family.len())
}

impl Suite {
    /// Whether `task` is one of this suite's tasks, optionally with its views, knobs and a
    /// render size.
    pub fn knows(&self, task: &str) -> bool {
        sized(task, |t| named_task(t, self.family, self.tasks, self.views))
    }

    fn unknown(&self, task: &str) -> String {
        let (family, unit) = (self.family, self.unit);
        format!(
            "unknown task '{task}' ({family}:<{unit}>, optionally :<view>+<view>..., :ood-object, :ood-light and :SIZE for SIZE x SIZE renders, 16-512; {unit}s: {}; views: {})",
            self.tasks.join(", "),
            self.views.join(", ")
        )
    }
}

/// Whether `task` names a task of one of [`SUITES`].
pub fn is_suite_task(task: &str) -> bool {
    suite_of(task).is_some_and(|s| s.knows(task))
}

/// One of [`ROBOSUITE_TASKS`], optionally with a render size (`robosuite:square:48`: both
/// cameras rendered at 48 x 48 instead of seed 000's 84 x 84).
pub fn is_robosuite_task(task: &str) -> bool {
    sized(task, |t| ROBOSUITE_TASKS.contains(&t))
}

/// [`remote_config`] on a given interpreter.
pub fn remote_config_on(task: &str, python: std::path::PathBuf) -> RemoteConfig {
    // Software EGL (Mesa) renders headless; one thread per worker, as workers run side by side.
    let env = [
        ("MUJOCO_GL", "egl"),
        ("PYOPENGL_PLATFORM", "egl"),
        ("OMP_NUM_THREADS", "1"),
    ]
    .map(|(k, v)| {
        (
            k.to_string(),
            std::env::var(k).unwrap_or_else(|_| v.to_string()),
        )
    })
    .to_vec();
    RemoteConfig {
        task: task.to_string(),
        options: json!({}),
        worker: WorkerSpec {
            python,
            env,
            start_timeout: Duration::from_secs(60),
        },
        make_timeout: Duration::from_secs(300),
        step_timeout: Duration::from_secs(120),
        max_restarts: 3,
    }
}

/// Builds any task by name: native ones in-process, robosuite ones in a worker.
pub fn make(task: &str) -> Result<Box<dyn Env>, String> {
    if !is_remote(task) {
        return manirep_sim::make(task);
    }
    let config = remote_config(task)?;
    let env = RemoteEnv::start(config).map_err(|e| format!("task '{task}': {e}"))?;
    Ok(Box::new(env))
}

/// Checks a task name without starting anything slow: native tasks are made, remote ones need
/// a known name and an interpreter.
pub fn check_task(task: &str) -> Result<(), String> {
    if is_remote(task) {
        remote_config(task).map(drop)
    } else {
        manirep_sim::make(task).map(drop)
    }
}

#[cfg(test)]
mod tests {
    use super::{is_robosuite_task, is_suite_task, remote_config};

    #[test]
    fn fetch_task_names_take_views_and_a_size() {
        for ok in [
            "fetch:push",
            "fetch:pick-and-place:128",
            "fetch:push:default+external_camera_0",
            "fetch:push:ood-object:ood-light:128",
            "fetch:pick-and-place:default:ood-light",
        ] {
            assert!(is_suite_task(ok), "{ok}");
        }
        for bad in [
            "fetch:slide",
            "fetch:push:nowhere",
            "fetch:",
            "fetch:push:8",
            "fetch:push:ood-dark",
            "fetch:push:ood-light:default",
        ] {
            assert!(!is_suite_task(bad), "{bad}");
        }
    }

    #[test]
    fn metaworld_task_names_are_its_fifty_tasks_with_an_optional_size() {
        for ok in [
            "metaworld:button-press",
            "metaworld:pick-place:224",
            "metaworld:window-close",
            "metaworld:pick-place:topview+gripperPOV",
            "metaworld:pick-place:corner3:128",
            "metaworld:reach:ood-object",
            "metaworld:reach:topview:ood-object:ood-light:224",
        ] {
            assert!(is_suite_task(ok), "{ok}");
        }
        for bad in [
            "metaworld:button-press-v3",
            "metaworld:pick-place:8",
            "metaworld:",
            "metaworld:fly",
            "metaworld:pick-place:nowhere",
            "metaworld:pick-place:topview+",
            "robosuite:square",
        ] {
            assert!(!is_suite_task(bad), "{bad}");
        }
    }

    #[test]
    fn kitchen_and_adroit_task_names() {
        for ok in [
            "kitchen:microwave",
            "kitchen:sliding-door:224",
            "kitchen:hinge-door:left+right",
            "kitchen:left-door",
            "kitchen:knob:default:ood-light",
            "kitchen:light:left_cap:ood-object:128",
        ] {
            assert!(is_suite_task(ok), "{ok}");
        }
        for bad in [
            "kitchen:kettle",
            "kitchen:",
            "kitchen:light:top",
            "kitchen:knob:8",
        ] {
            assert!(!is_suite_task(bad), "{bad}");
        }
        let message = remote_config("kitchen:kettle").err().unwrap();
        assert!(
            message
                .contains("subtasks: sliding-door, hinge-door, left-door, light, microwave, knob"),
            "{message}"
        );
    }

    #[test]
    fn robosuite_task_names_take_an_optional_render_size() {
        for ok in [
            "robosuite:square",
            "robosuite:square:shadow:48",
            "robosuite:can:clutter-shadow:84",
        ] {
            assert!(is_robosuite_task(ok), "{ok}");
        }
        for bad in [
            "robosuite:square:8",
            "robosuite:square:1000",
            "robosuite:can",
            "robosuite:square:x",
            "robosuite:48",
        ] {
            assert!(!is_robosuite_task(bad), "{bad}");
        }
    }
}
