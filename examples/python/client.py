"""A controller-side cknet client: model info, then a batch of candidate control sequences.

Needs the package in python/ (pip install ./python), which carries the generated stubs:
then: python examples/python/client.py 127.0.0.1:50051
"""

import struct
import sys

import grpc

from cknet.v1 import cknet_pb2, cknet_pb2_grpc


def f32_tensor(shape, values):
    """A packed little-endian f32 tensor."""
    return cknet_pb2.Tensor(shape=shape, dtype=cknet_pb2.DTYPE_F32, data=struct.pack(f"<{len(values)}f", *values))


def f32_values(tensor):
    if tensor.data:
        return list(struct.unpack(f"<{len(tensor.data) // 4}f", tensor.data))
    return list(tensor.values)


def main(address: str) -> int:
    with grpc.insecure_channel(address) as channel:
        stub = cknet_pb2_grpc.CknetStub(channel)
        info = stub.GetModelInfo(cknet_pb2.GetModelInfoRequest(), timeout=10)
        latent, controls = info.latent_dim, info.control_dim
        print(f"model {info.name}: env {info.env or '-'}, L={latent}, n={controls}, input {list(info.input_shape)}")

        # Sampling-based MPC: K candidate sequences from one latent state in one call.
        horizon, candidates = 30, 8
        z0 = [0.0] * latent
        sequences = [((k % 3) - 1.0) * 0.5 for k in range(candidates) for _ in range(horizon * controls)]
        request = cknet_pb2.PredictRequest(
            latent=f32_tensor([latent], z0),
            horizon=horizon,
            controls=f32_tensor([candidates, horizon, controls], sequences) if controls else None,
            frame_selection=cknet_pb2.FRAME_SELECTION_LAST,
        )
        reply = stub.Predict(request, timeout=10)
        shape = list(reply.latents.shape)
        assert shape == [candidates if controls else 1, horizon + 1, latent], shape
        values = f32_values(reply.latents)
        assert all(v == v for v in values), "NaN in the reply"
        print(f"predict: latents {shape}, frames at steps {list(reply.frame_steps)}, "
              f"frame tensor {list(reply.frames.tensor.shape)}")

        # A malformed request is refused with INVALID_ARGUMENT naming the field.
        try:
            stub.Predict(cknet_pb2.PredictRequest(latent=f32_tensor([latent], z0), horizon=0), timeout=10)
        except grpc.RpcError as err:
            assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, err.code()
            print(f"horizon 0 refused: {err.details()}")
        else:
            raise AssertionError("horizon 0 was accepted")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "127.0.0.1:50051"))
