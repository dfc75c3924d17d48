"""numpy arrays <-> cknet.v1.Tensor (packed little-endian data)."""

import numpy as np

from .v1 import cknet_pb2


def to_tensor(array) -> "cknet_pb2.Tensor":
    """An f32 tensor, or a u8 tensor for uint8 arrays (pixels 0..255, read as [0, 1])."""
    a = np.asarray(array)
    if a.dtype == np.uint8:
        return cknet_pb2.Tensor(shape=list(a.shape), dtype=cknet_pb2.DTYPE_U8, data=a.tobytes())
    a = np.ascontiguousarray(a, dtype="<f4")
    return cknet_pb2.Tensor(shape=list(a.shape), dtype=cknet_pb2.DTYPE_F32, data=a.tobytes())


def from_tensor(tensor) -> np.ndarray:
    """The tensor's values as a numpy array of its shape (f32; u8 tensors scaled to [0, 1], f16 widened)."""
    shape = tuple(tensor.shape)
    if tensor.dtype == cknet_pb2.DTYPE_U8:
        return np.frombuffer(tensor.data, dtype=np.uint8).reshape(shape).astype(np.float32) / 255.0
    if tensor.dtype == cknet_pb2.DTYPE_F16:
        return np.frombuffer(tensor.data, dtype="<f2").reshape(shape).astype(np.float32)
    if tensor.data:
        return np.frombuffer(tensor.data, dtype="<f4").reshape(shape).copy()
    return np.asarray(tensor.values, dtype=np.float32).reshape(shape)
