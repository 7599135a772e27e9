"""MTFT vehicle trajectory prediction from incomplete histories, in Rust, for numpy.

MTFT (the Multi-scale Temporal Fusion Transformer) predicts where a vehicle drives next
from its past track even when steps of that track are missing, without imputing them.
This package is a thin layer over the Rust crate ``mtft-core``: the same forward pass,
batch files, track-log readers and metrics as the ``mtft`` command.

Example::

    import mtft

    model = mtft.Model.load("highd.safetensors")        # or mtft.Model.default("argoverse")
    batch = mtft.prepare("01_tracks.csv", preset="highd")  # or mtft.read_batch(path)
    pred = model.predict(batch["history"], batch["observed"], batch["scene_sizes"])
    print(mtft.metrics(pred, batch["future"], preset="highd")["overall"])

    f = mtft.forecast("tracks.mcap", at="end")           # every vehicle, at the log's end
    print(f["target_ids"], f["prediction"][0])           # [B, T, 2] in the log's frame

    live = mtft.Forecaster(preset="argoverse")           # frame by frame, as they come
    live.update(12.3, ["7", "9"], [[1.5, -2.0], [8.0, 3.1]])
    ids, pred, times = live.forecast()                   # [N, T, 2] at the latest frame

Arrays follow the batch format: ``history`` ``[N, L, 2]`` float32 metres (relative to
each scene's target), ``observed`` ``[N, L]`` 0/1, ``scene_sizes`` ``[B]`` (rows per
scene, target first), ``future`` and predictions ``[B, T, 2]``.

Errors are built-in exceptions: ``ValueError`` for bad arrays, shapes, options or file
contents (the message names the argument, or the file, line and column), ``OSError``
(``FileNotFoundError``, ``PermissionError``, ...) when a file cannot be read or written;
``NoSceneError`` (a ``ValueError``) when no scene could be built from the logs.
Messages are those the ``mtft`` command prints, control characters escaped.
"""

from ._mtft import (
    Forecaster as Forecaster,
    Model as Model,
    NoSceneError as NoSceneError,
    __version__ as __version__,
    metrics as metrics,
    prepare as prepare,
    read_batch as read_batch,
    write_batch as write_batch,
)
from .forecast import forecast as forecast

__all__ = ["Forecaster", "Model", "NoSceneError", "forecast", "metrics", "prepare", "read_batch", "write_batch", "__version__"]
