"""Forecasts over many logs on Ray Data: :func:`predict_logs`, ``mtft predict`` spread
over the CPUs of one machine or a cluster.

Each log is read and cut into scenes by a Ray task (the readers and scene builder of
:func:`mtft.prepare`); an actor pool forecasts them, each actor loading the model once
and predicting the scenes of several logs in one call. The rows are those of
``mtft predict -o forecast.csv`` (same columns, same rounding), plus the log's path and
an error column: a log that cannot be read or forecast gives one row naming it instead
of stopping the run, so the other logs' rows are kept.

Needs ``ray[data]`` (``pip install mtft[ray]``); ``import mtft`` alone never imports it.
"""

from __future__ import annotations

import errno
import functools
import os
import pickle
import re
import stat
from typing import TYPE_CHECKING, Any, Dict, List, Optional, Sequence, Tuple, Union, cast

import numpy as np

try:
    import pyarrow as pa  # type: ignore[import-untyped]
    import ray
    import ray.data
except ImportError:  # pragma: no cover - exercised only without ray
    raise ImportError(
        "mtft.ray needs Ray Data: pip install 'mtft[ray]' (or pip install 'ray[data]')"
    )

from ._mtft import Model, NoSceneError, prepare

_Path = Union[str, "os.PathLike[str]"]
if TYPE_CHECKING:
    from ._mtft import _Preset
else:
    _Preset = str

FEET = 0.3048  # metres per foot, as the readers use it

#: The schema of every row: ``mtft predict``'s CSV columns, then the log and the error.
SCHEMA = pa.schema(
    [("recording", pa.string()), ("target_id", pa.string()), ("prediction_time", pa.float64()),
     ("model", pa.string()), ("step", pa.int64())]
    + [(c, pa.float64()) for c in ("time", "x", "y", "true_x", "true_y")]
    + [("path", pa.string()), ("error", pa.string())]
)
#: Its column names, in order.
COLUMNS = tuple(SCHEMA.names)

# Options of mtft.prepare that the model decides.
_FROM_MODEL = {"history_len", "future_len"}
# The scene builder's and readers' options: the keywords of mtft.prepare (the CLI's flags).
_SCENE_OPTIONS = {
    "format",
    "neighbours",
    "max_neighbours",
    "radius",
    "longitudinal_range",
    "lane_width",
    "stride",
    "min_history",
    "tolerance",
    "max_gap",
    "skip_bad_rows",
    "time_column",
    "id_column",
    "x_column",
    "y_column",
    "type_column",
    "time_unit",
    "frame_rate",
    "length_unit",
}
_BASELINES = {"cv", "kf-cv", "kf-ca"}


def _natural_key(path: str) -> List[Tuple[str, int]]:
    """Sort key of the CLI's folder listing: digit runs compare as numbers."""
    parts = re.split(r"(\d+)", path)
    return [(parts[i], int(parts[i + 1]) if i + 1 < len(parts) else -1) for i in range(0, len(parts), 2)]


def _require_regular(path: str) -> None:
    """A FIFO, socket or device named like a log would block a worker or never end: it
    is refused by name, as ``mtft predict -i`` refuses it (links are followed)."""
    mode = os.stat(path).st_mode
    if not stat.S_ISREG(mode):
        what = "a FIFO" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "a device"
        raise OSError(
            errno.EINVAL,
            f"{path}: {what}, not a regular file: only regular files are read; "
            "remove it from the folder or give the logs one by one",
        )


def log_files(paths: Union[_Path, Sequence[_Path]]) -> List[str]:
    """The logs a list of files and folders stands for, as ``mtft predict -i`` finds them:
    a folder's ``.csv``, ``.txt`` and ``.mcap`` files at any depth (not hidden ones, not
    highD's meta files, which are read with their ``XX_tracks.csv``), in natural order;
    one of them that is not a regular file (a FIFO, a device) raises ``OSError``.
    Paths are made absolute, so that workers started elsewhere find them."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: List[str] = []
    for p in paths:
        p = os.path.abspath(os.fspath(p))
        if not os.path.isdir(p):
            out.append(p)
            continue
        found = []
        for root, dirs, files in os.walk(p):
            dirs[:] = [d for d in dirs if not d.startswith(".")]
            for f in files:
                if f.startswith(".") or f.endswith(("_tracksMeta.csv", "_recordingMeta.csv")):
                    continue
                if f.lower().endswith((".csv", ".txt", ".mcap")):
                    path = os.path.join(root, f)
                    _require_regular(path)
                    found.append(path)
        if not found:
            raise ValueError(f"{p}: the folder holds no .csv, .txt or .mcap file")
        out.extend(sorted(found, key=_natural_key))
    if not out:
        raise ValueError("paths is empty: give at least one log file or folder")
    # A file given twice (or alone and in its folder) is read once, as by the CLI.
    seen = set()
    unique = []
    for f in out:
        key = os.path.realpath(f)
        if key not in seen:
            seen.add(key)
            unique.append(f)
    return unique


def _base_name(path: str) -> str:
    """What the readers name a log's recordings after: the file stem, ``XX`` of highD's
    ``XX_tracks.csv``."""
    name = os.path.basename(path)
    if name.endswith("_tracks.csv"):
        return name[: -len("_tracks.csv")]
    return os.path.splitext(name)[0]


def recording_bases(files: Sequence[str]) -> List[Optional[str]]:
    """The names of the CLI's rule (docs/formats.md) for logs of the same stem: their
    last folders, as few as tell them apart (``a/1``, ``b/1``), then with the extension;
    ``None`` for a stem no other log has. ``files`` are absolute, as :func:`log_files`
    gives them."""
    groups: Dict[str, List[int]] = {}
    for i, f in enumerate(files):
        groups.setdefault(_base_name(f), []).append(i)
    out: List[Optional[str]] = [None] * len(files)
    for base, members in groups.items():
        if len(members) < 2:
            continue
        folders = [[c for c in os.path.dirname(os.path.normpath(files[i])).split(os.sep) if c]
                   for i in members]
        deepest = max(len(f) for f in folders)

        def label(k: int, d: int, ext: bool) -> str:
            last = os.path.basename(files[members[k]]) if ext else base
            return "/".join(folders[k][max(0, len(folders[k]) - d):] + [last])

        chosen = None
        for ext in (False, True):
            for d in range(1, max(deepest, 1) + 1):
                labels = [label(k, d, ext) for k in range(len(members))]
                if len(set(labels)) == len(labels):
                    chosen = labels
                    break
            if chosen is not None:
                break
        if chosen is None:
            chosen = [f"{label(k, deepest, True)}~{k + 1}" for k in range(len(members))]
        for k, lab in enumerate(chosen):
            out[members[k]] = lab
    return out


def _round(v: np.ndarray, decimals: int) -> np.ndarray:
    """Rounding as the CLI's writers do it: halves away from zero, -0 as 0, values too
    large to scale left as they are."""
    k = 10.0**decimals
    vk = v * k
    a = np.abs(vk)
    r = np.floor(a)
    r = np.copysign(r + (a - r >= 0.5), vk) / k
    r = np.where(a < 9e15, r, v)
    return np.where(r == 0.0, 0.0, r)


def _to_log(points: np.ndarray, frames: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``[B, T, 2]`` scene-frame points to log-frame x and y ``[B, T]``, in the order of
    the CLI's arithmetic (``x0 + a * px + b * py``), so the bits agree."""
    p = points.astype(np.float64)
    f = frames[:, None, :]
    x = f[..., 0] + f[..., 2] * p[..., 0] + f[..., 3] * p[..., 1]
    y = f[..., 1] + f[..., 4] * p[..., 0] + f[..., 5] * p[..., 1]
    return x, y


def _error_table(path: str, message: str) -> "pa.Table":
    cols: Dict[str, List[Any]] = {c: [None] for c in COLUMNS}
    cols["path"], cols["error"] = [path], [message]
    return pa.Table.from_pydict(cols, schema=SCHEMA)


def _read_log(row: Dict[str, Any], *, preset: "_Preset", preset_given: bool, units: str,
              options: Dict[str, Any]) -> Dict[str, Any]:
    """Ray task: one log to its scenes (pickled, as the forecasting actors take them)."""
    path = row["path"]
    try:
        s: Dict[str, Any] = dict(prepare(path, preset, **options))
    except NoSceneError:
        # No scene is no rows, as in `mtft predict` on a folder, not an error.
        return {"path": path, "scenes": None, "error": None}
    except Exception as e:  # noqa: BLE001 - every failure is reported with its log
        return {"path": path, "scenes": None, "error": f"{type(e).__name__}: {e}"}
    formats = s["stats"]["formats"]
    base = row.get("base")
    if base is not None:
        # The reader named the recordings after the file's stem; another log has it too.
        own = _base_name(path) if formats == ["highd"] else os.path.splitext(os.path.basename(path))[0]
        s["recordings"] = [base + r[len(own):] if r == own or r.startswith(own + "#") else r
                           for r in s["recordings"]]
    # The CLI takes the preset from highD and NGSIM logs; here it is one for every log.
    if not preset_given and formats[0] in ("highd", "ngsim") and formats[0] != preset:
        return {
            "path": path,
            "scenes": None,
            "error": f"ValueError: {path}: a {formats[0]} log calls for the {formats[0]} "
            "preset: give preset= (and its weights=)",
        }
    if units == "log":
        feet = formats == ["ngsim"] or (formats == ["csv"] and options.get("length_unit") == "ft")
    else:
        feet = units == "ft"
    keep = ("history", "observed", "scene_sizes", "future", "future_observed",
            "target_ids", "recordings", "prediction_times", "scene_frames")
    scenes = {k: s[k] for k in keep}
    scenes["unit"] = FEET if feet else 1.0
    return {"path": path, "scenes": pickle.dumps(scenes, protocol=5), "error": None}


class _Forecaster:
    """Actor: loads the model once, forecasts the scenes of a batch of logs in one call."""

    def __init__(self, weights: Optional[str], preset: "_Preset", name: str):
        self.model = Model.default(preset) if weights is None else Model.load(weights, preset=preset)
        self.name = name

    def _rows(self, path: str, s: Dict[str, Any], pred: np.ndarray) -> "pa.Table":
        b, t = pred.shape[:2]
        if not np.isfinite(pred).all():
            i = int(np.argwhere(~np.isfinite(pred))[0, 0])
            return _error_table(path, f"ValueError: {path}: the model predicted a non-finite value for target `{s['target_ids'][i]}`")
        frames = np.asarray(s["scene_frames"], dtype=np.float64)
        unit = s["unit"]
        px, py = _to_log(pred, frames)
        pt = np.asarray(s["prediction_times"], dtype=np.float64)
        times = pt[:, None] + np.arange(1, t + 1, dtype=np.float64)[None, :] / self.model.rate_hz
        if s["future"] is None:
            known = np.zeros((b, t), dtype=bool)
            tx = ty = np.zeros((b, t))
        else:
            known = np.ones((b, t), dtype=bool) if s["future_observed"] is None else s["future_observed"].astype(bool)
            tx, ty = _to_log(s["future"], frames)
        n = b * t
        rep = lambda v: np.repeat(np.asarray(v, dtype=object), t)  # noqa: E731
        unknown = ~known.reshape(n)
        cols = {
            "recording": pa.array(rep(s["recordings"]), pa.string()),
            "target_id": pa.array(rep(s["target_ids"]), pa.string()),
            "prediction_time": pa.array(np.repeat(_round(pt, 6), t)),
            "model": pa.array([self.name] * n, pa.string()),
            "step": pa.array(np.tile(np.arange(1, t + 1, dtype=np.int64), b)),
            "time": pa.array(_round(times, 6).reshape(n)),
            "x": pa.array(_round(px / unit, 4).reshape(n)),
            "y": pa.array(_round(py / unit, 4).reshape(n)),
            "true_x": pa.array(_round(tx / unit, 4).reshape(n), mask=unknown),
            "true_y": pa.array(_round(ty / unit, 4).reshape(n), mask=unknown),
            "path": pa.array([path] * n, pa.string()),
            "error": pa.nulls(n, pa.string()),
        }
        return pa.Table.from_pydict(cols, schema=SCHEMA)

    def _one(self, path: str, s: Dict[str, Any]) -> "pa.Table":
        try:
            pred = self.model.predict(s["history"], s["observed"], s["scene_sizes"])
        except Exception as e:  # noqa: BLE001 - reported with its log
            return _error_table(path, f"{type(e).__name__}: {path}: {e}")
        return self._rows(path, s, pred)

    def __call__(self, batch: "pa.Table") -> "pa.Table":
        tables = []
        logs = []
        cols = [batch.column(c).to_pylist() for c in ("path", "scenes", "error")]
        for path, blob, error in zip(*cols):
            if error is not None:
                tables.append(_error_table(path, error))
            elif blob is not None:
                logs.append((path, pickle.loads(blob)))
        if logs:
            # The logs' scenes in one forward pass (scenes do not see each other).
            cat = lambda k: np.concatenate([s[k] for _, s in logs])  # noqa: E731
            try:
                pred = self.model.predict(cat("history"), cat("observed"), cat("scene_sizes"))
            except Exception:  # noqa: BLE001 - find the log at fault: one pass each
                tables.extend(self._one(path, s) for path, s in logs)
            else:
                start = 0
                for path, s in logs:
                    b = len(s["scene_sizes"])
                    tables.append(self._rows(path, s, pred[start : start + b]))
                    start += b
        if not tables:
            return SCHEMA.empty_table()
        return pa.concat_tables(tables)


def predict_logs(
    paths: Union[_Path, Sequence[_Path]],
    *,
    weights: Optional[_Path] = None,
    preset: Optional["_Preset"] = None,
    model: str = "mtft",
    at: Union[float, str, Sequence[Union[float, str]], None] = None,
    concurrency: Optional[int] = None,
    threads: int = 1,
    targets: Union[str, Sequence[str]] = "all",
    future: Optional[str] = None,
    units: str = "log",
    logs_per_batch: int = 16,
    **scene_options: Any,
) -> "ray.data.Dataset":
    """``mtft predict -i PATHS -o forecast.csv`` as a Ray Dataset: logs read by Ray tasks,
    forecast by an actor pool (one model loaded per actor).

    ``paths``: log files or folders of logs (see :func:`log_files`; they must be
    readable at the same paths on every worker). ``model``: ``"mtft"`` (the weights of
    ``weights``, or the default model of the preset, ``Model.default(preset)`` on each
    worker) or ``"NAME=FILE"`` (weights from FILE, labelled NAME), as the CLI's
    ``--model``; it is the ``model`` column. Only MTFT models: the CLI's baselines
    (``cv``, ``kf-cv``, ``kf-ca``) are not in the Python package. ``preset``: default the
    weights' own, else ``"argoverse"`` (a highD or NGSIM log then gives an error row:
    give ``preset=`` and ``weights=``). ``at``, ``targets``, ``future`` and the other
    keyword options (``stride``, ``min_history``, ``max_neighbours``, ``radius``,
    ``format``, ``skip_bad_rows``, the CSV column options, ...) are the CLI's flags of
    the same names (those of :func:`mtft.prepare`). ``units``: ``"log"`` (each log's
    own: feet for NGSIM, as the CLI writes them), ``"m"`` or ``"ft"``. ``concurrency``:
    forecasting actors (default: the cluster's CPUs over ``threads``), and at most as
    many reading tasks at a time (they reserve no CPU: a log is read in milliseconds and
    forecast in seconds). ``threads``: CPUs, and threads of the forward pass, of each
    actor. ``logs_per_batch``: logs per
    forward pass.

    Returns a lazy ``ray.data.Dataset`` whose rows have the columns :data:`COLUMNS`:
    ``recording, target_id, prediction_time, model, step, time, x, y, true_x, true_y``
    with the CLI CSV's numbers (positions to 1e-4 of the unit, times to 1e-6 s;
    ``true_x``/``true_y`` null where the log does not hold the future; a predicted x or
    y may differ from the CLI's in its last digit, as the last bits of the f32 forward
    pass depend on the batch it runs in and its threads), ``path`` (the
    log's absolute path) and ``error`` (null). A log that cannot be read, built or
    forecast (malformed, an ``at`` time outside it, ...) gives a single row with only
    ``path`` and ``error`` (the exception's type and message, which names the file,
    line or value) set; a log with no scene gives no row. Recording names follow the
    CLI's rule (:func:`recording_bases`): logs of the same stem in different folders are
    ``a/1`` and ``b/1``, a file given twice is read once. Rows of one log come in the
    CLI's order; logs come in no particular order. ``write_csv``, ``write_parquet``,
    ``filter`` etc. are Ray's.
    """
    name, file = model, None
    if "=" in model:
        name, file = (s.strip() for s in model.split("=", 1))
        if not name or not file:
            raise ValueError(f"model `{model}`: expected NAME=FILE")
        if weights is not None:
            raise ValueError(f"model `{model}` names its weights: leave weights= unset")
        weights = file
    elif model.lower() in _BASELINES:
        raise ValueError(
            f"model `{model}`: the baselines cv, kf-cv and kf-ca are the CLI's (mtft predict -m); "
            "mtft.ray runs MTFT models: mtft or NAME=FILE"
        )
    elif model.lower() != "mtft":
        raise ValueError(f"model `{model}`: expected mtft or NAME=FILE for other weights")
    unknown = set(scene_options) - _SCENE_OPTIONS
    if unknown:
        raise TypeError(f"predict_logs() got unknown options: {', '.join(sorted(unknown))}"
                        + (" (the model's L and T)" if unknown & _FROM_MODEL else ""))
    if units not in ("log", "m", "ft"):
        raise ValueError(f"units must be log, m or ft, not {units!r}")
    if threads < 1:
        raise ValueError("threads must be at least 1")
    if logs_per_batch < 1:
        raise ValueError("logs_per_batch must be at least 1")
    # Load the model here once: a missing or mismatched weights file fails now, not on
    # every worker; the readers need its preset and lengths.
    weights = None if weights is None else os.path.abspath(os.fspath(weights))
    m = Model.default(preset or "argoverse") if weights is None else Model.load(weights, preset=preset)
    model_preset = cast("_Preset", m.preset)
    if future is None:
        rule = targets if isinstance(targets, str) else "ids"
        future = "optional" if rule == "all" or rule.startswith("ids") else "required"
    options = dict(scene_options, future=future, targets=targets, at=at,
                   history_len=m.L, future_len=m.T)
    files = log_files(paths)
    if not ray.is_initialized():
        ray.init()
    if concurrency is None:
        concurrency = max(1, int(ray.cluster_resources().get("CPU", 1)) // threads)
    ds: "ray.data.Dataset" = ray.data.from_items(
        [{"path": f, "base": b} for f, b in zip(files, recording_bases(files))]
    )
    ds = ds.map(
        functools.partial(
            _read_log, preset=model_preset, units=units, options=options,
            preset_given=preset is not None or weights is not None,
        ),
        # Reading a log takes milliseconds, forecasting it seconds: the reading tasks
        # reserve no CPU (at most `concurrency` of them at a time), so that actors on
        # every CPU leave them room. Their differing CPU request also keeps Ray from
        # fusing the reading into the actors.
        num_cpus=0,
        compute=ray.data.TaskPoolStrategy(size=concurrency),
    )
    return ds.map_batches(
        _Forecaster,
        fn_constructor_kwargs=dict(weights=weights, preset=model_preset, name=name),
        batch_size=logs_per_batch,
        batch_format="pyarrow",
        compute=ray.data.ActorPoolStrategy(size=concurrency),
        num_cpus=threads,
        # Set where the actor's process starts, before the model's thread pool exists.
        runtime_env={"env_vars": {"RAYON_NUM_THREADS": str(threads)}},
    )
