"""Reliability under hostile load, against a running `cknet serve` (not run in CI).

    cknet serve --addr 127.0.0.1:50071 --drain-timeout 2 &
    python benches/attack.py --addr 127.0.0.1:50071 --pid $! --seconds 20

For `--seconds`, at once: `--big-clients` clients sending ~60 MiB Encode calls of raw camera frames (if
asked), 4 clients sending Encode calls of 8 large PNGs (3000x2000) in a loop, 2
clients sending image bombs (tiny PNGs whose headers declare 16-bit 6000x6000), 4 PredictStreams of
400 decoded frames that are never read (slow readers), while a prober asks health and a small Encode
every 50 ms. Prints the probes' latency percentiles, the daemon's peak RSS, the status codes seen,
then sends SIGTERM and times the exit. Needs the `cknet` Python package (`pip install ./python`).
"""

import argparse
import io
import os
import signal
import struct
import threading
import time
import zlib
from collections import Counter

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from PIL import Image

from cknet import to_tensor
from cknet.v1 import cknet_pb2, cknet_pb2_grpc


def f32_tensor(shape, values):
    return to_tensor(np.asarray(values, np.float32).reshape(shape))


def big_png():
    x = np.arange(3000, dtype=np.uint32)[None, :]
    y = np.arange(2000, dtype=np.uint32)[:, None]
    rgb = np.stack([(x % 251) + 0 * y, (y % 241) + 0 * x, np.full((2000, 3000), 90)], -1).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def bomb_png(width=6000, height=6000):
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 6, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")


def alive(pid):
    """Whether the process runs (a zombie, or one gone between two reads, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def rss_peak_mib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--addr", default="127.0.0.1:50051")
    ap.add_argument("--pid", type=int, required=True)
    ap.add_argument("--seconds", type=float, default=20)
    ap.add_argument("--big-clients", type=int, default=0,
                    help="also this many clients sending ~60 MiB Encode calls of raw RGB camera frames")
    args = ap.parse_args()
    opts = [("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)]
    stop = threading.Event()
    codes = Counter()
    lock = threading.Lock()

    def count(code):
        with lock:
            codes[code] += 1

    info = cknet_pb2_grpc.CknetStub(grpc.insecure_channel(args.addr)).GetModelInfo(cknet_pb2.GetModelInfoRequest())
    png = big_png()
    images = cknet_pb2.Frames(images=cknet_pb2.EncodedImages(images=[png] * 8))
    bombs = cknet_pb2.Frames(images=cknet_pb2.EncodedImages(images=[bomb_png()] * 2))

    def encoder(frames):
        stub = cknet_pb2_grpc.CknetStub(grpc.insecure_channel(args.addr, options=opts))
        while not stop.is_set():
            try:
                stub.Encode(cknet_pb2.EncodeRequest(frames=frames), timeout=30)
                count("OK")
            except grpc.RpcError as e:
                count(e.code().name)

    streams = []
    for _ in range(4):
        stub = cknet_pb2_grpc.CknetStub(grpc.insecure_channel(args.addr, options=opts))
        h = 400
        streams.append(stub.PredictStream(cknet_pb2.PredictRequest(
            latent=f32_tensor([info.latent_dim], np.zeros(info.latent_dim)), horizon=h,
            controls=f32_tensor([1, h, info.control_dim], np.zeros((1, h, info.control_dim))),
            frame_selection=cknet_pb2.FRAME_SELECTION_EVERY, frame_stride=1, chunk_steps=8)))
    workers = [threading.Thread(target=encoder, args=(images,), daemon=True) for _ in range(4)]
    workers += [threading.Thread(target=encoder, args=(bombs,), daemon=True) for _ in range(2)]
    if args.big_clients:
        # One state of c frames of 2500x2000 RGB per call, repeated to ~60 MiB (within the 64 MiB limit).
        c = info.input_shape[0]
        states = max(1, (60 << 20) // (c * 2000 * 2500 * 3))
        rgb = np.random.default_rng(0).integers(0, 256, (states * c, 2000, 2500, 3), dtype=np.uint8)
        big = cknet_pb2.Frames(rgb=cknet_pb2.Tensor(shape=list(rgb.shape), dtype=cknet_pb2.DTYPE_U8, data=rgb.tobytes()))
        workers += [threading.Thread(target=encoder, args=(big,), daemon=True) for _ in range(args.big_clients)]
    for w in workers:
        w.start()

    channel = grpc.insecure_channel(args.addr)
    health = health_pb2_grpc.HealthStub(channel)
    stub = cknet_pb2_grpc.CknetStub(channel)
    shape = [1, *info.input_shape]
    small = cknet_pb2.Frames(tensor=f32_tensor(shape, np.full(shape, 0.5)))
    health_ms, encode_ms = [], []
    end = time.time() + args.seconds
    while time.time() < end:
        t0 = time.perf_counter()
        health.Check(health_pb2.HealthCheckRequest(service="cknet.v1.Cknet"), timeout=10)
        t1 = time.perf_counter()
        try:
            stub.Encode(cknet_pb2.EncodeRequest(frames=small), timeout=10)
            encode_ms.append((time.perf_counter() - t1) * 1e3)
        except grpc.RpcError as e:
            count("probe " + e.code().name)
        health_ms.append((t1 - t0) * 1e3)
        time.sleep(0.05)
    peak = rss_peak_mib(args.pid)
    os.kill(args.pid, signal.SIGTERM)
    t_term = time.perf_counter()
    # This process's own threads can delay the poll below: a watcher in another process can time the
    # exit against this stamp instead.
    print(f"SIGTERM sent at unix time {time.time():.3f}", flush=True)
    while alive(args.pid):
        time.sleep(0.02)
    exit_s = time.perf_counter() - t_term
    stop.set()
    pct = lambda v, q: float(np.percentile(v, q)) if v else float("nan")
    print(f"health: {len(health_ms)} probes, p50 {pct(health_ms, 50):.1f} ms, p99 {pct(health_ms, 99):.1f} ms, max {max(health_ms):.1f} ms")
    print(f"small Encode beside the attack: p50 {pct(encode_ms, 50):.1f} ms, p99 {pct(encode_ms, 99):.1f} ms ({len(encode_ms)} ok)")
    print(f"daemon RSS peak {peak:.0f} MiB; status codes seen: {dict(codes)}")
    print(f"exit {exit_s:.2f} s after SIGTERM", flush=True)
    os._exit(0)
    del streams


if __name__ == "__main__":
    main()
