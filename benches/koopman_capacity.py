"""How far can a linear latent model with additive control, z' = A z + B u, place the object when it
is given the true state instead of pixels?

`examples/frame_information.rs` showed that a window's two input frames pin the state to well under
a pixel, so an encoder could in principle recover the state exactly. This script removes the pixels
altogether and asks what is left: the linear latent dynamics themselves. It fits, on a cknet dataset's
train split, models that lift the *true* state s to z, roll z' = A z + B u open loop under the
recorded controls, and read the position back; it then scores the test split's windows the way
`cknet eval` scores the object (the share within 3 px at 10 / 30 / 60 / 120 steps), with the
position-to-centroid map measured on the dataset's own frames.

  edmd  z = a fixed dictionary of the state (radial basis functions or monomials, L of them, with
        1, the position and the velocity among them), [A B] by least squares on one-step pairs
        (extended DMD). Needs numpy only.
        `--bilinear` adds N z u, dynamics that depend on the control (not the paper's model), to
        tell the control's additive entry apart from the lifting. `--reencode-every K,...` rolls
        out re-encoded: every K steps the state is read off z (its raw-state entries) and lifted
        again, the true-state counterpart of Predict's `reencode_every` (0: plain).
  deep  the CKNet latent model on the state: an MLP encoder s -> z (L), z' = A z + B u, an MLP
        decoder z -> s, trained on the open-loop prediction error over the whole horizon
        (`--scored` of its steps per window, `--windows` windows per step) plus a latent
        consistency term, as `--long-pred-weight` does for pixels. Needs torch (`--threads`,
        the training steps in `--steps`).
  dmdc  the plant's own linear model on the raw state (s' = A s + B u + c, least squares), started
        from the true state plus noise (`--start-noise`), or from the state a cknet model reads from
        the two frames (`--start-from CHECKPOINT`): how precisely the start must be known for a model
        that keeps the plant's growth (CartPole's falling pole).
  encoder  a convolutional encoder of cknet's shape trained on the states themselves (supervised),
        to see how precisely such a network reads the state from two frames when it is told it.

Neither edmd nor deep is an upper bound of what some linear model could do, but each is an attempt
with information the pixel model does not have. It reads files with the python client's package (python/: numpy and protobuf);
`deep` and `encoder` need torch; the findings are in docs/NOTES.md ("Long
horizons").

    python benches/koopman_capacity.py DATA_DIR edmd --latent 67,147,403
    python benches/koopman_capacity.py DATA_DIR deep --latent 32,64 --steps 6000
    python benches/koopman_capacity.py DATA_DIR deep --latent 32 --steps 36000 --score-every 4000 \
        --save RUN.pt      # scored on the way; stopped, the same command resumes it
    python benches/koopman_capacity.py MOUNTAINCAR_DATA edmd --latent 147 --control-scale 0
    python benches/koopman_capacity.py MOUNTAINCAR_DATA edmd --latent 147 --reencode-every 0,30,10,5,1
    python benches/koopman_capacity.py CARTPOLE_DATA dmdc --start-noise 0,0.01,0.1,1 \
        --noise-shape 0.0032,0.047,0.0065,0.085
    python benches/koopman_capacity.py CARTPOLE_DATA dmdc --start-from models/cartpole.safetensors

Not run in CI (it trains for minutes per cell).
"""

import argparse
import json
import os
import struct
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
from cknet.model import Checkpoint, read_safetensors  # noqa: E402  (the python client's package)

HORIZONS = [10, 30, 60, 120]
DARK = 0.5  # src/analysis/object.rs: a pixel darker than this belongs to the object


def episodes(tensors):
    """(states [T+1, n], controls [T]) per episode; controls are per transition."""
    off, S, U = tensors["episode_offsets"], tensors["states"], tensors["controls"][:, 0].astype(np.float64)
    return [(S[a:b], U[a - e : b - e - 1]) for e, (a, b) in enumerate(zip(off[:-1], off[1:]))]


def centroid_map(tensors, samples=20000, seed=0):
    """The frames' dark-pixel centroid (row, col) as a function of the position (state component 0),
    measured on `samples` frames: the object is the car in both simulators, drawn where its
    position puts it."""
    S, F = tensors["states"], tensors["frames"]
    idx = np.random.default_rng(seed).choice(len(S), min(samples, len(S)), replace=False)
    rows, cols = np.mgrid[0 : F.shape[1], 0 : F.shape[2]]
    xs, cs = [], []
    for i in idx:
        dark = F[i] / 255.0 < DARK
        if dark.any():
            xs.append(S[i, 0])
            cs.append((rows[dark].mean(), cols[dark].mean()))
    order = np.argsort(xs)
    xs, cs = np.asarray(xs)[order], np.asarray(cs)[order]

    def centroid(x):
        return np.stack([np.interp(x, xs, cs[:, 0]), np.interp(x, xs, cs[:, 1])], -1)

    return centroid


def window_starts(eps, start_every=40, horizon=120):
    """(episode, first input frame) of the windows `cknet eval` and frame_information score: one
    every 40 steps that fits two input frames and the horizon."""
    return [(e, t) for e, (S, _) in enumerate(eps) for t in range(0, len(S) - 1 - horizon, start_every)]


def test_windows(eps, horizon=120):
    """(state at the second input frame, the controls after it, the true positions after it)."""
    return [
        (eps[e][0][t + 1], eps[e][1][t + 1 : t + 1 + horizon], eps[e][0][t + 1 : t + 2 + horizon, 0])
        for e, t in window_starts(eps, horizon=horizon)
    ]


def hits(predict_positions, windows, centroid):
    """[windows, horizons]: whether each window's predicted object is within 3 px of the true one."""
    out = np.zeros((len(windows), len(HORIZONS)), dtype=bool)
    for i, (s0, u, xs) in enumerate(windows):
        xp = predict_positions(i, s0, u)  # [horizon + 1], index 0 the start
        for j, k in enumerate(HORIZONS):
            out[i, j] = np.linalg.norm(centroid(xp[k]) - centroid(xs[k])) <= 3.0
    return out


def score(predict_positions, windows, centroid):
    """Share of windows whose predicted object is within 3 px of the true one, at each horizon."""
    return hits(predict_positions, windows, centroid).mean(0)


def wall_reached(windows):
    """MountainCar: [windows, horizons], whether the car has reached the left wall (x = -1.2, where
    the simulator stops it dead: not a linear event) by each horizon, re-simulated from the window's
    start under its controls."""
    out = np.zeros((len(windows), len(HORIZONS)), dtype=bool)
    for i, (s0, u, _) in enumerate(windows):
        s, first = s0, None
        for k in range(max(HORIZONS)):
            s = mountaincar_step(s, u[k])
            if first is None and s[0] <= -1.2:
                first = k + 1
        out[i] = [first is not None and first <= h for h in HORIZONS]
    return out


def off_wall(hit, walls):
    """The share within 3 px at each horizon among the windows whose car has not reached the wall."""
    return " / ".join(f"{hit[~walls[:, j], j].mean():.2f}" for j in range(len(HORIZONS)))


def mountaincar_step(s, u):
    """src/env/mountaincar.rs's step (Gymnasium's MountainCarContinuous), in float64."""
    x, v = s
    v = np.clip(v + np.clip(u, -1.0, 1.0) * 0.0015 - 0.0025 * np.cos(3 * x), -0.07, 0.07)
    x = np.clip(x + v, -1.2, 0.6)
    if x == -1.2 and v < 0:
        v = 0.0
    return np.array([x, v])


def rescaled(eps, factor, every=40, length=160):
    """Windows of `length` steps starting at the recorded states every `every` steps, re-simulated
    with the recorded controls times `factor` (0: the car rolls on its own). Episodes end at the
    goal, so a re-simulated window may leave the recorded data's state space; it is not clipped."""
    out = []
    for S, u in eps:
        for t in range(0, len(S) - length - 1, every):
            s, states = S[t + 1], [S[t + 1]]
            controls = factor * u[t + 1 : t + 1 + length]
            for uk in controls:
                s = mountaincar_step(s, uk)
                states.append(s)
            out.append((np.array(states), controls))
    return out


class Scale:
    """Each state component to about [-1, 1] over the train split."""

    def __init__(self, eps):
        S = np.concatenate([s for s, _ in eps])
        self.mid = (S.max(0) + S.min(0)) / 2
        self.half = np.maximum((S.max(0) - S.min(0)) / 2, 1e-9)

    def __call__(self, S):
        return (S - self.mid) / self.half


def dictionary(S, scale, kind, size):
    """`size` functions of the states S [N, n]: 1, the raw state, then RBFs on a grid or monomials."""
    X = scale(S)
    cols = [np.ones(len(S))] + [S[:, i] for i in range(S.shape[1])]
    if kind == "rbf":
        per_axis = max(2, int(round((size - len(cols)) ** (1 / S.shape[1]))))
        centres = np.stack(np.meshgrid(*[np.linspace(-1, 1, per_axis)] * S.shape[1]), -1).reshape(-1, S.shape[1])
        width = 2.4 / per_axis
        for c in centres:
            cols.append(np.exp(-(((X - c) / width) ** 2).sum(1)))
    else:
        degree = 2
        while len(cols) < size:
            for powers in np.ndindex(*[degree + 1] * S.shape[1]):
                if sum(powers) == degree and len(cols) < size:
                    cols.append(np.prod(X ** np.array(powers), 1))
            degree += 1
    return np.stack(cols, -1)  # an RBF grid has the nearest square/cube size; the caller prints it


def edmd(train, windows, centroid, kind, size, bilinear=False, reencode_every=(0,)):
    """[A B] (and N if `bilinear`: z' = A z + B u + N z u) by least squares on one-step pairs; the
    shares within 3 px of its rollouts re-encoded every k steps, for each k of `reencode_every`."""
    scale = Scale(train)

    def regressors(F, u):
        cols = [F, u[:, None]] + ([F * u[:, None]] if bilinear else [])
        return np.concatenate(cols, 1)

    lifted = [(dictionary(S, scale, kind, size), u) for S, u in train]
    Z = np.concatenate([regressors(F[:-1], u) for F, u in lifted])
    Y = np.concatenate([F[1:] for F, _ in lifted])
    M = np.linalg.solve(Z.T @ Z + 1e-8 * np.eye(Z.shape[1]), Z.T @ Y).T
    n = Y.shape[1]
    A = M[:, :n]

    def lift(s):
        return dictionary(s[None], scale, kind, size)[0]

    def predictor(every):
        def predict(_, s0, u):
            z = lift(s0)
            xs = [z[1]]
            for step, uk in enumerate(u, 1):
                z = M @ regressors(z[None], np.array([uk]))[0]
                if every and step % every == 0:
                    # The dictionary's entries 1..=n are the raw state: read it off and lift it again.
                    z = lift(z[1 : 1 + len(s0)])
                xs.append(z[1])  # the position is the dictionary's second function
            return np.array(xs)

        return predict

    shares = [score(predictor(k), windows, centroid) for k in reencode_every]
    return shares, n, max(abs(np.linalg.eigvals(A)))


def dmdc(train):
    """The plant's linear model on the raw state, s' = A s + B u + c, by least squares."""
    Z = np.concatenate([np.concatenate([S[:-1], u[:, None], np.ones((len(u), 1))], 1) for S, u in train])
    Y = np.concatenate([S[1:] for S, _ in train])
    return np.linalg.lstsq(Z, Y, rcond=None)[0].T


def dmdc_from(M, windows, centroid, start):
    """Roll the plant's linear model M (`dmdc`) from `start(window index, true start state)`."""

    def roll(s, u):
        xs = [s[0]]
        for uk in u:
            s = M @ np.concatenate([s, [uk, 1.0]])
            xs.append(s[0])
        return np.array(xs)

    shares = score(lambda i, s0, u: roll(start(i, s0), u), windows, centroid)
    return shares, M.shape[0], max(abs(np.linalg.eigvals(M[:, : M.shape[0]])))


def readout_starts(checkpoint, test_t):
    """The start states a cknet model reads from each test window's two frames (encoder, then its
    linear read-out), in `test_windows` order."""
    ck = Checkpoint(checkpoint)
    off, frames = test_t["episode_offsets"], test_t["frames"]
    pairs = [np.stack([frames[off[e] + t], frames[off[e] + t + 1]]) for e, t in window_starts(episodes(test_t))]
    return ck.read_out(ck.encode(np.stack(pairs) / 255.0))


def supervised_encoder(train_t, test_t, steps, seed, threads, batch=64):
    """A convolutional encoder of cknet's shape (4×4 stride-2 convolutions 32-32-64-64, ReLU, an MLP
    of 256) trained to regress the state at the second of two frames from the pair, on the train
    split's states: how precisely such a network can read the state when told it. Returns the test
    pairs' median absolute error per state component."""
    import torch
    import torch.nn as nn

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)

    def pairs(t):
        off = t["episode_offsets"]
        # a pair (j, j + 1) within one episode; its target is the state of frame j + 1
        return np.concatenate([np.arange(a, b - 1) for a, b in zip(off[:-1], off[1:])])

    scale = Scale(episodes(train_t))
    F_train = torch.tensor(train_t["frames"])
    S_train = torch.tensor(scale(train_t["states"]), dtype=torch.float32)
    h, w = train_t["frames"].shape[1:]
    convs, c = [], 2
    for out in (32, 32, 64, 64):
        convs += [nn.Conv2d(c, out, 4, 2, 1), nn.ReLU()]
        c, h, w = out, h // 2, w // 2
    n = S_train.shape[1]
    net = nn.Sequential(*convs, nn.Flatten(), nn.Linear(c * h * w, 256), nn.ReLU(), nn.Linear(256, n))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    train_pairs = pairs(train_t)

    def batch_of(F, j):
        return torch.stack([F[j], F[j + 1]], 1).float() / 255.0

    t0 = time.time()
    for step in range(steps):
        if step in (steps // 2, 3 * steps // 4):
            for g in opt.param_groups:
                g["lr"] /= 4
        j = torch.tensor(rng.choice(train_pairs, batch))
        loss = ((net(batch_of(F_train, j)) - S_train[j + 1]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 1000 == 0:
            print(f"  step {step} loss {loss.item():.2e} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    F_test, test_pairs = torch.tensor(test_t["frames"]), pairs(test_t)
    with torch.no_grad():
        est = torch.cat([net(batch_of(F_test, torch.tensor(test_pairs[k : k + 256]))) for k in range(0, len(test_pairs), 256)])
    est = est.numpy() * scale.half + scale.mid
    return np.median(np.abs(est - test_t["states"][test_pairs + 1]), 0)


def deep(train, windows, centroid, latent, steps, seed, threads, horizon=120, batch=128, scored=24,
         score_every=0, save=None, walls=None, score_only=False):
    """Trains the state model; with `score_every`, scores the test windows every so many steps (a
    line each on stdout); with `save`, keeps a checkpoint there at each score and resumes from it
    (same latent size and `--steps`: the rate drops at two thirds of them)."""
    import torch
    import torch.nn as nn

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    scale = Scale(train)
    S = torch.tensor(scale(np.concatenate([s[:-1] for s, _ in train])), dtype=torch.float32)
    T = torch.tensor(scale(np.concatenate([s[1:] for s, _ in train])), dtype=torch.float32)
    U = torch.tensor(np.concatenate([u for _, u in train]), dtype=torch.float32)
    # transition j leads from S[j] to T[j] under U[j]; a start needs `horizon` transitions in its episode
    starts = np.concatenate([np.arange(len(u)) < len(u) - horizon for _, u in train]).nonzero()[0]
    n = S.shape[1]

    def mlp(a, b):
        return nn.Sequential(nn.Linear(a, 256), nn.ELU(), nn.Linear(256, 256), nn.ELU(), nn.Linear(256, b))

    enc, dec = mlp(n, latent), mlp(latent, n)
    A = nn.Parameter(0.99 * torch.eye(latent) + 0.01 * torch.randn(latent, latent) / latent**0.5)
    B = nn.Parameter(0.01 * torch.randn(latent))
    opt = torch.optim.Adam([*enc.parameters(), *dec.parameters(), A, B], lr=1e-3)

    def roll(z, u):
        zs = [z]
        for k in range(u.shape[1]):
            z = z @ A.T + u[:, k : k + 1] * B
            zs.append(z)
        return torch.stack(zs, 1)

    def predict(_, s0, u):
        with torch.no_grad():
            z = enc(torch.tensor(scale(s0[None]), dtype=torch.float32))
            Z = roll(z, torch.tensor(u[None], dtype=torch.float32))
            return dec(Z)[0, :, 0].numpy() * scale.half[0] + scale.mid[0]

    def rho():
        return max(abs(np.linalg.eigvals(A.detach().numpy())))

    first = 0
    if save and os.path.exists(save):
        ck = torch.load(save, weights_only=False)
        if ck["latent"] != latent or ck["steps"] != steps:
            sys.exit(f"{save} is of L={ck['latent']}, --steps {ck['steps']}: not this run")
        enc.load_state_dict(ck["enc"])
        dec.load_state_dict(ck["dec"])
        with torch.no_grad():
            A.copy_(ck["A"])
            B.copy_(ck["B"])
        opt.load_state_dict(ck["opt"])
        first = ck["step"]
        # a resumed run draws other windows than an unbroken one would; its figures are its own
        rng = np.random.default_rng([seed, first])
        torch.manual_seed(seed + first)
        print(f"  resumed {save} at step {first}", file=sys.stderr, flush=True)

    at = first  # the step the model is at
    if score_only:
        if not (save and os.path.exists(save)):
            sys.exit("--score-only scores the checkpoint in --save: there is none")
        first = steps
    t0 = time.time()
    for step in range(first, steps):
        if step >= 2 * steps // 3:
            for g in opt.param_groups:
                g["lr"] = 3e-4
        j = torch.tensor(rng.choice(starts, batch))
        ks = j[:, None] + torch.arange(horizon)[None]
        truth = torch.cat([S[j][:, None], T[ks]], 1)
        Z = roll(enc(S[j]), U[ks])
        at = torch.cat([torch.arange(0, 11), torch.randint(11, horizon + 1, (scored - 11,))])
        loss = ((dec(Z[:, at]) - truth[:, at]) ** 2).mean() + 0.1 * ((Z[:, at] - enc(truth[:, at])) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 1000 == 0:
            print(f"  step {step} loss {loss.item():.2e} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
        done = at = step + 1
        if score_every and done % score_every == 0 and done < steps:
            hit = hits(predict, windows, centroid)
            print(f"deep L={latent} step {done}: within 3 px @{'/'.join(map(str, HORIZONS))}: "
                  + " / ".join(f"{s:.2f}" for s in hit.mean(0)) + f"  (max |λ| {rho():.4f})"
                  + (f"; off the wall {off_wall(hit, walls)}" if walls is not None else ""), flush=True)
        if save and (done == steps or (score_every and done % score_every == 0)):
            state = {"latent": latent, "steps": steps, "step": done, "enc": enc.state_dict(),
                     "dec": dec.state_dict(), "A": A.detach(), "B": B.detach(), "opt": opt.state_dict()}
            torch.save(state, save + ".tmp")
            os.replace(save + ".tmp", save)  # a run stopped mid-write keeps its last checkpoint

    hit = hits(predict, windows, centroid)
    if walls is not None:
        print(f"deep L={latent} step {at}: off the wall {off_wall(hit, walls)}", flush=True)
    return hit.mean(0), latent, rho()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data", help="a `cknet collect` directory (train/test.safetensors)")
    p.add_argument("model", choices=["edmd", "deep", "dmdc", "encoder"])
    p.add_argument("--latent", default="32,64", help="comma-separated latent sizes")
    p.add_argument(
        "--bilinear",
        action="store_true",
        help="edmd only: fit z' = A z + B u + N z u, control-dependent dynamics outside the paper's linear model",
    )
    p.add_argument("--dictionary", choices=["rbf", "poly"], default="rbf", help="edmd only")
    p.add_argument(
        "--reencode-every",
        default="0",
        help="edmd only: comma-separated K; each rollout re-lifts the state read off z every K steps (0: plain)",
    )
    p.add_argument("--steps", type=int, default=6000, help="deep and encoder: training steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--windows", type=int, default=128, help="deep only: windows per training step")
    p.add_argument(
        "--scored", type=int, default=24, help="deep only: steps scored per window (the first 11 and random others)"
    )
    p.add_argument(
        "--control-scale",
        type=float,
        help="MountainCar only: re-simulate every window (train and test) from its recorded start with the "
        "recorded controls times this factor, to see how much of the error the control's additive entry causes",
    )
    p.add_argument(
        "--start-noise",
        default="0",
        help="dmdc only: comma-separated factors; the start state gets Gaussian noise whose median |error| per "
        "component is the factor times --noise-shape",
    )
    p.add_argument("--noise-shape", default="1", help="dmdc only: comma-separated median |error| per state component")
    p.add_argument(
        "--start-from",
        metavar="CHECKPOINT",
        help="dmdc only: start from the state a cknet checkpoint reads from the two frames (encoder, then its "
        "read-out: run `cknet readout` first)",
    )
    p.add_argument("--threads", type=int, default=2, help="deep and encoder: torch threads")
    p.add_argument("--score-every", type=int, default=0, help="deep only: score the test windows every so many steps")
    p.add_argument("--score-only", action="store_true", help="deep only: score the checkpoint in --save, do not train")
    p.add_argument(
        "--save",
        metavar="FILE",
        help="deep only (one --latent): keep a checkpoint in FILE at every score and at the end, and resume from it",
    )
    a = p.parse_args()
    if a.save and "," in a.latent:
        p.error("--save keeps one run: give one --latent")
    if a.scored < 11:
        p.error("--scored must be at least 11 (the first 11 steps are always scored)")
    train_t = read_safetensors(os.path.join(a.data, "train.safetensors"))[0]
    test_t = read_safetensors(os.path.join(a.data, "test.safetensors"))[0]
    train, test = episodes(train_t), episodes(test_t)
    if a.control_scale is not None:
        if train_t["states"].shape[1] != 2:
            sys.exit("--control-scale re-simulates MountainCar only")
        train, test = rescaled(train, a.control_scale), rescaled(test, a.control_scale, length=122)
    windows = test_windows(test)
    centroid = centroid_map(train_t)
    walls = None
    if train_t["states"].shape[1] == 2 and a.control_scale is None:
        walls = wall_reached(windows)
        print("MountainCar test windows whose car reaches the left wall by @" + "/".join(map(str, HORIZONS)) + ": "
              + " / ".join(f"{w:.3f}" for w in walls.mean(0)), flush=True)
    if a.model == "encoder":
        errors = supervised_encoder(train_t, test_t, a.steps, a.seed, a.threads)
        print(f"supervised encoder ({a.steps} steps): median |state error| on the test pairs "
              + " ".join(f"{v:.1e}" for v in errors))
        return
    if a.model == "dmdc":
        M = dmdc(train)
        if a.start_from:
            starts = readout_starts(a.start_from, test_t)
            errors = np.median(np.abs(np.array(starts) - np.array([w[0] for w in windows])), 0)
            shares, n, rho = dmdc_from(M, windows, centroid, lambda i, s0: starts[i])
            print(f"read-out of {os.path.basename(a.start_from)}: median |start error| "
                  + " ".join(f"{v:.1e}" for v in errors))
            print(f"dmdc from the read-out            within 3 px: " + " / ".join(f"{s:.2f}" for s in shares)
                  + f"  ({len(windows)} windows, max |λ| {rho:.4f})")
            return
        rng = np.random.default_rng(a.seed)
        shape = np.array([float(v) for v in a.noise_shape.split(",")]) / 0.6745  # median |N(0, σ)| = 0.6745 σ
        for factor in map(float, a.start_noise.split(",")):
            shares = np.mean(
                [dmdc_from(M, windows, centroid, lambda i, s0: s0 + factor * shape * rng.standard_normal(len(s0)))[0]
                 for _ in range(5)], 0)
            print(f"dmdc, start noise x{factor:<6} median |error| "
                  + " ".join(f"{v:.1e}" for v in factor * shape * 0.6745)
                  + "  within 3 px @" + "/".join(map(str, HORIZONS)) + ": " + " / ".join(f"{s:.2f}" for s in shares)
                  + f"  ({len(windows)} windows, 5 draws)")
        return
    for size in map(int, a.latent.split(",")):
        t0 = time.time()
        if a.model == "edmd":
            every = [int(k) for k in a.reencode_every.split(",")]
            all_shares, size, rho = edmd(train, windows, centroid, a.dictionary, size, a.bilinear, every)
            name = f"edmd {a.dictionary}" + (" bilinear" if a.bilinear else "")
            for k, shares in zip(every[:-1], all_shares[:-1]):
                label = f"{name}, re-encoded every {k}" if k else name
                print(f"{label:28s} L={size:4d}  within 3 px @{'/'.join(map(str, HORIZONS))}: "
                      + " / ".join(f"{s:.2f}" for s in shares) + f"  ({len(windows)} windows)", flush=True)
            shares = all_shares[-1]
            if every[-1]:
                name = f"{name}, re-encoded every {every[-1]}"
        else:
            shares, size, rho = deep(
                train, windows, centroid, size, a.steps, a.seed, a.threads, batch=a.windows, scored=a.scored,
                score_every=a.score_every, save=a.save, walls=walls, score_only=a.score_only,
            )
            name = f"deep ({a.steps} steps of {a.windows}×{a.scored}, seed {a.seed})"
            if a.score_only:
                name = "deep (the checkpoint)"
        print(
            f"{name:28s} L={size:4d}  within 3 px @{'/'.join(map(str, HORIZONS))}: "
            + " / ".join(f"{s:.2f}" for s in shares)
            + f"  ({len(windows)} windows, max |λ| {rho:.4f}, {time.time() - t0:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
