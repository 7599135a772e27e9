"""Type stubs of the native module ``mtft._mtft`` (re-exported by ``mtft``)."""

import os
import pathlib
from typing import Dict, List, Literal, Mapping, Optional, Sequence, Tuple, TypedDict, Union, final

import numpy as np
import numpy.typing as npt

__all__ = ["Forecaster", "Model", "NoSceneError", "__version__", "metrics", "prepare", "read_batch", "write_batch"]
__version__: str

# Names for annotations only (not at runtime; use them under `if TYPE_CHECKING:`).
_PathLike = Union[str, os.PathLike[str]]
_Preset = Literal["highd", "ngsim", "argoverse", "iargoverse"]
_Variant = Literal["mtft", "m-tf", "v-tf"]
_ArrayLike = npt.ArrayLike

class _Batch(TypedDict):
    """A batch as returned by :func:`read_batch` (and :func:`prepare`)."""

    history: npt.NDArray[np.float32]
    """``[N, L, 2]`` positions in metres, relative to each scene's target; 0 where missing."""
    observed: npt.NDArray[np.uint8]
    """``[N, L]``: 1 where the position was observed."""
    scene_sizes: npt.NDArray[np.int64]
    """``[B]`` rows per scene; the first row of each scene is its target."""
    future: Optional[npt.NDArray[np.float32]]
    """``[B, T, 2]`` ground truth of the targets, when known (0 at unknown steps)."""
    future_observed: Optional[npt.NDArray[np.uint8]]
    """``[B, T]``: 1 where the truth of a future step is known; None when all are."""
    preset: Optional[str]
    target_ids: Optional[List[str]]
    """Per scene: the target's track id in its log."""
    prediction_times: Optional[npt.NDArray[np.float64]]
    """Per scene ``[B]``: seconds on the log's clock of the last history step."""
    recordings: Optional[List[str]]
    row_ids: Optional[List[List[str]]]
    """Per scene: the track ids of its rows, target first."""
    scene_frames: Optional[npt.NDArray[np.float64]]
    """``[B, 6]`` ``(x0, y0, a00, a01, a10, a11)``: ``log = (x0, y0) + A @ scene``."""
    metadata: Dict[str, str]
    """Every metadata string of the file."""

class _PrepareStats(TypedDict):
    inputs: int
    formats: List[str]
    rows: int
    bad_rows: int
    bad_row_examples: List[str]
    duplicates: int
    non_finite: int
    ignored_messages: int
    recordings: int
    tracks: int
    prediction_times: int
    scenes: int
    without_dataset_target: int
    target_unobserved: int
    future_incomplete: int
    future_filled: int
    target_tracks: int
    """Forecasts: tracks that were a target at least once."""
    outside_windows: int
    """Forecasts: tracks observed in no prediction window."""
    few_observed: int
    """Forecasts: tracks with fewer than ``min_history`` observed steps in every window."""
    future_unknown: int
    """Forecasts: targets' future steps the log does not hold."""

class _Prepared(_Batch):
    """:func:`prepare`'s result: a batch plus the report of the run."""

    stats: _PrepareStats
    warnings: List[str]

class _HorizonMetrics(TypedDict):
    paper_rmse: float
    """The paper's RMSE: cumulative over the horizon's steps, per coordinate, metres."""
    per_step_rmse: float
    """Euclidean error at the horizon's last step, RMS over samples (CS-LSTM), metres."""
    ade: float
    fde: float
    miss_rate: float
    samples: int
    """Samples scored: those whose truth is known at the horizon's last step."""
    known_steps: int
    """Their known steps within the horizon (ADE and the paper RMSE are over these)."""

class _HorizonReportBase(TypedDict):
    seconds: float
    steps: int

class _HorizonReport(_HorizonReportBase, total=False):
    metrics: _HorizonMetrics
    """Absent when the horizon is longer than the future."""

class _MetricsReport(TypedDict):
    samples: int
    rate_hz: float
    future_len: int
    miss_threshold_m: float
    overall: _HorizonMetrics
    """Over the whole future: the Argoverse ADE, FDE and MR."""
    horizons: List[_HorizonReport]

class NoSceneError(ValueError):
    """No scene could be built from the logs (``mtft predict`` exits 3): nothing to
    forecast, not a malformed log. Raised by :func:`prepare`."""

@final
class Model:
    """A loaded MTFT model (or ablation); immutable, thread-safe, predicts without the GIL."""

    @staticmethod
    def load(path: _PathLike, preset: Optional[_Preset] = None, variant: Optional[_Variant] = None) -> "Model":
        """Loads a safetensors file written by ``mtft`` or the authors' ``.pth`` checkpoint.

        ``preset`` is required for files that do not record it (``.pth``). Raises
        ``OSError`` for an unreadable file, ``ValueError`` for a missing, unexpected or
        misshapen tensor.
        """
    @staticmethod
    def default(preset: _Preset) -> "Model":
        """The default model of ``preset``: ``<preset>.safetensors`` in ``$MTFT_MODELS``,
        in ``./models`` (as the ``mtft`` command), or shipped in the package
        (``mtft/models/``); ``FileNotFoundError`` saying how to make the weights
        (``mtft train``, ``mtft import``) when there is none."""
    def single_pass(self) -> "Model":
        """The same model with one forward pass per forecast (no mirror averaging, when
        the config records it; an ensemble file's first network alone): half the cost
        or less. The weights are shared."""
    def predict(self, history: _ArrayLike, observed: _ArrayLike, scene_sizes: _ArrayLike) -> npt.NDArray[np.float32]:
        """Predictions ``[B, T, 2]`` float32 from ``history`` ``[N, L, 2]``, ``observed``
        ``[N, L]`` and ``scene_sizes`` ``[B]``. Any float/int dtype or memory layout is
        converted (same answer as float32 C order); a wrong shape or dtype raises
        ``ValueError`` naming the argument. Releases the GIL."""
    @property
    def preset(self) -> str: ...
    @property
    def variant(self) -> str: ...
    @property
    def L(self) -> int:
        """History steps."""
    @property
    def history_len(self) -> int: ...
    @property
    def T(self) -> int:
        """Future steps."""
    @property
    def future_len(self) -> int: ...
    @property
    def hidden(self) -> int:
        """Hidden size D."""
    @property
    def heads(self) -> int:
        """Scales (attention heads) H."""
    @property
    def rate_hz(self) -> float: ...
    @property
    def parameter_count(self) -> int:
        """Parameters, of every network together for an ensemble file."""
    @property
    def networks(self) -> List[Dict[str, Union[str, int, float]]]:
        """Each network's config, the first first (several for an ensemble file, whose
        forecast is their mean); ``config``, ``hidden`` and ``heads`` are the first's."""
    @property
    def path(self) -> pathlib.Path: ...
    @property
    def config(self) -> Dict[str, Union[str, int, float]]:
        """The whole config (``preset``, ``variant``, ``history_len``, ``future_len``,
        ``hidden``, ``heads``, ``dropout``, ``align_heading``)."""

@final
class Forecaster:
    """Live forecasting, a frame at a time: the forecasts of ``mtft predict --at T`` on
    the log up to the latest frame, from each track's last history window."""

    def __new__(
        cls,
        model: Union[Model, _PathLike, None] = None,
        *,
        preset: Optional[_Preset] = None,
        min_history: int = 1,
    ) -> "Forecaster": ...
    def update(self, time: float, ids: Sequence[Union[str, int]], xy: _ArrayLike) -> None:
        """Adds one frame: ``ids`` (N) and ``xy`` ``[N, 2]`` metres at ``time`` seconds.
        ``ValueError`` (nothing kept) for a frame not newer than the last, an id twice,
        a NaN or out-of-range position, or mismatched shapes."""
    def forecast(
        self, ids: Optional[Sequence[Union[str, int]]] = None
    ) -> Tuple[List[str], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """``(ids, prediction [N, T, 2], times [T])`` at the latest frame, log frame,
        metres and seconds. Releases the GIL."""
    @property
    def num_tracks(self) -> int:
        """Tracks kept now."""
    @property
    def time(self) -> Optional[float]:
        """Time of the latest frame."""

def read_batch(path: _PathLike) -> _Batch:
    """Reads a batch file (``OSError`` if unreadable, ``ValueError`` if invalid)."""

def write_batch(
    path: _PathLike,
    history: Union[_ArrayLike, Mapping[str, object]],
    observed: Optional[_ArrayLike] = None,
    scene_sizes: Optional[_ArrayLike] = None,
    future: Optional[_ArrayLike] = None,
    *,
    future_observed: Optional[_ArrayLike] = None,
    metadata: Optional[Mapping[str, str]] = None,
    preset: Optional[_Preset] = None,
) -> None:
    """Writes a batch file that ``mtft predict`` reads (whole or not at all): the arrays
    ``history``, ``observed``, ``scene_sizes`` (and ``future``), or one batch dict from
    :func:`read_batch` or :func:`prepare` in place of ``history``."""

def prepare(
    path: Union[_PathLike, Sequence[_PathLike]],
    preset: _Preset,
    *,
    format: Optional[Literal["csv", "highd", "ngsim", "argoverse", "interaction", "mcap"]] = None,
    targets: Union[str, Sequence[str], None] = None,
    neighbours: Literal["auto", "lanes", "radius"] = "auto",
    max_neighbours: Optional[int] = None,
    radius: float = 30.0,
    longitudinal_range: float = 27.432,
    lane_width: float = 3.7,
    stride: Optional[int] = None,
    min_history: Optional[int] = None,
    history_len: Optional[int] = None,
    future_len: Optional[int] = None,
    tolerance: Optional[float] = None,
    max_gap: Optional[float] = None,
    skip_bad_rows: bool = False,
    time_column: Optional[str] = None,
    id_column: Optional[str] = None,
    x_column: Optional[str] = None,
    y_column: Optional[str] = None,
    type_column: Optional[str] = None,
    time_unit: Optional[str] = None,
    frame_rate: Optional[float] = None,
    length_unit: Literal["m", "ft"] = "m",
    future: Literal["required", "optional"] = "required",
    at: Union[float, str, Sequence[Union[float, str]], None] = None,
) -> _Prepared:
    """Reads track logs and builds the scenes of ``mtft prepare PATH --preset P --split
    none`` in memory (same arrays, same order, same metadata); ``future="optional"``
    builds the forecasts of ``mtft predict`` (times up to each log's end, or ``at``)."""

def metrics(
    prediction: _ArrayLike,
    future: _ArrayLike,
    *,
    preset: Optional[_Preset] = None,
    rate_hz: Optional[float] = None,
    horizons: Optional[Sequence[float]] = None,
    miss_threshold: float = 2.0,
) -> _MetricsReport:
    """The paper's metrics (RMSE at each horizon, per-step RMSE, ADE, FDE, MR) of
    ``[B, T, 2]`` predictions against ground truth; give ``preset`` or ``rate_hz``."""
