"""`mtft.Forecaster`: frame by frame, the forecasts of `mtft.forecast(..., at=T)` on the
log cut at T; refused frames raise ValueError and keep nothing."""

import json
import threading

import numpy as np
import pytest

import mtft
from conftest import LOGS, run_cli

HELD_OUT = LOGS / "argoverse1" / ".stream" / "2000.csv"


def frames_of(mtft_bin, log, tmp_path):
    out = tmp_path / "frames.jsonl"
    run_cli(mtft_bin, "convert", log, out)
    return [json.loads(line) for line in out.read_text().splitlines()]


def feed(live, frame):
    ids = [o["id"] for o in frame["objects"]]
    xy = np.array([[o["x"], o["y"]] for o in frame["objects"]])
    live.update(frame["timestamp"], ids, xy)


@pytest.mark.parametrize("k", [4, 25, 49])
def test_stream_equals_forecast_on_the_cut_log(mtft_bin, tmp_path, k):
    frames = frames_of(mtft_bin, HELD_OUT, tmp_path)
    live = mtft.Forecaster(preset="argoverse")
    for frame in frames[: k + 1]:
        feed(live, frame)
    t = frames[k]["timestamp"]
    assert live.time == t
    ids, pred, times = live.forecast()
    # The reference: the log's rows up to T, forecast at T.
    lines = HELD_OUT.read_text().splitlines()
    cut = tmp_path / "cut.csv"
    cut.write_text("\n".join([lines[0]] + [r for r in lines[1:] if float(r.split(",")[0]) <= t]) + "\n")
    ref = mtft.forecast(cut, at=t)
    assert ids == list(ref["target_ids"])
    assert pred.shape == ref["prediction"].shape and pred.dtype == np.float64
    np.testing.assert_allclose(pred, ref["prediction"], rtol=0, atol=1e-5)
    np.testing.assert_allclose(times, ref["times"][0], rtol=0, atol=1e-6)
    # Asked ids: those kept, in track order; unknown ones are left out.
    some = [ids[-1], "no-such-track", ids[0]]
    got, p2, _ = live.forecast(some)
    assert got == [ids[0], ids[-1]]
    # A batch of other scenes sums in another order: f32 rounding only.
    np.testing.assert_allclose(p2, pred[[0, len(ids) - 1]], rtol=0, atol=1e-5)


def test_refused_frames_raise_and_keep_nothing():
    live = mtft.Forecaster(preset="argoverse", min_history=2)
    ids, pred, times = live.forecast()
    assert ids == [] and pred.shape == (0, 30, 2) and times.shape == (0,)
    for f in range(10):
        t = f * 0.1
        live.update(t, ["a", 7], [[10 * t, 0.0], [5.0, 3 * t]])
    before = live.forecast()
    assert before[0] == ["a", "7"]
    with pytest.raises(ValueError, match="not newer"):
        live.update(0.5, ["a"], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="`a` appears twice"):
        live.update(1.0, ["a", "a"], [[0.0, 0.0], [1.0, 0.0]])
    with pytest.raises(ValueError, match="`7`: y NaN is not a finite"):
        live.update(1.0, ["a", 7], [[0.0, 0.0], [1.0, float("nan")]])
    with pytest.raises(ValueError, match=r"expected \[2, 2\]"):
        live.update(1.0, ["a", 7], [[0.0, 0.0, 1.0]])
    assert live.time == pytest.approx(0.9)
    after = live.forecast()
    assert after[0] == before[0]
    np.testing.assert_array_equal(after[1], before[1])
    # Only the tracks with min_history observed steps are forecast.
    live.update(1.0, ["a", 7, "new"], [[10.0, 0.0], [5.0, 3.0], [0.0, 0.0]])
    assert "new" not in live.forecast()[0]
    assert live.num_tracks == 3


def test_forecasts_run_in_threads_without_the_gil():
    live = mtft.Forecaster(mtft.Model.default("argoverse"))
    rng = np.random.default_rng(0)
    base = rng.uniform(-40, 40, size=(30, 2))
    for f in range(20):
        live.update(f * 0.1, list(range(30)), base + [f * 1.0, 0.0])
    out = [None] * 4
    ticks = []

    def work(i):
        out[i] = live.forecast()

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for th in threads:
        th.start()
    # The main thread keeps running Python while the forecasts compute.
    while any(th.is_alive() for th in threads):
        ticks.append(1)
    for th in threads:
        th.join()
    assert len(ticks) > 100
    for o in out[1:]:
        assert o[0] == out[0][0]
        np.testing.assert_array_equal(o[1], out[0][1])
