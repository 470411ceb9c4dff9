"""Nonlinear test systems, each written twice: torch (batched) and numpy (one state).

The numpy versions feed filterpy, the independent reference. They are
written separately on purpose, so a slip in one does not hide in the other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

import torchclf as tc


@dataclass
class ReferenceSystem:
    system: tc.System
    f_np: Callable  # (x [n], u [m], k) -> [n]
    h_np: Callable  # (x [n], k) -> [p]
    inputs: Callable  # (rng, steps, batch) -> [batch, steps, m]


def tunnel() -> ReferenceSystem:
    def f_np(x, u, k):
        return np.array([x[0] + np.sin(x[1] + u[0]), x[1] + u[0]])

    def h_np(x, k):
        return np.array([17.0 - abs(x[0])])

    return ReferenceSystem(tc.systems.tunnel(), f_np, h_np,
                           lambda rng, steps, batch: rng.uniform(-0.2, 0.2, (batch, steps, 1)))


def pendulum(dt: float = 0.1) -> ReferenceSystem:
    """Damped pendulum, angle measured through its sine."""
    def f(x, u, k):
        theta, omega = x[..., 0], x[..., 1]
        return torch.stack([theta + dt * omega,
                            omega + dt * (-9.81 * torch.sin(theta) - 0.2 * omega + u[..., 0])], dim=-1)

    def h(x, k):
        return torch.sin(x[..., :1]) + 0.1 * x[..., 1:2] ** 2

    def f_np(x, u, k):
        return np.array([x[0] + dt * x[1], x[1] + dt * (-9.81 * np.sin(x[0]) - 0.2 * x[1] + u[0])])

    def h_np(x, k):
        return np.array([np.sin(x[0]) + 0.1 * x[1] ** 2])

    system = tc.System(dynamics=f, measure=h, process_noise=np.diag([1e-3, 1e-2]), measurement_noise=0.05,
                       input_lower=[-2.0], input_upper=[2.0],
                       cost=tc.QuadraticCost(np.eye(2), 0.1), initial_mean=torch.tensor([0.8, 0.0], dtype=torch.float64),
                       initial_cov=np.diag([0.05, 0.1]), name="pendulum")
    return ReferenceSystem(system, f_np, h_np, lambda rng, steps, batch: rng.uniform(-1, 1, (batch, steps, 1)))


def unicycle() -> ReferenceSystem:
    """Unicycle with a time-variant turn bias, range and bearing to a landmark at the origin."""
    def f(x, u, k):
        heading = x[..., 2] + u[..., 1] + 0.05 * np.sin(0.3 * k)
        speed = u[..., 0]
        return torch.stack([x[..., 0] + speed * torch.cos(heading),
                            x[..., 1] + speed * torch.sin(heading), heading], dim=-1)

    def h(x, k):
        return torch.stack([torch.sqrt(x[..., 0] ** 2 + x[..., 1] ** 2),
                            torch.atan2(x[..., 1], x[..., 0])], dim=-1)

    def f_np(x, u, k):
        heading = x[2] + u[1] + 0.05 * np.sin(0.3 * k)
        return np.array([x[0] + u[0] * np.cos(heading), x[1] + u[0] * np.sin(heading), heading])

    def h_np(x, k):
        return np.array([np.hypot(x[0], x[1]), np.arctan2(x[1], x[0])])

    system = tc.System(dynamics=f, measure=h, process_noise=np.diag([0.02, 0.02, 0.001]),
                       measurement_noise=np.diag([0.1, 0.002]), input_lower=[0.0, -0.3], input_upper=[1.0, 0.3],
                       cost=tc.QuadraticCost(np.eye(3), np.eye(2)), initial_mean=torch.tensor([10.0, 5.0, 0.3], dtype=torch.float64),
                       initial_cov=np.diag([0.2, 0.2, 0.01]), name="unicycle")

    def inputs(rng, steps, batch):
        return np.stack([rng.uniform(0.2, 0.6, (batch, steps)), rng.uniform(-0.1, 0.1, (batch, steps))], -1)

    return ReferenceSystem(system, f_np, h_np, inputs)


ALL = {"tunnel": tunnel, "pendulum": pendulum, "unicycle": unicycle}
