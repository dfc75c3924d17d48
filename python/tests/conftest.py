"""Fixtures shared by the package's tests."""

import os

import grpc
import pytest

from cknet.v1 import cknet_pb2_grpc


@pytest.fixture(scope="module")
def stub():
    """A stub of the live `cknet serve` at CKNET_ADDR; the test is skipped without one."""
    addr = os.environ.get("CKNET_ADDR")
    if not addr:
        pytest.skip("CKNET_ADDR is not set (run through examples/python/run_against_server.sh)")
    channel = grpc.insecure_channel(addr)
    yield cknet_pb2_grpc.CknetStub(channel)
    channel.close()
