"""Projected gradient descent, the paper's optimizer: at each gamma, ``iterations`` steps on all rows at once, each
one forward and backward pass of the belief tree, with a per-row step length adapted by an Armijo test."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .base import ContinuationProblem, OptimizerResult, check_armijo, check_integer, check_positive


@dataclass(frozen=True)
class GradientDescent:
    """Projected gradient descent with a per-row Armijo step, preconditioned by the node path probabilities."""

    iterations: int = 10
    """Iterations per gamma."""
    step_size: float = 0.05
    """Initial step length (per row; doubled after an accepted step, halved after a rejected one)."""
    armijo: float = 1e-4
    """Sufficient-decrease constant of the step acceptance test."""
    tolerance: float = 1e-7
    """A row stops when its projected gradient step (or its step length) is shorter than this, in input units."""
    continuation_steps: int = 4
    """Gamma steps where the planner's settings leave the schedule open: gamma = 0, 1/4, ..., 1."""

    def __post_init__(self) -> None:
        check_integer("GradientDescent", "iterations", self.iterations, 0)
        check_integer("GradientDescent", "continuation_steps", self.continuation_steps, 0)
        check_positive("GradientDescent", "step_size", self.step_size)
        check_positive("GradientDescent", "tolerance", self.tolerance)
        check_armijo("GradientDescent", self.armijo)

    def default_continuation_steps(self, mixture: bool) -> int:
        return self.continuation_steps

    def for_variables(self, variables: int) -> GradientDescent:
        """The optimizer of a tree with ``variables`` controls per candidate: this one, for any size."""
        return self

    def copies(self, variables: int) -> int:
        return 1

    def minimize(self, problem: ContinuationProblem, controls: Tensor, schedule: list[float]) -> OptimizerResult:
        """Descend at each gamma of ``schedule`` in turn from ``controls`` [R, T, m]."""
        history: list[Tensor] = []
        gammas: list[float] = []
        total = torch.zeros(controls.shape[0], dtype=torch.int64, device=controls.device)
        for index, gamma in enumerate(schedule):
            controls, cost, ok, iterations, converged, costs, expired = self.descend(problem, controls, gamma)
            history += costs
            gammas += [gamma] * len(costs)
            total = total + iterations
            if expired:
                if index + 1 < len(schedule):  # stopped before the last gamma: nothing has converged on that model
                    converged = torch.zeros_like(converged)
                break
        return OptimizerResult(controls, cost, ok, total, converged, tuple(history), tuple(gammas), expired=expired)

    def descend(self, problem: ContinuationProblem, controls: Tensor, gamma: float):
        """Projected gradient descent at one gamma. Returns controls [R, T, m], cost [R], ok [R], iterations [R],
        converged [R], one [R] cost per iteration (NaN for rows that did not iterate), and whether the deadline
        stopped it."""
        lower, upper = problem.lower, problem.upper
        project = lambda u: torch.maximum(torch.minimum(u, upper), lower)  # noqa: E731
        evaluate = problem.objective(gamma)
        now = evaluate(controls, self.iterations > 0)
        cost, grad, ok = now.cost, now.grad, now.ok
        scale = now.scale  # the preconditioner of this gamma: on a mixture the path weights depend on the controls
        step = torch.full_like(cost, self.step_size)
        active = ok.clone()
        iterations = torch.zeros_like(cost, dtype=torch.int64)
        history, expired = [], False
        for _ in range(self.iterations):
            if not bool(active.any()):
                break
            if problem.expired():
                expired = True
                break
            trial = project(controls - step[:, None, None] * grad / scale)
            then = evaluate(trial, True)
            predicted = (grad * (trial - controls)).flatten(1).sum(-1)  # <= 0 for a projected descent step
            accept = active & then.ok & (then.cost <= cost + self.armijo * predicted)
            controls = torch.where(accept[:, None, None], trial, controls)
            cost = torch.where(accept, then.cost, cost)
            grad = torch.where(accept[:, None, None], then.grad, grad)
            step = torch.where(accept, 2.0 * step, 0.5 * step)
            iterations = iterations + active.long()
            history.append(torch.where(active, cost, torch.full_like(cost, float("nan"))))
            projected_step = (controls - project(controls - grad / scale)).flatten(1).norm(dim=-1)
            active = active & (projected_step > self.tolerance) & (step > self.tolerance)
        converged = ok & ~active
        return controls, cost, ok, iterations, converged, history, expired
