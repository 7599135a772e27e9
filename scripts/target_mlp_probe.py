"""How much of the Kalman filter's error can the target's own history explain?

A probe, not a model that ships: a one-hidden-layer MLP (PyTorch) that sees only the
target's history (heading-aligned, masked) and kf-ca's path, trained to predict the
residual truth - kf-ca. If it beats kf-ca on the validation scenes, the signal is in the
data, and a network that does not is limited by its training (steps, architecture), not
by the data. kf-ca is the independent NumPy filter of fixtures/reference/.

    mtft prepare DEST/argoverse1 --preset argoverse -o av/
    python3 scripts/target_mlp_probe.py av/train.safetensors av/val.safetensors [decoder] [--hidden D]

With `decoder` the network is instead MTFT's decoder fed by the history skip alone (a
linear layer from the same standardised inputs to D = 128, then the LSTM cell unrolled 30
steps from h = c = that, dec_l1..3 with leaky ReLU, the readout from zero; L1 plus
final-step L1, batches of 16, 24 epochs): what `--history-skip` gives the decoder.

Each training scene is used as built, with a random share of its steps hidden, and with
its last 1-10 steps hidden; validation as built and with its last 5 steps hidden. A hidden
copy is re-centred on its target's last observed position (the truth moves with it), as
`mtft eval --origin last-observed` does. Prints ADE/FDE (m) over the 3 s future.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch
from safetensors.numpy import load_file

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "fixtures", "reference"))
from make_baseline_case import kalman  # noqa: E402

T = 30


def targets(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = load_file(path)
    starts = np.concatenate([[0], np.cumsum(d["scene_sizes"])[:-1]])
    return d["history"][starts].astype(np.float64), d["observed"][starts].copy(), d["future"].astype(np.float64)


def hidden_copy(h, o, f, keep):
    """The copy with `keep` as its mask, re-centred on its last observed position."""
    seen = np.flatnonzero(keep)
    origin = h[seen[-1]].copy()
    return h - origin, keep, f - origin


def heading(h, o):
    seen = np.flatnonzero(o)
    last = h[seen[-1]]
    for i in seen[:-1][::-1]:
        if np.hypot(*(last - h[i])) >= 1.0:
            d = last - h[i]
            return d / np.hypot(*d)
    return np.array([1.0, 0.0])


def features(copies):
    X, Y, K = [], [], []
    for h, o, f in copies:
        c, s = heading(h, o)
        rot = np.array([[c, s], [-s, c]])  # turns the heading onto +x
        ha, fa = h @ rot.T, f @ rot.T
        k = kalman(ha, o, T, 3)
        X.append(np.concatenate([(ha * o[:, None]).ravel(), o, k.ravel()]))
        Y.append((fa - k).ravel())
        K.append(k)
    return np.array(X, np.float32), np.array(Y, np.float32)


def augment(h, o, f, rng):
    L = len(o)
    out = [(h, o, f)]
    keep = o.copy()
    keep[rng.random(L) < rng.uniform(0, 0.9)] = 0
    if keep.any():
        out.append(hidden_copy(h, o, f, keep))
    keep = o.copy()
    keep[L - rng.integers(1, 11):] = 0
    if keep.sum() >= 1:
        out.append(hidden_copy(h, o, f, keep))
    return out


class SkipDecoder(torch.nn.Module):
    def __init__(self, inputs: int, d: int = 128):
        super().__init__()
        self.skip = torch.nn.Linear(inputs, d)
        self.cell = torch.nn.LSTMCell(d, d)
        self.l1, self.l2, self.l3 = torch.nn.Linear(d, d // 2), torch.nn.Linear(d // 2, d // 4), torch.nn.Linear(d // 4, 2)
        torch.nn.init.zeros_(self.l3.weight)
        torch.nn.init.zeros_(self.l3.bias)
        with torch.no_grad():
            self.cell.bias_ih[d:2 * d] += 2.0  # --forget-bias 2

    def forward(self, x):
        h = c = self.skip(x)
        states = []
        for _ in range(T):
            h, c = self.cell(h, (h, c))
            states.append(h)
        z = torch.nn.functional.leaky_relu(self.l1(torch.stack(states, 1)), 0.1)
        z = torch.nn.functional.dropout(z, 0.1, self.training)
        z = torch.nn.functional.leaky_relu(self.l2(z), 0.1)
        return self.l3(z).reshape(len(x), -1)


def scores(residual):
    r = residual.reshape(len(residual), T, 2)
    return np.linalg.norm(r, axis=2).mean(), np.linalg.norm(r[:, -1], axis=1).mean()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("train")
    ap.add_argument("val")
    ap.add_argument("mode", nargs="?", choices=["mlp", "decoder"], default="mlp")
    ap.add_argument("--hidden", type=int, default=128, help="D of the decoder (decoder mode)")
    ap.add_argument("--epochs", type=int, help="passes over the training copies")
    ap.add_argument("--curve", action="store_true", help="print the validation ADE (as observed) after each epoch")
    ap.add_argument("--loss", choices=["displacement", "l1-final"],
                    help="the training loss: the mean Euclidean displacement (the MLP's default) or "
                         "mtft's urban L1 plus final-step L1 (the decoder's default)")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    torch.set_num_threads(1)
    th, to, tf = targets(args.train)
    train = [c for h, o, f in zip(th, to, tf) for c in augment(h, o, f, rng)]
    vh, vo, vf = targets(args.val)
    val = {"as observed": list(zip(vh, vo, vf)), "last 5 steps missing": []}
    for h, o, f in zip(vh, vo, vf):
        keep = o.copy()
        keep[-5:] = 0
        if keep.any():
            val["last 5 steps missing"].append(hidden_copy(h, o, f, keep))
    Xt, Yt = features(train)
    mu, sd = Xt.mean(0), Xt.std(0) + 1e-3
    Xt, Yt = torch.tensor((Xt - mu) / sd), torch.tensor(Yt)
    decoder = args.mode == "decoder"
    if decoder:
        net = SkipDecoder(Xt.shape[1], args.hidden)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        epochs, batch = 24, 16
    else:
        net = torch.nn.Sequential(torch.nn.Linear(Xt.shape[1], 128), torch.nn.ReLU(),
                                  torch.nn.Dropout(0.3), torch.nn.Linear(128, 2 * T))
        torch.nn.init.zeros_(net[-1].weight)
        torch.nn.init.zeros_(net[-1].bias)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
        epochs, batch = 150, 64
    epochs = args.epochs or epochs
    loss_kind = args.loss or ("l1-final" if decoder else "displacement")
    Xc, Yc = features(val["as observed"])
    Xc = torch.tensor((Xc - mu) / sd)
    for epoch in range(epochs):
        net.train()
        perm = torch.randperm(len(Xt))
        for i in range(0, len(Xt), batch):
            b = perm[i:i + batch]
            r = (Yt[b] - net(Xt[b])).view(-1, T, 2)
            if loss_kind == "l1-final":
                loss = r.abs().mean() + r[:, -1].abs().mean()
            else:
                loss = r.norm(dim=2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        if args.curve:
            net.eval()
            with torch.no_grad():
                ade, fde = scores(Yc - net(Xc).numpy())
            steps = (epoch + 1) * ((len(Xt) + batch - 1) // batch)
            print(f"epoch {epoch + 1} ({steps} steps): validation as observed ADE {ade:.3f} FDE {fde:.3f}", flush=True)
    net.eval()
    print(f"{'skip decoder' if decoder else 'MLP'}: {len(Xt)} training copies from {len(th)} scenes")
    for name, copies in val.items():
        Xv, Yv = features(copies)
        with torch.no_grad():
            fit = net(torch.tensor((Xv - mu) / sd)).numpy()
        (ka, kf), (ma, mf) = scores(Yv), scores(Yv - fit)
        print(f"{name} ({len(copies)}): kf-ca ADE {ka:.3f} FDE {kf:.3f}; "
              f"probe ADE {ma:.3f} FDE {mf:.3f} ({100 * (ma / ka - 1):+.1f} %, {100 * (mf / kf - 1):+.1f} %)")


if __name__ == "__main__":
    main()
