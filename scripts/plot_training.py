#!/usr/bin/env python3
"""Training curves as an SVG: loss (training and validation) and validation ADE per epoch.

Reads the CSV logs that `mtft train --log FILE` writes (columns epoch, learning_rate,
train_loss, val_loss, val_ade, val_fde, seconds). Several logs are stages of one model
(`--init` from the previous stage's kept file): they are drawn one after the other, a
dashed line where a stage starts, and each stage's kept epoch (its lowest validation loss,
the rule of `mtft train`) is circled. `--reference NAME=ADE` draws a horizontal line on the
ADE panel (a baseline's ADE under the same validation hiding). With `--overlay` the logs
are separate runs instead (say one per model width), given as NAME=FILE and drawn over each
other from epoch 1, one colour each. Plain Python, no plotting library.

    python3 scripts/plot_training.py stage1.csv stage2.csv -o docs/curve.svg \
        --reference kf-ca=2.785 --title "..."
    python3 scripts/plot_training.py --overlay D32=a.csv D64=b.csv -o docs/sweep.svg
"""

from __future__ import annotations

import argparse
import csv
import sys

WIDTH, PANEL_H, LEFT, RIGHT, TOP, GAP = 720, 220, 64, 16, 40, 56
COLOURS = {"train": "#1f77b4", "val": "#d62728", "ade": "#2ca02c", "ref": "#7f7f7f"}
RUN_COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]


def read_log(path: str) -> list[dict[str, float]]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    need = {"epoch", "train_loss", "val_loss", "val_ade"}
    if not rows or not need <= set(rows[0]):
        sys.exit(f"{path}: not a `mtft train --log` file (needs columns {sorted(need)})")
    out = []
    for i, r in enumerate(rows, start=2):
        try:
            out.append({k: float(r[k]) for k in need})
        except ValueError:
            sys.exit(f"{path}: line {i}: a value is not a number")
    return out


def ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    span = hi - lo or 1.0
    raw = span / n
    step = min((m * 10 ** e for e in range(-4, 6) for m in (1, 2, 5) if m * 10 ** e >= raw))
    first = -(-lo // step) * step
    return [first + k * step for k in range(int((hi - first) // step) + 1)]


def panel(y0: float, series: list[tuple[str, list[tuple[float, float]]]], x_max: float,
          label: str, lines: list[tuple[str, float]], marks: list[tuple[float, float]],
          starts: list[float]) -> list[str]:
    values = [v for _, pts in series for _, v in pts] + [v for _, v in lines]
    lo, hi = min(values), max(values)
    pad = (hi - lo) * 0.08 or 0.01
    lo, hi = lo - pad, hi + pad
    plot_w = WIDTH - LEFT - RIGHT

    def px(x: float) -> float:
        return LEFT + plot_w * x / x_max

    def py(v: float) -> float:
        return y0 + PANEL_H * (hi - v) / (hi - lo)

    out = [f'<rect x="{LEFT}" y="{y0}" width="{plot_w}" height="{PANEL_H}" fill="none" stroke="#999"/>',
           f'<text x="{LEFT}" y="{y0 - 8}" font-size="13">{label}</text>']
    for v in ticks(lo, hi):
        out.append(f'<line x1="{LEFT - 4}" x2="{LEFT}" y1="{py(v):.1f}" y2="{py(v):.1f}" stroke="#999"/>'
                   f'<text x="{LEFT - 6}" y="{py(v) + 4:.1f}" font-size="11" text-anchor="end">{v:g}</text>')
    for s in starts:
        out.append(f'<line x1="{px(s):.1f}" x2="{px(s):.1f}" y1="{y0}" y2="{y0 + PANEL_H}" '
                   'stroke="#bbb" stroke-dasharray="4 3"/>')
    for name, v in lines:
        out.append(f'<line x1="{LEFT}" x2="{LEFT + plot_w}" y1="{py(v):.1f}" y2="{py(v):.1f}" '
                   f'stroke="{COLOURS["ref"]}" stroke-dasharray="6 3"/>'
                   f'<text x="{LEFT + plot_w - 4}" y="{py(v) - 4:.1f}" font-size="11" '
                   f'text-anchor="end" fill="{COLOURS["ref"]}">{name} {v:g}</text>')
    for key, pts in series:
        path = " ".join(f"{px(x):.1f},{py(v):.1f}" for x, v in pts)
        colour = COLOURS.get(key, key)
        out.append(f'<polyline points="{path}" fill="none" stroke="{colour}" stroke-width="1.5"/>')
    for x, v in marks:
        out.append(f'<circle cx="{px(x):.1f}" cy="{py(v):.1f}" r="4" fill="none" stroke="#000"/>')
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+")
    ap.add_argument("-o", "--output", required=True)
    ap.add_argument("--reference", action="append", default=[], metavar="NAME=ADE")
    ap.add_argument("--title", default="")
    ap.add_argument("--overlay", action="store_true",
                    help="the logs are separate runs, NAME=FILE, drawn over each other")
    ap.add_argument("--max-epoch", type=float, help="--overlay: draw epochs up to this one")
    args = ap.parse_args()
    refs = []
    for r in args.reference:
        name, _, value = r.partition("=")
        try:
            refs.append((name, float(value)))
        except ValueError:
            sys.exit(f"--reference {r}: expected NAME=ADE")

    if args.overlay:
        overlay(args, refs)
        return
    train, val, ade, kept_loss, kept_ade, starts = [], [], [], [], [], []
    offset = 0.0
    for path in args.logs:
        rows = read_log(path)
        if offset:
            starts.append(offset)
        for r in rows:
            x = offset + r["epoch"]
            train.append((x, r["train_loss"]))
            val.append((x, r["val_loss"]))
            ade.append((x, r["val_ade"]))
        best = min(rows, key=lambda r: r["val_loss"])
        kept_loss.append((offset + best["epoch"], best["val_loss"]))
        kept_ade.append((offset + best["epoch"], best["val_ade"]))
        offset += max(r["epoch"] for r in rows)

    height = TOP + 2 * PANEL_H + GAP + 40
    svg = header(height, args.title)
    svg += panel(TOP, [("train", train), ("val", val)], offset,
                 "loss: training (blue), validation (red); circled: each stage's kept epoch",
                 [], kept_loss, starts)
    y1 = TOP + PANEL_H + GAP
    svg += panel(y1, [("ade", ade)], offset, "validation ADE (m)", refs, kept_ade, starts)
    svg += x_axis(y1, offset, "epoch (all stages in sequence)")
    write(args.output, svg)


def header(height: float, title: str) -> list[str]:
    return [f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{height}" '
            f'viewBox="0 0 {WIDTH} {height}" font-family="sans-serif">',
            f'<rect width="{WIDTH}" height="{height}" fill="white"/>',
            f'<text x="{LEFT}" y="18" font-size="14" font-weight="bold">{title}</text>']


def x_axis(y1: float, x_max: float, label: str) -> list[str]:
    out = []
    for x in ticks(0, x_max):
        px = LEFT + (WIDTH - LEFT - RIGHT) * x / x_max
        out.append(f'<text x="{px:.1f}" y="{y1 + PANEL_H + 16}" font-size="11" text-anchor="middle">{x:g}</text>')
    out.append(f'<text x="{WIDTH / 2}" y="{y1 + PANEL_H + 34}" font-size="12" text-anchor="middle">{label}</text>')
    return out


def write(path: str, svg: list[str]) -> None:
    svg.append("</svg>")
    with open(path, "w") as f:
        f.write("\n".join(svg) + "\n")


def overlay(args: argparse.Namespace, refs: list[tuple[str, float]]) -> None:
    """Separate runs over each other: training loss, then validation ADE; each run's kept
    epoch (lowest validation loss) circled, its name and colour in the legend."""
    if len(args.logs) > len(RUN_COLOURS):
        sys.exit(f"--overlay: at most {len(RUN_COLOURS)} runs")
    runs = []
    for item in args.logs:
        name, sep, path = item.partition("=")
        if not sep:
            sys.exit(f"--overlay: expected NAME=FILE, got {item}")
        rows = [r for r in read_log(path) if args.max_epoch is None or r["epoch"] <= args.max_epoch]
        if not rows:
            sys.exit(f"{path}: no epoch up to --max-epoch")
        runs.append((name, rows))
    x_max = max(r["epoch"] for _, rows in runs for r in rows)
    train = [(c, [(r["epoch"], r["train_loss"]) for r in rows]) for c, (_, rows) in zip(RUN_COLOURS, runs)]
    ade = [(c, [(r["epoch"], r["val_ade"]) for r in rows]) for c, (_, rows) in zip(RUN_COLOURS, runs)]
    kept = [min(rows, key=lambda r: r["val_loss"]) for _, rows in runs]
    legend = ", ".join(f'<tspan fill="{c}">{name}</tspan>' for c, (name, _) in zip(RUN_COLOURS, runs))
    height = TOP + 2 * PANEL_H + GAP + 40
    svg = header(height, args.title)
    svg += panel(TOP, train, x_max, f"training loss: {legend}", [], [], [])
    y1 = TOP + PANEL_H + GAP
    svg += panel(y1, ade, x_max, "validation ADE (m); circled: each run's kept epoch", refs,
                 [(r["epoch"], r["val_ade"]) for r in kept], [])
    svg += x_axis(y1, x_max, "epoch")
    write(args.output, svg)


if __name__ == "__main__":
    main()
