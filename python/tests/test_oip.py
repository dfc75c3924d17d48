"""The KServe Open Inference Protocol v2 face of the daemon, through the real `tritonclient[grpc]`
package. tritonclient needs protobuf 6 and this package's stubs protobuf 7, so the Triton side runs in
its own interpreter (CKNET_OIP_PYTHON, set by examples/python/run_against_server.sh) and this test
compares its answers with the native API's."""

import json
import os
import subprocess

import numpy as np
import pytest

from cknet import from_tensor, to_tensor
from cknet.v1 import cknet_pb2

EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "..", "examples", "python", "oip_client.py")


@pytest.fixture(scope="module")
def triton_answers():
    python = os.environ.get("CKNET_OIP_PYTHON")
    if not python:
        pytest.skip("CKNET_OIP_PYTHON is not set (run through examples/python/run_against_server.sh)")
    out = subprocess.run(
        [python, EXAMPLE, os.environ["CKNET_ADDR"], "--model", "mountaincar", "--json"],
        check=True,
        capture_output=True,
        text=True,
        timeout=120,
    )
    return json.loads(out.stdout)


def test_health_and_metadata(triton_answers, stub):
    a = triton_answers
    assert a["live"] and a["ready"] and a["model_ready"]
    assert not a["unknown_model_ready"]
    assert a["server"]["name"] == "cknet"
    info = stub.GetModelInfo(cknet_pb2.GetModelInfoRequest())
    meta = a["metadata"]
    assert meta["name"] == info.model == "mountaincar"
    assert meta["platform"] == "cknet"
    inputs = {i["name"]: (i["datatype"], [int(d) for d in i["shape"]]) for i in meta["inputs"]}
    c, h, w = info.input_shape
    assert inputs["frames"] == ("FP32", [-1, c, h, w])
    assert inputs["controls"] == ("FP32", [-1, -1, info.control_dim])
    outputs = {o["name"] for o in meta["outputs"]}
    assert {"latent", "latents", "readout"} <= outputs


def test_infer_equals_the_native_encode_and_predict(triton_answers, stub):
    a = triton_answers
    frames = np.array(a["frames"], dtype=np.float32)
    native = stub.Encode(cknet_pb2.EncodeRequest(frames=cknet_pb2.Frames(tensor=to_tensor(frames))))
    np.testing.assert_allclose(np.array(a["latent"]), from_tensor(native.latent), rtol=0, atol=1e-6)
    assert a["request_id"] == "oip-encode"

    controls = np.array(a["controls"], dtype=np.float32)
    z0 = np.array(a["latent"], dtype=np.float32)[0]
    predicted = stub.Predict(
        cknet_pb2.PredictRequest(
            latent=to_tensor(z0), horizon=controls.shape[1], controls=to_tensor(controls), readouts=True
        )
    )
    np.testing.assert_allclose(np.array(a["latents"]), from_tensor(predicted.latents), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.array(a["readout"]), from_tensor(predicted.readouts), rtol=0, atol=1e-6)


def test_a_bad_input_is_invalid_argument_naming_the_field(triton_answers):
    refused = triton_answers["refused"]
    assert refused is not None, "a frame of the wrong size was accepted"
    assert refused["status"] == "StatusCode.INVALID_ARGUMENT", refused
    assert "frames" in refused["message"], refused
