"""A cknet checkpoint in numpy: the safetensors reader and a reference forward pass (encode, rollout,
decode), written from docs/FORMAT.md alone."""

import json
import struct

import numpy as np

from .preprocess import Preprocess

_DTYPES = {"F32": "<f4", "F64": "<f8", "U8": "u1", "I64": "<i8"}


def read_safetensors(path):
    """(tensors by name, metadata dict) of a safetensors file."""
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    meta = header.pop("__metadata__", {})
    body = raw[8 + n :]
    tensors = {}
    for name, t in header.items():
        begin, end = t["data_offsets"]
        tensors[name] = np.frombuffer(body[begin:end], dtype=_DTYPES[t["dtype"]]).reshape(t["shape"])
    return tensors, meta


def _conv(x, w, b):
    """Conv2d, kernel 4, stride 2, padding 1: x [N, C, h, w], w [O, C, 4, 4]."""
    n, c, h, wd = x.shape
    oh, ow = (h + 2 - 4) // 2 + 1, (wd + 2 - 4) // 2 + 1
    xp = np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1)))
    y = np.zeros((n, w.shape[0], oh, ow), dtype=np.float64)
    for ki in range(4):
        for kj in range(4):
            patch = xp[:, :, ki : ki + 2 * oh : 2, kj : kj + 2 * ow : 2]
            y += np.einsum("nchw,oc->nohw", patch, w[:, :, ki, kj])
    return y + b[None, :, None, None]


def _deconv(x, w, b, out_h, out_w):
    """ConvTranspose2d, kernel 4, stride 2, padding 1, to [out_h, out_w] (output padding implied)."""
    n, c, h, wd = x.shape
    full = np.zeros((n, w.shape[1], 2 * h + 2, 2 * wd + 2), dtype=np.float64)
    for ki in range(4):
        for kj in range(4):
            full[:, :, ki : ki + 2 * h : 2, kj : kj + 2 * wd : 2] += np.einsum("nchw,co->nohw", x, w[:, :, ki, kj])
    return full[:, :, 1 : 1 + out_h, 1 : 1 + out_w] + b[None, :, None, None]


def _relu(x):
    return np.maximum(x, 0.0)


class Checkpoint:
    """Weights, config, provenance and read-out of a checkpoint; `encode`, `rollout`, `decode` in f64."""

    def __init__(self, path):
        tensors, meta = read_safetensors(path)
        payload = json.loads(meta["cknet-checkpoint"])
        if payload.get("format_version") != 1:
            raise ValueError(f"{path}: format version {payload.get('format_version')}, this reads 1")
        self.config = payload["config"]
        self.provenance = payload["provenance"]
        self.readout = payload.get("readout")
        self.t = {k: v.astype(np.float64) for k, v in tensors.items()}
        m = self.config["model"]
        self.model = m
        self.preprocess = Preprocess.from_config(m["preprocess"]) if m.get("preprocess") else None
        self.A = self.t["koopman.A"]
        self.B = self.t.get("koopman.B", np.zeros((m["latent"], 0)))
        sizes = [(m["height"], m["width"])]
        for _ in m["conv_channels"]:
            h, w = sizes[-1]
            sizes.append(((h + 2 - 4) // 2 + 1, (w + 2 - 4) // 2 + 1))
        self.sizes = sizes

    def _layers(self, prefix):
        i = 0
        while f"{prefix}{i}.weight" in self.t:
            yield self.t[f"{prefix}{i}.weight"], self.t[f"{prefix}{i}.bias"]
            i += 1

    def encode(self, states):
        """States [N, c, H, W] in [0, 1] -> latents [N, L] (the mean for variational models)."""
        h = np.asarray(states, dtype=np.float64)
        for w, b in self._layers("encoder.conv"):
            h = _relu(_conv(h, w, b))
        h = h.reshape(h.shape[0], -1)
        fcs = list(self._layers("encoder.fc"))
        for i, (w, b) in enumerate(fcs):
            h = h @ w.T + b
            if i < len(fcs) - 1:
                h = _relu(h)
        z = h[:, : self.model["latent"]]
        return np.tanh(z) if self.model["latent_activation"] == "tanh" else z

    def rollout(self, z0, controls):
        """z0 [L], controls [h, n] -> latents [h + 1, L], the start first."""
        z = [np.asarray(z0, dtype=np.float64)]
        for u in np.asarray(controls, dtype=np.float64).reshape(-1, self.B.shape[1]):
            z.append(self.A @ z[-1] + self.B @ u)
        return np.stack(z)

    def decode(self, z):
        """Latents [N, L] -> frames [N, c', H, W]."""
        h = np.asarray(z, dtype=np.float64)
        for w, b in self._layers("decoder.fc"):
            h = _relu(h @ w.T + b)
        k = len(self.model["conv_channels"])
        fh, fw = self.sizes[-1]
        h = h.reshape(h.shape[0], self.model["conv_channels"][-1], fh, fw)
        deconvs = list(self._layers("decoder.deconv"))
        for i, (w, b) in enumerate(deconvs):
            out_h, out_w = self.sizes[k - 1 - i]
            h = _deconv(h, w, b, out_h, out_w)
            h = 1.0 / (1.0 + np.exp(-h)) if i == len(deconvs) - 1 else _relu(h)
        return h

    def read_out(self, z):
        """The task read-out y = C z + d of latents [N, L] -> [N, m]."""
        if self.readout is None:
            raise ValueError("this checkpoint has no read-out (cknet readout fits one)")
        c = np.asarray(self.readout["c"]).reshape(len(self.readout["names"]), -1)
        return np.asarray(z) @ c.T + np.asarray(self.readout["d"])
