"""cknet from Python: numpy <-> wire tensors, the gRPC stubs, channels that balance over replicas and
retry, a Control session that survives losing its daemon, the frame preprocessing and a numpy
reference of the network (encode, rollout, decode) read straight from a checkpoint file.

The file formats are documented in docs/FORMAT.md of the repository; this package follows it.
"""

from .tensors import from_tensor, to_tensor
from .preprocess import Preprocess
from .model import Checkpoint
from .channel import ControlSession, channel, retry_delay, service_config

__all__ = ["Checkpoint", "ControlSession", "Preprocess", "channel", "from_tensor", "retry_delay", "service_config", "to_tensor"]
