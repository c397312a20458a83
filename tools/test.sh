#!/usr/bin/env bash
# The tests, as CI runs them, on a fresh machine too: install what they need
# (tools/setup-tests.sh), then formatting, clippy, every test binary (--no-fail-fast: all run
# even when one fails), and the kernel, convolution and CPU tests again with the instruction
# set capped at AVX2. Exits non-zero if anything failed.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup-tests.sh
export MANIREP_ZARR3_PYTHON="$PWD/.venv-ci/bin/python" MANIREP_ROBOSUITE_PYTHON="$PWD/.venv-robosuite/bin/python"
cargo fmt --all --check
cargo clippy --workspace --all-targets -- -D warnings
all=0
cargo test --workspace --no-fail-fast || all=$?
avx2=0
ONEDNN_MAX_CPU_ISA=AVX2 cargo test --workspace --no-fail-fast --test conv --test cpu --test simd --test norm --test decoders --test kernels || avx2=$?
[ $all = 0 ] && [ $avx2 = 0 ]
