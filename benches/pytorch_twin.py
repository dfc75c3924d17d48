"""A PyTorch twin of cknet's reference net and loss, timed interleaved with `cknet bench` on the same
machine, so that the ratios compare like with like (a figure from another run or machine does not).

The twin follows docs/FORMAT.md and src/train/loss.rs: convolutions 2→32→64→64→128 (kernel 4,
stride 2, padding 1, ReLU), MLP 256 → L = 32, the mirrored decoder with a sigmoid last, z' = Az + Bu
with n = 1; the loss of eqs. 10 and 12-16 (p = p_l = p_p = 10, τ = 0.05, α = (1, 1, 1, 1e-7)) on a
batch of 32 windows of 11 stacks, then one Adam step. Inference: encode one state, roll out 120 steps,
decode the 120 predicted latents. PyTorch runs in fp32 and under bf16 autocast (CPU), with as many
threads as cknet uses.

    python benches/pytorch_twin.py --cknet target/release/cknet [--sizes 64 32] [--rounds 3]
    python benches/pytorch_twin.py --cknet BASELINE target/release/cknet   # a build beside its baseline
    python benches/pytorch_twin.py --cknet target/release/cknet --check   # the same loss, first

`--check` has cknet write its fresh weights, its synthetic batch and its loss terms on them
(`cknet bench train --dump DIR`) at each size, loads both into the twin and compares the terms: the
timings compare like with like only if the twin computes what cknet computes.

Needs torch (not in CI: `pip install torch`). Each round runs cknet in each of `--precisions` (f32,
f32-onednn and bf16; the last two need libdnnl.so.2), then PyTorch fp32, then bf16, and prints every
median; the summary gives each cknet precision's speed relative to each PyTorch one (PyTorch time /
cknet time: above 1 means cknet is faster)."""

import argparse
import json
import re
import statistics
import subprocess
import time

import torch
from torch import nn

STACK, LATENT, CONTROLS, OUT = 2, 32, 1, 1
CONVS, HIDDEN = (32, 64, 64, 128), (256,)
P = PL = PP = 10
TAU = 0.05
ALPHA = (1.0, 1.0, 1.0, 1e-7)
BATCH = 32


class Twin(nn.Module):
    def __init__(self, size):
        super().__init__()
        chans = [STACK, *CONVS]
        sizes = [size]
        for _ in CONVS:
            sizes.append((sizes[-1] + 2 - 4) // 2 + 1)
        self.last = (CONVS[-1], sizes[-1], sizes[-1])
        features = CONVS[-1] * sizes[-1] ** 2
        self.convs = nn.ModuleList(nn.Conv2d(a, b, 4, 2, 1) for a, b in zip(chans, chans[1:]))
        dims = [features, *HIDDEN, LATENT]
        self.enc_fc = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims, dims[1:]))
        back = dims[::-1]
        self.dec_fc = nn.ModuleList(nn.Linear(a, b) for a, b in zip(back, back[1:]))
        dchans = [*CONVS[::-1], OUT]
        deconvs = []
        for i, (a, b) in enumerate(zip(dchans, dchans[1:])):
            j = len(CONVS) - 1 - i  # maps size sizes[j + 1] back to sizes[j]
            pad = sizes[j] - ((sizes[j + 1] - 1) * 2 + 4 - 2)
            deconvs.append(nn.ConvTranspose2d(a, b, 4, 2, 1, output_padding=pad))
        self.deconvs = nn.ModuleList(deconvs)
        self.A = nn.Parameter(torch.eye(LATENT) + 0.01 * torch.randn(LATENT, LATENT))
        self.B = nn.Parameter(0.1 * torch.randn(LATENT, CONTROLS))

    def encode(self, x):
        for conv in self.convs:
            x = torch.relu(conv(x))
        x = x.flatten(1)
        for i, fc in enumerate(self.enc_fc):
            x = fc(x)
            if i + 1 < len(self.enc_fc):
                x = torch.relu(x)
        return x

    def decode(self, z):
        for fc in self.dec_fc:
            z = torch.relu(fc(z))
        z = z.reshape(z.shape[0], *self.last)
        for i, deconv in enumerate(self.deconvs):
            z = deconv(z)
            z = torch.sigmoid(z) if i + 1 == len(self.deconvs) else torch.relu(z)
        return z

    def rollout(self, z, controls, horizon):
        traj = [z]
        for t in range(horizon):
            z = z @ self.A.T + controls[:, t] @ self.B.T
            traj.append(z)
        return torch.stack(traj, 1)

    def weights(self):
        return [p for name, p in self.named_parameters() if not name.endswith("bias")]


def weighted(steps):
    return 1.0 + torch.tanh(TAU * torch.arange(1, steps + 1, dtype=torch.float32))


def per_step_mse(out, target):
    return ((out - target) ** 2).mean(dim=(0, 2, 3, 4))


def loss(net, frames, controls, terms=False):
    b, _, h, w = frames.shape
    states = max(P, PL) + 1
    x = torch.stack([frames[:, j : j + states] for j in range(STACK)], 2).reshape(b * states, STACK, h, w)
    phi = net.encode(x).reshape(b, states, LATENT)
    horizon = max(PL, PP)
    traj = net.rollout(phi[:, 0], controls[:, :horizon], horizon)
    lin_err = ((traj[:, 1 : PL + 1] - phi[:, 1 : PL + 1]) ** 2).mean(-1).mean(0)
    linear = (lin_err * weighted(PL)).sum() / PL
    dec_in = torch.cat([phi[:, 1 : P + 1].reshape(b * P, LATENT), traj[:, 1 : PP + 1].reshape(b * PP, LATENT)])
    decoded = net.decode(dec_in)
    recon_out = decoded[: b * P].reshape(b, P, OUT, h, w)
    pred_out = decoded[b * P :].reshape(b, PP, OUT, h, w)
    # The newest frame of states x_1..x_k is frames[:, i + STACK - 1].
    target = lambda k: frames[:, STACK : STACK + k].unsqueeze(2)
    recon = per_step_mse(recon_out, target(P)).mean()
    pred = (per_step_mse(pred_out, target(PP)) * weighted(PP)).sum() / PP
    l2 = sum((p**2).sum() for p in net.weights())
    total = ALPHA[0] * linear + ALPHA[1] * recon + ALPHA[2] * pred + ALPHA[3] * l2
    if terms:
        return {k: float(v) for k, v in dict(linear=linear, recon=recon, pred=pred, l2=l2, total=total).items()}
    return total


def read_safetensors(path):
    """The tensors of a safetensors file (f32 only, as cknet writes them)."""
    raw = open(path, "rb").read()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    body = raw[8 + n :]
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        assert info["dtype"] == "F32", (name, info["dtype"])
        start, end = info["data_offsets"]
        out[name] = torch.frombuffer(bytearray(body[start:end]), dtype=torch.float32).reshape(info["shape"])
    return out


def load_cknet_weights(net, weights):
    """cknet's names onto the twin's parameters (both keep PyTorch's layouts: conv [out, in, k, k],
    transposed conv [in, out, k, k], linear [out, in])."""
    names = {"koopman.A": net.A, "koopman.B": net.B}
    for group, prefix in [(net.convs, "encoder.conv"), (net.enc_fc, "encoder.fc"), (net.dec_fc, "decoder.fc"), (net.deconvs, "decoder.deconv")]:
        for i, layer in enumerate(group):
            names[f"{prefix}{i}.weight"] = layer.weight
            names[f"{prefix}{i}.bias"] = layer.bias
    assert set(names) == set(weights), sorted(set(names) ^ set(weights))
    with torch.no_grad():
        for name, param in names.items():
            assert tuple(param.shape) == tuple(weights[name].shape), (name, param.shape, weights[name].shape)
            param.copy_(weights[name])


def check(binary, size, folder):
    """cknet's loss terms on its own weights and batch against the twin's; returns the worst relative gap."""
    subprocess.run([binary, "bench", "train", "--preset", f"reference{size}", "--dump", folder], check=True, capture_output=True)
    ours = json.load(open(f"{folder}/loss.json"))
    batch = read_safetensors(f"{folder}/batch.safetensors")
    net = Twin(size)
    load_cknet_weights(net, read_safetensors(f"{folder}/weights.safetensors"))
    with torch.no_grad():
        theirs = loss(net, batch["frames"], batch["controls"], terms=True)
    worst = 0.0
    for name in ["linear", "recon", "pred", "l2", "total"]:
        gap = abs(theirs[name] - ours[name]) / abs(ours[name])
        worst = max(worst, gap)
        print(f"check {size}x{size} {name}: cknet {ours[name]:.7g}, twin {theirs[name]:.7g}, relative gap {gap:.1e}")
    return worst


def train_median(size, bf16, steps):
    torch.manual_seed(0)
    net = Twin(size)
    adam = torch.optim.Adam(net.parameters(), lr=1e-4)
    frames = torch.rand(BATCH, max(P, PL, PP) + STACK, size, size)
    controls = torch.rand(BATCH, max(P, PL, PP), CONTROLS) * 2 - 1
    times = []
    for i in range(steps + 1):
        started = time.perf_counter()
        adam.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            total = loss(net, frames, controls)
        total.backward()
        adam.step()
        if i > 0:
            times.append(time.perf_counter() - started)
    return statistics.median(times)


def predict_median(size, bf16, repeats, horizon=120):
    torch.manual_seed(0)
    net = Twin(size).eval()
    state = torch.rand(1, STACK, size, size)
    controls = torch.rand(1, horizon, CONTROLS) * 2 - 1
    times = []
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        for i in range(repeats + 1):
            started = time.perf_counter()
            z = net.encode(state)
            traj = net.rollout(z, controls, horizon)
            frames = net.decode(traj[0, 1:])
            frames.float().sum().item()
            if i > 0:
                times.append(time.perf_counter() - started)
    return statistics.median(times)


def cknet_median(binary, what, size, count, precision):
    args = {"train": ["--steps", str(count)], "predict": ["--repeats", str(count)]}[what]
    out = subprocess.run(
        [binary, "bench", what, "--preset", f"reference{size}", "--precision", precision, *args],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    if what == "train":
        return float(re.search(r"step median ([0-9.]+) s", out).group(1))
    return float(re.search(r"decoded frames: median ([0-9.]+) ms", out).group(1)) / 1e3


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--cknet",
        nargs="+",
        default=["target/release/cknet"],
        help="cknet binaries to time, each in every precision, interleaved (a build against its baseline in one run)",
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 32])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2, help="PyTorch threads (cknet uses the machine's cores)")
    parser.add_argument("--steps", type=int, default=5, help="timed training steps per measurement")
    parser.add_argument("--repeats", type=int, default=20, help="timed inferences per measurement")
    parser.add_argument(
        "--precisions",
        nargs="+",
        default=["f32", "f32-onednn", "bf16"],
        help="cknet precisions to time (f32-onednn and bf16 need libdnnl.so.2, Debian's libdnnl2)",
    )
    parser.add_argument(
        "--torch",
        nargs="+",
        default=["fp32", "bf16"],
        choices=["fp32", "bf16"],
        help="PyTorch runs to time (bf16 autocast is slow on a CPU without AVX512-BF16 or AMX)",
    )
    parser.add_argument("--check", action="store_true", help="only compare the twin's loss with cknet's on cknet's weights and batch")
    parser.add_argument("--check-dir", default="target/twin-check", help="where cknet writes them for --check")
    a = parser.parse_args()
    torch.set_num_threads(a.threads)
    if a.check:
        worst = max(check(a.cknet[0], size, f"{a.check_dir}/{size}") for size in a.sizes)
        # f32 sums in a different order: a few parts in a million.
        print(f"check: worst relative gap {worst:.1e}")
        raise SystemExit(0 if worst < 1e-4 else 1)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, oneDNN {torch.backends.mkldnn.is_available()}")
    if len(a.cknet) > 1:
        print(", ".join(f"cknet#{i + 1} = {binary}" for i, binary in enumerate(a.cknet)))
    for size in a.sizes:
        for what, count in [("train", a.steps), ("predict", a.repeats)]:
            ours = {
                (f"cknet {p}" if len(a.cknet) == 1 else f"cknet#{i + 1} {p}"): (binary, p)
                for i, binary in enumerate(a.cknet)
                for p in a.precisions
            }
            theirs = [f"torch {t}" for t in a.torch]
            runs = {k: [] for k in [*ours, *theirs]}
            for r in range(a.rounds):
                for k, (binary, p) in ours.items():
                    runs[k].append(cknet_median(binary, what, size, count, p))
                measure = train_median if what == "train" else predict_median
                for t, k in zip(a.torch, theirs):
                    runs[k].append(measure(size, t == "bf16", count))
                print(f"{size}x{size} {what} round {r + 1}: " + ", ".join(f"{k} {v[-1] * 1e3:.1f} ms" for k, v in runs.items()))
            for k in ours:
                ck = statistics.median(runs[k])
                ratios = ", ".join(f"{statistics.median(runs[t]) / ck:.2f}x {t}" for t in theirs)
                print(f"== {size}x{size} {what}: {k} median {ck * 1e3:.1f} ms; its speed relative to {ratios}")

if __name__ == "__main__":
    main()
