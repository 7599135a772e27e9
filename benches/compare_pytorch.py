#!/usr/bin/env python3
"""mtft against a PyTorch eager implementation of the same model, on the same CPU.

The PyTorch model below is written from the authors' released model the way their code computes
it: all H heads of the interaction with one N x N block mask over the whole batch, and
a Python loop over the decoder steps. Both load the same safetensors weights (a seeded
f32 initialisation of the preset, or with --checkpoint a model file of the released
architecture, say one stored in f16, which PyTorch gets as f32; models with our prior or
history skip are refused, the PyTorch model has neither) and the same
inputs (scenes of 9 vehicles, 30 % of history missing); the script checks that they
agree to 1e-4 and prints

    batch size | PyTorch ms | mtft ms | ratio | ratio per round (lowest-highest)

Each engine's calls are split into rounds (--rounds) in which the two take turns, each
turn after a pause and a warm-up, so that a shared machine's slow spells fall on both;
the times are medians over all calls, and the last column shows how far the ratio moved
from round to round.

With --train it times training steps instead: one step is forward, loss, backward and an
Adam update of every weight, at the preset's loss (L1 plus final-step L1 for urban presets,
MSE for highway ones), on batches of the same scenes (seeded synthetic ones, or a batch file
with futures given by --data, say the train split of `mtft prepare`). PyTorch runs the model
above with its weights as parameters and torch.optim.Adam, cycling through the scenes in
order; mtft runs the steps of `mtft train` (its random hiding, rotation and decoder
dropout included; PyTorch has none of the three, which favours PyTorch slightly) through
the `train_steps` example, one process per round, started before its round and timed by
itself step by step. It prints

    batch size | PyTorch scenes/s | mtft scenes/s | ratio | ratio per round (lowest-highest)

from the median step times (the first two steps of each turn are warm-up, not counted).

Usage (installs torch if it is missing; not part of CI):
    python3 benches/compare_pytorch.py [--preset argoverse] [--threads 2] [--repeats 20] [--rounds 5]
        [--batches 1,8,32,256] [--checkpoint FILE.safetensors]
    python3 benches/compare_pytorch.py --train [--preset argoverse] [--batches 8,32] [--repeats 10]
        [--rounds 3] [--data prepared/train.safetensors]
The forward comparison needs the mtft Python package (bash scripts/setup.sh builds and
installs it); --train needs `cargo build --release -p mtft-benches --example train_steps`.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def ensure_torch():
    try:
        import torch  # noqa: F401
    except ImportError:
        subprocess.check_call([sys.executable, "-m", "pip", "install", "--quiet", "torch"])


PRESETS = {"highd": (15, 25), "ngsim": (15, 25), "argoverse": (20, 30), "iargoverse": (20, 30)}


def build_torch_model(torch, weights, L, T, D=128, H=5):
    nn = torch.nn
    F = torch.nn.functional

    def t(name):
        # Tensors are used as given (parameters being trained, float64 for gradient checks).
        w = weights[name]
        return w if torch.is_tensor(w) else torch.from_numpy(np.ascontiguousarray(w, dtype=np.float32))

    def linear(prefix):
        return lambda x: F.linear(x, t(prefix + ".weight"), t(prefix + ".bias"))

    def layer_norm(prefix):
        w, b = t(prefix + ".weight"), t(prefix + ".bias")
        return lambda x: F.layer_norm(x, (D,), w, b, 1e-5)

    class MHA(nn.Module):
        def __init__(self, prefix):
            super().__init__()
            self.q, self.k, self.v = (linear(f"{prefix}.{p}") for p in ("W_Q", "W_K", "W_V"))
            self.ln = layer_norm(prefix + ".layer_norm")

        def forward(self, x, blocked):
            n, s, _ = x.shape
            q = self.q(x).view(n, s, H, D).transpose(1, 2)
            k = self.k(x).view(n, s, H, D).transpose(1, 2)
            v = self.v(x).view(n, s, H, D).transpose(1, 2)
            scores = q @ k.transpose(-1, -2) / math.sqrt(D)
            scores = scores.masked_fill(blocked, -1e9)
            return self.ln(torch.softmax(scores, -1) @ v + q)

    enc_l1, enc_l2, enc_l3, enc_l4 = (linear(f"enc_l{i}") for i in (1, 2, 3, 4))
    temp_attn = MHA("TempEL.enc_self_attn")
    ffn1, ffn2 = linear("TempEL.ffn.Linear1"), linear("TempEL.ffn.Linear2")
    ffn_ln = layer_norm("TempEL.ffn.layer_norm")
    fus_q, fus_k, fus_v = (linear(f"MultiScaleFus.{p}") for p in ("W_Q", "W_K", "W_V"))
    social = MHA("GlobalSocial")
    w_ih, w_hh, b_ih, b_hh = (t(f"dec_LT.{n}") for n in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))
    dec1, dec2, dec3 = (linear(f"dec_l{i}") for i in (1, 2, 3))

    pos = np.arange(L)[:, None]
    j = np.arange(D)[None, :]
    angle = pos / np.power(1000.0, (j - j % 2) / D)
    pe = torch.from_numpy(np.where(j % 2 == 0, np.sin(angle), np.cos(angle)).astype(np.float32))
    a = np.arange(L)
    scale = torch.from_numpy(np.stack([(np.abs(a[:, None] - a[None, :]) % (h + 1)) != 0 for h in range(H)]))

    def forward(history, observed, scene_sizes):
        x = torch.where(observed[..., None], history, torch.zeros_like(history))
        n = x.shape[0]
        blocked = scale[None] | ~observed[:, None, None, :]  # [N, H, L, L]
        e = enc_l1(x) + pe
        for p in range(4):
            y = temp_attn(e, blocked)
            y = ffn_ln(ffn2(torch.relu(ffn1(y))) + y)
            if p < 3:
                e = enc_l2(y.transpose(1, 2).reshape(n, L, H * D))
        r_m = y
        delta = (~blocked).sum(-1).float()  # [N, H, L]
        w = torch.softmax(delta, -1)
        r_c = (w[..., None] * r_m).sum(2)  # [N, H, D]
        score = (fus_k(r_m) * fus_q(r_c)[:, :, None, :]).sum(-1) / math.sqrt(D)  # [N, H, L]
        alpha = torch.softmax(score, 1)
        fused = (alpha[..., None] * fus_v(r_m)).sum(1)  # [N, L, D]
        flat = torch.cat([fused, r_c], 1).reshape(n, -1)
        e_temp = enc_l4(F.leaky_relu(enc_l3(flat), 0.1))
        ids = torch.repeat_interleave(torch.arange(len(scene_sizes)), scene_sizes)
        social_blocked = (ids[:, None] != ids[None, :])[None, None]  # [1, 1, N, N]
        out = social(e_temp[None], social_blocked)  # [1, H, N, D]
        starts = torch.cumsum(scene_sizes, 0) - scene_sizes
        h = out[0, 0, starts]
        c = h
        hs = []
        for _ in range(T):
            gates = F.linear(h, w_ih, b_ih) + F.linear(h, w_hh, b_hh)
            i, f, g, o = gates.chunk(4, 1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
            hs.append(h)
        hs = torch.stack(hs, 1)
        return dec3(F.leaky_relu(dec2(F.leaky_relu(dec1(hs), 0.1)), 0.1))

    return forward


def make_scenes(rng, count, L, vehicles=9, missing=0.3):
    n = count * vehicles
    speed = rng.uniform(0.5, 3.0, size=(n, 1))
    k = np.arange(L)[None, :] - (L - 1)
    history = np.zeros((n, L, 2), np.float32)
    history[..., 0] = speed * k + rng.uniform(-30, 30, size=(n, 1))
    history[..., 1] = rng.uniform(-6, 6, size=(n, 1))
    history[::vehicles] -= history[::vehicles, -1:, :]
    observed = (rng.random((n, L)) >= missing).astype(np.uint8)
    observed[::vehicles, -1] = 1
    return history, observed, np.full(count, vehicles, np.int64)


def timed(fn, repeats):
    """The times (ms) of `repeats` calls of fn, after a pause and a warm-up."""
    # Let the other engine's idle threads stop spinning (OpenMP's and rayon's workers
    # busy-wait a while after their last task), so neither is timed against the other.
    # Then warm up for a while (caches, clocks, thread pools), not just one call.
    time.sleep(0.5)
    start = time.perf_counter()
    while time.perf_counter() - start < 0.5:
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - start))
    return times


def rounds_of(engines, repeats, rounds):
    """Each engine's call times over `rounds` rounds in which the engines take turns, so
    that both meet the same spells of a shared machine's noise."""
    per_round = max(1, math.ceil(repeats / rounds))
    return [[timed(fn, per_round) for fn in engines] for _ in range(rounds)]


URBAN = ("argoverse", "iargoverse")
WARMUP_STEPS = 2


def train_scenes(args, L, T):
    """history, observed, scene_sizes, future of the scenes both engines train on."""
    if args.data:
        from safetensors.numpy import load_file

        data = load_file(args.data)
        return data["history"], data["observed"], data["scene_sizes"], data["future"]
    rng = np.random.default_rng(0)
    count = 256
    history, observed, sizes = make_scenes(rng, count, L)
    speed = rng.uniform(0.5, 3.0, size=(count, 1))
    future = np.zeros((count, T, 2), np.float32)
    future[..., 0] = speed * np.arange(1, T + 1)[None, :]
    return history, observed, sizes, future


def batches_of(scenes, b):
    """An endless cycle over the scenes in order, b at a time (numpy arrays)."""
    history, observed, sizes, future = scenes
    starts = np.concatenate([[0], np.cumsum(sizes)])
    s = 0
    while True:
        idx = [(s + i) % len(sizes) for i in range(b)]
        rows = np.concatenate([np.arange(starts[i], starts[i + 1]) for i in idx])
        yield history[rows], observed[rows], sizes[idx], future[idx]
        s = (s + b) % len(sizes)


def torch_train_step(torch, forward, optimizer, urban, batch):
    history, observed, sizes, future = (torch.from_numpy(np.ascontiguousarray(a)) for a in batch)
    diff = forward(history, observed.bool(), sizes) - future
    loss = diff.abs().mean() + diff[:, -1].abs().mean() if urban else (diff * diff).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def compare_training(args, torch, L, T):
    from safetensors.numpy import save_file

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures", "reference"))
    import mtft_reference as reference

    here = os.path.dirname(os.path.abspath(__file__))
    binary = os.path.join(here, "..", "target", "release", "examples", "train_steps")
    if not os.path.exists(binary):
        sys.exit(f"{binary} is missing: cargo build --release -p mtft-benches --example train_steps")
    scenes = train_scenes(args, L, T)
    urban = args.preset in URBAN
    cfg = reference.Config.from_preset(args.preset)
    weights = reference.make_weights(cfg, 0)
    params = {k: torch.tensor(v, requires_grad=True) for k, v in weights.items()}
    forward = build_torch_model(torch, params, L, T)
    optimizer = torch.optim.Adam(list(params.values()), lr=1e-4)
    per_round = max(1, math.ceil(args.repeats / args.rounds))
    source = args.data or "seeded synthetic scenes of 9 vehicles"
    mean_size = float(np.mean(scenes[2]))
    print(f"training, preset {args.preset}, {source} ({mean_size:.1f} vehicles a scene), {args.threads} threads "
          f"(torch {torch.__version__}), median of {args.repeats} steps each, in {args.rounds} rounds taking turns")
    print(f"{'scenes':>7} | {'PyTorch scenes/s':>16} | {'mtft scenes/s':>13} | {'ratio':>6} | per round")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "scenes.safetensors")
        history, observed, sizes, future = scenes
        save_file({"history": history.astype(np.float32), "observed": observed.astype(np.uint8),
                   "scene_sizes": sizes.astype(np.int64), "future": future.astype(np.float32)},
                  path, metadata={"mtft.preset": args.preset})
        for b in map(int, args.batches.split(",")):
            stream = batches_of(scenes, b)
            times = []
            for _ in range(args.rounds):
                time.sleep(0.5)
                for _ in range(WARMUP_STEPS):
                    torch_train_step(torch, forward, optimizer, urban, next(stream))
                torch_ms = []
                for _ in range(per_round):
                    batch = next(stream)
                    start = time.perf_counter()
                    torch_train_step(torch, forward, optimizer, urban, batch)
                    torch_ms.append(1e3 * (time.perf_counter() - start))
                time.sleep(0.5)
                env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads))
                out = subprocess.run([binary, args.preset, str(b), str(per_round + WARMUP_STEPS), path],
                                     check=True, capture_output=True, text=True, env=env).stdout
                mtft_ms = json.loads(out.strip().splitlines()[-1])["step_ms"][WARMUP_STEPS:]
                times.append((torch_ms, mtft_ms))
            torch_rate = b / (1e-3 * float(np.median([t for tt, _ in times for t in tt])))
            mtft_rate = b / (1e-3 * float(np.median([t for _, mt in times for t in mt])))
            ratios = [np.median(tt) / np.median(mt) for tt, mt in times]
            rows.append(dict(scenes=b, torch_scenes_per_s=torch_rate, mtft_scenes_per_s=mtft_rate,
                             ratio=mtft_rate / torch_rate, round_ratios=ratios))
            print(f"{b:>7} | {torch_rate:>16.1f} | {mtft_rate:>13.1f} | {mtft_rate / torch_rate:>5.2f}x | "
                  f"{min(ratios):.2f}-{max(ratios):.2f}x")
    print(json.dumps(rows))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="argoverse", choices=sorted(PRESETS))
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=5, help="rounds the repeats are split into, the engines taking turns")
    ap.add_argument("--batches", default="1,8,32,256")
    ap.add_argument("--checkpoint", help="a model file of the preset instead of seeded weights")
    ap.add_argument("--train", action="store_true", help="time training steps instead of the forward pass")
    ap.add_argument("--data", help="--train: a batch file with futures to train on (default: seeded scenes)")
    args = ap.parse_args()

    os.environ.setdefault("RAYON_NUM_THREADS", str(args.threads))
    ensure_torch()
    import torch

    torch.set_num_threads(args.threads)
    L, T = PRESETS[args.preset]
    if args.train:
        if args.batches == "1,8,32,256":
            args.batches = "8,32"
        return compare_training(args, torch, L, T)
    if args.checkpoint:
        from safetensors import safe_open

        with safe_open(args.checkpoint, framework="numpy") as f:
            recorded = json.loads((f.metadata() or {}).get("mtft.config", "{}"))
        extra = [k for k in ("prior", "history_skip") if recorded.get(k)]
        if extra:
            sys.exit(f"{args.checkpoint}: the model has {' and '.join(extra)} (options of mtft, not "
                     "of the release), which the PyTorch model here does not; compare the released "
                     "forward pass with seeded weights or a checkpoint without them")
    import mtft
    # Seeded weights by the fixture rule (fixtures/reference), saved for mtft to load.
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures", "reference"))
    import mtft_reference as reference
    from safetensors.numpy import save_file

    dropout = {"highd": 0.15, "ngsim": 0.25, "argoverse": 0.1, "iargoverse": 0.25}[args.preset]
    cfg = reference.Config(preset=args.preset, variant="mtft", history_len=L, future_len=T, hidden=128, heads=5, dropout=dropout)
    if args.checkpoint:
        from safetensors.numpy import load_file

        weights = {k: v.astype(np.float32) for k, v in load_file(args.checkpoint).items()}
        model = mtft.Model.load(args.checkpoint, preset=args.preset)
    else:
        weights = reference.make_weights(cfg, 0)
        config_json = json.dumps(dict(preset=args.preset, variant="mtft", history_len=L, future_len=T, hidden=128, heads=5, dropout=dropout))
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "weights.safetensors")
            save_file(weights, path, metadata={"mtft.config": config_json})
            model = mtft.Model.load(path)
    torch_forward = build_torch_model(torch, weights, L, T)
    rng = np.random.default_rng(0)
    source = args.checkpoint or "seeded f32 weights"
    print(f"preset {args.preset}, {source}, {args.threads} threads (torch {torch.__version__}), median of {args.repeats} calls each, in {args.rounds} rounds taking turns")
    print(f"{'scenes':>7} | {'PyTorch ms':>10} | {'mtft ms':>8} | {'ratio':>6} | per round")
    rows = []
    for b in map(int, args.batches.split(",")):
        history, observed, sizes = make_scenes(rng, b, L)
        th, to, ts = torch.from_numpy(history), torch.from_numpy(observed.astype(bool)), torch.from_numpy(sizes)
        with torch.inference_mode():
            ref = torch_forward(th, to, ts).numpy()
        ours = model.predict(history, observed, sizes)
        diff = float(np.abs(ref - ours).max())
        if diff > 1e-4:
            sys.exit(f"batch {b}: mtft and PyTorch differ by {diff:.2e} (> 1e-4)")
        with torch.inference_mode():
            times = rounds_of([lambda: torch_forward(th, to, ts), lambda: model.predict(history, observed, sizes)], args.repeats, args.rounds)
        torch_ms = float(np.median([t for torch_times, _ in times for t in torch_times]))
        mtft_ms = float(np.median([t for _, mtft_times in times for t in mtft_times]))
        ratios = [np.median(a) / np.median(b) for a, b in times]
        rows.append(dict(scenes=b, torch_ms=torch_ms, mtft_ms=mtft_ms, ratio=torch_ms / mtft_ms, round_ratios=ratios, max_diff=diff))
        print(f"{b:>7} | {torch_ms:>10.2f} | {mtft_ms:>8.2f} | {torch_ms / mtft_ms:>5.2f}x | {min(ratios):.2f}-{max(ratios):.2f}x   (max |diff| {diff:.1e})")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
