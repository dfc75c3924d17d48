"""How wrong may a state estimate be before the true-state LQR stops balancing CartPole's hard starts?

`cknet control --true-state` regulates the simulator on its exact state; `--estimate` feeds the same
gains a model's read-out of the frames instead. This script asks the converse question with no model
at all: the same regulator (the plant linearised at upright by central differences, q = (1, 0.1, 10,
0.1), r = 0.1, u clamped to ±1) fed the true state with one defect, on hard starts drawn as `--start
'theta=0.15|-0.15,theta_dot=-0.3:0.3,x_dot=-0.3:0.3,x=-0.5:0.5'` draws them:

  gain   θ̇ read as g·θ̇: what a least-squares read-out does to a component it holds at R² ≈ g
  noise  Gaussian noise on every component, σ = k × the shipped model's read-out errors, white or
         AR(1) with correlation ρ from step to step

The physics are Gymnasium's CartPole-v1 equations with a continuous force, as src/env/cartpole.rs
steps them. Needs numpy only; a few seconds per row.

    python benches/estimate_tolerance.py [--episodes 200]
"""

import argparse

import numpy as np

GRAVITY, MASS_CART, MASS_POLE, LENGTH, FORCE_MAG, TAU = 9.8, 1.0, 0.1, 0.5, 10.0, 0.02
THETA_LIMIT, X_LIMIT = 12 * 2 * np.pi / 360, 2.4
# The shipped CartPole model's read-out errors on ordinary data (median absolute errors of x, ẋ, θ,
# θ̇, docs/NOTES.md "Long horizons") as Gaussian σ (median |e| = 0.674 σ).
READOUT_SIGMA = np.array([3.2e-3, 0.047, 6.5e-3, 0.085]) / 0.674


def step(s, u):
    x, x_dot, theta, theta_dot = s
    force = np.clip(u, -1.0, 1.0) * FORCE_MAG
    total, pml = MASS_POLE + MASS_CART, MASS_POLE * LENGTH
    cos, sin = np.cos(theta), np.sin(theta)
    temp = (force + pml * theta_dot * theta_dot * sin) / total
    theta_acc = (GRAVITY * sin - cos * temp) / (LENGTH * (4.0 / 3.0 - MASS_POLE * cos * cos / total))
    x_acc = temp - pml * theta_acc * cos / total
    return np.array([x + TAU * x_dot, x_dot + TAU * x_acc, theta + TAU * theta_dot, theta_dot + TAU * theta_acc])


def gains(q=(1, 0.1, 10, 0.1), r=0.1, delta=1e-4):
    a, b, zero = np.zeros((4, 4)), np.zeros((4, 1)), np.zeros(4)
    for j in range(4):
        e = np.eye(4)[j] * delta
        a[:, j] = (step(e, 0.0) - step(-e, 0.0)) / (2 * delta)
    b[:, 0] = (step(zero, delta) - step(zero, -delta)) / (2 * delta)
    q, r = np.diag(q).astype(float), np.array([[r]])
    p = q.copy()
    for _ in range(5000):  # the DARE by fixed-point iteration
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ k)
    return k[0]


def balanced(k, estimate, episodes, seed):
    """The share of hard starts kept up for 500 steps when the regulator sees estimate(s, rng)."""
    rng = np.random.default_rng(seed)
    starts = [np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), 0.15 * rng.choice([-1, 1]),
                        rng.uniform(-0.3, 0.3)]) for _ in range(episodes)]
    kept = 0
    for s in starts:
        est = estimate()
        for _ in range(500):
            s = step(s, -k @ est(s, rng))
            if abs(s[0]) > X_LIMIT or abs(s[2]) > THETA_LIMIT:
                break
        else:
            kept += 1
    return kept / episodes


def rate_gain(g):
    def make():
        return lambda s, rng: s * np.array([1, 1, 1, g])
    return make


def noisy(scale, rho):
    def make():
        e = np.zeros(4)

        def est(s, rng):
            nonlocal e
            e = rho * e + np.sqrt(1 - rho * rho) * rng.standard_normal(4) * READOUT_SIGMA * scale
            return s + e
        return est
    return make


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    k = gains()
    print(f"gains K = {np.round(k, 3).tolist()}, {a.episodes} hard starts, share balanced 500 steps")
    print("θ̇ read as g·θ̇:  " + "  ".join(f"g {g}: {balanced(k, rate_gain(g), a.episodes, a.seed):.2f}"
                                        for g in (1.0, 0.9, 0.8, 0.7, 0.6)))
    for rho in (0.0, 0.8):
        print(f"noise, ρ = {rho}:  " + "  ".join(
            f"{scale}×: {balanced(k, noisy(scale, rho), a.episodes, a.seed):.2f}" for scale in (1, 2, 3)))


if __name__ == "__main__":
    main()
