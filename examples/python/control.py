"""Steer Gymnasium's MountainCarContinuous-v0 from its pixels through a running `cknet serve`.

Each step: render the frame, preprocess it exactly as the daemon would (cknet.Preprocess, bit for bit),
stack the last c frames, and ask the daemon to Plan; apply the first control. The plan's controls,
shifted by one step, go back as the next call's warm start.

    pip install ./python "gymnasium[classic-control]"
    python examples/python/control.py 127.0.0.1:50051 --episodes 5

The last line printed is a JSON summary like `cknet control`'s.
"""

import argparse
import json
import time

import gymnasium as gym
import grpc
import numpy as np

from cknet import Preprocess, from_tensor, to_tensor
from cknet.v1 import cknet_pb2, cknet_pb2_grpc


def preprocess_of(info) -> Preprocess:
    p = info.preprocessing
    return Preprocess(p.threshold, p.crop_top, p.crop_bottom, p.crop_left, p.crop_right, p.height, p.width)


def run_episode(stub, pre, stack, seed, max_steps, horizon):
    env = gym.make("MountainCarContinuous-v0", render_mode="rgb_array")
    env.reset(seed=seed)
    frames, warm, times = [], None, []
    for step in range(max_steps):
        plane = pre.apply(env.render())
        frames = (frames or [plane] * stack)[1:] + [plane]
        request = cknet_pb2.PlanRequest(
            frames=cknet_pb2.Frames(tensor=to_tensor(np.stack(frames)[None])),
            goal=cknet_pb2.Goal(cost="mountaincar-energy"),
            horizon=horizon,
            method=cknet_pb2.PLAN_METHOD_CEM,
            seed=step,
        )
        if warm is not None:
            request.warm_start.CopyFrom(to_tensor(warm))
        started = time.perf_counter()
        reply = stub.Plan(request, timeout=10)
        times.append((time.perf_counter() - started) * 1e3)
        controls = from_tensor(reply.controls)
        warm = np.concatenate([controls[1:], controls[-1:]])
        _, _, terminated, truncated, _ = env.step(controls[0].astype(np.float32))
        if terminated:
            return True, step + 1, times
        if truncated:
            break
    return False, step + 1, times


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("address", nargs="?", default="127.0.0.1:50051")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=999)
    parser.add_argument("--horizon", type=int, default=30)
    args = parser.parse_args()
    with grpc.insecure_channel(args.address) as channel:
        stub = cknet_pb2_grpc.CknetStub(channel)
        info = stub.GetModelInfo(cknet_pb2.GetModelInfoRequest(), timeout=10)
        assert info.env == "mountaincar", f"the daemon serves a {info.env or 'unknown'} model"
        pre, stack = preprocess_of(info), info.input_shape[0]
        results = []
        for i in range(args.episodes):
            ok, steps, times = run_episode(stub, pre, stack, args.seed + i, args.max_steps, args.horizon)
            print(f"episode {i}: {'success' if ok else 'failure'} after {steps} steps, "
                  f"Plan call p50 {np.median(times):.2f} ms")
            results.append((ok, steps, times))
    all_times = np.concatenate([r[2] for r in results])
    successes = sum(r[0] for r in results)
    print(json.dumps({
        "env": "mountaincar", "planner": "cem", "plant": "gymnasium MountainCarContinuous-v0",
        "episodes": len(results), "successes": successes, "success_rate": successes / len(results),
        "mean_steps": float(np.mean([r[1] for r in results])),
        "step_ms_p50": float(np.percentile(all_times, 50)), "step_ms_p95": float(np.percentile(all_times, 95)),
    }))
    return 0 if successes == len(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
