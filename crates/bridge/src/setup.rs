//! `manirep setup robosuite` (or `setup suites`): one Python environment with the pinned
//! simulator packages of robosuite and the other suites, checked by making a task of each in a
//! worker, and recorded so that later commands find it.

use crate::python;
use crate::{ROBOSUITE_TASKS, RemoteEnv, SUITES, remote_config_on};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// The packages the worker environment needs (robosuite, MetaWorld and gymnasium-robotics in
/// one interpreter).
/// mujoco 3.3.0 is the version robosuite 1.5.2 runs unpatched with and that metaworld 3.1.1
/// pins: mujoco 4 breaks robosuite. `import metaworld` needs `packaging`.
pub const ROBOSUITE_PINS: [&str; 11] = [
    "robosuite==1.5.2",
    "metaworld==3.1.1",
    "gymnasium-robotics==1.4.2",
    "packaging==26.4",
    "mujoco==3.3.0",
    "numpy==1.26.4",
    "opencv-python==4.11.0.86",
    "h5py==3.16.0",
    // The action-modality analysis of the diagnostics (`manirep frozen modality`).
    "umap-learn==0.5.7",
    "scikit-learn==1.6.1",
    // `manirep view` writes its recordings with rerun's own SDK (its numpy1 extra picks a
    // pyarrow that works with robosuite's numpy 1.26).
    "rerun-sdk[numpy1]==0.46.1",
];

/// Prepares (or adopts) the interpreter, checks it, records it; returns its path.
pub fn robosuite(python_path: Option<&Path>, venv: Option<&Path>) -> Result<PathBuf, String> {
    let interpreter = match python_path {
        Some(p) => p.to_path_buf(),
        None => create_venv(
            venv.map_or_else(python::robosuite_venv, Path::to_path_buf)
                .as_path(),
        )?,
    };
    check(&interpreter)?;
    let record = python::robosuite_record();
    if let Some(dir) = record.parent() {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    let abs = std::fs::canonicalize(&interpreter).unwrap_or(interpreter.clone());
    let tmp = record.with_extension("tmp");
    std::fs::write(&tmp, format!("{}\n", abs.display()))
        .and_then(|()| std::fs::rename(&tmp, &record))
        .map_err(|e| format!("{}: {e}", record.display()))?;
    eprintln!("recorded {} in {}", abs.display(), record.display());
    Ok(abs)
}

fn run(cmd: &mut Command, what: &str) -> Result<(), String> {
    eprintln!("+ {what}");
    let status = cmd.status().map_err(|e| format!("{what}: {e}"))?;
    if status.success() {
        Ok(())
    } else {
        Err(format!("{what} failed ({status})"))
    }
}

/// A Python the pins have wheels for: `MANIREP_SETUP_PYTHON`, else the first of python3.12,
/// 3.11, 3.10, 3.9 and python3 whose version is 3.9-3.12 (numpy 1.26.4 has no wheels for 3.13).
fn pick_python() -> Result<String, String> {
    if let Ok(p) = std::env::var("MANIREP_SETUP_PYTHON") {
        return Ok(p);
    }
    let version = |p: &str| {
        let out = Command::new(p)
            .args(["-c", "import sys; print(sys.version_info[1])"])
            .output()
            .ok()?;
        let minor: u32 = String::from_utf8_lossy(&out.stdout).trim().parse().ok()?;
        out.status.success().then_some(minor)
    };
    let candidates = [
        "python3.12",
        "python3.11",
        "python3.10",
        "python3.9",
        "python3",
    ];
    candidates
        .iter()
        .find(|p| version(p).is_some_and(|m| (9..=12).contains(&m)))
        .map(|p| p.to_string())
        .ok_or_else(|| {
            "no Python 3.9-3.12 found (robosuite 1.5.2's pinned numpy 1.26.4 has no wheels for newer ones); install one and name it with MANIREP_SETUP_PYTHON or --python".into()
        })
}

/// Installs pip into a venv made without it, from pip's wheel on PyPI.
const BOOTSTRAP_PIP: &str = include_str!("../python/bootstrap_pip.py");

fn create_venv(dir: &Path) -> Result<PathBuf, String> {
    let py = dir.join("bin/python");
    if !py.exists() {
        let base = pick_python()?;
        let made = run(
            Command::new(&base).args(["-m", "venv"]).arg(dir),
            &format!("{base} -m venv {}", dir.display()),
        );
        if made.is_err() {
            // Debian and Ubuntu ship ensurepip apart (python3-venv): make the venv without pip
            // and fetch pip itself, which needs no root.
            let _ = std::fs::remove_dir_all(dir);
            run(
                Command::new(&base)
                    .args(["-m", "venv", "--without-pip"])
                    .arg(dir),
                &format!("{base} -m venv --without-pip {}", dir.display()),
            )?;
            run(
                Command::new(&py).args(["-c", BOOTSTRAP_PIP]),
                "installing pip from PyPI",
            )?;
        }
    }
    run(
        Command::new(&py)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
            ])
            .args(ROBOSUITE_PINS),
        &format!("pip install {}", ROBOSUITE_PINS.join(" ")),
    )?;
    Ok(py)
}

/// Makes every robosuite task and one task of each other suite in a worker on `interpreter`,
/// resets each and steps it once.
pub fn check(interpreter: &Path) -> Result<(), String> {
    let suites = SUITES
        .iter()
        .map(|s| format!("{}:{}", s.family, s.tasks[0]));
    for task in ROBOSUITE_TASKS.map(String::from).into_iter().chain(suites) {
        let task = task.as_str();
        let start = Instant::now();
        let mut config = remote_config_on(task, interpreter.to_path_buf());
        config.max_restarts = 0;
        let mut env = RemoteEnv::start(config).map_err(|e| format!("{task}: {e}"))?;
        env.try_reset(0).map_err(|e| format!("{task}: {e}"))?;
        let zeros = vec![0.0; manirep_sim::Env::spec(&env).action_dim];
        env.try_step(&zeros, true)
            .map_err(|e| format!("{task}: {e}"))?;
        let versions = env.hello().get("python").cloned().unwrap_or_default();
        eprintln!(
            "{task}: made, reset and stepped in {:.1} s (Python {versions})",
            start.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
