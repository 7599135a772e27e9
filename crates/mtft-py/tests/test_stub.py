"""The typed stub matches the native module (mypy's stubtest), when mypy is installed."""

import subprocess
import sys

import pytest


def test_stub_matches_the_runtime_module():
    pytest.importorskip("mypy.stubtest", reason="mypy is not installed (pip install mypy)")
    proc = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "mtft", "--ignore-disjoint-bases"],
        capture_output=True, text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
