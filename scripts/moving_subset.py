"""The training set of the default model: the scenes of a batch file whose target moved
more than 1 m over its history (first to last observed step), plus a random 10 % of the
others (seed 0), so that parked cars do not dominate `--targets all` scenes.

    python3 scripts/moving_subset.py avall/train.safetensors moving.safetensors
"""

import sys

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

KEEP_METADATA = ("mtft.preset", "mtft.rate_hz", "mtft.split", "mtft.builder")


def save_scenes(src: str, d: dict, dst: str, keep: np.ndarray, note: str) -> None:
    """Writes the scenes of `d` (the tensors of `src`) where `keep` is true to `dst`, with
    the batch-wide metadata of `src`."""
    with safe_open(src, framework="numpy") as f:
        meta = f.metadata() or {}
    sizes = d["scene_sizes"]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    rows = np.concatenate([np.arange(st, st + n) for st, n, k in zip(starts, sizes, keep) if k])
    out = {
        "history": d["history"][rows],
        "observed": d["observed"][rows],
        "scene_sizes": sizes[keep],
        "future": d["future"][keep],
    }
    # Per-scene metadata (ids, times, frames) would no longer line up: only the batch-wide keys.
    kept = {k: v for k, v in meta.items() if k in KEEP_METADATA}
    kept["mtft.note"] = f"{src}: {note}"
    save_file(out, dst, metadata=kept)
    print(f"{dst}: {keep.sum()} of {len(sizes)} scenes, {len(rows)} rows")


def main() -> None:
    src, dst = sys.argv[1], sys.argv[2]
    d = load_file(src)
    sizes = d["scene_sizes"]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    keep = np.zeros(len(sizes), dtype=bool)
    rng = np.random.default_rng(0)
    draws = rng.random(len(sizes))
    for s, (st, n) in enumerate(zip(starts, sizes)):
        seen = np.flatnonzero(d["observed"][st])
        h = d["history"][st]
        moved = len(seen) > 1 and np.hypot(*(h[seen[-1]] - h[seen[0]])) > 1.0
        keep[s] = moved or draws[s] < 0.1
    save_scenes(src, d, dst, keep, "targets moved > 1 m in the history, plus 10 % of the rest (seed 0)")


if __name__ == "__main__":
    main()
