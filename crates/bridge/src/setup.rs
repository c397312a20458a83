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
pub const ROBOSUITE_PINS: [&str; 10] = [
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

fn create_venv(dir: &Path) -> Result<PathBuf, String> {
    let py = dir.join("bin/python");
    if !py.exists() {
        let base = std::env::var("MANIREP_SETUP_PYTHON").unwrap_or_else(|_| "python3".into());
        run(
            Command::new(&base).args(["-m", "venv"]).arg(dir),
            &format!("{base} -m venv {}", dir.display()),
        )?;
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
