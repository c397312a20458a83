//! Where the worker's Python comes from: the worker package embedded in this binary (unpacked
//! once per version into manirep's data directory, so an installed binary needs no source
//! tree), and the interpreter of each task family.

use std::path::{Path, PathBuf};

/// The worker package's files, embedded at build time.
const PACKAGE: &[(&str, &str)] = &[
    (
        "__init__.py",
        include_str!("../python/manirep_worker/__init__.py"),
    ),
    (
        "__main__.py",
        include_str!("../python/manirep_worker/__main__.py"),
    ),
    (
        "protocol.py",
        include_str!("../python/manirep_worker/protocol.py"),
    ),
    (
        "server.py",
        include_str!("../python/manirep_worker/server.py"),
    ),
    ("toy.py", include_str!("../python/manirep_worker/toy.py")),
    (
        "modality.py",
        include_str!("../python/manirep_worker/modality.py"),
    ),
    ("tsne.py", include_str!("../python/manirep_worker/tsne.py")),
    (
        "rerun_log.py",
        include_str!("../python/manirep_worker/rerun_log.py"),
    ),
    (
        "video_frames.py",
        include_str!("../python/manirep_worker/video_frames.py"),
    ),
    (
        "robosuite_env.py",
        include_str!("../python/manirep_worker/robosuite_env.py"),
    ),
    (
        "robosuite_expert.py",
        include_str!("../python/manirep_worker/robosuite_expert.py"),
    ),
    (
        "fetch_env.py",
        include_str!("../python/manirep_worker/fetch_env.py"),
    ),
    (
        "adroit_env.py",
        include_str!("../python/manirep_worker/adroit_env.py"),
    ),
    (
        "kitchen_env.py",
        include_str!("../python/manirep_worker/kitchen_env.py"),
    ),
    ("ood.py", include_str!("../python/manirep_worker/ood.py")),
    (
        "mujoco_views.py",
        include_str!("../python/manirep_worker/mujoco_views.py"),
    ),
    (
        "metaworld_env.py",
        include_str!("../python/manirep_worker/metaworld_env.py"),
    ),
    (
        "rigid_flow.py",
        include_str!("../python/manirep_worker/rigid_flow.py"),
    ),
    (
        "task_names.py",
        include_str!("../python/manirep_worker/task_names.py"),
    ),
    (
        "robomimic_file.py",
        include_str!("../python/manirep_worker/robomimic_file.py"),
    ),
];

/// manirep's data directory: `$MANIREP_HOME`, else `$XDG_DATA_HOME/manirep`, else
/// `~/.local/share/manirep`.
pub fn data_dir() -> PathBuf {
    if let Some(home) = std::env::var_os("MANIREP_HOME") {
        return PathBuf::from(home);
    }
    if let Some(xdg) = std::env::var_os("XDG_DATA_HOME") {
        return PathBuf::from(xdg).join("manirep");
    }
    let home = std::env::var_os("HOME").map_or_else(std::env::temp_dir, PathBuf::from);
    home.join(".local/share/manirep")
}

/// FNV-1a over the package, naming its unpacked directory so versions never mix.
fn package_hash() -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for (name, text) in PACKAGE {
        for b in name.bytes().chain(text.bytes()) {
            h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

/// The directory to put on `PYTHONPATH`: holds `manirep_worker/` with this binary's files.
/// Written into a temporary directory and renamed, so concurrent starts never see half a
/// package.
pub fn worker_package() -> Result<PathBuf, String> {
    let root = data_dir().join("worker");
    let dir = root.join(format!("{:016x}", package_hash()));
    if dir.join("manirep_worker").join("server.py").is_file() {
        return Ok(dir);
    }
    let fail = |e: std::io::Error| format!("cannot unpack the worker into {}: {e}", root.display());
    std::fs::create_dir_all(&root).map_err(fail)?;
    let tmp = root.join(format!(
        ".tmp-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let pkg = tmp.join("manirep_worker");
    std::fs::create_dir_all(&pkg).map_err(fail)?;
    for (name, text) in PACKAGE {
        std::fs::write(pkg.join(name), text).map_err(fail)?;
    }
    match std::fs::rename(&tmp, &dir) {
        Ok(()) => Ok(dir),
        // Another process got there first: its copy is identical.
        Err(_) if dir.join("manirep_worker").join("server.py").is_file() => {
            let _ = std::fs::remove_dir_all(&tmp);
            Ok(dir)
        }
        Err(e) => Err(fail(e)),
    }
}

/// The file in which `manirep setup robosuite` records the interpreter it prepared.
pub fn robosuite_record() -> PathBuf {
    data_dir().join("robosuite-python")
}

/// The default virtual environment `manirep setup robosuite` creates.
pub fn robosuite_venv() -> PathBuf {
    data_dir().join("venv-robosuite")
}

/// The interpreter for robosuite workers: `$MANIREP_ROBOSUITE_PYTHON`, else the one
/// `manirep setup robosuite` recorded.
/// Run `python -m manirep_worker.<module> <arg>` with the worker environment's interpreter and
/// return its stdout; a failure is one line: `what`, the interpreter, the exit status, the
/// last line of its stderr and `hint`.
pub fn run_module(module: &str, arg: &Path, what: &str, hint: &str) -> Result<Vec<u8>, String> {
    let python = robosuite_python()?;
    let package = worker_package()?;
    let out = std::process::Command::new(&python)
        .env("PYTHONPATH", &package)
        .args(["-m", &format!("manirep_worker.{module}")])
        .arg(arg)
        .stdin(std::process::Stdio::null())
        .output()
        .map_err(|e| format!("starting {}: {e}", python.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err
            .lines()
            .rev()
            .find(|l| !l.trim().is_empty())
            .unwrap_or("");
        return Err(format!(
            "{what} in {} failed ({}): {last}{hint}",
            python.display(),
            out.status
        ));
    }
    Ok(out.stdout)
}

pub fn robosuite_python() -> Result<PathBuf, String> {
    const FIX: &str = "run `manirep setup robosuite` (or set MANIREP_ROBOSUITE_PYTHON to a Python with robosuite 1.5.2)";
    if let Some(p) = std::env::var_os("MANIREP_ROBOSUITE_PYTHON") {
        let p = PathBuf::from(p);
        return if is_executable(&p) {
            Ok(p)
        } else {
            Err(format!(
                "MANIREP_ROBOSUITE_PYTHON={} is not an executable file: {FIX}",
                p.display()
            ))
        };
    }
    let record = robosuite_record();
    let recorded = std::fs::read_to_string(&record)
        .map_err(|_| format!("no Python environment for robosuite: {FIX}"))?;
    let p = PathBuf::from(recorded.trim());
    if is_executable(&p) {
        Ok(p)
    } else {
        Err(format!(
            "the robosuite Python recorded in {} ({}) is gone: {FIX}",
            record.display(),
            p.display()
        ))
    }
}

/// The interpreter for the pure-Python test environment: `$MANIREP_PYTHON` or `python3`.
pub fn plain_python() -> PathBuf {
    std::env::var_os("MANIREP_PYTHON").map_or_else(|| PathBuf::from("python3"), PathBuf::from)
}

fn is_executable(p: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    p.metadata()
        .map(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
        .unwrap_or(false)
}
