"""Helpers shared by several test modules: a linear-Gaussian system, belief batches, the configs folder."""

from pathlib import Path

import numpy as np
import torch

import torchclf as tc

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TUNNEL = CONFIGS / "tunnel.toml"
"""The paper's scenario file, the base of the sweep tests."""

A = np.array([[1.0, 0.2], [-0.1, 0.95]])
B = np.array([[0.0], [0.2]])
H = np.array([[1.0, 0.3]])
Q, R, QN = np.diag([1.0, 0.5]), np.array([[0.3]]), np.diag([2.0, 1.0])


def linear_system():
    At, Bt, Ht = (torch.as_tensor(M) for M in (A, B, H))
    return tc.System(dynamics=lambda x, u, k: x @ At.T + u @ Bt.T, measure=lambda x, k: x @ Ht.T,
                     process_noise=np.diag([0.01, 0.02]), measurement_noise=0.1,
                     input_lower=[-50.0], input_upper=[50.0], cost=tc.QuadraticCost(Q, R, terminal_weight=QN),
                     initial_mean=[1.0, -0.5], initial_cov=np.diag([0.2, 0.1]))


def beliefs(system, means, scale=1.0):
    means = torch.as_tensor(means, dtype=torch.float64)
    return tc.Gaussian(means, scale * system.initial_cov.expand(means.shape[0], -1, -1))
