"""Replicas behind a gRPC balancer, on loopback, everything started and stopped here: N `cknet serve`
processes on one model repository, and in front of them nginx with docker/nginx/cknet.conf (`--via
nginx`) or the client's own round_robin over their addresses (`--via client`, what `dns:///` does
over a Kubernetes headless Service). Under load from unary clients (Predict, Plan) and Control
streams, all through python/cknet/channel.py (the retry policy and `ControlSession`):

1. the calls spread over the replicas (each replica's `cknet_requests_total`);
2. the replica with the most Control streams is killed with SIGKILL (or, `--signal TERM`, drained
   as a rollout does): every unary call still succeeds (UNAVAILABLE retried), the streams on it end
   and resume on another replica, and the first action after each resume equals what a fresh
   session on the same setup and frames gives on a replica that lived;
3. `--swap MODEL` then replaces the served model file under all replicas (an atomic rename): every
   Predict reply equals the old model's or the new model's reply to it, bit for bit, and every
   stream's actions are all the old model's or all the new one's.

Prints what it measured and exits non-zero if any of it fails.

    python benches/replicas.py --cknet target/release/cknet --via nginx --seconds 30 \
        --swap models/mountaincar-variational.safetensors
    python benches/replicas.py --cknet target/release/cknet --via client --seconds 30
    python benches/replicas.py --container cknet:0.1.0 --engine docker --via nginx   # the image

Needs the python package (python/) and, for `--via nginx`, nginx (Debian's package).
"""

import argparse
import collections
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
import grpc  # noqa: E402
import cknet  # noqa: E402
from cknet import from_tensor, to_tensor  # noqa: E402
from cknet.v1 import cknet_pb2 as pb  # noqa: E402
from cknet.v1 import cknet_pb2_grpc  # noqa: E402

# One Control session's record: the frame ids sent, the actions received, how often it resumed, how
# often a busy daemon had it ask again, the statuses its lost streams ended with, and the indices of
# the frames answered right after a resume.
Episode = collections.namedtuple("Episode", "sent actions resumes retries statuses resumed_at")

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
MODEL_NAME = "served"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port, proc, log, seconds=60):
    deadline = time.time() + seconds
    while time.time() < deadline:
        if proc.poll() is not None:
            sys.exit(f"a helper exited early:\n{open(log).read()}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.1)
    sys.exit(f"port {port} did not open within {seconds} s:\n{open(log).read()}")


class Replica:
    """One `cknet serve` on free ports, serving the folder `repo`: the binary `binary`, or the image
    `container` run by `engine` (host network, `repo`'s folder mounted at the same path)."""

    def __init__(self, binary, repo, workdir, i, container=None, engine="docker"):
        self.port, self.metrics_port = free_port(), free_port()
        self.log = os.path.join(workdir, f"replica{i}.log")
        serve = ["serve", "--addr", f"127.0.0.1:{self.port}", "--metrics-addr",
                 f"127.0.0.1:{self.metrics_port}", "--model-dir", repo, "--reload-interval", "0.5",
                 "--workers", "1"]
        self.engine, self.name = engine.split(), None
        if container:
            self.name = f"cknet-replica-{os.getpid()}-{i}"
            command = self.engine + ["run", "--rm", "--name", self.name, "--network", "host", "-v",
                                     f"{workdir}:{workdir}", "--entrypoint", "cknet", container] + serve
        else:
            command = [binary] + serve
        self.proc = subprocess.Popen(command, stdout=open(self.log, "w"), stderr=subprocess.STDOUT)

    def signal(self, sig):
        """Sends `sig` to the daemon (inside its container if it has one)."""
        if self.name:
            subprocess.run(self.engine + ["kill", "--signal", sig, self.name], check=True,
                           stdout=subprocess.DEVNULL)
        else:
            self.proc.send_signal(getattr(signal, f"SIG{sig}"))

    def calls(self):
        """Finished calls by method and code, from this replica's /metrics."""
        text = urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=5).read().decode()
        out = {}
        for labels, n in re.findall(r"^cknet_requests_total\{([^}]*)\} (\d+)", text, re.M):
            pairs = dict(re.findall(r'(\w+)="([^"]*)"', labels))
            out[(pairs["method"], pairs["code"])] = int(n)
        return out

    def open_streams(self):
        """Control streams open on this replica now (`cknet_in_flight_requests`)."""
        text = urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=5).read().decode()
        m = re.search(r'^cknet_in_flight_requests\{method="Control"\} (\d+)', text, re.M)
        return int(m.group(1)) if m else 0

    def ok_calls(self):
        return sum(n for (method, code), n in self.calls().items() if code == "OK")

    def stop(self):
        if self.proc.poll() is None:
            self.signal("TERM")
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.signal("KILL")
                self.proc.wait(15)


class Nginx:
    """nginx with docker/nginx/cknet.conf, its upstream and listen ports replaced by ours."""

    def __init__(self, replicas, workdir):
        self.port = free_port()
        conf = open(os.path.join(ROOT, "docker", "nginx", "cknet.conf")).read()
        servers = "".join(f"        server 127.0.0.1:{r.port} max_fails=1 fail_timeout=5s;\n" for r in replicas)
        conf, n = re.subn(r"(        server 127\.0\.0\.1:\d+ [^\n]*\n)+", servers, conf)
        assert n == 1, "the shipped config's upstream block changed shape"
        conf, n = re.subn(r"listen 127\.0\.0\.1:\d+ http2;", f"listen 127.0.0.1:{self.port} http2;", conf)
        assert n == 1, "the shipped config's listen line changed shape"
        prefix = os.path.join(workdir, "nginx")
        os.makedirs(os.path.join(prefix, "logs"), exist_ok=True)
        path = os.path.join(prefix, "cknet.conf")
        open(path, "w").write(conf)
        self.log = os.path.join(workdir, "nginx.log")
        self.proc = subprocess.Popen(
            ["nginx", "-p", prefix, "-c", path, "-g", "daemon off;"],
            stdout=open(self.log, "w"), stderr=subprocess.STDOUT,
        )
        wait_for_port(self.port, self.proc, self.log)

    def stop(self):
        self.proc.terminate()
        self.proc.wait(10)


def frames_of(info, k):
    """Observation k's frame: one plane of the model's input size, a pattern that moves with k."""
    c, h, w = info.input_shape
    yy, xx = np.mgrid[0:h, 0:w]
    plane = ((np.sin(0.2 * xx + 0.37 * k) * np.cos(0.15 * yy) + 1) / 2).astype(np.float32)
    return pb.Frames(tensor=to_tensor(plane[None]))


def goal_of(info):
    """A quadratic goal on the model's read-out: its first output at 0.3, the rest free."""
    m = len(info.readout.names)
    return pb.Goal(target=[0.3] + [0.0] * (m - 1)), [1.0] + [0.0] * (m - 1)


def predict_request(info, model):
    c, h, w = info.input_shape
    state = np.stack([from_tensor(frames_of(info, j).tensor)[0] for j in range(c)])
    controls = np.linspace(-1, 1, 30 * info.control_dim, dtype=np.float32).reshape(30, info.control_dim)
    return pb.PredictRequest(frames=pb.Frames(tensor=to_tensor(state)), horizon=30,
                             controls=to_tensor(controls), model=model)


def plan_request(info, latent, model):
    goal, q = goal_of(info)
    return pb.PlanRequest(latent=to_tensor(latent), goal=goal, q=q, r=0.1, horizon=30,
                          method=pb.PLAN_METHOD_LQR, model=model)


def control_setup(info, model):
    goal, q = goal_of(info)
    return pb.PlanRequest(goal=goal, q=q, r=0.1, horizon=30, method=pb.PLAN_METHOD_LQR, model=model)


class Load:
    """Unary clients and Control streams through `target` until `stop` is set; what each saw."""

    def __init__(self, target, balance, info, unary, streams, steps):
        self.target, self.balance, self.info = target, balance, info
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.unary_ok, self.unary_failed, self.predictions = 0, [], []
        self.episodes = []  # an Episode per finished Control session
        self.stream_failed = []
        self.threads = [threading.Thread(target=self.unary_client, args=(i,)) for i in range(unary)]
        self.threads += [threading.Thread(target=self.stream_client, args=(i, steps)) for i in range(streams)]

    def start(self):
        for t in self.threads:
            t.start()

    def finish(self):
        self.stop.set()
        for t in self.threads:
            t.join(60)

    def unary_client(self, i):
        stub = cknet_pb2_grpc.CknetStub(cknet.channel(self.target, self.balance))
        predict = predict_request(self.info, MODEL_NAME)
        latent = np.full(self.info.latent_dim, 0.05, dtype=np.float32)
        plan = plan_request(self.info, latent, MODEL_NAME)
        k = 0
        while not self.stop.is_set():
            try:
                if k % 2 == 0:
                    reply = stub.Predict(predict, timeout=30)
                    with self.lock:
                        self.predictions.append(reply.latents.data)
                else:
                    stub.Plan(plan, timeout=30)
                with self.lock:
                    self.unary_ok += 1
            except grpc.RpcError as e:
                with self.lock:
                    self.unary_failed.append((e.code().name, e.details()))
            k += 1

    def stream_client(self, i, steps):
        stub = cknet_pb2_grpc.CknetStub(cknet.channel(self.target, self.balance))
        depth = self.info.input_shape[0]
        while not self.stop.is_set():
            try:
                session = cknet.ControlSession(stub, control_setup(self.info, MODEL_NAME), depth)
                sent, actions, resumed_at = [], [], []
                for k in range(steps):
                    if self.stop.is_set():
                        break
                    before = session.resumes
                    frame = frames_of(self.info, 97 * i + k)
                    action = session.act(frame)
                    sent.append(97 * i + k)
                    actions.append(from_tensor(action.control).tolist())
                    if session.resumes > before:
                        resumed_at.append(len(sent) - 1)
                    time.sleep(0.02)
                session.close()
                with self.lock:
                    self.episodes.append(Episode(sent, actions, session.resumes, session.retries, session.statuses,
                                                 resumed_at))
            except grpc.RpcError as e:
                with self.lock:
                    self.stream_failed.append((e.code().name, e.details()))
                time.sleep(0.1)


def fresh_actions(stub, info, model, frame_ids):
    """The actions a fresh Control session on `model` gives for the frames `frame_ids`."""
    session = cknet.ControlSession(stub, control_setup(info, model), info.input_shape[0])
    out = [from_tensor(session.act(frames_of(info, k)).control).tolist() for k in frame_ids]
    session.close()
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cknet", default=os.path.join(ROOT, "target", "release", "cknet"), help="the cknet binary")
    p.add_argument("--model", default=os.path.join(ROOT, "models", "mountaincar.safetensors"))
    p.add_argument("--swap", metavar="MODEL", help="then replace the served file with this checkpoint under load")
    p.add_argument("--via", choices=["nginx", "client"], default="nginx")
    p.add_argument("--replicas", type=int, default=3)
    p.add_argument("--container", metavar="IMAGE", help="run the replicas from this image (docker/Dockerfile's)")
    p.add_argument("--engine", default="docker", help="with --container: the engine command, e.g. podman")
    p.add_argument("--signal", choices=["KILL", "TERM"], default="KILL",
                   help="how the replica is stopped: SIGKILL (a crash) or SIGTERM (a rollout's drain)")
    p.add_argument("--seconds", type=float, default=20.0, help="load before and after the kill, in all")
    p.add_argument("--unary", type=int, default=4, help="unary client threads")
    p.add_argument("--streams", type=int, default=3, help="Control stream client threads")
    p.add_argument("--steps", type=int, default=100, help="frames per Control session")
    a = p.parse_args()

    work = tempfile.mkdtemp(prefix="cknet-replicas-")
    # A container's daemon runs as its own user: it reads the repositories through the mount.
    os.chmod(work, 0o755)
    repo = os.path.join(work, "repo")
    os.makedirs(repo)
    shutil.copy(a.model, os.path.join(repo, f"{MODEL_NAME}.safetensors"))
    # A reference daemon with both checkpoints under their own names: what each model answers.
    ref_repo = os.path.join(work, "reference")
    os.makedirs(ref_repo)
    shutil.copy(a.model, os.path.join(ref_repo, "old.safetensors"))
    if a.swap:
        shutil.copy(a.swap, os.path.join(ref_repo, "new.safetensors"))
    helpers = []
    failures = []
    try:
        replicas = [Replica(a.cknet, repo, work, i, a.container, a.engine) for i in range(a.replicas)]
        reference = Replica(a.cknet, ref_repo, work, "-reference")
        helpers += replicas + [reference]
        for r in helpers:
            wait_for_port(r.port, r.proc, r.log)
        ref_stub = cknet_pb2_grpc.CknetStub(cknet.channel(f"127.0.0.1:{reference.port}", balance=False))
        info = ref_stub.GetModelInfo(pb.GetModelInfoRequest(model="old"), timeout=30)
        if a.via == "nginx":
            proxy = Nginx(replicas, work)
            helpers.append(proxy)
            target, balance = f"127.0.0.1:{proxy.port}", False
        else:
            target, balance = "ipv4:" + ",".join(f"127.0.0.1:{r.port}" for r in replicas), True
        expected = {"old": ref_stub.Predict(predict_request(info, "old"), timeout=60).latents.data}
        if a.swap:
            new_info = ref_stub.GetModelInfo(pb.GetModelInfoRequest(model="new"), timeout=30)
            assert list(new_info.input_shape) == list(info.input_shape), "--swap needs a model of the same input"
            expected["new"] = ref_stub.Predict(predict_request(info, "new"), timeout=60).latents.data

        print(f"{a.replicas} replicas via {a.via} ({target}), {a.unary} unary clients, {a.streams} Control "
              f"streams of {a.steps} frames, model {os.path.basename(a.model)}", flush=True)
        load = Load(target, balance, info, a.unary, a.streams, a.steps)
        start = time.time()
        load.start()
        time.sleep(a.seconds / 3)
        before = [r.ok_calls() for r in replicas]
        print("calls answered per replica before the stop: " + " / ".join(map(str, before)), flush=True)
        if min(before) == 0:
            failures.append("a replica answered no call: the calls did not spread")
        # The replica with the most Control streams open: the resume is what is being measured.
        streams = [r.open_streams() for r in replicas]
        v = max(range(len(replicas)), key=lambda i: streams[i])
        victim = replicas.pop(v)
        victim.signal(a.signal)
        killed_at = time.time() - start
        victim.proc.wait(30)
        print(f"stopped replica {v} (SIG{a.signal}, {streams[v]} Control streams open on it) at {killed_at:.1f} s; "
              f"it exited after {time.time() - start - killed_at:.2f} s", flush=True)
        if a.swap:
            time.sleep(a.seconds / 3)
            staged = os.path.join(repo, ".staged")
            shutil.copy(a.swap, staged)
            os.rename(staged, os.path.join(repo, f"{MODEL_NAME}.safetensors"))
            print(f"replaced the served file with {os.path.basename(a.swap)} at {time.time() - start:.1f} s",
                  flush=True)
            time.sleep(a.seconds / 3)
        else:
            time.sleep(2 * a.seconds / 3)
        load.finish()
        after = [r.ok_calls() for r in replicas]
        print("calls answered per surviving replica in all: " + " / ".join(map(str, after)), flush=True)

        print(f"unary calls: {load.unary_ok} succeeded, {len(load.unary_failed)} failed", flush=True)
        if load.unary_failed:
            failures.append(f"unary calls failed: {sorted(set(load.unary_failed))[:5]}")
        episodes = load.episodes
        resumes = sum(e.resumes for e in episodes)
        statuses = sorted({f"{code.name}: {details}" for e in episodes for code, details in e.statuses})
        retries = sum(e.retries for e in episodes)
        print(f"Control sessions: {len(episodes)} finished, {resumes} resumed after losing their replica, "
              f"{retries} asked again after a busy daemon's retry delay, {len(load.stream_failed)} failed",
              flush=True)
        for status in statuses:
            print(f"  a lost stream ended with {status}", flush=True)
        if load.stream_failed:
            failures.append(f"Control sessions failed: {sorted(set(load.stream_failed))[:5]}")
        if resumes == 0:
            failures.append("no Control session was on the killed replica: nothing resumed")
        # The first action after each resume against a fresh session on the same frames (on the
        # reference daemon: the same binary and checkpoint, a process that was never killed).
        checked = 0
        for e in episodes:
            sent, actions = e.sent, e.actions
            for at in e.resumed_at:
                depth = info.input_shape[0]
                window = sent[max(0, at - depth + 1) : at + 1]
                model = "old"
                if fresh_actions(ref_stub, info, model, window)[-1] != actions[at]:
                    model = "new" if a.swap else None
                    if model is None or fresh_actions(ref_stub, info, model, window)[-1] != actions[at]:
                        failures.append(f"a resumed action differs from a fresh session's (frame {sent[at]})")
                checked += 1
        print(f"resumed actions checked against a fresh session on the same frames: {checked}", flush=True)

        mixed = [x for x in load.predictions if x not in expected.values()]
        counts = {name: sum(x == v for x in load.predictions) for name, v in expected.items()}
        print("Predict replies: " + ", ".join(f"{n} the {name} model's" for name, n in counts.items())
              + f", {len(mixed)} neither", flush=True)
        if mixed:
            failures.append(f"{len(mixed)} Predict replies were neither model's")
        if a.swap:
            if counts.get("new", 0) == 0:
                failures.append("no Predict reply came from the new model: the swap did not happen")
            mixed_sessions = 0
            for e in episodes:
                if e.resumes:
                    continue  # a resumed session may cross the swap by design: a new session
                by_model = {m: fresh_actions(ref_stub, info, m, e.sent) for m in expected}
                if e.actions not in by_model.values():
                    mixed_sessions += 1
            print(f"Control sessions whose actions are neither all one model's: {mixed_sessions}", flush=True)
            if mixed_sessions:
                failures.append(f"{mixed_sessions} Control sessions mixed two models")
    finally:
        for h in helpers:
            try:
                h.stop()
            except Exception:  # a helper that is already gone
                pass
        shutil.rmtree(work, ignore_errors=True)
    for f in failures:
        print("FAILED: " + f, file=sys.stderr)
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
