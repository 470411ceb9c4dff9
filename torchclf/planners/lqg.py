"""Certainty-equivalent LQG: linearize at the estimate's mean and apply the LQR gain."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..beliefs.chance import ChanceConstraint
from ..models.cost import QuadraticCost
from ..beliefs.gaussian import Gaussian
from ..beliefs.mixture import GaussianMixture
from ..models.system import System
from .base import Planner, PlanResult, PlanStatus, check_belief_batch
from .linearize import dare_gain, linearize_dynamics, riccati_gains


@dataclass(frozen=True)
class LQGSettings:
    """Settings of the certainty-equivalent LQG planner."""

    horizon: int | None = None
    """Finite Riccati horizon N, or None for the infinite-horizon gain (DARE)."""
    chance: ChanceConstraint | None = None
    """Constraint tightening (method "back-off", reading only ``epsilon``), one step ahead: the input is corrected (on the dynamics linearized at the estimate,
    by cyclic projections onto the half-spaces) so that the next predicted mean keeps each half-space of the
    system's ``state_constraints`` backed off by z_{1-epsilon} sqrt(a' P_pred a), i.e. P(a'x > b) <= epsilon per
    half-space for the predicted Gaussian (of the heaviest component, for a mixture). Where the backed-off
    half-spaces leave no common input the correction ends between them. None: plain certainty equivalence."""

    def __post_init__(self) -> None:
        if self.chance is not None:
            if not isinstance(self.chance, ChanceConstraint):
                raise ValueError(f"LQGSettings.chance: expected a ChanceConstraint or None, got {self.chance!r}")
            object.__setattr__(self, "chance", self.chance.resolved("LQGSettings", ("back-off",)))
        if self.horizon is not None and (not isinstance(self.horizon, int) or isinstance(self.horizon, bool)
                                         or self.horizon < 1):
            raise ValueError(f"LQGSettings.horizon: must be None or an integer >= 1, got {self.horizon!r}")


def require_quadratic_cost(system: System, planner: str) -> QuadraticCost:
    if not isinstance(system.cost, QuadraticCost):
        raise ValueError(f"{planner}: needs a QuadraticCost (its LQR part is quadratic), got {type(system.cost).__name__}")
    return system.cost


BACKOFF_PASSES = 10
"""Cyclic passes of the constraint back-off over the half-spaces (two parallel walls need one pass when feasible)."""


class LQG(Planner):
    """Linearize f at (E{x}, 0) and apply u = clip(-K (E{x} - target)).

    This is certainty equivalence: the estimate is treated as the true state,
    so the planner never acts to gain information (the paper's Linearized LQG).
    """

    name = "LQG"
    accepts_mixtures = True

    def __init__(self, system: System, settings: LQGSettings | None = None):
        self.system, self.settings = system, settings or LQGSettings()
        self.cost = require_quadratic_cost(system, "LQG")
        if self.settings.chance is not None and system.state_constraints is None:
            raise ValueError(f"LQG: a chance constraint (epsilon = {self.settings.chance.epsilon}) needs a system with "
                             "state_constraints")

    def gain(self, mean, k: int):
        """Linearized LQR gain at the means [B, n]: K [B, m, n], cost-to-go P [B, n, n], ok [B]."""
        system, cost = self.system, self.cost
        u_lin = system.clip_input(torch.zeros(mean.shape[0], system.input_dim, dtype=mean.dtype, device=mean.device))
        _, A, B = linearize_dynamics(system, mean, u_lin, k)
        if self.settings.horizon is None:
            return dare_gain(A, B, cost.state_weight, cost.input_weight)
        horizon = self.settings.horizon
        gains, P = riccati_gains(A.unsqueeze(1).expand(-1, horizon, -1, -1), B.unsqueeze(1).expand(-1, horizon, -1, -1),
                                 cost.state_weight, cost.input_weight, cost.terminal_weight)
        return gains[:, 0], P, torch.isfinite(gains[:, 0]).flatten(-2).all(-1)

    def _plan(self, belief: Gaussian | GaussianMixture, k: int, until: float | None = None) -> PlanResult:
        # a gain and a matrix product: a deadline does not change it
        if isinstance(belief, GaussianMixture):  # certainty equivalence on the most probable hypothesis:
            belief = belief.dominant()            # the moments of a mirror pair sit at the centre, which is useless
        batch = check_belief_batch(belief, self.system.state_dim)
        mean = belief.mean.detach()
        gain, P, ok = self.gain(mean, k)
        offset = mean - self.cost.target
        u = self.system.clip_input(-(gain @ offset.unsqueeze(-1)).squeeze(-1))
        u = torch.where(ok.unsqueeze(-1), u, self.system.clip_input(torch.zeros_like(u)))
        if self.settings.chance is not None and not self.perfect_information:
            u = self.tightened(belief, u, k)
        value = ((offset.unsqueeze(-2) @ P).squeeze(-2) * offset).sum(-1) + (P * belief.cov.detach()).sum((-2, -1))
        status = torch.where(ok, int(PlanStatus.CONVERGED), int(PlanStatus.NUMERICAL_FAILURE))
        return PlanResult(input=u, status=status, iterations=torch.zeros(batch, dtype=torch.int64, device=belief.device),
                          expected_cost=value)


    def tightened(self, belief: Gaussian, u: Tensor, k: int) -> Tensor:
        """The input u [B, m] corrected so that the predicted mean keeps A x <= b - z_{1-eps} sqrt(a'P_pred a).

        On f linearized at (mean, u): x+ ~ f0 + B du, P_pred = A P A' + Q. Cyclic projections (``BACKOFF_PASSES``
        passes over the c half-spaces, each the least-norm du that meets one) find a du that meets them all where
        one exists; the result is clipped to the input bounds.
        """
        system = self.system
        mean, cov = belief.mean.detach(), belief.cov.detach()
        f0, A, B = linearize_dynamics(system, mean, u, k)
        predicted_cov = A @ cov @ A.mT + system.process_cov(f0, k)
        normals, offsets = system.state_constraints.at(k + 1)
        normals, offsets = normals.to(mean), offsets.to(mean)
        z = -float(torch.special.ndtri(torch.tensor(self.settings.chance.epsilon, dtype=torch.float64)))
        spread = ((normals @ predicted_cov) * normals).sum(-1).clamp_min(0.0).sqrt()   # [B, c]
        limits = offsets - z * spread
        du = torch.zeros_like(u)
        for _ in range(BACKOFF_PASSES):  # c half-spaces: a few, a Python loop over them is fine
            for j in range(normals.shape[0]):
                direction = (normals[j] @ B)                                           # a'B [B, m]
                excess = (f0 @ normals[j]) + (direction * du).sum(-1) - limits[:, j]   # a'(f0 + B du) - limit [B]
                size = (direction * direction).sum(-1)
                step = torch.where((excess > 0) & (size > 0), excess / size.clamp_min(torch.finfo(u.dtype).tiny),
                                   torch.zeros_like(excess))
                du = du - step.unsqueeze(-1) * direction
        return system.clip_input(u + du)


class Oracle(LQG):
    """The LQR gain on the *true* state: perfect state information, the same noise.

    The simulator hands it the true state as a zero-covariance belief. No
    controller that only sees measurements can beat it in expectation, so it
    calibrates the cost scale. It is a reference, not a feasible (or dual) controller.
    """

    name = "Oracle"
    perfect_information = True

    def __init__(self, system: System, settings: LQGSettings | None = None):
        if settings is not None and settings.chance is not None:
            raise ValueError(f"Oracle: a chance constraint (epsilon = {settings.chance.epsilon}) is not honoured: the "
                             "Oracle applies the LQR gain to the true state and has no belief to back off; remove it")
        super().__init__(system, settings)
