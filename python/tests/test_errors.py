"""Structured errors (AIP-193) read the way a Python client reads them, with grpcio-status: every
status carries a google.rpc.ErrorInfo, INVALID_ARGUMENT a BadRequest naming the field. Needs a live
`cknet serve` (address in CKNET_ADDR)."""

import grpc
import pytest
from google.rpc import error_details_pb2
from grpc_status import rpc_status

from cknet import to_tensor
from cknet.v1 import cknet_pb2


def details(err):
    """The status's ErrorInfo and BadRequest, unpacked from its details."""
    status = rpc_status.from_call(err)
    assert status is not None, "the status carries no google.rpc.Status details"
    assert status.code == err.code().value[0]
    found = {}
    for any_detail in status.details:
        for kind in (error_details_pb2.ErrorInfo, error_details_pb2.BadRequest, error_details_pb2.RetryInfo):
            if any_detail.Is(kind.DESCRIPTOR):
                message = kind()
                any_detail.Unpack(message)
                found[kind.__name__] = message
    return found


def test_an_invalid_argument_names_its_field_in_a_bad_request(stub):
    info = stub.GetModelInfo(cknet_pb2.GetModelInfoRequest())
    latent = to_tensor([0.0] * info.latent_dim)
    with pytest.raises(grpc.RpcError) as caught:
        stub.Predict(cknet_pb2.PredictRequest(latent=latent, horizon=0))
    err = caught.value
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    found = details(err)
    assert found["ErrorInfo"].reason == "INVALID_FIELD"
    assert found["ErrorInfo"].domain == "cknet.v1"
    violations = found["BadRequest"].field_violations
    assert [v.field for v in violations] == ["horizon"], violations
    assert err.details().startswith("horizon:")
    assert "RetryInfo" not in found


def test_a_shape_error_names_the_tensor(stub):
    # A latent of the wrong length is refused before any work.
    with pytest.raises(grpc.RpcError) as caught:
        stub.Decode(cknet_pb2.DecodeRequest(latent=to_tensor([[0.0] * 3])))
    err = caught.value
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    found = details(err)
    assert found["ErrorInfo"].reason == "INVALID_FIELD"
    (violation,) = found["BadRequest"].field_violations
    assert violation.field.startswith("latent"), violation
    assert violation.description
