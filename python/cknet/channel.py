"""gRPC channels to cknet daemons that survive losing one: a retry policy for UNAVAILABLE on the
unary calls, and round-robin balancing over every address a target resolves to.

    channel = cknet.channel("dns:///cknet-headless.default.svc.cluster.local:50051")  # every pod
    channel = cknet.channel("ipv4:127.0.0.1:50051,127.0.0.1:50052")                   # a fixed list
    channel = cknet.channel("cknet-proxy:8080", balance=False)                       # one proxy

With `dns:///` the channel resolves a Kubernetes headless Service to all its pods and spreads calls
over them (gRPC's default, pick_first, would pin one pod). A unary call that fails with UNAVAILABLE
(a replica killed or draining, a proxy with no upstream) is retried on the next pick; a Control stream
is not retried by gRPC, because the session lived in the lost replica: `ControlSession` below goes on
with a new stream.
"""

import json
import queue

import grpc

from .v1 import cknet_pb2 as pb
from .v1 import cknet_pb2_grpc

# Retried: UNAVAILABLE only (the call did not run, or ran on a replica that is gone; every cknet
# unary call is a pure function of its request, so running it again is safe).
RETRY_POLICY = {
    "maxAttempts": 5,
    "initialBackoff": "0.05s",
    "maxBackoff": "1s",
    "backoffMultiplier": 2,
    "retryableStatusCodes": ["UNAVAILABLE"],
}


def service_config(balance=True):
    """The gRPC service config cknet's clients use: the retry policy on every cknet.v1 and OIP call,
    and round_robin over the resolved addresses when `balance`."""
    config = {
        "methodConfig": [
            {
                "name": [{"service": "cknet.v1.Cknet"}, {"service": "inference.GRPCInferenceService"}],
                "retryPolicy": RETRY_POLICY,
            }
        ]
    }
    if balance:
        config["loadBalancingConfig"] = [{"round_robin": {}}]
    return json.dumps(config)


def channel(target, balance=True, max_message_bytes=64 << 20):
    """An insecure channel to `target` with `service_config(balance)` (and messages up to cknet's
    default limit)."""
    options = [
        ("grpc.service_config", service_config(balance)),
        ("grpc.enable_retries", 1),
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
    ]
    if target.startswith(("ipv4:", "ipv6:")) and "," in target:
        # gRPC would send the whole address list as the :authority, which no HTTP/2 server
        # accepts (the daemon resets such streams with PROTOCOL_ERROR): name the first address.
        options.append(("grpc.default_authority", target.split(":", 1)[1].split(",")[0]))
    return grpc.insecure_channel(target, options=options)


class ControlSession:
    """A Control stream that goes on after losing its daemon: the setup, then one frame per `act`.
    When the stream is lost (`lost`: a drain's UNAVAILABLE, or a transport failure such as the
    RST_STREAM a proxy sends when its replica dies), it opens a new one on the same channel (the
    balancer picks a live replica), sends the setup and the last `depth` frames again, and answers
    the frame from the new session: the same action a fresh session on those frames gives.
    `resumes` counts how often that happened; any other error (a bad frame, say) is raised."""

    def __init__(self, stub, setup, depth, timeout=600):
        self.stub, self.setup, self.depth, self.timeout = stub, setup, depth, timeout
        self.frames = []
        self.resumes = 0
        self.statuses = []
        self._open()

    def _open(self):
        self.outbox = queue.Queue()
        self.outbox.put(pb.Observation(setup=self.setup))
        self.calls = self.stub.Control(iter(self.outbox.get, None), timeout=self.timeout)

    def act(self, frame):
        """The action for `frame` (a `pb.Frames`)."""
        self.frames = (self.frames + [frame])[-self.depth :]
        self.outbox.put(pb.Observation(frame=frame))
        try:
            return next(self.calls)
        except grpc.RpcError as e:
            if not lost(e):
                raise
            self.statuses.append((e.code(), e.details()))
            return self._resume()

    def _resume(self):
        self.resumes += 1
        self.close()
        self._open()
        for frame in self.frames:
            self.outbox.put(pb.Observation(frame=frame))
        actions = [next(self.calls) for _ in self.frames]
        return actions[-1]

    def close(self):
        self.outbox.put(None)
        self.calls.cancel()


def lost(error):
    """Whether a failed stream was lost with its daemon rather than refused by it: UNAVAILABLE (a
    daemon that drains says so, a channel with no live replica too), or INTERNAL / UNKNOWN without
    cknet's error details, which every status the daemon itself makes carries (a proxy resets the
    stream when its upstream dies: RST_STREAM, seen by gRPC as INTERNAL)."""
    code = error.code()
    if code == grpc.StatusCode.UNAVAILABLE:
        return True
    if code in (grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN):
        trailers = dict(error.trailing_metadata() or ())
        return "grpc-status-details-bin" not in trailers
    return False


def stub(target, balance=True):
    """A `cknet.v1.Cknet` stub over `channel(target, balance)`."""
    return cknet_pb2_grpc.CknetStub(channel(target, balance))
