"""Hostile input: forged arrays and files raise an ordinary Exception (never a
PanicException, never an abort), and no call returns a non-finite number."""

import json
import struct
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

import mtft
from conftest import LOGS, TINY_WEIGHTS, arrays


def test_scene_sizes_that_wrap_around_raise_value_error(tiny_model, tmp_path):
    h = np.zeros((9, 15, 2), np.float32)
    o = np.ones((9, 15), np.uint8)
    wrap = np.array([2**63 - 1, 2**63 - 1, 11], np.int64)
    with pytest.raises(ValueError, match=r"scene_sizes sum to more than 2\^64"):
        tiny_model.predict(h, o, wrap)
    path = tmp_path / "wrap.safetensors"
    save_file({"history": h, "observed": o, "scene_sizes": wrap}, str(path))
    with pytest.raises(ValueError, match=r"wrap.safetensors: scene_sizes sum to more than 2\^64"):
        mtft.read_batch(path)
    with pytest.raises(ValueError, match=r"scene_sizes sum to more than 2\^64"):
        mtft.write_batch(tmp_path / "out.safetensors", h, o, wrap)


def test_huge_history_values_raise_instead_of_predicting_nan(tiny_model, tiny_case):
    h, o, s = arrays(tiny_case)
    h = np.full_like(h, 3e38)
    with pytest.raises(ValueError, match=r"history\[0, 0\] = \(3e38, 3e38\) is observed but more than 1e9 m"):
        tiny_model.predict(h, o, s)
    # Finite but large inputs within the bound still give finite predictions.
    big = np.full_like(h, 9e8)
    assert np.isfinite(tiny_model.predict(big, o, s)).all()


def test_weights_holding_nan_are_refused_at_load_naming_the_tensor(tmp_path):
    tensors = load_file(str(TINY_WEIGHTS))
    with open(TINY_WEIGHTS, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        metadata = json.loads(f.read(n)).get("__metadata__")
    w = tensors["dec_l3.weight"].copy()
    w.flat[5] = np.nan
    tensors["dec_l3.weight"] = w
    path = tmp_path / "nan.safetensors"
    save_file(tensors, str(path), metadata=metadata)
    with pytest.raises(ValueError, match=r"nan.safetensors: tensor `dec_l3.weight` holds NaN at flat index 5"):
        mtft.Model.load(path)


def test_write_batch_refuses_observed_nan_as_predict_does(tmp_path):
    h = np.zeros((2, 4, 2), np.float32)
    h[1, 2] = np.nan
    o = np.ones((2, 4), np.uint8)
    with pytest.raises(ValueError, match=r"history\[1, 2\] = \(NaN, NaN\) is observed but not finite"):
        mtft.write_batch(tmp_path / "b.safetensors", h, o, np.array([2]))
    assert not (tmp_path / "b.safetensors").exists()
    o[1, 2] = 0  # missing: NaN is fine there
    mtft.write_batch(tmp_path / "b.safetensors", h, o, np.array([2]))


def test_legacy_pth_is_named_as_such(tmp_path):
    path = tmp_path / "old.pth"
    path.write_bytes(b"\x80\x02\x8a\x0al\xfc\x9cF\xf9 j\xa8P\x19.")
    with pytest.raises(ValueError, match=r"old.pth: .*legacy \(non-zip\) PyTorch checkpoint"):
        mtft.Model.load(path, preset="highd")


@pytest.mark.parametrize(
    "call",
    [
        lambda m, p: m.predict(np.zeros((3, 15, 2)), np.ones((3, 15)), np.array([2**62, 2**62, 2**63 - 1 - 2**63 + 3])),
        lambda m, p: m.predict(np.full((1, 15, 2), -3.4e38, np.float32), np.ones((1, 15)), np.array([1])),
        lambda m, p: mtft.read_batch(p / "missing.safetensors"),
        lambda m, p: mtft.prepare(p, preset="highd"),
    ],
)
def test_every_failure_is_an_exception_subclass(tiny_model, tmp_path, call):
    try:
        call(tiny_model, tmp_path)
    except Exception:
        pass
    except BaseException as e:  # a PanicException would land here
        pytest.fail(f"{type(e).__name__} is not an Exception: {e}")


def test_unsigned_scene_sizes_are_read_as_unsigned(tiny_model):
    h = np.zeros((9, 15, 2), np.float32)
    o = np.ones((9, 15), np.uint8)
    # 2**64 - 1 is not -1: the message shows the value given.
    with pytest.raises(ValueError, match=r"scene_sizes sum to 18446744073709551615, but"):
        tiny_model.predict(h, o, np.array([2**64 - 1], np.uint64))
    # Unsigned sizes that fit predict as signed ones do.
    a = tiny_model.predict(h, o, np.array([4, 5], np.uint64))
    b = tiny_model.predict(h, o, np.array([4, 5], np.int64))
    assert np.array_equal(a, b)


def test_an_input_too_large_for_memory_raises_memory_error():
    # In a child process whose address space is capped just above its arrays: the
    # model's copy of the history cannot be allocated, and that is a MemoryError, not an
    # abort of the interpreter.
    code = f"""
import resource
import numpy as np
import mtft

m = mtft.Model.load({str(TINY_WEIGHTS)!r})
n = 8_000_000  # 960 MB of history
h = np.zeros((n, 15, 2), np.float32)
o = np.ones((n, 15), np.uint8)
with open("/proc/self/statm") as f:
    vm = int(f.read().split()[0]) * resource.getpagesize()
resource.setrlimit(resource.RLIMIT_AS, (vm + 1_500_000_000, resource.RLIM_INFINITY))
try:
    m.predict(h, o, np.array([n]))
except MemoryError as e:
    print("MemoryError:", e)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "MemoryError: out of memory: could not allocate" in out.stdout, out.stdout


ARGO = LOGS / "argoverse1" / "1.csv"


def test_a_huge_stride_ends_at_once_and_zero_is_a_value_error():
    out = mtft.forecast(ARGO, stride=2**64 - 1)
    assert len(set(out["prediction_times"].tolist())) == 1
    for bad, match in [(0, "stride 0"), (2**64, "stride 18446744073709551616 is out of range"), (-1, "stride -1 is out of range")]:
        with pytest.raises(ValueError, match=match):
            mtft.forecast(ARGO, stride=bad)


@pytest.mark.parametrize("name", ["history_len", "future_len", "min_history", "max_neighbours", "stride"])
@pytest.mark.parametrize("value", [2**63, 10**12, 2**64, -5, 1.5, "7", True])
def test_size_arguments_are_checked_before_anything_is_allocated(name, value):
    if name == "stride" and value in (2**63, 10**12):
        # A stride beyond the log: its last timestamp only.
        out = mtft.prepare(ARGO, "argoverse", future="optional", stride=value)
        assert len(set(out["prediction_times"])) == 1
        return
    with pytest.raises(ValueError, match=name):
        mtft.prepare(ARGO, "argoverse", future="optional", **{name: value})


def test_random_keyword_arguments_raise_an_ordinary_exception_or_build():
    # A seeded sweep over prepare's keywords with the values callers get wrong.
    rng = np.random.default_rng(32)
    values = [None, 0, 1, 3, 20, 10_000, 10_001, 2**31, 2**63, 2**64 - 1, 2**64, -1, 0.5, float("nan"), float("inf"), 1e300, "x", True]
    sizes = ["history_len", "future_len", "min_history", "max_neighbours", "stride"]
    floats = ["radius", "longitudinal_range", "lane_width", "tolerance", "max_gap"]
    for _ in range(150):
        kwargs = {}
        for name in sizes + floats:
            if rng.random() < 0.3:
                kwargs[name] = values[rng.integers(len(values))]
        if rng.random() < 0.3:
            kwargs["at"] = [1e300, -1e300, 0.0, "end"][rng.integers(4)]
        try:
            out = mtft.prepare(ARGO, "argoverse", future="optional", **kwargs)
        except (ValueError, TypeError, OSError, MemoryError):
            continue
        except BaseException as e:  # a PanicException would land here
            pytest.fail(f"{kwargs}: {type(e).__name__}: {e}")
        assert np.isfinite(out["history"]).all(), kwargs


def _pth(path, pickle_bytes):
    import zipfile

    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", pickle_bytes)
    return path


def test_a_pickle_nested_a_million_deep_is_a_value_error_not_a_crash(tmp_path):
    # In a child process: a stack overflow would kill it with SIGSEGV.
    path = _pth(tmp_path / "deep.pth", b"\x80\x02)" + b"\x85" * 1_000_000 + b".")
    code = f"""
import mtft
try:
    mtft.Model.load({str(path)!r}, preset="highd")
except ValueError as e:
    print("ValueError:", e)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "ValueError:" in out.stdout and "more than 200 deep" in out.stdout, out.stdout


def test_devices_and_fifos_raise_os_error_naming_them(tmp_path):
    import os

    with pytest.raises(OSError, match="/dev/zero: a character device, not a regular file"):
        mtft.Model.load("/dev/zero")
    with pytest.raises(OSError, match="/dev/zero"):
        mtft.read_batch("/dev/zero")
    folder = tmp_path / "logs"
    folder.mkdir()
    (folder / "1.csv").write_bytes(ARGO.read_bytes())
    os.mkfifo(folder / "2.csv")
    with pytest.raises(OSError, match=r"2.csv: a FIFO, not a regular file"):
        mtft.prepare(folder, "argoverse")
    with pytest.raises(OSError, match=r"2.csv: a FIFO, not a regular file"):
        mtft.prepare(folder / "2.csv", "argoverse")
    from mtft.ray import log_files

    with pytest.raises(OSError, match=r"2.csv: a FIFO, not a regular file"):
        log_files(folder)


def test_nanosecond_epochs_in_a_timestamp_column_are_a_value_error(tmp_path):
    rows = ["timestamp,id,x,y"]
    for k in range(60):
        t = 1_700_000_000_000_000_000 + k * 100_000_000
        rows += [f"{t},a,{k},0", f"{t},b,{k},4"]
    log = tmp_path / "ns.csv"
    log.write_text("\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"ns.csv: .*column `timestamp`, read as seconds.*time_unit="):
        mtft.prepare(log, "argoverse", future="optional")
    out = mtft.prepare(log, "argoverse", future="optional", time_unit="ns")
    assert out["history"].shape[0] > 0
