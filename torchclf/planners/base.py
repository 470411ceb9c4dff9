"""The planner interface and its per-element result record."""

from __future__ import annotations

import math
import operator
import time
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..beliefs.gaussian import Gaussian, cholesky_ex
from ..beliefs.mixture import GaussianMixture

if TYPE_CHECKING:
    from ..models.system import System


MIXTURE_VIEWS = ("whole", "dominant")
"""How a tree planner takes a GaussianMixture belief: over all its components, or its heaviest one alone."""


class PlanStatus(IntEnum):
    """How planning ended for one batch element."""

    CONVERGED = 0
    MAX_ITERATIONS = 1
    NUMERICAL_FAILURE = 2
    DEADLINE = 3
    """The optimizer stopped at the plan's deadline with its best input so far."""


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
    violation: Tensor | None = None
    """[B, K] the largest P(violation | component i) of the state constraints that the chosen plan predicts over its
    horizon, per component of the belief (K = 1 for a Gaussian; ``ChancePenalty.planned_violation``): ApproxCLF and
    OLF with a chance constraint; None for the other planners. NaN for a component of weight 0 (an unused slot) and
    where planning or the chosen plan's tree failed."""

    trees: tuple | None = None
    """[B] the ``PlanTree`` of each robot's plan (``plan(keep_tree=True)``); None where not asked for."""

    def info(self, index: int) -> PlanInfo:
        history = [] if self.history is None else [v for v in self.history[index].tolist() if v == v]
        return PlanInfo(PlanStatus(int(self.status[index])), int(self.iterations[index]),
                        float(self.expected_cost[index]), history)


class Planner:
    """Interface: ``plan(belief [B], k) -> PlanResult``; ``reset()`` forgets the warm start.

    Subclasses implement ``_plan``. ``plan`` guards it: a batch element whose
    belief is unusable (NaN or inf in the mean or covariance, or a covariance
    that is not positive definite) is planned on a stand-in belief, and every
    element whose belief was unusable, whose input came out non-finite or
    whose planner reported ``NUMERICAL_FAILURE`` gets the fallback input
    (``fallback_input``) with that status. The other elements are unaffected.
    """

    system: "System"

    name: str = "planner"
    dual: bool = False
    """True for planners that anticipate measurements (and so may act to gain information)."""
    perfect_information: bool = False
    """True for a reference that is handed the true state (a zero-covariance belief) instead of the estimate."""
    accepts_mixtures: bool = False
    """True for planners whose ``_plan`` takes ``GaussianMixture`` beliefs itself (LQG: certainty
    equivalence on the heaviest component)."""
    models_the_filter: bool = False
    """True for planners that predict the filter inside their tree: they are built with the method's ``estimator``
    (a UKF of the planning model) and the mixture ``components`` of the beliefs they will be handed."""

    @property
    def mixture_view(self) -> str:
        """How the planner takes a mixture: "whole" (``_plan`` gets the mixture), "dominant" (it plans on the
        heaviest component; a tree planner's ``settings.mixture``), or "refuse"."""
        return getattr(getattr(self, "settings", None), "mixture", "whole" if self.accepts_mixtures else "refuse")

    def expected_components(self, components: int) -> int:
        """The mixture components K per belief this planner will plan on (sizes its tree): ``components`` if it
        plans over whole mixtures, else 1."""
        if not isinstance(components, int) or isinstance(components, bool) or components < 1:
            raise ValueError(f"{type(self).__name__}: components must be an integer >= 1, got {components!r}")
        return components if self.mixture_view == "whole" else 1

    def tree_nodes(self) -> int | None:
        """Belief nodes per root of the planner's tree (all depths), or None if it builds no tree."""
        return None

    def branches(self) -> int | None:
        """Representative measurements per step L, or None if it anticipates no measurement."""
        return None

    def check_size(self, batch: int) -> None:
        """Raise ValueError, with the numbers, if planning for ``batch`` beliefs would not fit in memory."""

    keeps_trees = False
    """Whether ``plan(keep_tree=True)`` can return the tree the plan anticipated (the tree planners)."""

    def plan(self, belief: Gaussian, k: int, deadline: float | None = None, keep_tree: bool = False) -> PlanResult:
        """Plan for a belief batch [B] at time step k; the input is always finite and within the bounds.

        ``deadline``: seconds from now. An iterative planner stops optimizing there and returns its best input so
        far, with status ``DEADLINE``; a planner of fixed cost (LQG, DiscreteCLF, the Oracle) is not changed by it.
        None: no deadline. ``keep_tree``: also return each robot's ``PlanTree`` (``PlanResult.trees``), from one more
        evaluation of the chosen plan without a gradient; the plan itself is the same. Only the tree planners
        (``keeps_trees``) have one."""
        if not isinstance(keep_tree, bool):
            raise ValueError(f"plan: keep_tree must be true or false, got {keep_tree!r}")
        if keep_tree and not self.keeps_trees:
            raise ValueError(f"plan: {type(self).__name__} builds no belief tree, so keep_tree=True has none to keep "
                             "(the tree planners ApproxCLF, OLF and DiscreteCLF do)")
        if deadline is not None and (isinstance(deadline, bool) or not isinstance(deadline, (int, float))
                                     or not deadline >= 0):
            raise ValueError(f"plan: deadline must be a number of seconds >= 0 or None, got {deadline!r}")
        until = None if deadline is None else time.perf_counter() + deadline
        k = check_step(k, f"{type(self).__name__}.plan")
        batch = check_belief_batch(belief, self.system.state_dim)
        if belief.dtype != self.system.dtype:
            raise ValueError(f"plan: the belief is {belief.dtype} and the system {self.system.dtype}; convert the "
                             "belief (belief.to(dtype=...)) or build the system in the belief's dtype")
        belief = belief.detach()
        mixture = isinstance(belief, GaussianMixture)
        if mixture and self.mixture_view == "refuse":
            raise ValueError(f"{type(self).__name__}: plans on Gaussian beliefs only; give it a Gaussian "
                             "(e.g. mixture.dominant())")
        if mixture and self.mixture_view == "dominant":
            belief, mixture = belief.dominant(), False
        usable = usable_beliefs(belief.moments() if mixture else belief, allow_zero_cov=self.perfect_information)
        if not bool(usable.all()):  # plan the others on their own; stand in for the broken ones
            stand_in = Gaussian(self.system.initial_mean.expand(batch, -1), self.system.initial_cov.expand(batch, -1, -1))
            if mixture:
                stand_in = GaussianMixture.from_gaussian(stand_in, belief.components)
                belief = GaussianMixture(belief.log_weights.nan_to_num(nan=-math.inf, neginf=-math.inf), belief.means,
                                         belief.covs).where(
                    usable, stand_in)
            else:
                belief = Gaussian(belief.mean, belief.cov).where(usable, stand_in)
        result = self._plan(belief, k, until, keep_tree=True) if keep_tree else self._plan(belief, k, until)
        check_plan_result(result, batch, self.system.input_dim, type(self).__name__)
        if keep_tree and (result.trees is None or len(result.trees) != batch):
            raise ValueError(f"{type(self).__name__} was asked for its trees and returned "
                             f"{'none' if result.trees is None else len(result.trees)} for {batch} beliefs")
        ok = usable & torch.isfinite(result.input).all(-1) & (result.status != int(PlanStatus.NUMERICAL_FAILURE))
        if bool(ok.all()):
            return result
        failed = int(PlanStatus.NUMERICAL_FAILURE)
        return PlanResult(
            input=torch.where(ok[:, None], result.input, fallback_input(self.system).expand(batch, -1)),
            status=torch.where(ok, result.status, torch.full_like(result.status, failed)),
            iterations=result.iterations,
            expected_cost=torch.where(ok, result.expected_cost, torch.full_like(result.expected_cost, float("nan"))),
            history=result.history, history_gamma=result.history_gamma,
            violation=None if result.violation is None else
            torch.where(ok[:, None], result.violation, torch.full_like(result.violation, float("nan"))),
            trees=result.trees)

    def _plan(self, belief: Gaussian, k: int, until: float | None = None) -> PlanResult:
        """The planner proper, on a batch [B] of usable beliefs; ``until``: the deadline as a ``time.perf_counter()``
        reading (None: none)."""
        raise NotImplementedError

    def save_state(self):
        """What ``restore_state`` needs to undo a ``plan`` call that raised (``Controller`` calls both): a shallow copy
        of the attributes, which undoes every attribute a plan rebinds (a warm start). A planner that changes its
        objects in place overrides both."""
        return dict(getattr(self, "__dict__", {}))

    def restore_state(self, state) -> None:
        """Put back what ``save_state`` returned."""
        if hasattr(self, "__dict__"):
            vars(self).clear()
            vars(self).update(state)

    def prepare(self, calls: int) -> None:
        """Told before a closed loop of ``calls`` plan calls (``simulate`` does): a planner that can trade a one-off
        cost for faster calls (compiling its kernel) decides here. Nothing by default."""

    def reset(self) -> None:
        """Forget any warm start (call between independent simulations)."""


def check_step(k, owner: str) -> int:
    """The time step ``k`` as an int, or ValueError naming the problem (an integer >= 0; numpy and 0-d integer tensors
    count; a bool does not)."""
    try:
        if isinstance(k, bool) or (isinstance(k, Tensor) and k.dtype == torch.bool):
            raise TypeError
        step = operator.index(k)
    except TypeError:
        raise ValueError(f"{owner}: the time step k must be an integer, got {k!r}") from None
    if step < 0:
        raise ValueError(f"{owner}: the time step k must be >= 0, got {step}")
    return step


def check_plan_result(result, batch: int, input_dim: int, owner: str) -> None:
    """ValueError, naming the field, unless ``result`` is a plan of ``batch`` robots: a floating input [B, m], integer
    ``PlanStatus`` codes [B], an expected cost and iterations [B]."""
    def described(value) -> str:
        return f"shape {tuple(value.shape)} of {value.dtype}" if isinstance(value, Tensor) else type(value).__name__

    u = getattr(result, "input", None)
    if not isinstance(u, Tensor) or tuple(u.shape) != (batch, input_dim) or not u.is_floating_point():
        raise ValueError(f"{owner} returned an input of {described(u)}, expected a floating tensor of shape "
                         f"{(batch, input_dim)} ([B, m])")
    status = getattr(result, "status", None)
    integer = isinstance(status, Tensor) and not status.is_floating_point() and not status.is_complex() \
        and status.dtype != torch.bool
    if not integer or tuple(status.shape) != (batch,):
        raise ValueError(f"{owner} returned a status of {described(status)}, expected integer PlanStatus codes of "
                         f"shape ({batch},) ([B])")
    codes = [int(code) for code in PlanStatus]
    unknown = ~torch.isin(status, torch.tensor(codes, device=status.device))
    if bool(unknown.any()):
        raise ValueError(f"{owner} returned status codes {sorted(set(status[unknown].tolist()))}, which are not "
                         f"PlanStatus codes ({', '.join(f'{c.value} {c.name}' for c in PlanStatus)})")
    for field in ("expected_cost", "iterations"):  # what simulate records
        value = getattr(result, field, None)
        if not isinstance(value, Tensor) or tuple(value.shape) != (batch,) or value.is_complex():
            raise ValueError(f"{owner} returned {field} of {described(value)}, expected a real tensor of shape "
                             f"({batch},) ([B])")


def fallback_input(system: "System") -> Tensor:
    """[m] the input applied where planning failed: the midpoint of the bounds where both are
    finite, else 0 projected onto the bounds (0 if it is inside)."""
    lower, upper = system.input_lower, system.input_upper
    both = torch.isfinite(lower) & torch.isfinite(upper)
    return torch.where(both, 0.5 * (lower + upper), system.clip_input(torch.zeros_like(lower)))


def usable_beliefs(belief: Gaussian, allow_zero_cov: bool = False) -> Tensor:
    """[B] True where the mean and covariance are finite and the covariance is positive definite
    (or, with ``allow_zero_cov``, merely finite: a perfect-information belief has P = 0)."""
    finite = torch.isfinite(belief.mean).all(-1) & torch.isfinite(belief.cov).flatten(-2).all(-1)
    if allow_zero_cov:
        return finite
    _, positive = cholesky_ex(torch.where(finite[..., None, None], belief.cov, torch.ones_like(belief.cov)))
    return finite & positive


def check_belief_batch(belief: Gaussian, state_dim: int) -> int:
    """Return B for a belief with batch [B] and the system's state dimension, else raise."""
    if len(belief.batch_shape) != 1:
        raise ValueError(f"plan: expected a belief with batch shape [B], got {tuple(belief.batch_shape)}")
    if belief.dim != state_dim:
        raise ValueError(f"plan: belief has {belief.dim} states, the system {state_dim}")
    return belief.batch_shape[0]


def full_status(batch: int, status: PlanStatus, device=None) -> Tensor:
    return torch.full((batch,), int(status), dtype=torch.int64, device=device)
