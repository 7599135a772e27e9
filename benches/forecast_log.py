#!/usr/bin/env python3
"""Forecasting a whole log with `mtft predict`: is it faster than real time?

Writes a synthetic drive log (--vehicles vehicles in a platoon on a five-lane road, 10 Hz,
--minutes long, each faster than the platoon for a minute and then slower, so that they
overtake each other and the platoon keeps its density however long the log, with lane
changes, 5 % of samples dropped at random as perception dropouts), converts it to our
MCAP track schema with `mtft convert`, then times `mtft predict -i log.mcap --stride S -o forecasts.csv` with
the shipped default model for each --strides value (grid steps of 0.1 s: 5 = every
0.5 s). Every vehicle is forecast at every prediction time with its neighbours within
30 m (at most 12), so a scene has about 13 vehicles. Prints, per stride: prediction
times, scenes, vehicle encodings per prediction time, wall time, CPU time, and the
real-time factor (log duration / wall time; above 1 is faster than real time) and the
same from CPU time spread over the cores (log duration / (CPU time / cores)), which a
busy machine disturbs less. Threads: mtft uses RAYON_NUM_THREADS (default: all cores).
With --single-pass each stride is timed twice, side by side: with the model's own setting
(two passes a forecast for a model that averages over the scene's mirror image), then
with `mtft predict --single-pass`. With --weights A,B,.. each model is timed in turn
instead of the default (say models of several widths; A+B times the ensemble of A and B,
`-m ensemble=A+B`), and --rounds N repeats the whole
set N times, taking turns, so a noisy machine's drift falls on all of them alike.

Usage:
    python3 benches/forecast_log.py [--minutes 10] [--vehicles 50] [--strides 5,1]
        [--binary target/release/mtft] [--keep DIR] [--single-pass]
        [--weights FILE,FILE] [--rounds 1]
"""
import argparse
import math
import os
import random
import re
import resource
import subprocess
import sys
import tempfile
import time


def write_log(path, minutes, vehicles, seed=0):
    rng = random.Random(seed)
    rate = 10.0
    steps = int(minutes * 60 * rate)
    lanes = 5
    cars = []
    for v in range(vehicles):
        cars.append({
            "x": (v // lanes) * 12.0 + rng.uniform(-2, 2),
            "lane": v % lanes,
            "v0": rng.uniform(11, 15),
            "phase": rng.uniform(0, 2 * math.pi),
            "period": rng.uniform(20, 60),
        })
    with open(path, "w") as f:
        f.write("time,id,type,x,y\n")
        for k in range(steps):
            t = k / rate
            for i, c in enumerate(cars):
                # Speeds vary around the platoon's 13 m/s, each vehicle faster than it for a
                # minute, then slower (so vehicles overtake slowly, and the platoon keeps its
                # density however long the log); a lane change every ~40 s, over 4 s.
                speed = (13.0 + (c["v0"] - 13.0) * math.sin(2 * math.pi * t / 120 + c["phase"])
                         + 1.5 * math.sin(2 * math.pi * t / c["period"] + c["phase"]))
                c["x"] += speed / rate
                target = (i + int((t + 3 * i) // 40)) % lanes
                c["lane"] += max(-0.025, min(0.025, target - c["lane"]))
                if rng.random() < 0.05:
                    continue
                f.write(f"{t:.3f},car-{i},car,{c['x']:.3f},{3.5 * c['lane']:.3f}\n")
    return steps / rate


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--strides", default="5,1")
    ap.add_argument("--binary", default="target/release/mtft")
    ap.add_argument("--keep", help="write the log and outputs here instead of a temporary folder")
    ap.add_argument("--single-pass", action="store_true",
                    help="also time each stride with mtft predict --single-pass")
    ap.add_argument("--weights", help="comma-separated model files to time instead of the default")
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args()
    out_dir = args.keep or tempfile.mkdtemp(prefix="mtft-forecast-")
    os.makedirs(out_dir, exist_ok=True)
    csv = os.path.join(out_dir, "log.csv")
    mcap = os.path.join(out_dir, "log.mcap")
    duration = write_log(csv, args.minutes, args.vehicles)
    subprocess.run([args.binary, "convert", csv, mcap], check=True, capture_output=True)
    print(f"log: {args.vehicles} vehicles, {duration:.0f} s at 10 Hz ({mcap}); "
          f"threads: {os.environ.get('RAYON_NUM_THREADS', os.cpu_count())}")
    cores = int(os.environ.get("RAYON_NUM_THREADS", os.cpu_count()))
    print("round | model | stride | passes | prediction times | scenes | vehicles per time | wall s | "
          "CPU s | real-time factor (wall) | (CPU / cores)")
    settings = [("model's own", [])] + ([("single", ["--single-pass"])] if args.single_pass else [])
    def flags_of(w):
        return ["-m", f"ensemble={w}"] if "+" in w else ["-w", w]
    models = [(w, flags_of(w)) for w in args.weights.split(",")] if args.weights else [("default", [])]
    runs = [(int(s), m, p) for s in args.strides.split(",") for m in models for p in settings]
    vehicles_at = {}
    for round_ in range(1, args.rounds + 1):
        for stride, (model, weights), (passes, flags) in runs:
            pred = os.path.join(out_dir, f"forecast-{stride}.csv")
            start = time.perf_counter()
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            p = subprocess.run([args.binary, "predict", "-i", mcap, "--stride", str(stride), "-o", pred]
                               + weights + flags, capture_output=True, text=True)
            wall = time.perf_counter() - start
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            if p.returncode != 0:
                sys.exit(p.stderr)
            m = re.search(r"in ([\d,]+) scenes? \(?.*?at ([\d,]+) prediction times?", p.stderr)
            scenes, times = (int(g.replace(",", "")) for g in m.groups())
            if stride not in vehicles_at:
                vehicles_at[stride] = ""
                try:
                    import mtft
                    b = mtft.prepare(mcap, "argoverse", future="optional", stride=stride)
                    vehicles_at[stride] = f"{int(b['scene_sizes'].sum()) / times:.0f}"
                except ImportError:
                    pass
            print(f"{round_} | {model} | {stride} ({stride / 10:.1f} s) | {passes} | {times} | {scenes} | "
                  f"{vehicles_at[stride]} | {wall:.1f} | {cpu:.1f} | "
                  f"{duration / wall:.2f}x | {duration / (cpu / cores):.2f}x", flush=True)


if __name__ == "__main__":
    main()
