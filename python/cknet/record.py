"""Record episodes in the layout `cknet import` reads: from any Gymnasium env, or from your own loop.

From a Gymnasium env with ``render_mode="rgb_array"`` and a Box action space, driven by an exploring
controller (smooth noise plus pushes held at the bounds)::

    python -m cknet.record --env Pendulum-v1 --episodes 200 --out recordings/pendulum
    cknet import --from recordings/pendulum --out data/pendulum --size 64x64

From your own loop (a real camera, a real actuator), one call per step::

    from cknet.record import Recorder
    rec = Recorder("recordings/arm", name="arm", dt=0.05, controls=[("torque", -1.0, 1.0)])
    for episode in range(20):
        rec.begin()
        for t in range(200):
            frame = camera.read()            # H x W x 3 (or H x W) uint8
            u = my_controller(frame)
            rec.step(frame, u, state=None)   # the control applied after this frame
            actuator.apply(u)
        rec.end(frame=camera.read())         # the last frame, which no control follows
    rec.close()                              # writes meta.json

Layout written (docs/FORMAT.md, "Import layout"): ``OUT/meta.json``, and per episode
``OUT/episode-00000/000000.png ...``, ``controls.csv`` (one row per transition) and, when states are
given, ``states.csv`` (one row per frame). Files are written to a temporary name and renamed, and an
episode's folder appears only once the episode has ended, so an interrupted recording leaves only
whole episodes.
"""

import argparse
import json
import os
import shutil
import struct
import sys
import time
import zlib

import numpy as np

__all__ = ["Recorder", "ExploringController", "record_gym", "write_png"]


def write_png(path, image, level=1):
    """Writes an H x W x 3 or H x W uint8 array as a PNG (zlib from the standard library), atomically."""
    a = np.ascontiguousarray(image)
    if a.dtype != np.uint8:
        raise ValueError(f"{path}: frames are uint8, got {a.dtype}")
    if a.ndim == 2:
        color = 0
    elif a.ndim == 3 and a.shape[2] == 3:
        color = 2
    elif a.ndim == 3 and a.shape[2] == 4:
        a, color = np.ascontiguousarray(a[:, :, :3]), 2
    else:
        raise ValueError(f"{path}: a frame is H x W or H x W x 3, got shape {a.shape}")
    h, w = a.shape[:2]
    rows = a.reshape(h, -1)
    raw = np.empty((h, rows.shape[1] + 1), np.uint8)
    raw[:, 0] = 0  # filter type None for every row
    raw[:, 1:] = rows

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, color, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw.tobytes(), level)) + chunk(b"IEND", b"")
    _atomic_write(path, png)


def _atomic_write(path, data):
    tmp = f"{path}.tmp.{os.getpid()}"
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode) as f:
        f.write(data)
    os.replace(tmp, path)


class Recorder:
    """Writes episodes in cknet's import layout, one :meth:`step` call per control step.

    ``controls`` is a list of ``(name, low, high)``: the names head ``controls.csv`` and the bounds go
    to ``meta.json``, where ``cknet import`` checks every control against them. ``state_names`` name
    the columns of the optional states (what read-outs are fitted on).
    """

    def __init__(self, out, name, dt, controls, state_names=None, controller=None):
        if not controls:
            raise ValueError("controls: at least one (name, low, high)")
        if not (dt > 0):
            raise ValueError(f"dt: {dt} must be positive")
        self.out = os.fspath(out)
        self.name, self.dt = name, float(dt)
        self.controls = [(str(n), float(lo), float(hi)) for n, lo, hi in controls]
        self.state_names = list(state_names) if state_names else None
        self.controller = controller
        os.makedirs(self.out, exist_ok=True)
        existing = [d for d in os.listdir(self.out) if d.startswith("episode-")]
        self.episodes = len(existing)
        self._dir = None

    def begin(self):
        """Starts an episode (in a hidden folder until :meth:`end`)."""
        if self._dir is not None:
            raise RuntimeError("an episode is already open; call end() first")
        self._final = os.path.join(self.out, f"episode-{self.episodes:05d}")
        self._dir = os.path.join(self.out, f".episode-{self.episodes:05d}.partial")
        shutil.rmtree(self._dir, ignore_errors=True)
        os.makedirs(self._dir)
        self._frames, self._controls, self._states, self._size = 0, [], [], None

    def _frame(self, frame, state):
        a = np.asarray(frame)
        if self._size is None:
            self._size = a.shape
        elif a.shape != self._size:
            raise ValueError(f"frame {self._frames}: shape {a.shape}, the episode's frames are {self._size}")
        if (state is None) != (self.state_names is None):
            raise ValueError(f"frame {self._frames}: state must be given exactly when state_names are")
        if state is not None:
            s = np.asarray(state, np.float64).reshape(-1)
            if len(s) != len(self.state_names):
                raise ValueError(f"frame {self._frames}: {len(s)} state values, {len(self.state_names)} names")
            if not np.all(np.isfinite(s)):
                raise ValueError(f"frame {self._frames}: state {s} is not finite")
            self._states.append(s)
        write_png(os.path.join(self._dir, f"{self._frames:06d}.png"), a)
        self._frames += 1

    def step(self, frame, control, state=None):
        """Records a frame and the control applied after it (and the state at the frame)."""
        if self._dir is None:
            raise RuntimeError("call begin() before step()")
        u = np.asarray(control, np.float64).reshape(-1)
        if len(u) != len(self.controls):
            raise ValueError(f"step {self._frames}: {len(u)} control values, {len(self.controls)} controls")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"step {self._frames}: control {u} is not finite")
        for (name, lo, hi), v in zip(self.controls, u):
            if not lo <= v <= hi:
                raise ValueError(f"step {self._frames}: {name} = {v} is outside [{lo}, {hi}]")
        self._frame(frame, state)
        self._controls.append(u)

    def end(self, frame=None, state=None):
        """Ends the episode with its last frame (which no control follows); without one, the last
        step's control is dropped, since it leads to no recorded frame."""
        if self._dir is None:
            raise RuntimeError("no episode is open")
        if frame is not None:
            self._frame(frame, state)
        else:
            self._controls = self._controls[: max(self._frames - 1, 0)]
        if self._frames < 2:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None
            raise ValueError("an episode needs at least two frames")
        header = ",".join(n for n, _, _ in self.controls)
        _atomic_write(os.path.join(self._dir, "controls.csv"), _csv(header, self._controls))
        if self.state_names is not None:
            _atomic_write(os.path.join(self._dir, "states.csv"), _csv(",".join(self.state_names), self._states))
        os.replace(self._dir, self._final)
        self._dir = None
        self.episodes += 1
        self._write_meta()

    def _write_meta(self):
        meta = {
            "name": self.name,
            "dt": self.dt,
            "controls": [{"name": n, "low": lo, "high": hi} for n, lo, hi in self.controls],
        }
        if self.controller:
            meta["controller"] = self.controller
        _atomic_write(os.path.join(self.out, "meta.json"), json.dumps(meta, indent=2) + "\n")

    def close(self):
        """Writes meta.json (also written after every episode) and drops an episode left open."""
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None
        self._write_meta()


def _csv(header, rows):
    lines = [header] + [",".join(repr(float(v)) for v in row) for row in rows]
    return "\n".join(lines) + "\n"


class ExploringController:
    """Smooth exploration within box bounds: an Ornstein-Uhlenbeck walk, and with some share of the
    steps a push held at a bound for a while (as ``cknet collect --hold-share`` does), so that the
    control's effect is visible over a window."""

    def __init__(self, low, high, rng, hold_share=0.3, hold_steps=(4, 20), theta=0.15, sigma=0.3):
        self.low, self.high = np.asarray(low, np.float64), np.asarray(high, np.float64)
        self.rng, self.hold_share, self.hold_steps = rng, hold_share, hold_steps
        self.theta, self.sigma = theta, sigma
        self.reset()

    def reset(self):
        self.x = np.zeros_like(self.low)  # the walk, in units of the half range
        self.hold, self.held = 0, None

    def __call__(self):
        mid, half = (self.high + self.low) / 2, (self.high - self.low) / 2
        self.x += -self.theta * self.x + self.sigma * self.rng.standard_normal(self.x.shape)
        self.x = np.clip(self.x, -1, 1)
        if self.hold == 0 and self.hold_share > 0:
            mean = sum(self.hold_steps) / 2
            if self.rng.random() < self.hold_share / (mean * (1 - self.hold_share)):
                self.hold = int(self.rng.integers(self.hold_steps[0], self.hold_steps[1] + 1))
                self.held = np.where(self.rng.random(self.x.shape) < 0.5, self.low, self.high)
        if self.hold > 0:
            self.hold -= 1
            return self.held.copy()
        return mid + half * self.x


# Names of the observation and action columns of some Gymnasium envs (states.csv's and
# controls.csv's headers); other envs get obs0, obs1, ... and u (or u0, u1, ...).
STATE_NAMES = {
    "Pendulum-v1": ["cos_theta", "sin_theta", "theta_dot"],
    "MountainCarContinuous-v0": ["position", "velocity"],
}
CONTROL_NAMES = {
    "Pendulum-v1": ["torque"],
    "MountainCarContinuous-v0": ["force"],
}


def record_gym(env_id, episodes, out, seed=0, max_steps=None, hold_share=0.3, hold_steps=(4, 20),
               name=None, progress=True):
    """Records ``episodes`` episodes of a Gymnasium env under :class:`ExploringController`; the states
    are the env's observations. Returns the Recorder."""
    import gymnasium as gym

    env = gym.make(env_id, render_mode="rgb_array")
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise SystemExit(f"{env_id}: the action space is {space}, not a Box (continuous controls)")
    obs_dim = int(np.prod(env.observation_space.shape))
    state_names = STATE_NAMES.get(env_id) or [f"obs{i}" for i in range(obs_dim)]
    fps = env.metadata.get("render_fps") or 30
    dt = getattr(env.unwrapped, "dt", None) or 1.0 / fps
    low, high = space.low.reshape(-1), space.high.reshape(-1)
    names = CONTROL_NAMES.get(env_id) or ([f"u{i}" for i in range(len(low))] if len(low) > 1 else ["u"])
    controls = [(n, float(lo), float(hi)) for n, lo, hi in zip(names, low, high)]
    explorer = ExploringController(low, high, np.random.default_rng(seed), hold_share, hold_steps)
    rec = Recorder(out, name or env_id.split("-")[0].lower(), dt, controls, state_names,
                   controller=f"exploring: Ornstein-Uhlenbeck noise, {hold_share:.0%} of steps held at a bound "
                              f"for {hold_steps[0]}-{hold_steps[1]} steps (cknet.record)")
    started = time.time()
    first = rec.episodes
    for k in range(first, episodes):
        obs, _ = env.reset(seed=seed + k)
        # Each episode's noise has its own seed, so a resumed recording writes what an
        # uninterrupted one would.
        explorer.rng = np.random.default_rng([seed, k])
        explorer.reset()
        rec.begin()
        steps = max_steps or env.spec.max_episode_steps or 200
        for _ in range(steps):
            u = explorer().astype(space.dtype).reshape(space.shape)
            rec.step(env.render(), u.reshape(-1), obs)
            obs, _, terminated, truncated, _ = env.step(u)
            if terminated or truncated:
                break
        rec.end(env.render(), obs)
        if progress:
            done = k + 1 - first
            rate = done / max(time.time() - started, 1e-9)
            print(f"\r{env_id}: episode {k + 1}/{episodes} ({rate:.2f} episodes/s)", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    rec.close()
    env.close()
    return rec


def main(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m cknet.record",
        description="Record episodes of a Gymnasium env (rgb_array render, Box actions) in cknet's import "
                    "layout, driven by an exploring controller. Resumable: episodes already in OUT are kept "
                    "and recording goes on from the next.")
    p.add_argument("--env", required=True, help="Gymnasium env id, e.g. Pendulum-v1")
    p.add_argument("--episodes", type=int, required=True, help="episodes in OUT when done")
    p.add_argument("--out", required=True, help="folder to write (created)")
    p.add_argument("--seed", type=int, default=0, help="episode k resets with seed + k (default 0)")
    p.add_argument("--max-steps", type=int, help="steps per episode (default: the env's limit)")
    p.add_argument("--hold-share", type=float, default=0.3, help="share of steps held at a bound (default 0.3)")
    p.add_argument("--hold-steps", type=int, nargs=2, default=(4, 20), metavar=("MIN", "MAX"),
                   help="length range of a held push (default 4 20)")
    p.add_argument("--name", help="the system's name (default: the env id's first part, lower case)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    a = p.parse_args(argv)
    rec = record_gym(a.env, a.episodes, a.out, a.seed, a.max_steps, a.hold_share, tuple(a.hold_steps), a.name,
                     not a.quiet)
    print(f"{a.out}: {rec.episodes} episodes of {a.env}; next: cknet import --from {a.out} --out DATASET")


if __name__ == "__main__":
    main()
