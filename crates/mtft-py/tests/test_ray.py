"""`mtft.ray.predict_logs`: the rows of `mtft predict -o .csv`, from Ray tasks and actors."""

import csv
import math
import os
import shutil
import subprocess
import sys

import pytest

from conftest import LOGS, TINY_WEIGHTS, run_cli

try:
    import ray
except ImportError:
    ray = None

needs_ray = pytest.mark.skipif(
    ray is None, reason="ray is not installed: pip install 'ray[data]' (requirements-dev.txt)"
)

CSV_COLUMNS = ["recording", "target_id", "prediction_time", "model", "step", "time",
               "x", "y", "true_x", "true_y"]


@pytest.fixture(scope="session")
def ray_session():
    """One local Ray instance of 2 CPUs for every test here (start-up takes seconds)."""
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    yield
    ray.shutdown()


def key(r):
    """A row as comparable values: floats as floats (the CLI prints the shortest form
    that reads back to the same float), empty truth cells as None."""
    out = []
    for c in CSV_COLUMNS:
        v = r[c]
        if c in ("recording", "target_id", "model"):
            out.append(v)
        elif c == "step":
            out.append(int(v))
        elif v is None or v == "":
            out.append(None)
        else:
            out.append(float(v))
    return tuple(out)


def cli_rows(mtft_bin, tmp_path, inputs, *flags, threads=1):
    """The CLI's rows, its forward pass on `threads` threads: the last bits of an f32
    forward pass depend on the thread count, and the actors use one by default."""
    out = tmp_path / "cli.csv"
    env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    args = [str(mtft_bin), "predict", "-i", *map(str, inputs), "-o", str(out), "-q", *map(str, flags)]
    proc = subprocess.run(args, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr
    with open(out) as f:
        return [key(r) for r in csv.DictReader(f)]


def ray_rows(paths, **kw):
    import mtft.ray

    kw.setdefault("concurrency", 1)
    return mtft.ray.predict_logs(paths, **kw).take_all()


def same_rows(ours, theirs):
    """Every row equal, bit for bit; the logs' order is free, a log's own order is the CLI's."""
    assert len(ours) == len(theirs)
    by_log = {}
    for r in ours:
        by_log.setdefault(r["path"], []).append(key(r))
    # Rows of one log stay together and in the CLI's order.
    theirs_by_rec = {}
    for r in theirs:
        theirs_by_rec.setdefault(r[0], []).append(r)
    for path, rows in by_log.items():
        assert rows == theirs_by_rec[rows[0][0]], path
    assert sorted(map(str, sum(by_log.values(), []))) == sorted(map(str, theirs))


@needs_ray
def test_argoverse_logs_equal_the_cli(mtft_bin, tmp_path, ray_session):
    folder = LOGS / "argoverse1"
    theirs = cli_rows(mtft_bin, tmp_path, [folder], "--stride", "30")
    ours = ray_rows(folder, stride=30)
    assert {r["error"] for r in ours} == {None}
    assert {os.path.basename(r["path"]) for r in ours} == {"1.csv", "10.csv", "148.csv", "240.csv"}
    assert any(r["true_x"] is None for r in ours) and any(r["true_x"] is not None for r in ours)
    same_rows(ours, theirs)


@needs_ray
def test_actors_on_two_threads_equal_the_cli_on_two(mtft_bin, tmp_path, ray_session):
    log = LOGS / "argoverse1" / "10.csv"
    two = cli_rows(mtft_bin, tmp_path, [log], "--stride", "30", threads=2)
    one = cli_rows(mtft_bin, tmp_path, [log], "--stride", "30", threads=1)
    assert one != two, "this log's positions do not depend on the threads: the test shows nothing"
    same_rows(ray_rows(log, stride=30, threads=2), two)


@needs_ray
def test_ngsim_in_feet_and_scene_options_equal_the_cli(mtft_bin, tmp_path, ray_session):
    folder = LOGS / "ngsim"
    flags = ["-w", TINY_WEIGHTS, "--stride", "10", "-k", "3", "--at", "end"]
    theirs = cli_rows(mtft_bin, tmp_path, [folder], *flags)
    ours = ray_rows(folder, weights=TINY_WEIGHTS, stride=10, max_neighbours=3, at="end")
    same_rows(ours, theirs)
    # Feet, as the CLI writes NGSIM: the same forecast in metres is 0.3048 times these.
    metres = ray_rows(folder, weights=TINY_WEIGHTS, stride=10, max_neighbours=3, at="end", units="m")
    feet = {key(r)[:6]: r["x"] for r in ours}
    for r in metres[:50]:
        assert r["x"] == pytest.approx(feet[key(r)[:6]] * 0.3048, abs=1e-4)


@needs_ray
def test_named_weights_and_replay_targets_equal_the_cli(mtft_bin, tmp_path, ray_session):
    log = LOGS / "highd" / "01_tracks.csv"
    flags = ["-m", f"tiny={TINY_WEIGHTS}", "--targets", "auto", "--stride", "25"]
    theirs = cli_rows(mtft_bin, tmp_path, [log], *flags)
    ours = ray_rows(log, model=f"tiny={TINY_WEIGHTS}", targets="auto", stride=25)
    assert {r["model"] for r in ours} == {"tiny"}
    assert all(r["true_x"] is not None for r in ours), "replay rules: complete futures only"
    same_rows(ours, theirs)


@needs_ray
def test_a_bad_log_is_reported_by_path_and_the_others_kept(mtft_bin, tmp_path, ray_session):
    folder = tmp_path / "fleet"
    folder.mkdir()
    for name in ("1.csv", "148.csv"):
        shutil.copy(LOGS / "argoverse1" / name, folder / name)
    bad = folder / "2.csv"
    bad.write_text((LOGS / "argoverse1" / "1.csv").read_text().replace("AGENT", "AGENT,oops", 1))
    short = folder / "3.csv"  # one frame: no scene, so no row (as in `mtft predict`)
    lines = (LOGS / "argoverse1" / "1.csv").read_text().splitlines()
    short.write_text("\n".join(lines[:2]) + "\n")
    # The CLI stops at the bad log (exit 1, nothing written).
    assert run_cli(mtft_bin, "predict", "-i", folder, "-o", tmp_path / "x.csv", check=False).returncode == 1
    theirs = cli_rows(mtft_bin, tmp_path, [folder / "1.csv", folder / "148.csv"], "--at", "end")
    ours = ray_rows(folder, at="end")
    errors = [r for r in ours if r["error"] is not None]
    assert len(errors) == 1
    assert errors[0]["path"] == str(bad)
    assert str(bad) in errors[0]["error"] and "line 2" in errors[0]["error"], errors[0]["error"]
    assert all(errors[0][c] is None for c in CSV_COLUMNS)
    assert not any(r["path"] == str(short) for r in ours)
    same_rows([r for r in ours if r["error"] is None], theirs)


@needs_ray
def test_a_time_outside_a_log_is_that_logs_error(ray_session):
    ours = ray_rows([LOGS / "argoverse1" / "1.csv", LOGS / "highd" / "01_tracks.csv"],
                    weights=TINY_WEIGHTS, at=3.0)
    errors = {os.path.basename(r["path"]): r["error"] for r in ours if r["error"]}
    assert list(errors) == ["01_tracks.csv"] and "3" in errors["01_tracks.csv"]
    assert any(r["error"] is None for r in ours)


@needs_ray
def test_written_csv_reads_back_with_the_cli_columns(tmp_path, ray_session):
    import mtft.ray

    ds = mtft.ray.predict_logs(LOGS / "argoverse1" / "1.csv", at="end", concurrency=1)
    ds.write_csv(str(tmp_path / "out"))
    files = sorted((tmp_path / "out").glob("*.csv"))
    with open(files[0]) as f:
        header = next(csv.reader(f))
    assert header == list(mtft.ray.COLUMNS)
    assert header[: len(CSV_COLUMNS)] == CSV_COLUMNS


def test_usage_errors_are_raised_before_any_work(tmp_path):
    if ray is None:
        pytest.skip("ray is not installed: pip install 'ray[data]' (requirements-dev.txt)")
    import mtft.ray

    with pytest.raises(ValueError, match="baselines"):
        mtft.ray.predict_logs(LOGS / "argoverse1", model="kf-cv")
    with pytest.raises(ValueError, match="NAME=FILE"):
        mtft.ray.predict_logs(LOGS / "argoverse1", model="lstm")
    with pytest.raises(TypeError, match="radiuss"):
        mtft.ray.predict_logs(LOGS / "argoverse1", radiuss=3.0)
    with pytest.raises(FileNotFoundError):
        mtft.ray.predict_logs(LOGS / "argoverse1", weights="no-such.safetensors")
    with pytest.raises(ValueError, match="no .csv"):
        mtft.ray.predict_logs(tmp_path)


def test_import_mtft_does_not_import_ray_and_mtft_ray_names_the_extra():
    code = (
        "import sys, mtft\n"
        "assert 'ray' not in sys.modules, 'import mtft imported ray'\n"
        "sys.modules['ray'] = None\n"
        "try:\n"
        "    import mtft.ray\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "pip install 'mtft[ray]'" in out.stdout
