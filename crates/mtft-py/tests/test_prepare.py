"""mtft.prepare (the track readers and scene builder) against `mtft prepare --split none`."""

import json

import numpy as np
import pytest
from safetensors.numpy import load_file

import mtft
from conftest import LOGS, cli_errors, run_cli

CASES = [
    ("argoverse1", "argoverse", []),
    ("highd/01_tracks.csv", "highd", []),
    ("ngsim/trajectories-0400-0415.txt", "ngsim", []),
    ("ngsim/combined.csv", "ngsim", []),
    # iargoverse selects OTHERS with real gaps by default; the INTERACTION log has none.
    ("interaction/vehicle_tracks_000.csv", "iargoverse", ["--targets", "all"]),
    ("generic/jittered.csv", "argoverse", ["--targets", "all", "-k", "3"]),
]


def kwargs_of(flags):
    out, it = {}, iter(flags)
    for flag in it:
        value = next(it)
        key = {"-k": "max_neighbours"}.get(flag, flag.lstrip("-").replace("-", "_"))
        out[key] = int(value) if key == "max_neighbours" else value
    return out


@pytest.mark.parametrize("log, preset, flags", CASES, ids=[c[0] for c in CASES])
def test_prepare_equals_the_cli(mtft_bin, tmp_path, log, preset, flags):
    path = LOGS / log
    run_cli(mtft_bin, "prepare", path, "--preset", preset, "-o", tmp_path, "--split", "none", "-q", *flags)
    cli_file = tmp_path / "all.safetensors"
    ours = mtft.prepare(path, preset=preset, **kwargs_of(flags))

    raw = load_file(cli_file)  # read independently of mtft
    for key in ("history", "observed", "scene_sizes", "future"):
        assert ours[key].dtype == raw[key].dtype, key
        np.testing.assert_array_equal(ours[key], raw[key], err_msg=key)
    cli = mtft.read_batch(cli_file)
    assert ours["metadata"] == cli["metadata"]
    for key in ("target_ids", "recordings", "row_ids", "preset"):
        assert ours[key] == cli[key], key
    np.testing.assert_array_equal(ours["prediction_times"], cli["prediction_times"])
    np.testing.assert_array_equal(ours["scene_frames"], cli["scene_frames"])
    # The decoded metadata is the file's JSON.
    assert ours["target_ids"] == json.loads(cli["metadata"]["mtft.target_ids"])
    assert ours["prediction_times"].tolist() == json.loads(cli["metadata"]["mtft.prediction_times"])
    b = len(ours["scene_sizes"])
    assert ours["stats"]["scenes"] == b > 0 and len(ours["target_ids"]) == b
    assert [r[0] for r in ours["row_ids"]] == ours["target_ids"]


def test_a_list_of_inputs_and_a_list_of_target_ids(mtft_bin, tmp_path):
    files = sorted((LOGS / "argoverse1").glob("*.csv"))
    whole = mtft.prepare(LOGS / "argoverse1", preset="argoverse")
    listed = mtft.prepare(files, preset="argoverse")
    # Folders are read in natural order (1, 10, 148, 240), the list as given.
    order = [f.stem for f in files]
    assert sorted(listed["recordings"]) == sorted(whole["recordings"]) and listed["recordings"] == order
    ids = mtft.prepare(LOGS / "highd" / "01_tracks.csv", preset="highd", targets=["2", "4"])
    run_cli(mtft_bin, "prepare", LOGS / "highd" / "01_tracks.csv", "--preset", "highd",
            "--targets", "ids:2,4", "-o", tmp_path, "--split", "none", "-q")
    cli = mtft.read_batch(tmp_path / "all.safetensors")
    assert set(ids["target_ids"]) == {"2", "4"} and ids["target_ids"] == cli["target_ids"]
    np.testing.assert_array_equal(ids["history"], cli["history"])


def test_prepared_scenes_predict_and_write(tiny_model, tmp_path):
    b = mtft.prepare(LOGS / "highd" / "01_tracks.csv", preset="highd")
    pred = tiny_model.predict(b["history"], b["observed"], b["scene_sizes"])
    assert pred.shape == b["future"].shape
    mtft.write_batch(tmp_path / "b.safetensors", b)
    again = mtft.read_batch(tmp_path / "b.safetensors")
    assert again["target_ids"] == b["target_ids"]


def test_reader_errors_are_the_cli_messages(mtft_bin, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time,id,x,y\n0.0,a,1.0,2.0\n0.1,a,oops,2.0\n")
    with pytest.raises(ValueError) as e:
        mtft.prepare(bad, preset="argoverse")
    proc = run_cli(mtft_bin, "prepare", bad, "--preset", "argoverse", "-o", tmp_path / "out", "--split", "none", check=False)
    assert str(e.value) in cli_errors(proc)
    assert str(e.value).startswith(f"{bad}:3:3 (column `x`)")
    # Skipping bad rows leaves too little for a scene: the CLI's "no scene" error.
    with pytest.raises(ValueError, match="no scene could be built"):
        mtft.prepare(bad, preset="argoverse", skip_bad_rows=True)
    with pytest.raises(FileNotFoundError):
        mtft.prepare(tmp_path / "nothing.csv", preset="argoverse")
    with pytest.raises(ValueError, match="unknown preset"):
        mtft.prepare(bad, preset="mars")
    with pytest.raises(ValueError, match="unknown neighbour rule"):
        mtft.prepare(bad, preset="argoverse", neighbours="nearest")
    with pytest.raises(ValueError, match="unknown format"):
        mtft.prepare(bad, preset="argoverse", format="xml")
