#!/usr/bin/env bash
# Sets everything up on a fresh machine and runs the main job on the shipped default.
#   bash scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== Python packages (requirements-dev.txt)"
python3 -m pip install --quiet --disable-pip-version-check -r requirements-dev.txt

echo "== Rust workspace (release)"
cargo build --workspace --release --locked

echo "== Python package: abi3 wheel (release), installed with pip"
# The wheel ships the repository's default weights (models/<preset>.safetensors) when
# there are any: they are copied into the package folder (git-ignored) before the build.
models_dir=crates/mtft-py/python/mtft/models
rm -rf "$models_dir"
if compgen -G "models/*.safetensors" > /dev/null; then
  mkdir -p "$models_dir"
  cp models/*.safetensors "$models_dir"/
fi
rm -rf target/wheels/setup
python3 -m maturin build --release --locked -m crates/mtft-py/Cargo.toml -o target/wheels/setup
python3 -m pip install --quiet --disable-pip-version-check --force-reinstall --no-deps \
  target/wheels/setup/mtft-*.whl
python3 -c "import mtft; print('mtft', mtft.__version__, 'from', mtft.__file__)"

echo "== mtft predict: a forecast at the end of a real Argoverse log, shipped default model and a Kalman baseline"
mkdir -p target/example
# models/argoverse.safetensors is the default for urban logs (README, "The default model").
./target/release/mtft predict -i fixtures/logs/argoverse1/1.csv --at end -m mtft,kf-cv \
  -o target/example/forecast.csv --plot target/example/forecast.svg
head -3 target/example/forecast.csv
./target/release/mtft eval -i fixtures/logs/argoverse1 -m mtft,kf-cv --buckets none
./target/release/mtft info --weights models/argoverse.safetensors
