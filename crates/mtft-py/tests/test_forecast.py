"""`mtft.forecast` and `prepare(future="optional")`: the forecasts of `mtft predict`."""

import csv

import numpy as np
import pytest

import mtft
from conftest import LOGS, run_cli


def occlusion_log(path):
    """Two vehicles at constant velocity, 10 Hz for 3 s; `gone` misses its last 5 frames."""
    rows = ["time,id,type,x,y"]
    for f in range(30):
        t = 50.0 + f * 0.1
        rows.append(f"{t:.3f},seen,car,{10 * (t - 50):.3f},2")
        if f < 25:
            rows.append(f"{t:.3f},gone,car,{5 + 8 * (t - 50):.3f},{-3 + (t - 50):.3f}")
    path.write_text("\n".join(rows) + "\n")
    return path


def cli_rows(mtft_bin, tmp_path, log, *flags):
    out = tmp_path / "f.csv"
    run_cli(mtft_bin, "predict", "-i", log, "-o", out, *flags)
    with open(out) as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("at", [None, "end", [51.5, "end"]])
def test_forecast_equals_the_cli(mtft_bin, tmp_path, at):
    log = LOGS / "argoverse1" / "1.csv"
    flags = []
    if at is not None:
        flags = ["--at", ",".join(map(str, at)) if isinstance(at, list) else at]
    if at == [51.5, "end"]:
        log = occlusion_log(tmp_path / "occluded.csv")
    rows = cli_rows(mtft_bin, tmp_path, log, *flags)
    f = mtft.forecast(log, at=at)
    b, t = f["prediction"].shape[:2]
    assert t == 30 and len(rows) == b * t
    assert f["times"].shape == (b, t) and f["truth_observed"].shape == (b, t)
    for i, r in enumerate(rows):
        s, k = divmod(i, t)
        assert r["target_id"] == f["target_ids"][s]
        assert float(r["prediction_time"]) == pytest.approx(f["prediction_times"][s], abs=1e-6)
        assert float(r["time"]) == pytest.approx(f["times"][s, k], abs=1e-6)
        assert float(r["x"]) == pytest.approx(f["prediction"][s, k, 0], abs=2e-4)
        assert float(r["y"]) == pytest.approx(f["prediction"][s, k, 1], abs=2e-4)
        if r["true_x"]:
            assert f["truth_observed"][s, k]
            assert float(r["true_x"]) == pytest.approx(f["truth"][s, k, 0], abs=2e-4)
        else:
            assert not f["truth_observed"][s, k] and f["truth"][s, k, 0] == 0.0


def test_an_occluded_track_is_forecast_from_its_last_observed_position(tmp_path):
    log = occlusion_log(tmp_path / "occluded.csv")
    s = mtft.prepare(log, "argoverse", future="optional", at="end")
    i = s["target_ids"].index("gone")
    rows = np.cumsum(np.r_[0, s["scene_sizes"]])
    target = rows[i]
    # The last 5 history steps are missing and the origin is the last observed position.
    assert list(s["observed"][target, -6:]) == [1, 0, 0, 0, 0, 0]
    np.testing.assert_allclose(s["history"][target, -6], [0, 0], atol=1e-6)
    np.testing.assert_allclose(s["scene_frames"][i, :2], [5 + 8 * 2.4, -3 + 2.4], atol=1e-9)
    assert s["future"] is None and s["future_observed"] is None, "the log ends at the time"
    assert s["stats"]["target_tracks"] == 2 and s["stats"]["future_unknown"] == 2 * 30


def test_partial_futures_are_marked(tmp_path):
    log = occlusion_log(tmp_path / "occluded.csv")
    s = mtft.prepare(log, "argoverse", future="optional", stride=5)
    known = s["future_observed"]
    assert known is not None and known.shape == s["future"].shape[:2]
    assert known.any() and not known.all()
    assert (s["future"][known == 0] == 0).all()
    path = tmp_path / "b.safetensors"
    mtft.write_batch(path, s)
    back = mtft.read_batch(path)
    np.testing.assert_array_equal(back["future_observed"], known)


def test_times_outside_the_log_raise_naming_its_span(tmp_path):
    log = occlusion_log(tmp_path / "occluded.csv")
    with pytest.raises(ValueError, match=r"60.*50.*52\.9"):
        mtft.forecast(log, at=60.0)
    with pytest.raises(ValueError, match="end"):
        mtft.prepare(log, "argoverse", future="optional", at="soon")
    with pytest.raises(ValueError, match="required or optional"):
        mtft.prepare(log, "argoverse", future="maybe")
