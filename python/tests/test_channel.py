"""`cknet.ControlSession` against a daemon that refuses it for want of room: it waits the delay the
status's RetryInfo asks for and asks again. Starts its own `cknet serve` (binary in CKNET_BIN) that
keeps one Control stream at a time."""

import os
import socket
import subprocess
import threading
import time

import grpc
import numpy as np
import pytest

import cknet
from cknet import from_tensor, to_tensor
from cknet.v1 import cknet_pb2 as pb
from cknet.v1 import cknet_pb2_grpc

pytestmark = pytest.mark.skipif(not os.environ.get("CKNET_BIN"), reason="CKNET_BIN (the cknet binary) is not set")


@pytest.fixture(scope="module")
def one_stream_stub(tmp_path_factory):
    """A stub of a daemon started with `--max-control-streams 1`, stopped after the module."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = open(tmp_path_factory.mktemp("serve") / "serve.log", "w")
    daemon = subprocess.Popen([os.environ["CKNET_BIN"], "serve", "--addr", f"127.0.0.1:{port}",
                               "--max-control-streams", "1"], stdout=log, stderr=subprocess.STDOUT)
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    try:
        grpc.channel_ready_future(channel).result(timeout=30)
        yield cknet_pb2_grpc.CknetStub(channel)
    finally:
        channel.close()
        daemon.terminate()
        daemon.wait(timeout=30)
        log.close()


def session(stub, **kw):
    info = stub.GetModelInfo(pb.GetModelInfoRequest())
    m = len(info.readout.names)
    setup = pb.PlanRequest(goal=pb.Goal(target=[0.0] * m), q=[1.0] + [0.0] * (m - 1), r=0.1, horizon=10,
                           method=pb.PLAN_METHOD_LQR)
    c, h, w = info.input_shape
    frame = pb.Frames(tensor=to_tensor(np.full((1, h, w), 0.5, np.float32)))
    return cknet.ControlSession(stub, setup, c, **kw), frame


def test_a_refused_session_waits_the_retry_delay_and_starts_when_the_stream_is_free(one_stream_stub):
    first, frame = session(one_stream_stub)
    first.act(frame)
    second, _ = session(one_stream_stub)
    closer = threading.Timer(0.5, first.close)
    closer.start()
    started = time.monotonic()
    action = second.act(frame)
    closer.join()
    assert from_tensor(action.control).size == one_stream_stub.GetModelInfo(pb.GetModelInfoRequest()).control_dim
    assert second.retries >= 1, "the second session was never refused: the limit did not apply"
    assert second.resumes == 0
    # The daemon asks for 1 s: the session waited it before the retry that found the stream free.
    assert time.monotonic() - started >= 1.0
    second.close()


def test_a_session_still_refused_after_its_retries_raises_the_status(one_stream_stub):
    first, frame = session(one_stream_stub)
    first.act(frame)
    try:
        second, _ = session(one_stream_stub, busy_retries=1)
        with pytest.raises(grpc.RpcError) as caught:
            second.act(frame)
        assert caught.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert cknet.retry_delay(caught.value) == 1.0
        assert second.retries == 1
    finally:
        first.close()
