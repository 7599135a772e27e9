"""Forecasts on track logs: :func:`forecast`, the Python form of ``mtft predict``.

It chains :func:`mtft.prepare` (with ``future="optional"``: prediction times up to each
log's last timestamp, every track observed in the window a target, gaps and all),
:meth:`mtft.Model.predict`, and the map from each scene's frame back to the log's
(``log = (x0, y0) + A @ scene``, the ``scene_frames`` rows), so its numbers are those of
``mtft predict -o forecast.csv`` on the same logs and options (in metres).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any, Dict, Optional, Sequence, Union, cast

import numpy as np

from ._mtft import Model, prepare

if TYPE_CHECKING:
    from ._mtft import _Preset

_Path = Union[str, "os.PathLike[str]"]


def _to_log(points: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """``[B, T, 2]`` scene-frame points to the log frame with ``[B, 6]`` frames."""
    a = frames[:, 2:].reshape(-1, 2, 2)
    return frames[:, None, :2] + np.einsum("bij,btj->bti", a, points.astype(np.float64))


def forecast(
    path: Union[_Path, Sequence[_Path]],
    model: Union[Model, _Path, None] = None,
    *,
    preset: "Optional[_Preset]" = None,
    at: Union[float, str, Sequence[Union[float, str]], None] = None,
    stride: Optional[int] = None,
    min_history: Optional[int] = None,
    targets: Union[str, Sequence[str]] = "all",
    **options: Any,
) -> Dict[str, Any]:
    """Forecasts every track of the logs at every ``stride`` steps up to each log's end.

    ``model`` is a :class:`Model`, a weights file, or None for the default weights of
    ``preset`` (default: the model's preset, else ``"argoverse"``). ``at`` gives the
    prediction times instead (seconds on the log's clock, or ``"end"``: each log's last
    timestamp); a time outside a log raises ``ValueError`` naming its span. A target needs
    ``min_history`` (default 1) observed steps in the L-step window ending at the
    prediction time, whatever its gaps: a track occluded at that time is forecast from
    its last observed position. Other keyword options are those of :func:`mtft.prepare`.

    Returns a dict with, for B scenes of T future steps:

    - ``prediction`` float64 ``[B, T, 2]``: the forecast in the log's frame, metres;
    - ``times`` float64 ``[B, T]``: seconds on the log's clock of each future step;
    - ``truth`` float64 ``[B, T, 2]`` and ``truth_observed`` bool ``[B, T]``: the real
      future where the log holds it (0 elsewhere);
    - ``target_ids``, ``recordings`` (lists of str) and ``prediction_times`` float64 ``[B]``;
    - ``scenes``: the :func:`mtft.prepare` dict the model read (arrays in scene frames,
      ``stats`` with the counts of tracks seen, predicted and skipped).
    """
    if model is None:
        model = Model.default(preset or "argoverse")
    elif not isinstance(model, Model):
        model = Model.load(model, preset=preset)
    scenes = prepare(
        path,
        preset if preset is not None else cast("_Preset", model.preset),
        future="optional",
        at=at,
        stride=stride,
        min_history=min_history,
        targets=targets,
        history_len=model.L,
        future_len=model.T,
        **options,
    )
    pred = model.predict(scenes["history"], scenes["observed"], scenes["scene_sizes"])
    frames = np.asarray(scenes["scene_frames"], dtype=np.float64)
    b, t = pred.shape[0], model.T
    future = scenes["future"]
    if future is None:
        truth = np.zeros((b, t, 2))
        known = np.zeros((b, t), dtype=bool)
    else:
        known = (
            np.ones((b, t), dtype=bool)
            if scenes["future_observed"] is None
            else scenes["future_observed"].astype(bool)
        )
        truth = np.where(known[..., None], _to_log(future, frames), 0.0)
    pt = np.asarray(scenes["prediction_times"], dtype=np.float64)
    return {
        "prediction": _to_log(pred, frames),
        "times": np.round(pt[:, None] + np.arange(1, t + 1) / model.rate_hz, 6),
        "truth": truth,
        "truth_observed": known,
        "target_ids": scenes["target_ids"],
        "recordings": scenes["recordings"],
        "prediction_times": pt,
        "scenes": scenes,
    }
