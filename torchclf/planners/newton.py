"""ApproxCLF's second-order optimizer: projected Newton steps with a predictor-corrector along gamma.

The tree controls are few (T*m = 8 at N = 8, L = 1), so a full Hessian per
candidate is affordable. It comes from central differences of the exact
(autograd) gradient: the 2*T*m perturbed copies of every candidate ride along
as one more batch dimension, so one batched forward + backward pass of the
kernel gives the cost, the gradient and the Hessian of every candidate at
once (eager PyTorch at this size is bound by the number of ops, not their
width). With the gamma-perturbed copies it also gives d(gradient)/d(gamma).

One Newton iteration, for all candidates at once:

1. the free variables: those not held at a bound by their gradient
   (Bertsekas' projected Newton, with an exact active set at the bounds);
2. the direction d = -|H_FF|^-1 g_F on them (|H| takes the absolute value of
   each eigenvalue and floors the small ones, so an indefinite Hessian still
   gives a descent direction; the held variables do not move);
3. a batched backtracking line search on the projected path
   u(alpha) = P(u + alpha d), alpha in ``LINE_SEARCH``, one forward pass,
   with the Armijo test.

Between gammas the tangent of the solution path, du/dgamma = -H^-1 dg/dgamma
(on the free variables), predicts the next solution; the prediction is kept
only where it lowers the next gamma's cost, and Newton corrects it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor

LINE_SEARCH = (1.0, 0.5, 0.25, 0.1, 0.025)
"""Step lengths tried along the projected Newton path, in one batched forward pass."""

EIGENVALUE_FLOOR = 1e-8
"""Eigenvalues of |H| below this times the largest are raised to it (a Levenberg-Marquardt-like floor)."""


@dataclass(frozen=True, eq=False)
class SecondOrder:
    """What one stencil evaluation returns for R candidates."""

    cost: Tensor
    """[R] expected cost at the controls."""
    grad: Tensor
    """[R, T, m] its exact gradient."""
    hess: Tensor
    """[R, D, D] Hessian, D = T*m (central differences of the gradient, symmetrized)."""
    ok: Tensor
    """[R] bool: every copy of the candidate evaluated to finite numbers."""
    grad_gamma: Tensor | None = None
    """[R, T, m] d(gradient)/d(gamma), if asked for."""


def stencil(controls: Tensor, step: float) -> Tensor:
    """The controls [R, T, m] and their 2*D perturbations +-step along each coordinate -> [R, 1 + 2D, T, m]."""
    R, T, m = controls.shape
    eye = step * torch.eye(T * m, dtype=controls.dtype, device=controls.device).view(T * m, T, m)
    offsets = torch.cat([torch.zeros_like(eye[:1]), eye, -eye])
    return controls.unsqueeze(1) + offsets


def hessian_from_stencil(grads: Tensor, step: float) -> Tensor:
    """Gradients at the stencil points [R, 1 + 2D, T, m] -> symmetric Hessian [R, D, D]."""
    R, S, T, m = grads.shape
    D = T * m
    plus, minus = grads[:, 1:D + 1].reshape(R, D, D), grads[:, D + 1:2 * D + 1].reshape(R, D, D)
    hess = (plus - minus) / (2.0 * step)  # row j: d(grad)/d(u_j)
    return 0.5 * (hess + hess.mT)


def free_variables(controls: Tensor, grad: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """[R, T, m] bool: False where a variable sits at a bound and its gradient pushes it outward."""
    at_lower = (controls <= lower) & (grad > 0)
    at_upper = (controls >= upper) & (grad < 0)
    return ~(at_lower | at_upper)


def newton_direction(vector: Tensor, hess: Tensor, free: Tensor) -> Tensor:
    """-|H_FF|^-1 v_F on the free variables, 0 on the others. vector, free [R, T, m], hess [R, D, D]."""
    R = vector.shape[0]
    f = free.reshape(R, -1)
    v = torch.where(f, vector.reshape(R, -1), torch.zeros_like(vector.reshape(R, -1)))
    both = f.unsqueeze(-1) & f.unsqueeze(-2)
    reduced = torch.where(both, hess, torch.zeros_like(hess)) + torch.diag_embed((~f).to(hess.dtype))
    values, vectors = torch.linalg.eigh(reduced)
    size = values.abs()
    size = size.clamp_min(EIGENVALUE_FLOOR * size.amax(-1, keepdim=True).clamp_min(torch.finfo(hess.dtype).tiny))
    direction = -(vectors @ ((vectors.mT @ v.unsqueeze(-1)) / size.unsqueeze(-1))).squeeze(-1)
    return torch.where(f, direction, torch.zeros_like(direction)).view_as(vector)


def projected_gradient_norm(controls: Tensor, grad: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """[R] ||u - P(u - g)||: zero exactly at a KKT point of the box-constrained problem."""
    projected = torch.maximum(torch.minimum(controls - grad, upper), lower)
    return (controls - projected).flatten(1).norm(dim=-1)


Evaluate = Callable[[Tensor, float, bool], SecondOrder]
"""(controls [R, T, m], gamma, with d/dgamma) -> SecondOrder."""
EvaluateCost = Callable[[Tensor, float], tuple[Tensor, Tensor]]
"""(controls [R, A, T, m], gamma) -> cost [R, A], ok [R, A] (forward only)."""


def newton_continuation(evaluate: Evaluate, evaluate_cost: EvaluateCost, controls: Tensor, schedule: list[float],
                        iterations: int, tolerance: float, armijo: float, lower: Tensor, upper: Tensor,
                        predictor: bool = True):
    """Projected Newton at each gamma of ``schedule``, with the tangent predictor between gammas.

    Returns controls [R, T, m], cost [R] (at the last gamma), ok [R], Newton iterations [R], converged [R],
    the cost history (one [R] tensor per iteration, NaN where an element did not iterate) and its gammas.
    """
    project = lambda u: torch.maximum(torch.minimum(u, upper), lower)  # noqa: E731
    R = controls.shape[0]
    steps = torch.tensor(LINE_SEARCH, dtype=controls.dtype, device=controls.device)
    total = torch.zeros(R, dtype=torch.int64, device=controls.device)
    history, history_gamma = [], []
    cost = ok = converged = None
    for index, gamma in enumerate(schedule):
        next_gamma = schedule[index + 1] if index + 1 < len(schedule) else None
        tangent = predictor and next_gamma is not None
        active = torch.ones(R, dtype=torch.bool, device=controls.device)
        for _ in range(max(iterations, 1)):
            last = evaluate(controls, gamma, tangent)
            cost, ok = last.cost, last.ok
            small = projected_gradient_norm(controls, last.grad, lower, upper) <= tolerance
            converged = ok & small  # at the point just evaluated; a step taken below clears it
            active = active & ok & ~small
            if iterations == 0 or not bool(active.any()):
                break
            free = free_variables(controls, last.grad, lower, upper)
            direction = newton_direction(last.grad, last.hess, free)
            trials = project(controls.unsqueeze(1) + steps[:, None, None] * direction.unsqueeze(1))  # [R, A, T, m]
            trial_cost, trial_ok = evaluate_cost(trials, gamma)
            decrease = (last.grad.unsqueeze(1) * (trials - controls.unsqueeze(1))).flatten(2).sum(-1)  # [R, A], <= 0
            accept = trial_ok & (trial_cost <= cost.unsqueeze(1) + armijo * decrease) & active.unsqueeze(1)
            moved = accept.any(-1)
            first = torch.where(moved, accept.to(torch.int64).argmax(-1), torch.zeros_like(total))  # the longest step
            chosen = trials[torch.arange(R, device=controls.device), first]
            controls = torch.where(moved[:, None, None], chosen, controls)
            cost = torch.where(moved, trial_cost.gather(1, first[:, None]).squeeze(1), cost)
            converged = converged & ~moved
            total = total + active.long()
            history.append(torch.where(active, cost, torch.full_like(cost, float("nan"))))
            history_gamma.append(gamma)
            active = active & moved  # a row that found no descent stops
        if tangent:  # predict the solution at the next gamma; keep it where it lowers that gamma's cost
            slope = newton_direction(last.grad_gamma, last.hess, free_variables(controls, last.grad, lower, upper))
            predicted = project(controls + (next_gamma - gamma) * slope)
            pair_cost, pair_ok = evaluate_cost(torch.stack([controls, predicted], 1), next_gamma)
            better = pair_ok[:, 1] & (~pair_ok[:, 0] | (pair_cost[:, 1] < pair_cost[:, 0]))
            controls = torch.where(better[:, None, None], predicted, controls)
    return controls, cost, ok, total, converged, history, history_gamma
