#!/usr/bin/env bash
# Install what the tests need on a Debian or Ubuntu machine with Rust and Python 3, and nothing
# else: system libraries (apt, as root or through sudo), rustfmt and clippy, and two Python
# environments in the checkout. Safe to rerun: what is present is kept.
#   .venv-ci         zarr 3, for the test that reads manirep's stores from Python
#   .venv-robosuite  the worker environment (robosuite 1.5.2, metaworld 3.1.1,
#                    gymnasium-robotics 1.4.2, mujoco 3.3.0, rerun-sdk 0.46.1; about 1.6 GB;
#                    docs/WORKER.md)
set -euo pipefail
cd "$(dirname "$0")/.."

as_root() {
  if [ "$(id -u)" = 0 ]; then "$@"
  elif command -v sudo >/dev/null 2>&1; then sudo "$@"
  else echo "setup-tests.sh: installing system packages needs root or sudo: $*" >&2; return 1
  fi
}
updated=0
apt_install() {
  [ $updated = 1 ] || { as_root apt-get update -qq; updated=1; }
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@"
}
have_lib() { (ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null) | grep -q "$1 "; }

command -v cargo >/dev/null || { echo "setup-tests.sh: cargo is required (rustup, stable 1.95)" >&2; exit 1; }
# robosuite's pins (numpy 1.26.4) have wheels for Python 3.9-3.12 and zarr 3 needs 3.11, so
# both environments take the first Python 3.11 or 3.12 found (Debian 12: 3.11, Ubuntu 24.04:
# 3.12); MANIREP_TEST_PYTHON names another.
pick_python() {
  for p in ${MANIREP_TEST_PYTHON:-} python3.12 python3.11 python3; do
    command -v "$p" >/dev/null 2>&1 || continue
    case $("$p" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null) in
      3.11|3.12) command -v "$p"; return 0 ;;
    esac
  done
  return 1
}
py=$(pick_python) || {
  echo "setup-tests.sh: no Python 3.11 or 3.12 found (have: $(python3 --version 2>&1)); robosuite 1.5.2's pinned numpy has no wheels for newer ones. Install one (apt, pyenv, uv) and set MANIREP_TEST_PYTHON to it." >&2
  exit 1
}
ver=$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])')

need=()
# A C compiler and linker (Rust links through cc; blosc-src builds Zarr v2's Blosc codec).
command -v cc >/dev/null 2>&1 || need+=(build-essential)
# oneDNN 2.6, the CPU convolution library (loaded at run time; the tests hold it against
# burn's kernels and finite differences).
have_lib libdnnl.so.2 || need+=(libdnnl-dev)
# Chipmunk 2D 7.0.3, PushT's physics (gym-pusht's own library; the replay test holds it
# against recorded gym-pusht trajectories).
have_lib libchipmunk.so.7 || need+=(libchipmunk7)
# Headless rendering of the worker's MuJoCo scenes: EGL on Mesa's software renderer; and the
# libraries robosuite's PyOpenGL and OpenCV's wheel load (found missing on a fresh Debian 12).
have_lib libEGL_mesa.so.0 || need+=(libegl1 libegl-mesa0 libgl1-mesa-dri)
have_lib libGL.so.1 || need+=(libgl1)
have_lib libglib-2.0.so.0 || need+=(libglib2.0-0)
have_lib libSM.so.6 || need+=(libsm6 libice6)
have_lib libXext.so.6 || need+=(libxext6)
# A one-node Slurm for the Slurm executor's test (tools/slurm-local.sh starts it).
[ -x /usr/sbin/slurmctld ] && [ -x /usr/sbin/slurmd ] && command -v sbatch >/dev/null && [ -x /usr/sbin/munged ] ||
  need+=(slurmctld slurmd slurm-client munge)
# FFmpeg with dav1d and SVT-AV1: LeRobot's AV1 videos, decoded on import and encoded on export.
command -v ffmpeg >/dev/null && command -v ffprobe >/dev/null || need+=(ffmpeg)
# Python's headers: robosuite's input dependency (evdev) builds from source.
"$py" -c 'import os, sys, sysconfig; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' ||
  need+=("python$ver-dev")
[ ${#need[@]} = 0 ] || apt_install "${need[@]}"
rustup component add rustfmt clippy >/dev/null 2>&1 || true

# A virtual environment with pip, also where Debian's python3-venv (ensurepip) is missing:
# installed with apt where that is allowed, else pip bootstrapped from its wheel on PyPI.
make_venv() {
  local dir=$1
  rm -rf "$dir"
  "$py" -m venv "$dir" 2>/dev/null && return 0
  rm -rf "$dir"
  if apt_install "python$ver-venv" 2>/dev/null; then
    "$py" -m venv "$dir" && return 0
    rm -rf "$dir"
  fi
  echo "setup-tests.sh: no ensurepip for $py; bootstrapping pip from PyPI into $dir" >&2
  "$py" -m venv --without-pip "$dir"
  "$dir/bin/python" crates/bridge/python/bootstrap_pip.py
}

if [ ! -x .venv-ci/bin/python ] || ! .venv-ci/bin/python -c 'import zarr, sys; sys.exit(int(zarr.__version__.split(".")[0]) < 3)' 2>/dev/null; then
  make_venv .venv-ci
  .venv-ci/bin/python -m pip install -q "zarr>=3,<4"
fi
# The pins are `manirep setup robosuite`'s, read from crates/bridge/src/setup.rs so that the
# two never differ; the tests against real robosuite use this interpreter.
pins=$(sed -n '/pub const ROBOSUITE_PINS/,/^];/p' crates/bridge/src/setup.rs | grep -oE '^\s*"[^"]+==[^"]+"' | tr -d ' "')
[ -n "$pins" ] || { echo "setup-tests.sh: no ROBOSUITE_PINS in crates/bridge/src/setup.rs" >&2; exit 1; }
if [ ! -x .venv-robosuite/bin/python ] || ! .venv-robosuite/bin/python -c 'import robosuite, mujoco, metaworld, gymnasium_robotics, umap, sklearn, rerun' 2>/dev/null; then
  [ -x .venv-robosuite/bin/python ] || make_venv .venv-robosuite
  mapfile -t pin_list <<< "$pins"   # one pin per line, never globbed ([numpy1])
  .venv-robosuite/bin/python -m pip install -q "${pin_list[@]}"
fi
