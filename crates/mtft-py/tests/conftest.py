"""Shared fixtures: the repository's files and the `mtft` binary the tests compare with."""

import os
import pathlib
import subprocess

import numpy as np
import pytest

import mtft

ROOT = pathlib.Path(__file__).resolve().parents[3]
FIXTURES = ROOT / "fixtures"
TINY_WEIGHTS = FIXTURES / "tiny" / "tiny.safetensors"
TINY_CASE = FIXTURES / "tiny" / "tiny_case.safetensors"
LOGS = FIXTURES / "logs"


@pytest.fixture(scope="session")
def mtft_bin() -> pathlib.Path:
    """The release binary built by scripts/setup.sh (or $MTFT_BIN). In CI it must exist."""
    path = pathlib.Path(os.environ.get("MTFT_BIN", ROOT / "target" / "release" / "mtft"))
    if not path.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"{path} is missing: scripts/setup.sh builds it")
        pytest.skip(f"{path} is missing (run `cargo build --workspace --release`)")
    return path


def run_cli(mtft_bin, *args, check=True):
    """Runs `mtft ARGS`; returns the completed process (stderr captured as text)."""
    proc = subprocess.run([str(mtft_bin), *map(str, args)], capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise AssertionError(f"mtft {' '.join(map(str, args))} failed:\n{proc.stderr}")
    return proc


def cli_errors(proc) -> list:
    """The messages the CLI printed for its error: the `error:` line, then each
    `caused by:` line (the CLI adds context such as "loading weights W" around the
    library's message)."""
    assert proc.returncode == 1, proc.stderr
    out = []
    for line in proc.stderr.splitlines():
        line = line.strip()
        for prefix in ("error: ", "caused by: "):
            if line.startswith(prefix):
                out.append(line[len(prefix):])
    assert out, proc.stderr
    return out


@pytest.fixture(scope="session")
def tiny_model() -> mtft.Model:
    return mtft.Model.load(TINY_WEIGHTS)


@pytest.fixture(scope="session")
def tiny_case() -> dict:
    return mtft.read_batch(TINY_CASE)


@pytest.fixture(scope="session")
def highd_batch() -> dict:
    """39 highD scenes of 1 to 5 vehicles (L = 15, the tiny model's preset)."""
    return mtft.prepare(LOGS / "highd" / "01_tracks.csv", preset="highd")


def arrays(batch):
    return batch["history"], batch["observed"], batch["scene_sizes"]


def hide_steps(batch, seed=0, share=0.4):
    """A copy of the batch with a share of the history steps marked missing (NaN)."""
    rng = np.random.default_rng(seed)
    history = batch["history"].copy()
    observed = batch["observed"].copy()
    hidden = rng.random(observed.shape) < share
    hidden[:, -1] = False
    observed[hidden] = 0
    history[hidden] = np.nan
    return dict(batch, history=history, observed=observed)
