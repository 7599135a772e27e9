"""`mtft.ray.predict_logs`: the rows of `mtft predict -o .csv`, from Ray tasks and actors."""

import csv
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


def cli_rows(mtft_bin, tmp_path, inputs, *flags):
    out = tmp_path / "cli.csv"
    run_cli(mtft_bin, "predict", "-i", *inputs, "-o", out, "-q", *flags)
    with open(out) as f:
        return [key(r) for r in csv.DictReader(f)]


def ray_rows(paths, **kw):
    import mtft.ray

    kw.setdefault("concurrency", 1)
    return mtft.ray.predict_logs(paths, **kw).take_all()


def same_rows(ours, theirs):
    """The CLI's rows, a log's rows together and in the CLI's order: the logs' rows one
    after the other in the CLI's order of the logs. Everything is equal but the
    predicted x and y, which may differ by one unit of their last digit (1e-4) in a few
    rows: the last bits of the f32 forward pass depend on the batch it ran in and the
    threads, and rounding to 1e-4 shows them where a value lies on a rounding boundary."""
    import mtft.ray

    by_log = {}
    for r in ours:
        by_log.setdefault(r["path"], []).append(key(r))
    in_order = []
    for path in sorted(by_log, key=mtft.ray._natural_key):  # the CLI's folder order
        in_order.extend(by_log[path])
    assert len(in_order) == len(theirs)
    xy = CSV_COLUMNS.index("x"), CSV_COLUMNS.index("y")
    last_digit = 0
    for i, (a, b) in enumerate(zip(in_order, theirs)):
        assert [v for k, v in enumerate(a) if k not in xy] == [v for k, v in enumerate(b) if k not in xy], i
        for k in xy:
            assert abs(a[k] - b[k]) <= 1.000001e-4, (i, a, b)
        last_digit += a[xy[0]] != b[xy[0]] or a[xy[1]] != b[xy[1]]
    assert last_digit <= max(1, len(theirs) // 100), f"{last_digit} of {len(theirs)} rows differ"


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
def test_ngsim_in_feet_and_scene_options_equal_the_cli(mtft_bin, tmp_path, ray_session):
    folder = LOGS / "ngsim"
    flags = ["-w", TINY_WEIGHTS, "--stride", "10", "-k", "3", "--at", "end"]
    theirs = cli_rows(mtft_bin, tmp_path, [folder], *flags)
    ours = ray_rows(folder, weights=TINY_WEIGHTS, stride=10, max_neighbours=3, at="end")
    same_rows(ours, theirs)
    # Feet, as the CLI writes NGSIM: the same forecast in metres is 0.3048 times these.
    metres = ray_rows(folder, weights=TINY_WEIGHTS, stride=10, max_neighbours=3, at="end", units="m")
    feet = {(r["path"],) + key(r)[:6]: r["x"] for r in ours}
    assert len(metres) == len(ours)
    for r in metres:
        assert r["x"] == pytest.approx(feet[(r["path"],) + key(r)[:6]] * 0.3048, abs=1e-4)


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
    lines = (LOGS / "argoverse1" / "1.csv").read_text().splitlines()
    row = lines[1].split(",")
    row[3] = "abc"  # X on line 2
    bad.write_text("\n".join([lines[0], ",".join(row)] + lines[2:]) + "\n")
    short = folder / "3.csv"  # one frame, under --min-history 2: no scene, no row
    short.write_text("\n".join(lines[:2]) + "\n")
    # The CLI stops at the bad log (exit 1, nothing written).
    assert run_cli(mtft_bin, "predict", "-i", folder, "-o", tmp_path / "x.csv", check=False).returncode == 1
    good = [folder / "1.csv", folder / "148.csv", short]
    theirs = cli_rows(mtft_bin, tmp_path, good, "--at", "end", "--min-history", "2")
    ours = ray_rows(folder, at="end", min_history=2)
    errors = [r for r in ours if r["error"] is not None]
    assert len(errors) == 1
    assert errors[0]["path"] == str(bad)
    assert f"{bad}:2:4" in errors[0]["error"] and "abc" in errors[0]["error"], errors[0]["error"]
    assert all(errors[0][c] is None for c in CSV_COLUMNS)
    assert not any(r["path"] == str(short) for r in ours)
    same_rows([r for r in ours if r["error"] is None], theirs)


@needs_ray
def test_a_bad_log_whose_path_reads_like_no_scene_still_gives_its_row(tmp_path, ray_session):
    # The folder's name holds the words of the no-scene message: errors are told apart
    # by their type, so the malformed log is reported and the short one gives no row.
    folder = tmp_path / "no scene could be built"
    folder.mkdir()
    lines = (LOGS / "argoverse1" / "1.csv").read_text().splitlines()
    row = lines[1].split(",")
    row[3] = "abc"
    bad = folder / "2.csv"
    bad.write_text("\n".join([lines[0], ",".join(row)] + lines[2:]) + "\n")
    short = folder / "3.csv"
    short.write_text("\n".join(lines[:2]) + "\n")
    ours = ray_rows(folder, at="end", min_history=2)
    assert [r["path"] for r in ours] == [str(bad)]
    assert "abc" in ours[0]["error"], ours[0]["error"]


@needs_ray
def test_same_stems_are_named_as_the_cli_names_them(mtft_bin, tmp_path, ray_session):
    for sub in ("a", "b"):
        (tmp_path / "logs" / sub).mkdir(parents=True)
        shutil.copy(LOGS / "argoverse1" / "1.csv", tmp_path / "logs" / sub / "1.csv")
    a1 = tmp_path / "logs" / "a" / "1.csv"
    theirs = cli_rows(mtft_bin, tmp_path, [tmp_path / "logs"], "--at", "end")
    ours = ray_rows([a1, tmp_path / "logs"], at="end")
    assert {r[0] for r in theirs} == {r["recording"] for r in ours} == {"a/1", "b/1"}
    same_rows(ours, theirs)


@needs_ray
def test_a_time_outside_a_log_is_that_logs_error(ray_session):
    ours = ray_rows([LOGS / "argoverse1" / "1.csv", LOGS / "highd" / "01_tracks.csv"],
                    weights=TINY_WEIGHTS, at=3.0)
    errors = {os.path.basename(r["path"]): r["error"] for r in ours if r["error"]}
    # Argoverse's clock is in the 1e8 s: 3.0 s lies before 1.csv; highD's starts at 0.
    assert list(errors) == ["1.csv"] and "3" in errors["1.csv"], errors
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
