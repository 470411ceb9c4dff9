"""The online controller: a filter and a planner in a loop with a real system, one robot or a batch.

``simulate`` is the true system plus a ``Controller``: a benchmark and a robot run the same filter and planning
code. One step at time k folds the measurement y_k, taken after the previous input, into the belief (predict
with that input, update with y_k), plans on the filter's planning belief, and returns the input inside the
bounds::

    controller = tc.Controller(system, planner, estimator)
    controller.reset()                      # the system's initial belief, one robot
    u = controller.step()                   # k = 0: no measurement yet, plan on the prior
    while running:
        u = controller.step(sensor(u))      # y [p] -> u [m]; a batch of B robots: y [B, p] -> u [B, m]

A measurement with NaN or inf is skipped (the belief is only predicted), counted in ``skipped`` and reported
in ``last_step``; ``strict=True`` raises instead, naming the step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..beliefs.gaussian import Gaussian
from ..beliefs.mixture import GaussianMixture
from ..filters.ukf import UKF
from ..models.system import System
from ..planners.base import Planner, PlanResult


@dataclass(frozen=True, eq=False)
class StepInfo:
    """What the last ``step`` did, per robot."""

    k: int
    """The time step it planned at."""
    measured: Tensor
    """[B] bool: a measurement was folded in (False at k = 0 without one, and where it was skipped)."""
    skipped: Tensor
    """[B] bool: the measurement was not finite and was skipped (predict only)."""


class Controller:
    """An online loop of ``estimator`` (default: a UKF of ``system``) and ``planner`` on ``system``'s model.

    ``reset(belief)`` starts it; ``step(y, k=None, deadline=None) -> u`` folds in the measurement of step k and
    plans. ``belief`` is the filter's belief, ``last_plan`` the planner's ``PlanResult``, ``k`` the step it
    planned at last, ``skipped`` [B] the measurements it skipped so far. A planner with ``perfect_information``
    (the Oracle) needs the true state, which ``step`` does not have: ``simulate`` hands it to ``plan``.
    """

    def __init__(self, system: System, planner: Planner, estimator=None, *, strict: bool = False):
        if not isinstance(strict, bool):
            raise ValueError(f"Controller: strict must be true or false, got {strict!r}")
        self.system, self.planner, self.strict = system, planner, strict
        self.estimator = estimator if estimator is not None else UKF(system)
        self.belief = None
        self.last_plan: PlanResult | None = None
        self.last_step: StepInfo | None = None
        self.k = -1
        self.skipped: Tensor | None = None
        self._input: Tensor | None = None
        self._batched = True

    # --------------------------------------------------------------- the loop
    def reset(self, belief: Gaussian | GaussianMixture | None = None, seed: int = 0) -> None:
        """Start from ``belief``: a Gaussian [n] (one robot; ``step`` then takes y [p] and returns u [m]), a batch
        [B], or a mixture [B] for a mixture filter; None: the system's initial belief, one robot. ``seed`` seeds
        the filter's own random numbers (a particle filter's)."""
        system = self.system
        if belief is None:
            belief = Gaussian(system.initial_mean, system.initial_cov)
        self._batched = len(belief.batch_shape) == 1
        if len(belief.batch_shape) not in (0, 1):
            raise ValueError(f"Controller.reset: expected a belief of one robot [n] or a batch [B, n], got batch "
                             f"shape {tuple(belief.batch_shape)}")
        if not self._batched:  # one robot: a batch of one inside
            belief = GaussianMixture(belief.log_weights[None], belief.means[None], belief.covs[None]) \
                if isinstance(belief, GaussianMixture) else Gaussian(belief.mean[None], belief.cov[None])
        self.estimator.reset(seed)
        self.belief = self.estimator.initial(belief) if isinstance(belief, Gaussian) else belief
        self.planner.reset()
        self.k, self._input, self.last_plan, self.last_step = -1, None, None, None
        self.skipped = torch.zeros(belief.batch_shape[0], dtype=torch.int64)

    def step(self, y: Tensor | None = None, k: int | None = None, deadline: float | None = None) -> Tensor:
        """Fold in the measurement ``y`` of step ``k`` (default: one step after the last plan) and plan there;
        the input [B, m] (one robot: [m]), inside the bounds. Before the first input, ``y`` may be None (plan on
        the prior) or the first measurement (an update without a prediction). ``deadline``: seconds for the plan
        (``Planner.plan``)."""
        if self.belief is None:
            raise ValueError("Controller.step: call reset() first")
        if self.planner.perfect_information:
            raise ValueError(f"Controller.step: {self.planner.name} plans on the true state, which a controller does "
                             "not have (simulate hands it to Controller.plan)")
        k = self.k + 1 if k is None else k
        if not isinstance(k, int) or isinstance(k, bool) or k < 0 or (self._input is not None and k <= self.k):
            raise ValueError(f"Controller.step: k must be an integer after the last planned step {self.k}, got {k!r}")
        batch = self.skipped.shape[0]
        measured = torch.zeros(batch, dtype=torch.bool)
        skipped = torch.zeros(batch, dtype=torch.bool)
        if y is not None:
            y = torch.as_tensor(y, dtype=self.system.dtype, device=self.system.device)
            y = y if self._batched else y[None]
            if y.shape != (batch, self.system.measurement_dim):
                raise ValueError(f"Controller.step: expected a measurement of shape "
                                 f"{(batch, self.system.measurement_dim) if self._batched else (self.system.measurement_dim,)}, "
                                 f"got {tuple(y.shape) if self._batched else tuple(y.shape[1:])}")
            finite = torch.isfinite(y).all(-1)
            if self.strict and not bool(finite.all()):
                raise ValueError(f"Controller.step: the measurement of step {k} is not finite for robot(s) "
                                 f"{torch.nonzero(~finite).flatten().tolist()} (strict mode)")
            self.belief = self.folded(y, k, finite)
            skipped, measured = (~finite).cpu(), finite.cpu()
            self.skipped = self.skipped + skipped.long()
        elif self._input is not None:  # no measurement this step: predict only, counted as skipped
            with torch.no_grad():
                self.belief = self.estimator.predict(self.belief, self._input, k - 1)
            skipped = torch.ones(batch, dtype=torch.bool)
            self.skipped = self.skipped + 1
        u = self.plan(self.estimator.planning_belief(self.belief), k, deadline)
        self.last_step = StepInfo(k, measured, skipped)
        return u if self._batched else u[0]

    # ------------------------------------------------------ the loop's pieces
    def plan(self, belief, k: int, deadline: float | None = None) -> Tensor:
        """Plan on ``belief`` [B] at step ``k``; keeps the ``PlanResult`` and the input (clipped to the bounds), the
        next prediction's input. Returns the input [B, m]."""
        # a planner of one's own may override plan(belief, k) without a deadline: it is passed only when given
        self.last_plan = self.planner.plan(belief, k) if deadline is None else \
            self.planner.plan(belief, k, deadline=deadline)
        self._input = self.system.clip_input(self.last_plan.input.detach())
        self.k = k
        return self._input

    def filtered(self, y: Tensor, k: int):
        """The belief after the last input and the measurement y [B, p] of step k (not kept: ``commit``); before
        the first input, the update of the current belief alone."""
        with torch.no_grad():
            prior = self.belief if self._input is None else self.estimator.predict(self.belief, self._input, k - 1)
            return self.estimator.update(prior, y, k)

    def folded(self, y: Tensor, k: int, finite: Tensor):
        """``filtered``, with the rows whose measurement is not finite ([B] bool ``finite`` False) only predicted."""
        if bool(finite.all()):
            return self.filtered(y, k)
        with torch.no_grad():
            prior = self.belief if self._input is None else self.estimator.predict(self.belief, self._input, k - 1)
            updated = self.estimator.update(prior, torch.where(finite[:, None], y, torch.zeros_like(y)), k)
            return updated.where(finite, prior)

    def commit(self, belief, rows: Tensor) -> None:
        """Take ``belief`` [B] as the controller's belief for the ``rows`` [B] bool; the others keep theirs."""
        self.belief = belief.where(rows, self.belief)

    @property
    def estimate(self) -> Gaussian:
        """The filter's Gaussian estimate of the current belief [B]."""
        return self.estimator.estimate(self.belief)
