#!/usr/bin/env bash
# Runs every test: the Rust workspace (release profile, shared with the set-up build).
#   bash scripts/test.sh
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --release --locked
