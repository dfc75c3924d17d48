"""cknet from Python: numpy <-> wire tensors, the gRPC stubs, the frame preprocessing and a numpy
reference of the network (encode, rollout, decode) read straight from a checkpoint file.

The file formats are documented in docs/FORMAT.md of the repository; this package follows it.
"""

from .tensors import from_tensor, to_tensor
from .preprocess import Preprocess
from .model import Checkpoint

__all__ = ["Checkpoint", "Preprocess", "from_tensor", "to_tensor"]
