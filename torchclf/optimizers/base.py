"""What every optimizer of the tree controls works on, and what it returns.

An optimizer minimizes the expected cost of R rows of controls [R, T, m] (R = robots x multi-start candidates)
within the input bounds, along a homotopy: a schedule of gammas in [0, 1] blends a linear model (gamma = 0) into
the exact one (gamma = 1). The planner describes the problem (``ContinuationProblem``); the optimizer is a small
frozen settings object with one method, ``minimize(problem, controls, schedule) -> OptimizerResult``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol

import torch
from torch import Tensor


def check_integer(owner: str, name: str, value, minimum: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{owner}.{name}: must be an integer >= {minimum}, got {value!r}")


def check_positive(owner: str, name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ValueError(f"{owner}.{name}: must be > 0, got {value!r}")


def check_armijo(owner: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < 1:
        raise ValueError(f"{owner}.armijo: must be in [0, 1), got {value!r}")


@dataclass(frozen=True, eq=False)
class Evaluation:
    """The objective at R rows of controls, on one model."""

    cost: Tensor
    """[R] expected cost."""
    grad: Tensor | None
    """[R, T, m] its gradient (0 where the row is not ``ok``), or None if not asked for."""
    ok: Tensor
    """[R] bool: the row evaluated to finite numbers."""
    scale: Tensor
    """[R, T, m] or broadcastable: the path probability of each control's node, a positive diagonal preconditioner."""


@dataclass(frozen=True, eq=False)
class OptimizerResult:
    """What ``minimize`` returns for R rows."""

    controls: Tensor
    """[R, T, m] the optimized controls, inside the bounds."""
    cost: Tensor
    """[R] their cost at the schedule's last gamma."""
    ok: Tensor
    """[R] bool: the cost is finite."""
    iterations: Tensor
    """[R] int64: iterations taken, over all gammas."""
    converged: Tensor
    """[R] bool: the last gamma's stopping test was met (not just the iteration limit)."""
    history: tuple[Tensor, ...] = ()
    """One [R] cost per iteration (NaN where a row did not iterate)."""
    history_gamma: tuple[float, ...] = ()
    """The gamma of each ``history`` entry."""
    expired: bool = False
    """The problem's deadline stopped the optimizer (its cost is then at the last gamma it reached)."""


class ContinuationProblem(Protocol):
    """The planner's side: R rows of tree controls, their bounds, and evaluations at any gamma of the homotopy."""

    lower: Tensor
    """[m] input lower bounds (may be -inf)."""
    upper: Tensor
    """[m] input upper bounds (may be +inf)."""
    groups: Tensor
    """[R] int64: the robot each row plans for (its multi-start candidates share a group)."""
    duplicates: Tensor
    """[R] bool: the row starts where an earlier row of its group starts (it need not iterate)."""
    dtype: torch.dtype
    """The controls' dtype (finite-difference steps depend on it)."""

    def expired(self) -> bool:
        """Whether the plan's deadline has passed (optimizers check it before every iteration)."""

    def objective(self, gamma: float) -> Callable[[Tensor, bool], Evaluation]:
        """``evaluate(controls [R, T, m], gradient) -> Evaluation`` on the model at ``gamma`` (built once)."""

    def second_order(self, step: float, differences: str | None):
        """Newton's evaluations with finite-difference step ``step``: ``(evaluate, evaluate_cost)`` of
        ``optimizers.newton`` (a Hessian stencil with ``differences`` "forward" or "central"; none if None)."""

    def hessian_product(self, step: float):
        """Newton-CG's Hessian-vector products (``optimizers.newton.Product``), forward differences of ``step``."""


class Optimizer(Protocol):
    """A frozen settings object that minimizes a ``ContinuationProblem``."""

    def minimize(self, problem: ContinuationProblem, controls: Tensor, schedule: list[float]) -> OptimizerResult:
        """Optimize the rows from ``controls`` [R, T, m] through the gammas of ``schedule``."""

    def default_continuation_steps(self, mixture: bool) -> int:
        """Continuation steps (gamma = 0, 1/s, ..., 1) where the planner's settings leave them open."""

    def for_variables(self, variables: int) -> Optimizer:
        """The optimizer that plans a tree of ``variables`` controls per candidate (itself, or a fallback); raises
        ValueError where none fits."""

    def copies(self, variables: int) -> int:
        """How many copies of each row's tree one evaluation holds (for the memory check)."""
