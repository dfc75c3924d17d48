"""How much of the state a linear read-out gets from the last k latents instead of the last one.

A controller that estimates the state from z_t alone reads it from the model's c stacked frames; one
that reads it from [z_t, z_{t-1}, ..., z_{t-k+1}] sees c + k - 1 frames, which is what a model with a
deeper stack could offer at most through a linear read-out of its own latent. This script encodes a
cknet dataset's val and test splits with each checkpoint (the numpy reference, python/cknet), fits
the recorded state on the last k latents by least squares on val, and prints the R² of each state
component on test, for k = 1, 2, 3.

    python benches/history_readout.py --data DATASET_DIR CHECKPOINT...

Needs numpy only (and python/ on the path, which it adds); about 4 minutes per checkpoint and split
of 3 000 CartPole frames on one core.
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
from cknet import Checkpoint  # noqa: E402
from cknet.model import read_safetensors  # noqa: E402


def episode_latents(ckpt, path, batch=256):
    """Per episode: the latents of every full frame stack and the state recorded at its last frame."""
    tensors, _ = read_safetensors(path)
    frames = tensors["frames"].astype(np.float64) / 255.0
    states, offsets = tensors["states"], tensors["episode_offsets"]
    c = ckpt.model["stack"]
    out = []
    for a, b in zip(offsets[:-1], offsets[1:]):
        last = np.arange(a + c - 1, b)
        x = np.stack([frames[last - (c - 1 - j)] for j in range(c)], 1)
        z = np.concatenate([ckpt.encode(x[i : i + batch]) for i in range(0, len(x), batch)])
        out.append((z, states[last]))
    return out


def design(episodes, k):
    """[z_t, ..., z_{t-k+1}, 1] and s_t over every t of every episode with k latents behind it."""
    xs, ys = [], []
    for z, s in episodes:
        xs.append(np.concatenate([z[k - 1 - j : len(z) - j] for j in range(k)], 1))
        ys.append(s[k - 1 :])
    x = np.concatenate(xs)
    return np.c_[x, np.ones(len(x))], np.concatenate(ys)


def r_squared(y, p):
    return 1 - ((y - p) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a cknet dataset directory (val and test splits)")
    p.add_argument("checkpoints", nargs="+")
    a = p.parse_args()
    for path in a.checkpoints:
        ckpt = Checkpoint(path)
        val = episode_latents(ckpt, os.path.join(a.data, "val.safetensors"))
        test = episode_latents(ckpt, os.path.join(a.data, "test.safetensors"))
        print(f"{path}: R² on test of " + ", ".join(ckpt.model["system"]["states"]))
        for k in (1, 2, 3):
            x, y = design(val, k)
            w = np.linalg.lstsq(x, y, rcond=None)[0]
            xt, yt = design(test, k)
            r2 = " ".join(f"{v:.3f}" for v in r_squared(yt, xt @ w))
            print(f"  the last {k} latent(s) ({ckpt.model['stack'] + k - 1} frames): {r2}")


if __name__ == "__main__":
    main()
