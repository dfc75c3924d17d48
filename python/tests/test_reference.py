"""The numpy reference against the Rust code: preprocessing on the committed test vector, and
encode / rollout / decode against a live `cknet serve` (address in CKNET_ADDR) of the same checkpoint
(path in CKNET_MODEL)."""

import os
import pathlib

import numpy as np
import pytest

from cknet import Checkpoint, from_tensor, to_tensor
from cknet.v1 import cknet_pb2

ROOT = pathlib.Path(__file__).resolve().parents[2]
VECTORS = ROOT / "docs" / "vectors"
TOLERANCE = 1e-5


def frame_rgb():
    from PIL import Image

    return np.asarray(Image.open(VECTORS / "mountaincar-frame.png").convert("RGB"))


@pytest.fixture(scope="module")
def ckpt():
    return Checkpoint(os.environ.get("CKNET_MODEL", ROOT / "models" / "mountaincar.safetensors"))


def state(ckpt):
    """Two frames: the test vector, then the same frame shifted 2 px right (a moving car)."""
    plane = ckpt.preprocess.apply(frame_rgb()).astype(np.float32) / 255.0
    moved = np.roll(plane, 2, axis=1)
    return np.stack([plane, moved])[None]


def close(got, want, what):
    err = np.max(np.abs(np.asarray(got, np.float64) - np.asarray(want, np.float64)) / np.maximum(1.0, np.abs(want)))
    assert err <= TOLERANCE, f"{what}: largest relative difference {err:.2e}"


def test_preprocessing_matches_the_test_vector(ckpt):
    want = np.fromfile(VECTORS / "mountaincar-frame.u8", dtype=np.uint8).reshape(64, 64)
    got = ckpt.preprocess.apply(frame_rgb())
    assert np.array_equal(got, want), f"{np.count_nonzero(got != want)} of 4096 bytes differ"


def test_encode_matches_the_server(ckpt, stub):
    x = state(ckpt)
    reply = stub.Encode(cknet_pb2.EncodeRequest(frames=cknet_pb2.Frames(tensor=to_tensor(x))), timeout=30)
    close(from_tensor(reply.latent), ckpt.encode(x), "encode")


def test_rollout_and_decode_match_the_server(ckpt, stub):
    z0 = ckpt.encode(state(ckpt))[0].astype(np.float32)
    h = 30
    u = np.sin(np.arange(h, dtype=np.float32) / 5.0)[:, None]
    reply = stub.Predict(
        cknet_pb2.PredictRequest(
            latent=to_tensor(z0), horizon=h, controls=to_tensor(u), frame_selection=cknet_pb2.FRAME_SELECTION_LAST
        ),
        timeout=30,
    )
    latents = from_tensor(reply.latents)[0]
    close(latents, ckpt.rollout(z0, u), "rollout")
    frames = from_tensor(reply.frames.tensor)[0, 0]
    close(frames, ckpt.decode(latents[-1:].astype(np.float64))[0], "decode")


def test_f16_latents_are_the_f32_ones_rounded(ckpt, stub):
    z0 = ckpt.encode(state(ckpt))[0].astype(np.float32)
    u = np.zeros((8, 20, 1), np.float32)
    u[:, :, 0] = np.linspace(-1.0, 1.0, 8)[:, None]
    ask = lambda dtype: stub.Predict(
        cknet_pb2.PredictRequest(latent=to_tensor(z0), horizon=20, controls=to_tensor(u), latent_dtype=dtype),
        timeout=30,
    ).latents
    wide, narrow = ask(cknet_pb2.DTYPE_F32), ask(cknet_pb2.DTYPE_F16)
    assert narrow.dtype == cknet_pb2.DTYPE_F16 and len(narrow.data) * 2 == len(wide.data)
    assert np.array_equal(from_tensor(narrow), from_tensor(wide).astype(np.float16).astype(np.float32))


def test_last_latents_and_read_outs_only_match_the_reference(ckpt, stub):
    """LATENT_SELECTION_LAST / _NONE come from the condensed form on the server: numpy rolls out step by step."""
    z0 = ckpt.encode(state(ckpt))[0].astype(np.float32)
    k, h = 4, 40
    u = np.zeros((k, h, 1), np.float32)
    u[:, :, 0] = np.linspace(-1.0, 1.0, k)[:, None] * np.cos(np.arange(h) / 7.0)[None, :]
    ask = lambda selection, readouts: stub.Predict(
        cknet_pb2.PredictRequest(
            latent=to_tensor(z0), horizon=h, controls=to_tensor(u), latent_selection=selection, readouts=readouts
        ),
        timeout=30,
    )
    want = np.stack([ckpt.rollout(z0, u[c]) for c in range(k)])
    last = ask(cknet_pb2.LATENT_SELECTION_LAST, False)
    assert list(last.latents.shape) == [k, 1, len(z0)] and not last.HasField("readouts")
    close(from_tensor(last.latents)[:, 0], want[:, -1], "last latents")
    none = ask(cknet_pb2.LATENT_SELECTION_NONE, True)
    assert not none.HasField("latents")
    close(from_tensor(none.readouts), ckpt.read_out(want.reshape(-1, len(z0))).reshape(k, h + 1, -1), "read-outs")
