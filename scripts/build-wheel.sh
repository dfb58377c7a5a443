#!/usr/bin/env bash
# Builds the `herd` Python wheel (crates/py) in release mode with the herd binary bundled
# (herd/_bin/herd, what herd.train runs), into target/wheels/. Needs maturin (PyPI):
#   python3 -m venv .py-venv && .py-venv/bin/pip install maturin==1.13.0
#   scripts/build-wheel.sh [.py-venv/bin/maturin]
# Then: pip install target/wheels/herd-*.whl (one abi3 wheel for CPython >= 3.9 on this platform).
set -euo pipefail
cd "$(dirname "$0")/.."
maturin=${1:-${MATURIN:-maturin}}
cargo build --release --locked -p herd-cli --bin herd
mkdir -p crates/py/python/herd/_bin
cp target/release/herd crates/py/python/herd/_bin/herd
"$maturin" build --release --locked -m crates/py/Cargo.toml --out target/wheels
ls -l target/wheels/
