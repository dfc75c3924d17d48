"""Retune a checkpoint's latent dynamics (A, B) for long horizons with its encoder and decoder fixed,
under one of a few losses, and write the result as a new checkpoint for `cknet eval`.

The question it answers: given the networks a run learned, how much of the long-horizon error is
in A and B, and which loss finds it? The train split's two-frame states are encoded once; every
step rolls train windows open loop under their recorded controls and scores them:

  latent    (default) the mean ‖ẑ_k − φ(x_k)‖² over every step k of every window (`--every`: one
            window start in so many), full batch: the long prediction's latent term at all steps.
  --head W  W times the miss share d² / (d² + 9) of the object's position read from the rolled
            latent by a small MLP (fitted once, `--head-fit` steps, on the encoded latents against
            the true frames' centroids as `cknet eval` finds them, then fixed) at every step of
            `--head-windows` windows per step: a position error at all 120 steps without decoding
            a frame, as `koopman_capacity.py deep` scores the decoded state (`--latent W` adds the
            latent term at every step besides).
  --image N N windows per step, `--scored` steps each (one from each equal stretch of the horizon,
            plus the steps in `--always`), decoded by the fixed decoder and compared with the true
            frame: pixel MSE (times `--pixel`, default 1), plus
              --centroid W  W times the squared distance of the soft object centroids (px² / 4096),
                            or with --robust W times d² / (d² + 9), a smooth share of misses at 3 px;
              --mass W      W times ln((m̂ + 1) / (m + 1))² of the dark masses;
              --latent W    W times the mean ‖ẑ_k − φ(x_k)‖² per component over every step of
                            those windows (what the decoder ignores but a read-out sees).

The robust centroid term is `cknet train --long-pred-object`'s (without the mass term; the trainer
adds its mass term to the same weight), and `cknet train --system-only` is this script's setting of
fixed networks; this script is the faster way to try losses (no window losses, no network gradient).
Findings: docs/NOTES.md ("Long horizons: what has been tried").

    python benches/tune_system.py CHECKPOINT DATA_DIR OUT.safetensors --steps 800 \\
        --image 64 --scored 4 --always 5,10 --centroid 0.01 --robust
    cknet readout --model OUT.safetensors --data TABLE_I_DATA
    cknet eval --model OUT.safetensors --data TABLE_I_DATA --out EVAL

DATA_DIR holds the frames the model reads (already preprocessed: a dataset `cknet train` took).
Needs torch and numpy; reads files with the python client's package (python/). Not run in CI.
"""

import argparse
import json
import os
import struct
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
from cknet.model import Checkpoint, read_safetensors  # noqa: E402  (the python client's package)

MISS_RADIUS_PX = 3.0  # cknet eval's "within 3 px"


class Networks:
    """The checkpoint's encoder and decoder in torch (f32, the file's weights), fixed."""

    def __init__(self, path):
        self.ck = Checkpoint(path)
        # the file's f32 values (the reader widens them to f64 exactly)
        f32 = lambda *xs: [torch.tensor(x, dtype=torch.float32) for x in xs]  # noqa: E731
        self.layers = {p: [f32(w, b) for w, b in self.ck._layers(p)] for p in ("encoder.conv", "encoder.fc", "decoder.fc", "decoder.deconv")}
        self.A, self.B = f32(self.ck.A, self.ck.B)

    def _layers(self, prefix):
        return self.layers[prefix]

    def encode(self, x):
        for w, b in self._layers("encoder.conv"):
            x = torch.relu(F.conv2d(x, w, b, stride=2, padding=1))
        x = x.flatten(1)
        fcs = list(self._layers("encoder.fc"))
        for i, (w, b) in enumerate(fcs):
            x = x @ w.T + b
            if i < len(fcs) - 1:
                x = torch.relu(x)
        return torch.tanh(x) if self.ck.model["latent_activation"] == "tanh" else x

    def decode(self, z):
        h = z
        for w, b in self._layers("decoder.fc"):
            h = torch.relu(h @ w.T + b)
        fh, fw = self.ck.sizes[-1]
        h = h.reshape(-1, self.ck.model["conv_channels"][-1], fh, fw)
        deconvs = list(self._layers("decoder.deconv"))
        for i, (w, b) in enumerate(deconvs):
            out_h, out_w = self.ck.sizes[len(deconvs) - 1 - i]
            h = F.conv_transpose2d(h, w, b, stride=2, padding=1)[:, :, :out_h, :out_w]
            h = torch.sigmoid(h) if i == len(deconvs) - 1 else torch.relu(h)
        return h


def soft_centroid(img):
    """(row, col) of frames [N, 1, H, W] with every pixel weighed by its darkness max(1 - x, 0)."""
    dark = (1 - img[:, 0]).clamp(min=0)
    rows = torch.arange(float(dark.shape[1]))
    cols = torch.arange(float(dark.shape[2]))
    m = dark.sum((1, 2)) + 1e-6
    return torch.stack([(dark.sum(2) * rows).sum(1) / m, (dark.sum(1) * cols).sum(1) / m], 1)


def long_episodes(nets, path, min_frames):
    """(latents of the pairs (t, t + 1) [T - 1, L], controls [T - 1], first frame's row) of every
    episode of at least `min_frames` frames."""
    t, _ = read_safetensors(path)
    off, frames, controls = t["episode_offsets"], t["frames"], t["controls"][:, 0]
    out = []
    for e, (a, b) in enumerate(zip(off[:-1], off[1:])):
        if b - a < min_frames:
            continue
        f = torch.tensor(frames[a:b].astype(np.float32) / 255.0)
        pairs = torch.stack([f[:-1], f[1:]], 1)
        with torch.no_grad():
            z = torch.cat([nets.encode(pairs[i : i + 256]) for i in range(0, len(pairs), 256)])
        out.append((z, torch.tensor(controls[a - e : b - e - 1].astype(np.float32)), int(a)))
    return out, frames


def hard_centroids(frames):
    """(row, col) of every frame's pixels darker than 0.5 (src/analysis/object.rs), NaN where none."""
    out = np.full((len(frames), 2), np.nan, dtype=np.float32)
    h, w = frames.shape[1:]
    rows, cols = np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64)
    for i in range(0, len(frames), 4096):
        dark = frames[i : i + 4096] < 128  # u8 gray: x = v / 255 < 0.5
        n = dark.sum((1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            out[i : i + 4096, 0] = (dark.sum(2) @ rows) / n
            out[i : i + 4096, 1] = (dark.sum(1) @ cols) / n
    return out


def fit_head(z, c, steps, seed=0):
    """A small MLP z -> (row, col) / 64 fitted to the rows where c is known (Adam, minibatches of
    512), fixed afterwards; a linear or quadratic least-squares head of stage 7's latents misses the
    car by a median 2.6 / 0.64 px, this one by about 0.3 px."""
    ok = ~torch.isnan(c).any(1)
    z, c = z[ok], c[ok]
    mu, sd = z.mean(0), z.std(0)
    g = torch.Generator().manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(z.shape[1], 128), torch.nn.ELU(), torch.nn.Linear(128, 128), torch.nn.ELU(), torch.nn.Linear(128, 2)
    )
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    for step in range(steps):
        if step == 2 * steps // 3:
            for group in opt.param_groups:
                group["lr"] = 3e-4
        j = torch.randint(len(z), (512,), generator=g)
        loss = ((net((z[j] - mu) / sd) - c[j] / 64) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    for q in net.parameters():
        q.requires_grad_(False)
    return lambda x: net((x - mu) / sd) * 64


def windows(eps, every, horizon):
    """Start latents [W, L], controls [W, h], target latents [W, h, L] and (row of the start
    episode's first frame, start) per window. Control u[t + 1] moves pair t to pair t + 1."""
    z0, us, targets, where = [], [], [], []
    for z, u, first in eps:
        for t in range(0, len(z) - horizon, every):
            z0.append(z[t])
            us.append(u[t + 1 : t + 1 + horizon])
            targets.append(z[t + 1 : t + 1 + horizon])
            where.append((first, t))
    return torch.stack(z0), torch.stack(us), torch.stack(targets), where


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("data", help="the directory of train.safetensors and val.safetensors")
    p.add_argument("out", help="the retuned checkpoint (the input's bytes with A and B replaced)")
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--lr", type=float, default=1e-4, help="Adam's rate on A and B")
    p.add_argument("--every", type=int, default=4, help="one train window start in so many")
    p.add_argument("--horizon", type=int, default=120)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--image", type=int, default=0, help="windows per step of the decoded loss (0: latent loss)")
    p.add_argument("--scored", type=int, default=4, help="steps per window of the decoded loss")
    p.add_argument("--always", default="", help="steps scored in every window besides, e.g. 5,10")
    p.add_argument("--pixel", type=float, default=1.0, help="weight of the decoded loss's pixel MSE")
    p.add_argument("--latent", type=float, default=0.0, help="weight of the decoded loss's latent term (every step of its windows)")
    p.add_argument("--head", type=float, default=0.0, help="weight of the position-head term (every step of its windows)")
    p.add_argument("--head-fit", type=int, default=6000, help="Adam steps fitting the position head")
    p.add_argument("--head-windows", type=int, default=512, help="windows per step of the position-head term")
    p.add_argument("--centroid", type=float, default=0.0)
    p.add_argument("--robust", action="store_true", help="the centroid term as a smooth share of misses")
    p.add_argument("--mass", type=float, default=0.0)
    p.add_argument("--fix-b", action="store_true", help="keep B as it is (only A learns)")
    p.add_argument("--cache", help="a file to keep the encoded latents in between runs")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    nets = Networks(a.checkpoint)
    L, H = nets.ck.model["latent"], a.horizon

    t0 = time.time()
    if a.cache and os.path.exists(a.cache):
        train, val = torch.load(a.cache)
    else:
        train, val = (long_episodes(nets, os.path.join(a.data, f"{s}.safetensors"), H + 2)[0] for s in ("train", "val"))
        if a.cache:
            torch.save((train, val), a.cache)
    frames = read_safetensors(os.path.join(a.data, "train.safetensors"))[0]["frames"] if a.image or a.head else None
    tr, va = windows(train, a.every, H), windows(val, 40, H)
    print(f"{len(tr[3])} train / {len(va[3])} val windows, encoded in {time.time() - t0:.0f} s", flush=True)
    if a.head:
        cent = torch.tensor(hard_centroids(frames))
        # pair t of an episode starting at row `first` ends on frame first + t + 1
        z_all = torch.cat([z for z, _, _ in train])
        c_all = torch.cat([cent[first + 1 : first + 1 + len(z)] for z, _, first in train])
        val_z = torch.cat([z for z, _, _ in val])
        val_frames = read_safetensors(os.path.join(a.data, "val.safetensors"))[0]["frames"]
        val_c = torch.cat([torch.tensor(hard_centroids(val_frames[first + 1 : first + 1 + len(z)])) for z, _, first in val])
        head = fit_head(z_all, c_all, a.head_fit)
        with torch.no_grad():
            miss = (head(val_z) - val_c).norm(dim=1)
        print(f"position head on the val split's encoded latents: median |error| {miss.nanmedian().item():.3f} px, "
              f"p90 {miss.nanquantile(0.9).item():.3f} px ({time.time() - t0:.0f} s)", flush=True)
        # the true centroid after step k of each window: frame first + t + k + 1
        head_truth = torch.stack([cent[first + t + 2 : first + t + 2 + H] for first, t in tr[3]])

    A = torch.nn.Parameter(nets.A.clone())
    B = torch.nn.Parameter(nets.B.clone())

    def roll(z, u):
        zs = []
        for k in range(u.shape[1]):
            z = z @ A.T + u[:, k : k + 1] @ B.T
            zs.append(z)
        return torch.stack(zs, 1)

    def latent_errors(w):
        return ((roll(w[0], w[1]) - w[2]) ** 2).sum(2).mean(0)

    def report(w):
        with torch.no_grad():
            e = latent_errors(w)
        return " ".join(f"{e[k - 1].item():.3g}" for k in (1, 10, 30, 60, 120))

    print(f"latent error at 1/10/30/60/120 steps: train {report(tr)}, val {report(va)}", flush=True)
    opt = torch.optim.Adam([A] if a.fix_b else [A, B], lr=a.lr)
    rng = np.random.default_rng(0)
    always = np.array([int(x) for x in a.always.split(",") if x])
    for step in range(a.steps):
        if a.image:
            j = rng.choice(len(tr[3]), a.image)
            ks = np.stack([1 + rng.integers(i * H // a.scored, (i + 1) * H // a.scored, a.image) for i in range(a.scored)], 1)
            if len(always):
                ks = np.concatenate([np.broadcast_to(always, (a.image, len(always))), ks], 1)
            z = roll(tr[0][j], tr[1][j][:, : ks.max()])
            predicted = z[np.arange(a.image)[:, None], ks - 1].reshape(-1, L)
            # step k of a window from pair t ends on frame t + k + 1 of its episode
            truth = np.stack([frames[tr[3][i][0] + tr[3][i][1] + k + 1] for i, row in zip(j, ks) for k in row])
            truth = torch.tensor(truth.astype(np.float32) / 255.0)[:, None]
            img = nets.decode(predicted)
            loss = a.pixel * ((img - truth) ** 2).mean()
            if a.latent:
                # the predicted latents themselves, so that what the decoder ignores does not drift
                loss = loss + a.latent * ((z - tr[2][j][:, : z.shape[1]]) ** 2).mean()
            if a.centroid:
                d2 = ((soft_centroid(img) - soft_centroid(truth)) ** 2).sum(1)
                r2 = MISS_RADIUS_PX**2
                loss = loss + a.centroid * ((d2 / (d2 + r2)).mean() if a.robust else d2.mean() / 4096)
            if a.mass:
                mp, mt = (1 - img[:, 0]).clamp(min=0).sum((1, 2)), (1 - truth[:, 0]).sum((1, 2))
                loss = loss + a.mass * (torch.log((mp + 1) / (mt + 1)) ** 2).mean()
        elif a.head:
            j = torch.tensor(rng.choice(len(tr[3]), a.head_windows))
            z = roll(tr[0][j], tr[1][j])
            d2 = ((head(z) - head_truth[j]) ** 2).sum(2)
            ok = ~torch.isnan(d2)
            loss = a.head * (d2[ok] / (d2[ok] + MISS_RADIUS_PX**2)).mean()
            if a.latent:
                loss = loss + a.latent * ((z - tr[2][j]) ** 2).mean()
        else:
            loss = latent_errors(tr).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 200 == 0 or step == a.steps - 1:
            rho = max(abs(np.linalg.eigvals(A.detach().numpy())))
            print(f"step {step} loss {loss.item():.5f} max|λ| {rho:.4f} val {report(va)} ({time.time() - t0:.0f} s)", flush=True)

    raw = open(a.checkpoint, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    body = bytearray(raw[8 + n :])
    for name, value in (("koopman.A", A), ("koopman.B", B)):
        begin, end = header[name]["data_offsets"]
        body[begin:end] = value.detach().numpy().astype("<f4").tobytes()
    tmp = a.out + ".tmp"
    with open(tmp, "wb") as f:
        f.write(raw[: 8 + n] + bytes(body))
    os.replace(tmp, a.out)
    print("wrote", a.out)


if __name__ == "__main__":
    main()
