#!/usr/bin/env bash
# Runs every test: the Rust workspace (release profile, shared with the set-up build), then
# the Python package's tests (pytest, against the wheel the set-up installed and the
# release binary).
#   bash scripts/test.sh
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --release --locked
python3 -m pytest crates/mtft-py/tests -q
