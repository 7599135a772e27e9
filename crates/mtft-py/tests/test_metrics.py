"""mtft.metrics against their definitions (the paper's and the field's), written in NumPy."""

import json

import numpy as np
import pytest

import mtft
from conftest import LOGS, TINY_WEIGHTS, hide_steps, run_cli


def reference(pred, fut, steps, threshold=2.0):
    p, f = pred[:, :steps].astype(np.float64), fut[:, :steps].astype(np.float64)
    d = np.linalg.norm(p - f, axis=-1)
    return {
        "paper_rmse": np.sqrt(np.mean((p - f) ** 2)),
        "per_step_rmse": np.sqrt(np.mean(d[:, -1] ** 2)),
        "ade": d.mean(),
        "fde": d[:, -1].mean(),
        "miss_rate": np.mean(d[:, -1] > threshold),
    }


def test_metrics_follow_the_definitions():
    rng = np.random.default_rng(0)
    fut = rng.normal(scale=10, size=(40, 25, 2)).astype(np.float32)
    pred = fut + rng.normal(scale=1.5, size=fut.shape).astype(np.float32)
    m = mtft.metrics(pred, fut, preset="highd")
    assert (m["samples"], m["rate_hz"], m["future_len"], m["miss_threshold_m"]) == (40, 5.0, 25, 2.0)
    assert [h["seconds"] for h in m["horizons"]] == [1.0, 2.0, 3.0, 4.0, 5.0]
    for h in m["horizons"]:
        assert h["steps"] == 5 * h["seconds"]
        for k, v in reference(pred, fut, h["steps"]).items():
            assert h["metrics"][k] == pytest.approx(v, rel=1e-9), (h["seconds"], k)
    for k, v in reference(pred, fut, 25).items():
        assert m["overall"][k] == pytest.approx(v, rel=1e-9), k


def test_argoverse_horizons_and_options():
    rng = np.random.default_rng(1)
    fut = rng.normal(size=(7, 30, 2))  # float64: converted
    pred = np.asfortranarray(fut + 3.0)
    m = mtft.metrics(pred, fut, rate_hz=10.0, miss_threshold=5.0)
    assert [h["seconds"] for h in m["horizons"]] == [1.0, 2.0, 3.0]
    assert m["overall"]["fde"] == pytest.approx(3 * np.sqrt(2), rel=1e-6)
    assert m["overall"]["miss_rate"] == 0.0
    m = mtft.metrics(pred, fut, preset="argoverse", horizons=[0.5, 4.0])
    assert m["horizons"][0]["steps"] == 5 and "metrics" in m["horizons"][0]
    assert "metrics" not in m["horizons"][1]  # 4 s is past the 3 s future


def test_metric_errors():
    a = np.zeros((2, 25, 2), np.float32)
    with pytest.raises(ValueError, match="give preset= or rate_hz="):
        mtft.metrics(a, a)
    with pytest.raises(ValueError, match=r"future must have the shape of prediction \(2, 25, 2\), got shape \(2, 20, 2\)"):
        mtft.metrics(a, a[:, :20], preset="highd")
    with pytest.raises(ValueError, match=r"prediction must have shape \[B, T, 2\]"):
        mtft.metrics(a[..., 0], a[..., 0], preset="highd")
    b = a.copy()
    b[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match=r"future\[1, 3, 0\] = NaN, expected a finite number"):
        mtft.metrics(a, b, preset="highd")
    with pytest.raises(ValueError, match="horizon 0.3 s at 5 Hz"):
        mtft.metrics(a, a, preset="highd", horizons=[0.3])
    with pytest.raises(ValueError, match="disagrees with the highd preset"):
        mtft.metrics(a, a, preset="highd", rate_hz=10.0)


def test_metrics_equal_mtft_eval_on_the_same_predictions(mtft_bin, tiny_model, tmp_path):
    batch = hide_steps(mtft.prepare(LOGS / "highd" / "01_tracks.csv", preset="highd"), seed=3)
    batch_file, pred_file, table = (tmp_path / n for n in ("b.safetensors", "p.safetensors", "t.json"))
    mtft.write_batch(batch_file, batch)
    run_cli(mtft_bin, "predict", "--weights", TINY_WEIGHTS, "--input", batch_file, "--output", pred_file)
    run_cli(mtft_bin, "eval", "-i", batch_file, "--predictions", pred_file, "-o", table, "-q")
    rows = json.loads(table.read_text())["rows"]
    (row,) = [r for r in rows if r["bucket"] == "as observed"]
    pred = tiny_model.predict(batch["history"], batch["observed"], batch["scene_sizes"])
    assert mtft.metrics(pred, batch["future"], preset="highd") == row["metrics"]
