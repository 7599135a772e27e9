"""read_batch / write_batch: round trips, files the CLI reads, and file errors with the
CLI's messages."""

import numpy as np
import pytest
from safetensors.numpy import load_file

import mtft
from conftest import TINY_CASE, TINY_WEIGHTS, arrays, cli_errors, run_cli


def test_read_batch_gives_the_file_arrays(tiny_case):
    raw = load_file(TINY_CASE)
    assert tiny_case["history"].dtype == np.float32 and tiny_case["history"].shape == (8, 15, 2)
    assert tiny_case["observed"].dtype == np.uint8
    assert tiny_case["scene_sizes"].dtype == np.int64
    for key in ("history", "observed", "scene_sizes"):
        np.testing.assert_array_equal(tiny_case[key], raw[key])
    assert tiny_case["future"] is None
    assert tiny_case["preset"] == "highd"
    assert tiny_case["metadata"]["mtft.preset"] == "highd"
    # Not a prepared batch: no scene metadata.
    assert tiny_case["target_ids"] is None and tiny_case["prediction_times"] is None


def test_round_trip_with_future_and_metadata(tmp_path):
    rng = np.random.default_rng(0)
    h = rng.normal(size=(5, 4, 2)).astype(np.float32)
    o = (rng.random((5, 4)) < 0.7).astype(np.uint8)
    s = np.array([2, 3])
    f = rng.normal(size=(2, 6, 2))  # float64: converted
    path = tmp_path / "b.safetensors"
    mtft.write_batch(path, h, o, s, f, metadata={"note": "hello"}, preset="argoverse")
    b = mtft.read_batch(str(path))
    np.testing.assert_array_equal(b["history"], h)
    np.testing.assert_array_equal(b["observed"], o)
    np.testing.assert_array_equal(b["scene_sizes"], s)
    np.testing.assert_array_equal(b["future"], f.astype(np.float32))
    assert b["preset"] == "argoverse" and b["metadata"]["note"] == "hello"
    # A batch dict writes back to the same file contents.
    again = tmp_path / "again.safetensors"
    mtft.write_batch(again, b)
    assert again.read_bytes() == path.read_bytes()


def test_a_written_batch_is_what_the_cli_predicts_on(mtft_bin, tiny_model, tiny_case, tmp_path):
    h, o, s = arrays(tiny_case)
    path = tmp_path / "fortran.safetensors"
    mtft.write_batch(path, np.asfortranarray(h.astype(np.float64)), o.astype(bool), s.tolist(), preset="highd")
    out = tmp_path / "pred.safetensors"
    run_cli(mtft_bin, "predict", "--weights", TINY_WEIGHTS, "--input", path, "--output", out)
    np.testing.assert_array_equal(load_file(out)["prediction"], tiny_model.predict(h, o, s))


def test_write_batch_checks_its_arrays(tmp_path, tiny_case):
    h, o, s = arrays(tiny_case)
    p = tmp_path / "x.safetensors"
    with pytest.raises(ValueError, match=r"future must have shape \[B, T, 2\] with B = 3"):
        mtft.write_batch(p, h, o, s, np.zeros((2, 5, 2)))
    with pytest.raises(ValueError, match=r"scene_sizes sum to 7"):
        mtft.write_batch(p, h, o, np.array([1, 2, 4]))
    with pytest.raises(ValueError, match=r"write_batch needs `scene_sizes`"):
        mtft.write_batch(p, h, o)
    with pytest.raises(ValueError, match=r"unknown preset `mars`"):
        mtft.write_batch(p, h, o, s, preset="mars")
    with pytest.raises(ValueError, match=r"metadata must be a dict of str to str"):
        mtft.write_batch(p, h, o, s, metadata={"a": 1})
    assert not p.exists()


def test_missing_file_is_file_not_found_with_the_cli_message(mtft_bin, tmp_path):
    missing = tmp_path / "missing.safetensors"
    with pytest.raises(FileNotFoundError) as e:
        mtft.read_batch(missing)
    proc = run_cli(mtft_bin, "info", "--batch", missing, check=False)
    assert str(e.value) == f"{missing}: No such file or directory (os error 2)"
    assert str(e.value) in cli_errors(proc)


def test_unwritable_path_is_an_os_error(tiny_case, tmp_path):
    with pytest.raises(FileNotFoundError, match="no-such-dir"):
        mtft.write_batch(tmp_path / "no-such-dir" / "b.safetensors", tiny_case)


def test_not_a_batch_file_is_a_value_error_with_the_cli_message(mtft_bin, tmp_path):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a tensor file")
    with pytest.raises(ValueError) as e:
        mtft.read_batch(junk)
    assert str(junk) in str(e.value) and "not a safetensors file" in str(e.value)
    proc = run_cli(mtft_bin, "info", "--batch", junk, check=False)
    assert str(e.value) in cli_errors(proc)


def test_a_weight_file_is_not_a_batch(tmp_path):
    with pytest.raises(ValueError, match=r"tensor `history` is missing"):
        mtft.read_batch(TINY_WEIGHTS)
