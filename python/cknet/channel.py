"""gRPC channels to cknet daemons that survive losing one: a retry policy for UNAVAILABLE on the
unary calls, and round-robin balancing over every address a target resolves to.

    channel = cknet.channel("dns:///cknet-headless.default.svc.cluster.local:50051")  # every pod
    channel = cknet.channel("ipv4:127.0.0.1:50051,127.0.0.1:50052")                   # a fixed list
    channel = cknet.channel("cknet-proxy:8080", balance=False)                       # one proxy

With `dns:///` the channel resolves a Kubernetes headless Service to all its pods and spreads calls
over them (gRPC's default, pick_first, would pin one pod). A unary call that fails with UNAVAILABLE
(a replica killed or draining, a proxy with no upstream) is retried on the next pick; a Control stream
is not retried by gRPC, because the session lived in the lost replica: `ControlSession` below goes on
with a new stream, and also after a daemon too busy to start it (RESOURCE_EXHAUSTED), once the delay
the status's `google.rpc.RetryInfo` asks for has passed.
"""

import json
import queue
import time

import grpc
from google.rpc import error_details_pb2
from grpc_status import rpc_status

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
    `resumes` counts how often that happened. A daemon that sheds the stream's first frames
    (RESOURCE_EXHAUSTED: no compute thread soon enough, and no earlier action to answer with) is
    asked again the same way after the status's `RetryInfo` delay, up to `busy_retries` times in a
    row; `retries` counts those. Any other error (a bad frame, say) is raised."""

    def __init__(self, stub, setup, depth, timeout=600, busy_retries=5):
        self.stub, self.setup, self.depth, self.timeout = stub, setup, depth, timeout
        self.busy_retries = busy_retries
        self.frames = []
        self.resumes = 0
        self.retries = 0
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
        answer, busy, resumed = self._next, 0, False
        while True:
            try:
                return answer()
            except grpc.RpcError as e:
                delay = retry_delay(e)
                if delay is not None and busy < self.busy_retries:
                    busy += 1
                    self.retries += 1
                    time.sleep(delay)
                elif lost(e) and not resumed:
                    resumed = True
                    self.resumes += 1
                    self.statuses.append((e.code(), e.details()))
                else:
                    raise
                answer = self._replay

    def _next(self):
        return next(self.calls)

    def _replay(self):
        """A new stream: the setup and the last `depth` frames; the last frame's action."""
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


def retry_delay(error):
    """The delay in seconds a RESOURCE_EXHAUSTED status asks for in its `google.rpc.RetryInfo`, or
    None for any other status (or one without the detail)."""
    if error.code() != grpc.StatusCode.RESOURCE_EXHAUSTED:
        return None
    status = rpc_status.from_call(error)
    for detail in status.details if status else ():
        if detail.Is(error_details_pb2.RetryInfo.DESCRIPTOR):
            info = error_details_pb2.RetryInfo()
            detail.Unpack(info)
            return info.retry_delay.ToTimedelta().total_seconds()
    return None


def stub(target, balance=True):
    """A `cknet.v1.Cknet` stub over `channel(target, balance)`."""
    return cknet_pb2_grpc.CknetStub(channel(target, balance))
