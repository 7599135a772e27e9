"""A synthetic live stream for `mtft stream`: JSON lines of `mtft.TrackFrame` messages.

    python3 benches/stream_synthetic.py --minutes 60 > hour.jsonl
    /usr/bin/time -v mtft stream hour.jsonl --backlog all --stride 600 -q > /dev/null

About 50 vehicles on a five-lane road at 10 Hz; each drives for 30-90 s and leaves, and a
new id takes its place, so an hour holds thousands of tracks that appear and vanish
(what a forecaster must forget to stay bounded). 5 % of samples are dropped. Deterministic.
"""

import argparse
import json
import math
import random
import sys


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    frames = int(round(args.minutes * 60 * args.rate))
    dt = 1.0 / args.rate
    next_id = 0
    # Slot -> (id, start time, lifetime, lane, offset, speed).
    slots = []
    for s in range(args.vehicles):
        slots.append((next_id, -rng.uniform(0, 60), rng.uniform(30, 90), s % 5, (s // 5) * 12.0, rng.uniform(20, 30)))
        next_id += 1
    out = sys.stdout
    for f in range(frames):
        t = f * dt
        objects = []
        for i, (vid, start, life, lane, offset, speed) in enumerate(slots):
            if t - start > life:
                vid, start, life = next_id, t, rng.uniform(30, 90)
                speed = rng.uniform(20, 30)
                next_id += 1
                slots[i] = (vid, start, life, lane, offset, speed)
            if rng.random() < 0.05:
                continue
            age = t - start
            x = offset + speed * age + 2.0 * math.sin(age / 10.0)
            objects.append({"id": str(vid), "x": round(x, 3), "y": lane * 3.7, "type": "car"})
        out.write(json.dumps({"timestamp": round(t, 3), "objects": objects}, separators=(",", ":")))
        out.write("\n")
    print(f"{frames} frames, {next_id} vehicles", file=sys.stderr)


if __name__ == "__main__":
    main()
