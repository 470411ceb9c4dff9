"""Jacobians by autograd and the LQR gains that the LQG planner and ApproxCLF's initial solution share."""

from __future__ import annotations

import torch
from torch import Tensor

from ..models.system import System


def jacobians(function, *inputs: Tensor) -> list[Tensor]:
    """Jacobians of a batched ``function(*inputs) -> [B, d]`` w.r.t. each input [B, n_i].

    The batch elements are independent, so the gradient of ``output[:, i].sum()``
    gives row i of every element's Jacobian: d backward passes, no loop over B.

    Returns: one [B, d, n_i] tensor per input.
    """
    with torch.enable_grad():
        leaves = [x.detach().requires_grad_(True) for x in inputs]
        output = function(*leaves)
        rows = [torch.autograd.grad(output[..., i].sum(), leaves, retain_graph=True, allow_unused=True)
                for i in range(output.shape[-1])]
    return [torch.stack([torch.zeros_like(leaf) if row[j] is None else row[j] for row in rows], dim=-2)
            for j, leaf in enumerate(leaves)]


def jacobians_of_steps(outputs: Tensor, *inputs: list[Tensor]) -> list[Tensor]:
    """Jacobians of per-step outputs [B, N, d] w.r.t. per-step inputs: each of ``inputs`` is a list of N leaves
    [B, n_i], the output of step j depending only on the j-th leaf of each list -> one [B, N, d, n_i] tensor per
    list. d backward passes in all, for every step at once (``jacobians`` step by step takes d per step)."""
    leaves = [leaf for steps in inputs for leaf in steps]
    rows = [torch.autograd.grad(outputs[..., i].sum(), leaves, retain_graph=True, allow_unused=True)
            for i in range(outputs.shape[-1])]
    result, start = [], 0
    for steps in inputs:
        per_step = [torch.stack([torch.zeros_like(leaf) if row[start + j] is None else row[start + j] for row in rows],
                                dim=-2) for j, leaf in enumerate(steps)]
        result.append(torch.stack(per_step, dim=1))
        start += len(steps)
    return result


def linearize_dynamics(system: System, x: Tensor, u: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """f(x, u, k) ~ f0 + A (x' - x) + B (u' - u). x: [B, n], u: [B, m] -> f0 [B, n], A [B, n, n], B [B, n, m]."""
    A, B = jacobians(lambda x_, u_: system.dynamics(x_, u_, k), x, u)
    with torch.no_grad():
        f0 = system.dynamics(x, u, k)
    return f0, A, B


def linearize_measurement(system: System, x: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """h(x', k) ~ h0 + H (x' - x). x: [B, n] -> h0 [B, p], H [B, p, n]."""
    (H,) = jacobians(lambda x_: system.measure(x_, k), x)
    with torch.no_grad():
        h0 = system.measure(x, k)
    return h0, H


def riccati_gains(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, QN: Tensor) -> Tensor:
    """Finite-horizon LQR gains for x_{k+1} = A_k x + B_k u, cost sum x'Qx + u'Ru + x_N'Q_N x_N.

    A: [B, N, n, n], B: [B, N, n, m] -> K: [B, N, m, n] with u_k = -K_k x_k, and the
    cost-to-go matrix P_0 [B, n, n] (V_0 = x_0' P_0 x_0 for the noise-free problem).
    """
    horizon = A.shape[1]
    P = QN.expand(A.shape[0], *QN.shape)
    gains = []
    for k in reversed(range(horizon)):  # a loop over time, not over batch elements
        Ak, Bk = A[:, k], B[:, k]
        BtP = Bk.mT @ P
        K = torch.linalg.solve(R + BtP @ Bk, BtP @ Ak)
        P = Q + Ak.mT @ P @ (Ak - Bk @ K)
        P = 0.5 * (P + P.mT)
        gains.append(K)
    return torch.stack(gains[::-1], dim=1), P


def dare_gain(A: Tensor, B: Tensor, Q: Tensor, R: Tensor, tolerance: float = 1e-13,
              max_iterations: int = 60) -> tuple[Tensor, Tensor, Tensor]:
    """Infinite-horizon LQR gain from the discrete algebraic Riccati equation.

    Structure-preserving doubling (Chu, Fan & Lin, 2005): quadratic
    convergence, so a few tens of batched iterations instead of thousands of
    Riccati steps. A: [B, n, n], B: [B, n, m] -> K [B, m, n], the solution
    P [B, n, n] and converged [B] (False where it did not settle, e.g. an
    unstabilisable linearisation).
    """
    n = A.shape[-1]
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    G = B @ torch.linalg.solve(R, B.mT)
    H = Q.expand_as(A).clone()
    Ak = A
    converged = torch.zeros(A.shape[0], dtype=torch.bool, device=A.device)
    for _ in range(max_iterations):
        W = eye + G @ H
        W_inv_A = torch.linalg.solve(W, Ak)
        H_next = H + Ak.mT @ H @ W_inv_A
        G = G + Ak @ torch.linalg.solve(W, G) @ Ak.mT
        Ak = Ak @ W_inv_A
        change = (H_next - H).abs().amax((-2, -1)) / H_next.abs().amax((-2, -1)).clamp_min(1.0)
        H = 0.5 * (H_next + H_next.mT)
        converged = change <= tolerance
        if bool(converged.all()) or not bool(torch.isfinite(H).all()):
            break
    BtP = B.mT @ H
    gain = torch.linalg.solve(R + BtP @ B, BtP @ A)
    return gain, H, converged & torch.isfinite(H).flatten(-2).all(-1)
