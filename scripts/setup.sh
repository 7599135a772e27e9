#!/usr/bin/env bash
# Sets everything up on a fresh machine and runs the main job on the shipped default.
#   bash scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== Python packages (requirements-dev.txt)"
python3 -m pip install --quiet --disable-pip-version-check -r requirements-dev.txt

echo "== Rust workspace (release)"
cargo build --workspace --release --locked

echo "== mtft predict on the shipped fixture"
mkdir -p target/example
./target/release/mtft predict \
  --weights fixtures/tiny/tiny.safetensors \
  --input fixtures/tiny/tiny_case.safetensors \
  --output target/example/prediction.safetensors
./target/release/mtft info --batch fixtures/tiny/tiny_case.safetensors | head -3
