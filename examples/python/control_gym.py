"""Steer any Gymnasium env from its pixels through a running `cknet serve`.

Each step renders the env's frame, preprocesses it as the daemon would (cknet.Preprocess, bit for bit;
`--raw` sends the raw RGB frames instead and lets the daemon do it), and asks the daemon for a control:
a `Plan` call with the last c frames (the previous plan goes back as the warm start), or with
`--stream` one `Control` stream per episode that gets only the newest frame. The task is the served
model's own (`cknet task`) unless `--target`/`--q` give one.

    pip install ./python "gymnasium[classic-control]"
    python examples/python/control_gym.py Pendulum-v1 --server 127.0.0.1:50051 --model pendulum
    python examples/python/control_gym.py MountainCarContinuous-v0 --server 127.0.0.1:50051 --model mountaincar

It prints a line per episode and, last, a JSON summary: episodes, successes (the env's rule:
MountainCar at the flag; Pendulum upright, |theta| < 0.3 rad, at each of the last 50 steps), mean
return and the control step's p50 / p95 in milliseconds (frame to control, the daemon's call included).
"""

import argparse
import json
import math
import queue
import time

import grpc
import gymnasium as gym
import numpy as np

from cknet import Preprocess, from_tensor, to_tensor
from cknet.v1 import cknet_pb2 as pb
from cknet.v1 import cknet_pb2_grpc

UPRIGHT_RAD, UPRIGHT_STEPS = 0.3, 50


def success(env_id, terminated, thetas):
    """The env's own rule of success."""
    if env_id.startswith("MountainCar"):
        return bool(terminated)
    if env_id.startswith("Pendulum"):
        return len(thetas) >= UPRIGHT_STEPS and all(abs(t) < UPRIGHT_RAD for t in thetas[-UPRIGHT_STEPS:])
    return False


def angle(env_id, env):
    if env_id.startswith("Pendulum"):
        th = env.unwrapped.state[0]
        return math.atan2(math.sin(th), math.cos(th))
    return None


def preprocess_of(info):
    p = info.preprocessing
    return Preprocess(p.threshold, p.crop_top, p.crop_bottom, p.crop_left, p.crop_right, p.height, p.width)


class Planner:
    """Plan calls, one per step, with the last c frames."""

    def __init__(self, stub, info, request, raw):
        self.stub, self.request, self.raw = stub, request, raw
        self.pre, self.stack = preprocess_of(info), info.input_shape[0]

    def reset(self):
        self.frames, self.warm, self.step = [], None, 0

    def act(self, frame):
        item = frame if self.raw else self.pre.apply(frame)
        self.frames = (self.frames or [item] * self.stack)[1:] + [item]
        req = pb.PlanRequest()
        req.CopyFrom(self.request)
        if self.raw:
            req.frames.CopyFrom(pb.Frames(rgb=to_tensor(np.stack(self.frames))))
        else:
            req.frames.CopyFrom(pb.Frames(tensor=to_tensor(np.stack(self.frames)[None])))
        if self.warm is not None:
            req.warm_start.CopyFrom(to_tensor(self.warm))
        req.seed = self.request.seed + self.step
        self.step += 1
        reply = self.stub.Plan(req, timeout=10)
        controls = from_tensor(reply.controls)
        self.warm = np.concatenate([controls[1:], controls[-1:]])
        return controls[0]


class Session:
    """One Control stream per episode: the task once, then the newest frame per step."""

    def __init__(self, stub, info, request, raw):
        self.stub, self.request, self.raw = stub, request, raw
        self.pre = preprocess_of(info)
        self.calls = None

    def reset(self):
        self.close()
        self.outbox = queue.Queue()
        self.outbox.put(pb.Observation(setup=self.request))
        self.calls = self.stub.Control(iter(self.outbox.get, None), timeout=600)

    def act(self, frame):
        if self.raw:
            msg = pb.Frames(rgb=to_tensor(frame[None]))
        else:
            msg = pb.Frames(tensor=to_tensor(self.pre.apply(frame)[None]))
        self.outbox.put(pb.Observation(frame=msg))
        return from_tensor(next(self.calls).control)

    def close(self):
        if self.calls is not None:
            self.outbox.put(None)
            self.calls.cancel()
            self.calls = None


class PendulumOnState:
    """The privileged baseline: Pendulum-v1 steered from its true state, not its pixels. Energy pumping
    (u = k (E* - E) theta_dot, which raises the energy toward the upright's) until the pole is near the
    top, then an LQR on the plant linearised at the top (its own equations and dt)."""

    G, M, L, DT, U_MAX = 10.0, 1.0, 1.0, 0.05, 2.0

    def __init__(self, env):
        self.env = env
        a = 3 * self.G / (2 * self.L)
        b = 3 / (self.M * self.L**2)
        # gymnasium's update: thdot' = thdot + (a sin th + b u) dt; th' = th + thdot' dt
        A = np.array([[1 + a * self.DT**2, self.DT], [a * self.DT, 1.0]])
        B = np.array([[b * self.DT**2], [b * self.DT]])
        Q, R = np.diag([1.0, 0.1]), np.array([[0.001]])
        P = Q.copy()
        for _ in range(2000):
            K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
            P = Q + A.T @ P @ (A - B @ K)
        self.K = K

    def reset(self):
        pass

    def act(self, frame):
        th, thdot = self.env.unwrapped.state
        th = math.atan2(math.sin(th), math.cos(th))
        if abs(th) < 0.6:
            return np.clip(-(self.K @ np.array([th, thdot])), -self.U_MAX, self.U_MAX)
        inertia = self.M * self.L**2 / 3
        energy = 0.5 * inertia * thdot**2 + self.M * self.G * self.L / 2 * (math.cos(th) - 1)
        return np.clip([-2.0 * energy * thdot if thdot != 0 else self.U_MAX], -self.U_MAX, self.U_MAX)


def run_episode(env_id, controller, seed, max_steps):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=seed)
    if isinstance(controller, PendulumOnState):
        controller.env = env
    controller.reset()
    space = env.action_space
    ret, times, thetas, terminated = 0.0, [], [], False
    for _ in range(max_steps or env.spec.max_episode_steps or 1000):
        frame = env.render()
        started = time.perf_counter()
        u = controller.act(frame)
        times.append((time.perf_counter() - started) * 1e3)
        u = np.clip(np.asarray(u, space.dtype).reshape(space.shape), space.low, space.high)
        _, reward, terminated, truncated, _ = env.step(u)
        ret += float(reward)
        th = angle(env_id, env)
        if th is not None:
            thetas.append(th)
        if terminated or truncated:
            break
    env.close()
    return success(env_id, terminated, thetas), len(times), ret, times


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env", help="Gymnasium env id with an rgb_array render and Box actions")
    parser.add_argument("--server", default="127.0.0.1:50051", help="the daemon's host:port")
    parser.add_argument("--model", default="", help="which served model (default: the daemon's default)")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0, help="episode i resets with seed + i")
    parser.add_argument("--max-steps", type=int, help="default: the env's limit")
    parser.add_argument("--stream", action="store_true", help="one Control stream per episode instead of Plan calls")
    parser.add_argument("--raw", action="store_true", help="send raw RGB frames; the daemon preprocesses them")
    parser.add_argument("--horizon", type=int, default=0, help="default: the task's")
    parser.add_argument("--method", choices=["lqr", "cem", "mpc"], help="default: the task's planner")
    parser.add_argument("--target", type=float, nargs="+", help="a goal of your own: target read-out")
    parser.add_argument("--q", type=float, nargs="+", help="weights on the read-out (with --target, or the task's)")
    parser.add_argument("--r", type=float, default=0.0, help="weight on u^2 (default: the task's)")
    parser.add_argument("--privileged", action="store_true",
                        help="Pendulum only: the baseline on the true state (energy pumping, then LQR); no daemon")
    args = parser.parse_args()
    if args.privileged:
        if not args.env.startswith("Pendulum"):
            parser.error("--privileged has a controller for Pendulum only")
        results = run_all(args, PendulumOnState(None))
        summarise(args, results, model="privileged-state", system="pendulum", transport="state")
        return

    request = pb.PlanRequest(model=args.model, horizon=args.horizon, q=args.q or [], r=args.r)
    if args.target:
        request.goal.CopyFrom(pb.Goal(target=args.target))
    if args.method:
        request.method = {"lqr": pb.PLAN_METHOD_LQR, "cem": pb.PLAN_METHOD_CEM, "mpc": pb.PLAN_METHOD_MPC}[args.method]
    with grpc.insecure_channel(args.server) as channel:
        stub = cknet_pb2_grpc.CknetStub(channel)
        info = stub.GetModelInfo(pb.GetModelInfoRequest(model=args.model), timeout=10)
        if not args.target and not info.HasField("default_task"):
            parser.error(f"model {info.model} has no default task; give --target and --q, or set one with `cknet task`")
        controller = (Session if args.stream else Planner)(stub, info, request, args.raw)
        results = run_all(args, controller)
        if args.stream:
            controller.close()
    summarise(args, results, model=info.model, system=info.system.name,
              transport="control-stream" if args.stream else "plan")


def run_all(args, controller):
    results = []
    for i in range(args.episodes):
        ok, steps, ret, times = run_episode(args.env, controller, args.seed + i, args.max_steps)
        print(f"episode {i}: {'success' if ok else 'failure'} after {steps} steps, return {ret:.1f}, "
              f"control step p50 {np.median(times):.2f} ms", flush=True)
        results.append((ok, steps, ret, times))
    return results


def summarise(args, results, model, system, transport):
    all_times = np.concatenate([r[3] for r in results])
    successes = sum(r[0] for r in results)
    print(json.dumps({
        "env": args.env, "model": model, "system": system, "transport": transport,
        "episodes": len(results), "successes": successes, "success_rate": successes / len(results),
        "mean_return": float(np.mean([r[2] for r in results])),
        "mean_steps": float(np.mean([r[1] for r in results])),
        "step_ms_p50": float(np.percentile(all_times, 50)), "step_ms_p95": float(np.percentile(all_times, 95)),
    }))


if __name__ == "__main__":
    main()
