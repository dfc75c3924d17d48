"""Peak memory one large call adds to `cknet serve` (the daemon's VmHWM after five calls, minus its
peak before them), each kind against a fresh daemon, for one or more builds given as arguments:

    target/py-client-venv/bin/python benches/job_memory.py target/release/cknet [OTHER_BUILD ...]

These are the per-compute-thread terms of the README's memory bound. Not run by CI."""

import pathlib
import socket
import subprocess
import sys

import grpc
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python"))
from cknet import to_tensor  # noqa: E402
from cknet.v1 import cknet_pb2, cknet_pb2_grpc  # noqa: E402

MODEL = ROOT / "models" / "mountaincar.safetensors"


def peak_mib(pid):
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) / 1024


def measure(binary, call, calls=5):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    daemon = subprocess.Popen(
        [binary, "serve", "--model", str(MODEL), "--addr", f"127.0.0.1:{port}"], stderr=subprocess.DEVNULL
    )
    try:
        limit = [("grpc.max_receive_message_length", 64 << 20), ("grpc.max_send_message_length", 64 << 20)]
        channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=limit)
        grpc.channel_ready_future(channel).result(timeout=30)
        stub = cknet_pb2_grpc.CknetStub(channel)
        before = peak_mib(daemon.pid)
        for _ in range(calls):
            call(stub)
        return before, peak_mib(daemon.pid)
    finally:
        daemon.terminate()
        daemon.wait()


def encode(n):
    states = np.full((n, 2, 64, 64), 0.5, np.float32)
    return lambda stub: stub.Encode(cknet_pb2.EncodeRequest(frames=cknet_pb2.Frames(tensor=to_tensor(states))))


def predict_frames(stub):
    stub.Predict(
        cknet_pb2.PredictRequest(
            latent=to_tensor(np.full(32, 0.05, np.float32)),
            horizon=120,
            controls=to_tensor(np.zeros((4, 120, 1), np.float32)),
            frame_selection=cknet_pb2.FRAME_SELECTION_EVERY,
            format=cknet_pb2.FRAME_FORMAT_U8,
        )
    )


CASES = [("Encode of 1 state", encode(1)), ("Encode of 256 states", encode(256)), ("Predict of 480 frames", predict_frames)]

if __name__ == "__main__":
    for name, call in CASES:
        for binary in sys.argv[1:] or [str(ROOT / "target" / "release" / "cknet")]:
            before, peak = measure(binary, call)
            print(f"{binary}: {name}: peak {peak:.0f} MiB, {peak - before:+.0f} MiB over the idle daemon's {before:.0f}")
