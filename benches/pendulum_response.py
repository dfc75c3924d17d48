"""A served Pendulum-v1 model's open-loop response to a held torque against the plant's own.

From `--starts` resets (seeds 0, 1, ...), two frames (one step of zero torque between them) start a
Predict with `readouts` under a held torque of -2, 0 and +2; the angle (atan2 of the `sin_theta` and
`cos_theta` read-outs) and `theta_dot` at steps 10 and 30 are compared with Gymnasium's simulation
of the same torques. Needs a daemon serving a model with those read-outs and `gymnasium[classic-control]`:

    cknet serve --model models/pendulum.safetensors &
    SDL_VIDEODRIVER=dummy python benches/pendulum_response.py --server 127.0.0.1:50051
"""

import argparse
import os
import sys

import grpc
import gymnasium as gym
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "python"))
sys.path.insert(0, os.path.join(HERE, "..", "examples", "python"))

from cknet import from_tensor, to_tensor  # noqa: E402
from cknet.v1 import cknet_pb2 as pb  # noqa: E402
from cknet.v1 import cknet_pb2_grpc  # noqa: E402
from control_gym import preprocess_of  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--server", default="127.0.0.1:50051")
    parser.add_argument("--model", default="")
    parser.add_argument("--starts", type=int, default=30)
    args = parser.parse_args()
    stub = cknet_pb2_grpc.CknetStub(grpc.insecure_channel(args.server))
    info = stub.GetModelInfo(pb.GetModelInfoRequest(model=args.model))
    names = list(info.readout.names)
    cos_i, sin_i, vel_i = (names.index(n) for n in ("cos_theta", "sin_theta", "theta_dot"))
    pre = preprocess_of(info)
    horizon = 30
    for u in (0.0, 2.0, -2.0):
        errors = {10: [], 30: []}
        for seed in range(args.starts):
            env = gym.make("Pendulum-v1", render_mode="rgb_array")
            env.reset(seed=seed)
            first = pre.apply(env.render())
            env.step(np.array([0.0], np.float32))
            second = pre.apply(env.render())
            req = pb.PredictRequest(model=args.model, horizon=horizon, readouts=True)
            req.frames.CopyFrom(pb.Frames(tensor=to_tensor(np.stack([first, second])[None])))
            req.controls.CopyFrom(to_tensor(np.full((horizon, 1), u, np.float32)))
            y = from_tensor(stub.Predict(req).readouts)[0]
            truth = []
            for _ in range(horizon):
                env.step(np.array([u], np.float32))
                truth.append(tuple(env.unwrapped.state))
            env.close()
            for k in errors:
                theta = np.arctan2(y[k, sin_i], y[k, cos_i])
                d_theta = (theta - truth[k - 1][0] + np.pi) % (2 * np.pi) - np.pi
                errors[k].append((abs(d_theta), abs(y[k, vel_i] - truth[k - 1][1])))
        for k, e in errors.items():
            e = np.array(e)
            print(f"torque {u:+.0f}, step {k}: median |theta error| {np.median(e[:, 0]):.2f} rad, "
                  f"median |theta_dot error| {np.median(e[:, 1]):.2f} rad/s ({args.starts} starts)")


if __name__ == "__main__":
    main()
