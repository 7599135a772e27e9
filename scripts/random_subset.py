"""A random share of a batch file's scenes, for learning curves over the amount of data:
each scene is kept when its uniform draw (numpy, seed 0) is below the share, so a smaller
share is a subset of a larger one.

    python3 scripts/random_subset.py av/train.safetensors half.safetensors 0.5
"""

import sys

import numpy as np
from safetensors.numpy import load_file

from moving_subset import save_scenes


def main() -> None:
    if len(sys.argv) != 4:
        sys.exit("usage: random_subset.py SRC.safetensors DST.safetensors SHARE")
    src, dst = sys.argv[1], sys.argv[2]
    try:
        share = float(sys.argv[3])
    except ValueError:
        share = float("nan")
    if not 0.0 < share <= 1.0:
        sys.exit(f"SHARE must be a number in (0, 1], got {sys.argv[3]!r}")
    d = load_file(src)
    keep = np.random.default_rng(0).random(len(d["scene_sizes"])) < share
    save_scenes(src, d, dst, keep, f"a random {share:g} of the scenes (seed 0)")


if __name__ == "__main__":
    main()
