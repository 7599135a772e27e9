"""Model.predict: equal to the CLI, any dtype or layout converted, errors that name the
argument, and a GIL-free forward pass that threads can share."""

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from safetensors.numpy import load_file

import mtft
from conftest import TINY_CASE, TINY_WEIGHTS, arrays, hide_steps, run_cli


def cli_predict(mtft_bin, batch_path, tmp_path):
    out = tmp_path / "prediction.safetensors"
    run_cli(mtft_bin, "predict", "--weights", TINY_WEIGHTS, "--input", batch_path, "--output", out)
    return load_file(out)["prediction"]


def test_matches_the_cli_on_the_tiny_case(mtft_bin, tiny_model, tiny_case, tmp_path):
    pred = tiny_model.predict(*arrays(tiny_case))
    assert pred.dtype == np.float32 and pred.shape == (3, 25, 2)
    np.testing.assert_array_equal(pred, cli_predict(mtft_bin, TINY_CASE, tmp_path))
    # And the NumPy reference's numbers shipped with the case.
    expected = load_file(TINY_CASE)["expected_prediction"]
    np.testing.assert_allclose(pred, expected, rtol=0, atol=1e-6)


def test_matches_the_cli_on_a_prepared_batch_with_missing_steps(mtft_bin, tiny_model, highd_batch, tmp_path):
    batch = hide_steps(highd_batch)
    path = tmp_path / "batch.safetensors"
    mtft.write_batch(path, batch)
    pred = tiny_model.predict(*arrays(batch))
    assert pred.shape == (39, 25, 2)
    np.testing.assert_array_equal(pred, cli_predict(mtft_bin, path, tmp_path))


@pytest.mark.parametrize(
    "convert",
    [
        pytest.param(lambda h, o, s: (h.astype(np.float64), o, s), id="float64"),
        pytest.param(lambda h, o, s: (h.astype(">f4"), o, s), id="big-endian"),
        pytest.param(lambda h, o, s: (np.asfortranarray(h), np.asfortranarray(o), s), id="fortran"),
        pytest.param(
            lambda h, o, s: (np.asfortranarray(h.astype(np.float64)), np.asfortranarray(o).astype(bool), s),
            id="fortran-float64-bool",
        ),
        pytest.param(
            # Every other element of a wider array: strided, not contiguous.
            lambda h, o, s: (np.repeat(h, 2, axis=2)[:, :, ::2], np.repeat(o, 3, axis=1)[:, ::3], s[::1]),
            id="non-contiguous",
        ),
        pytest.param(
            lambda h, o, s: (h.transpose(2, 0, 1).copy().transpose(1, 2, 0), o.T.copy().T, s),
            id="transposed-views",
        ),
        pytest.param(lambda h, o, s: (h, o.astype(np.int64), s.astype(np.int32)), id="int-dtypes"),
        pytest.param(lambda h, o, s: (h, o.astype(np.float64), s.astype(np.uint64)), id="float-mask"),
        pytest.param(lambda h, o, s: (h.tolist(), o.tolist(), s.tolist()), id="lists"),
    ],
)
def test_any_dtype_or_layout_gives_the_float32_c_order_answer(tiny_model, highd_batch, convert):
    batch = hide_steps(highd_batch, seed=1)
    history, observed, sizes = arrays(batch)
    history = np.nan_to_num(history)  # NaN at missing steps: also fine, but lists compare simpler
    reference = tiny_model.predict(
        np.ascontiguousarray(history, np.float32), np.ascontiguousarray(observed, np.uint8), sizes
    )
    got = tiny_model.predict(*convert(history, observed, sizes))
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, reference)


def test_fortran_input_is_not_read_as_raw_memory(tiny_model, highd_batch):
    # The raw memory of a Fortran-ordered array, read as C order, is a different batch:
    # if the binding read it so, the answer would differ.
    history, observed, sizes = arrays(highd_batch)
    f = np.asfortranarray(history)
    raw = np.frombuffer(f.tobytes(order="A"), dtype=np.float32).reshape(history.shape)
    assert not np.array_equal(raw, history)
    np.testing.assert_array_equal(tiny_model.predict(f, observed, sizes), tiny_model.predict(history, observed, sizes))


def test_missing_steps_are_ignored_whatever_their_value(tiny_model, highd_batch):
    batch = hide_steps(highd_batch, seed=2)
    h, o, s = arrays(batch)
    with_nan = tiny_model.predict(h, o, s)
    with_junk = tiny_model.predict(np.where(o[..., None] == 1, h, 1e6), o, s)
    np.testing.assert_array_equal(with_nan, with_junk)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda h, o, s: (h[:, :, 0], o, s), r"history must have shape \[N, 15, 2\].*got shape \(8, 15\)"),
        (lambda h, o, s: (h[:, :10], o[:, :10], s), r"history has L = 10 steps .* highd model expects L = 15"),
        (lambda h, o, s: (np.concatenate([h, h], 2), o, s), r"history must have shape .*\(8, 15, 4\)"),
        (lambda h, o, s: (h, o[:, :14], s), r"observed must have shape \[N, L\] = \(8, 15\) like history, got shape \(8, 14\)"),
        (lambda h, o, s: (h, o, s[:2]), r"scene_sizes sum to 4, but history has N = 8 rows"),
        (lambda h, o, s: (h, o, s.reshape(1, -1)), r"scene_sizes must be 1-D \[B\].*\(1, 3\)"),
        (lambda h, o, s: (h, o, s[:0]), r"scene_sizes is empty"),
        (lambda h, o, s: (h, o, np.array([3, 0, 5])), r"scene_sizes\[1\] = 0, expected a positive number"),
        (lambda h, o, s: (h, o, s.astype(np.float64)), r"scene_sizes must be an array of integers .*float64"),
        (lambda h, o, s: (h.astype(str), o, s), r"history must be an array of numbers .*got dtype <U"),
        (lambda h, o, s: (h.astype(np.complex64), o, s), r"history must be an array of numbers .*complex64"),
        (lambda h, o, s: (h, np.where(o == 1, 2, 0), s), r"observed\[0, \d+\] = 2, expected 0 or 1"),
        # 256 would wrap to 0 as uint8: refused instead.
        (lambda h, o, s: (h, np.where(o == 1, 256, 0), s), r"observed\[0, \d+\] = 256, expected 0 or 1"),
        (lambda h, o, s: (h, o * 0.5, s), r"observed\[0, \d+\] = 0.5, expected 0 or 1"),
        (lambda h, o, s: (h, o.astype(str), s), r"observed must be an array of 0 and 1 .*<U"),
        (lambda h, o, s: (np.full_like(h, np.nan), o, s), r"history\[\d+, \d+\] = \(NaN, NaN\) is observed but not finite"),
        (lambda h, o, s: ("history", o, s), r"history must be an array of numbers"),
        (lambda h, o, s: ([[1, 2], [3]], o, s), r"history is not an array"),
    ],
)
def test_bad_arrays_raise_value_error_naming_the_argument(tiny_model, tiny_case, change, message):
    h, o, s = arrays(tiny_case)
    with pytest.raises(ValueError, match=message):
        tiny_model.predict(*change(h, o, s))


def test_concurrent_calls_equal_serial_ones(tiny_model, highd_batch):
    # 24 different batches: scene subsets of the prepared file, with different hidden steps.
    sizes = highd_batch["scene_sizes"]
    starts = np.concatenate([[0], np.cumsum(sizes)])
    jobs = []
    for k in range(24):
        b = hide_steps(highd_batch, seed=k, share=0.1 + 0.02 * k)
        first, last = k % 10, k % 10 + 5 + k
        rows = slice(starts[first], starts[last])
        jobs.append((b["history"][rows], b["observed"][rows], sizes[first:last]))
    serial = [tiny_model.predict(*j) for j in jobs]
    with ThreadPoolExecutor(max_workers=4) as pool:
        for _ in range(3):
            concurrent = list(pool.map(lambda j: tiny_model.predict(*j), jobs))
            for a, b in zip(serial, concurrent):
                np.testing.assert_array_equal(a, b)


def test_the_gil_is_released_during_the_forward_pass(tiny_model, highd_batch):
    # A long call (about 50 copies of the batch); a Python thread ticking every ms must
    # keep ticking while it runs. With the GIL held, it would stall for the whole call.
    reps = 50
    h, o, s = (np.concatenate([a] * reps) for a in arrays(highd_batch))
    tiny_model.predict(h, o, s)  # warm up
    ticks, stop = [], threading.Event()

    def ticker():
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    t = threading.Thread(target=ticker)
    t.start()
    time.sleep(0.02)
    start = time.perf_counter()
    tiny_model.predict(h, o, s)
    end = time.perf_counter()
    stop.set()
    t.join()
    duration = end - start
    inside = [x for x in ticks if start <= x <= end]
    gaps = np.diff([start, *inside, end])
    assert duration > 0.05, f"the call took {duration:.3f} s: too short to tell"
    assert gaps.max() < duration / 2, f"ticker stalled {gaps.max():.3f} s of a {duration:.3f} s call"
