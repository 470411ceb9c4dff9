"""The planner interface and its per-element result record."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import torch
from torch import Tensor

from ..gaussian import Gaussian


class PlanStatus(IntEnum):
    """How planning ended for one batch element."""

    CONVERGED = 0
    MAX_ITERATIONS = 1
    NUMERICAL_FAILURE = 2


@dataclass(frozen=True, eq=False)
class PlanInfo:
    """The record of one batch element (``PlanResult.info(b)``)."""

    status: PlanStatus
    iterations: int
    expected_cost: float
    history: list[float]


@dataclass(frozen=True, eq=False)
class PlanResult:
    """What a planner returns for a batch of B beliefs."""

    input: Tensor
    """[B, m] the input to apply, always within the system's bounds."""
    status: Tensor
    """[B] int64 ``PlanStatus`` codes."""
    iterations: Tensor
    """[B] int64 gradient iterations spent (0 for non-iterative planners)."""
    expected_cost: Tensor
    """[B] the planner's own expected cost of its plan (its model, its horizon)."""
    history: Tensor | None = None
    """[B, I] expected cost after each iteration, for iterative planners; NaN where the element
    did not iterate (it had converged, or its evaluation failed)."""
    history_gamma: Tensor | None = None
    """[I] the continuation parameter gamma of each history column (ApproxCLF)."""

    def info(self, index: int) -> PlanInfo:
        history = [] if self.history is None else [v for v in self.history[index].tolist() if v == v]
        return PlanInfo(PlanStatus(int(self.status[index])), int(self.iterations[index]),
                        float(self.expected_cost[index]), history)


class Planner:
    """Interface: ``plan(belief [B], k) -> PlanResult``; ``reset()`` forgets the warm start."""

    name: str = "planner"
    dual: bool = False
    """True for planners that anticipate measurements (and so may act to gain information)."""
    perfect_information: bool = False
    """True for a reference that is handed the true state (a zero-covariance belief) instead of the estimate."""

    def tree_nodes(self) -> int | None:
        """Belief nodes per root of the planner's tree (all depths), or None if it builds no tree."""
        return None

    def branches(self) -> int | None:
        """Representative measurements per step L, or None if it anticipates no measurement."""
        return None

    def plan(self, belief: Gaussian, k: int) -> PlanResult:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget any warm start (call between independent simulations)."""


def check_belief_batch(belief: Gaussian, state_dim: int) -> int:
    """Return B for a belief with batch [B] and the system's state dimension, else raise."""
    if len(belief.batch_shape) != 1:
        raise ValueError(f"plan: expected a belief with batch shape [B], got {tuple(belief.batch_shape)}")
    if belief.dim != state_dim:
        raise ValueError(f"plan: belief has {belief.dim} states, the system {state_dim}")
    return belief.batch_shape[0]


def full_status(batch: int, status: PlanStatus, device=None) -> Tensor:
    return torch.full((batch,), int(status), dtype=torch.int64, device=device)
