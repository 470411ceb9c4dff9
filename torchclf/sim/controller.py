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

A call that raises changes nothing: ``reset`` checks everything before it changes anything, and ``step`` restores
the controller, the planner's attributes and the filter's random number generators (a particle filter's) as they
were. ``step`` never returns a non-finite input: a plan with one is a failed plan, and its robots get the last
input applied to them, clipped to the bounds (zero before the first), counted in ``last_step.fallback``; the next
prediction uses that input. ``strict=True`` raises instead, naming the step and the robots.
"""

from __future__ import annotations

import dataclasses
import numbers
import operator
from dataclasses import dataclass

import torch
from torch import Tensor

from .._validate import check_finite, check_spd
from ..beliefs.gaussian import Gaussian
from ..beliefs.mixture import GaussianMixture
from ..filters.ukf import UKF
from ..models.system import System
from ..planners.base import Planner, PlanResult, PlanStatus, check_plan_result, check_step


@dataclass(frozen=True, eq=False)
class StepInfo:
    """What the last ``step`` did, per robot."""

    k: int
    """The time step it planned at."""
    measured: Tensor
    """[B] bool: a measurement was folded in (False at k = 0 without one, and where it was skipped)."""
    skipped: Tensor
    """[B] bool: the measurement was not finite and was skipped (predict only)."""
    fallback: Tensor | None = None
    """[B] bool: the plan's input was not finite, and the last applied input (zero before the first) was returned."""


class Controller:
    """An online loop of ``estimator`` (default: a UKF of ``system``) and ``planner`` on ``system``'s model.

    ``reset(belief)`` starts it; ``step(y, k=None, deadline=None) -> u`` folds in the measurement of step k and
    plans. ``belief`` is the filter's belief, ``last_plan`` the planner's ``PlanResult``, ``k`` the step it
    planned at last, ``skipped`` [B] the measurements it skipped so far. A planner with ``perfect_information``
    (the Oracle) needs the true state, which ``step`` does not have: ``simulate`` hands it to ``plan``.

    ``gate``: a measurement component more than this many standard deviations from the filter's predicted
    measurement (of its Gaussian estimate, S including R) is an outlier and skipped like a NaN one; None: no gate.
    A row whose update still gives a non-finite or invalid estimate is skipped too.
    """

    def __init__(self, system: System, planner: Planner, estimator=None, *, strict: bool = False,
                 gate: float | None = 6.0):
        if not isinstance(strict, bool):
            raise ValueError(f"Controller: strict must be true or false, got {strict!r}")
        if gate is not None and (isinstance(gate, bool) or not isinstance(gate, numbers.Real) or not gate > 0):
            raise ValueError(f"Controller: gate must be a number of standard deviations > 0 or None, got {gate!r}")
        self.gate = None if gate is None else float(gate)
        if not isinstance(system, System):
            raise ValueError(f"Controller: expected a tc.System, got {type(system).__name__}")
        if not (callable(getattr(planner, "plan", None)) and callable(getattr(planner, "reset", None))):
            raise ValueError(f"Controller: expected a planner (with plan() and reset(), e.g. tc.LQG(system)), got "
                             f"{type(planner).__name__}")
        for role, part in (("planner", planner), ("estimator", estimator)):
            other = getattr(part, "system", None)
            if isinstance(other, System) and not any(same_model(other, mine) for mine in (system, system.model)):
                raise ValueError(f"Controller: the {role} {type(part).__name__} was built for a system "
                                 f"({other.name!r}) whose f or h differs from those of the controller's system "
                                 f"({system.name!r}) and of its planning model, at the initial mean (a filter or "
                                 "planner of the wrong model would act on the robot silently); build it on the same "
                                 "system, or plan on another model on purpose through system.scenario.planning_model")
        self._predictor = UKF(system)  # the predicted measurement of the filter's estimate, for the gate
        self.system, self.planner, self.strict = system, planner, strict
        self.estimator = estimator if estimator is not None else UKF(system)
        self.belief = None
        self.last_plan: PlanResult | None = None
        self.last_step: StepInfo | None = None
        self.k = -1
        self.skipped: Tensor | None = None
        self.raw_input: Tensor | None = None
        """[B, m] the last plan's input as the planner returned it (before the bounds' clipping and any fallback)."""
        self._input: Tensor | None = None
        self._batched = True

    # --------------------------------------------------------------- the loop
    def reset(self, belief: Gaussian | GaussianMixture | None = None, seed: int = 0) -> None:
        """Start from ``belief``: a Gaussian [n] (one robot; ``step`` then takes y [p] and returns u [m]), a batch
        [B], or a mixture [B] for a mixture filter; None: the system's initial belief, one robot. ``seed`` (an integer
        in [0, 2**63)) seeds the filter's own random numbers (a particle filter's)."""
        system = self.system
        if belief is None:
            belief = Gaussian(system.initial_mean, system.initial_cov)
        if not isinstance(belief, (Gaussian, GaussianMixture)):
            raise ValueError(f"Controller.reset: expected a tc.Gaussian or tc.GaussianMixture belief (or None), got "
                             f"{type(belief).__name__}")
        if len(belief.batch_shape) not in (0, 1) or (len(belief.batch_shape) == 1 and belief.batch_shape[0] == 0):
            raise ValueError(f"Controller.reset: expected a belief of one robot [n] or a batch [B >= 1, n], got batch "
                             f"shape {tuple(belief.batch_shape)}")
        batched = len(belief.batch_shape) == 1
        if not batched:  # one robot: a batch of one inside
            belief = GaussianMixture(belief.log_weights[None], belief.means[None], belief.covs[None]) \
                if isinstance(belief, GaussianMixture) else Gaussian(belief.mean[None], belief.cov[None])
        if belief.dim != system.state_dim:
            raise ValueError(f"Controller.reset: the belief has {belief.dim} states, the system {system.state_dim}")
        if belief.dtype != system.dtype:
            raise ValueError(f"Controller.reset: the belief is {belief.dtype} and the system {system.dtype}; convert "
                             "the belief (belief.to(dtype=...)) or build the system in the belief's dtype")
        if torch.device(belief.device) != torch.device(system.device):
            raise ValueError(f"Controller.reset: the belief is on {belief.device} and the system on {system.device}; "
                             "move the belief (belief.to(device=...))")
        # finite, symmetric positive definite: a filter would start from nonsense otherwise
        if isinstance(belief, GaussianMixture):
            check_finite(belief.means, "Controller.reset: the belief's means")
            weights = belief.log_weights
            if bool(torch.isnan(weights).any() | (weights == torch.inf).any()) or \
                    not bool(torch.isfinite(weights).any(-1).all()):
                raise ValueError("Controller.reset: the belief's log weights must be finite or -inf (an unused "
                                 "component), with a finite one in every mixture")
            check_spd(belief.covs, "Controller.reset: the belief's covariances")
        else:
            belief.check("Controller.reset: the belief")
        if isinstance(belief, GaussianMixture):  # taken as the filter's own belief: it must be one it can hold
            slots = getattr(getattr(self.estimator, "gaussian_sum", None), "max_components", None)
            if slots != belief.components:
                raise ValueError(f"Controller.reset: a {belief.components}-component mixture, but the filter "
                                 f"{type(self.estimator).__name__} holds " + (f"{slots} components: give it a "
                                 "Gaussian (it starts its own mixture) or a mixture of that many" if slots else
                                 "no mixture: give it a Gaussian"))
        given = seed
        try:
            seed = operator.index(seed)
        except TypeError:
            seed = None
        if seed is None or isinstance(given, bool) or not 0 <= seed < 2**63:
            raise ValueError(f"Controller.reset: seed must be an integer in [0, 2**63), got {given!r}")
        state = self._snapshot()
        try:
            self._reset(belief, batched, seed)
        except BaseException:
            self._restore(state)
            raise

    def _reset(self, belief, batched: bool, seed: int) -> None:
        self._batched = batched
        self.estimator.reset(seed)
        self.belief = self.estimator.initial(belief) if isinstance(belief, Gaussian) else belief
        self.planner.reset()
        self.k, self._input, self.last_plan, self.last_step = -1, None, None, None
        self.skipped = torch.zeros(belief.batch_shape[0], dtype=torch.int64)

    def step(self, y: Tensor | None = None, k: int | None = None, deadline: float | None = None,
             keep_tree: bool = False) -> Tensor:
        """Fold in the measurement ``y`` of step ``k`` (default: one step after the last plan) and plan there;
        the input [B, m] (one robot: [m]), inside the bounds. Before the first input, ``y`` may be None (plan on
        the prior) or the first measurement (an update without a prediction). ``deadline``: seconds for the plan
        (``Planner.plan``). ``keep_tree``: the plan keeps each robot's ``PlanTree`` (``last_plan.trees``)."""
        if self.belief is None:
            raise ValueError("Controller.step: call reset() first")
        if self.planner.perfect_information:
            raise ValueError(f"Controller.step: {self.planner.name} plans on the true state, which a controller does "
                             "not have (simulate hands it to Controller.plan)")
        k = self.k + 1 if k is None else k
        try:
            if isinstance(k, bool):
                raise TypeError
            k = operator.index(k)  # numpy integers too
        except TypeError:
            raise ValueError(f"Controller.step: k must be an integer, got {k!r}") from None
        if k < 0 or (self._input is not None and k != self.k + 1):
            raise ValueError(f"Controller.step: k must be the step after the last planned one ({self.k + 1}), got "
                             f"{k!r}: the filter predicts one step per call (pass y=None for a step without a "
                             "measurement)")
        if deadline is not None and (isinstance(deadline, bool) or not isinstance(deadline, numbers.Real)
                                     or not float(deadline) >= 0):
            raise ValueError(f"Controller.step: deadline must be a number of seconds >= 0 or None, got {deadline!r}")
        deadline = None if deadline is None else float(deadline)
        if not isinstance(keep_tree, bool):
            raise ValueError(f"Controller.step: keep_tree must be true or false, got {keep_tree!r}")
        state = self._snapshot()
        try:
            return self._step(y, k, deadline, keep_tree)
        except BaseException:  # a refused or failed call changes nothing (an interrupt neither)
            self._restore(state)
            raise

    def _step(self, y, k: int, deadline: float | None, keep_tree: bool = False) -> Tensor:
        batch = self.skipped.shape[0]
        measured = torch.zeros(batch, dtype=torch.bool)
        skipped = torch.zeros(batch, dtype=torch.bool)
        belief = self.belief  # the new belief is kept only once the plan on it has returned
        if y is not None:
            try:
                y = torch.as_tensor(y).to(self.system.device)
            except (TypeError, ValueError, RuntimeError, NotImplementedError) as error:
                raise ValueError(f"Controller.step: the measurement is not numbers on a device torch can copy from "
                                 f"({type(error).__name__}: {error})") from None
            if y.is_complex():
                raise ValueError("Controller.step: the measurement is complex; expected real numbers")
            if y.dtype == torch.bool:
                raise ValueError("Controller.step: the measurement is boolean; expected real numbers")
            y = y.to(self.system.dtype)
            y = y if self._batched else y[None]
            if y.shape != (batch, self.system.measurement_dim):
                raise ValueError(f"Controller.step: expected a measurement of shape "
                                 f"{(batch, self.system.measurement_dim) if self._batched else (self.system.measurement_dim,)}, "
                                 f"got {tuple(y.shape) if self._batched else tuple(y.shape[1:])}")
            finite = torch.isfinite(y).all(-1)
            if self.strict and not bool(finite.all()):
                raise ValueError(f"Controller.step: the measurement of step {k} is not finite for robot(s) "
                                 f"{torch.nonzero(~finite).flatten().tolist()} (strict mode)")
            belief, used = self.folded(y, k, finite)
            if self.strict and not bool((used | ~finite).all()):
                raise ValueError(f"Controller.step: the measurement of step {k} is an outlier (beyond the gate of "
                                 f"{self.gate} standard deviations) or breaks the filter for robot(s) "
                                 f"{torch.nonzero(finite & ~used).flatten().tolist()} (strict mode)")
            measured = used.cpu()
            skipped = ~measured
        elif self._input is not None:  # no measurement this step: predict only, counted as skipped
            with torch.no_grad():
                belief = self._prior(k)
            skipped = torch.ones(batch, dtype=torch.bool)
        applied = self._input
        u = self._plan_on(belief, k, deadline, keep_tree)
        failed = int(PlanStatus.NUMERICAL_FAILURE)
        fallback = ~torch.isfinite(self.raw_input).all(-1).to(u.device) | (self.last_plan.status.to(u.device) == failed)
        if bool(fallback.any()):  # a failed plan: never a non-finite input, nor a planner's stand-in, to the robot
            robots = torch.nonzero(fallback).flatten().tolist()
            if self.strict:
                raise ValueError(f"Controller.step: the plan of step {k} failed (a non-finite input, or the planner's "
                                 f"numerical failure) for robot(s) {robots} (strict mode)")
            safe = self.system.clip_input(torch.zeros_like(u)) if applied is None else applied
            u = torch.where(fallback[:, None], safe, u)
            self._input = u  # the next prediction uses the input applied
            plan = self.last_plan
            self.last_plan = dataclasses.replace(plan, input=u.to(plan.input.device), status=torch.where(
                fallback.to(plan.status.device), torch.full_like(plan.status, failed), plan.status))
        self.belief = belief
        self.skipped = self.skipped + skipped.long()
        self.last_step = StepInfo(k, measured, skipped, fallback.cpu())
        return u.clone() if self._batched else u[0].clone()

    def _snapshot(self) -> tuple:
        """What a call may change: the controller's attributes, the planner's state (``Planner.save_state``), the
        filter's attributes, and the state of the random number generators of the filter and the planner (their
        attributes and their attributes' attributes)."""
        planner = getattr(self.planner, "save_state", None)
        return (dict(vars(self)), planner() if planner else dict(getattr(self.planner, "__dict__", {})),
                dict(getattr(self.estimator, "__dict__", {})),
                [(generator, generator.get_state()) for generator in _generators(self.estimator, self.planner)])

    def _restore(self, state: tuple) -> None:
        mine, planner, estimator, generators = state
        vars(self).clear()
        vars(self).update(mine)
        if hasattr(self.planner, "restore_state"):
            self.planner.restore_state(planner)
        elif hasattr(self.planner, "__dict__"):
            vars(self.planner).clear()
            vars(self.planner).update(planner)
        if hasattr(self.estimator, "__dict__"):
            vars(self.estimator).clear()
            vars(self.estimator).update(estimator)
        for generator, generator_state in generators:
            generator.set_state(generator_state)

    # ------------------------------------------------------ the loop's pieces
    def _plan_on(self, belief, k: int, deadline: float | None, keep_tree: bool = False) -> Tensor:
        """``plan`` on the filter's planning belief of ``belief``."""
        return self.plan(self.estimator.planning_belief(belief), k, deadline, keep_tree=keep_tree)

    def plan(self, belief, k: int, deadline: float | None = None, keep_tree: bool = False) -> Tensor:
        """Plan on ``belief`` [B] at step ``k``; keeps the ``PlanResult`` and the input (clipped to the bounds), the
        next prediction's input. Returns the input [B, m]. ``keep_tree``: as ``Planner.plan``."""
        k = check_step(k, "Controller.plan")
        if not isinstance(keep_tree, bool):
            raise ValueError(f"Controller.plan: keep_tree must be true or false, got {keep_tree!r}")
        # a planner of one's own may override plan(belief, k) without a deadline or keep_tree: each is passed only
        # when asked for
        options = {} if deadline is None else {"deadline": deadline}
        if keep_tree:
            options["keep_tree"] = True
        result = self.planner.plan(belief, k, **options)
        batch = belief.batch_shape[0]
        if self.skipped is not None and batch != self.skipped.shape[0]:
            raise ValueError(f"Controller.plan: a belief of {batch} robots, but the controller was reset for "
                             f"{self.skipped.shape[0]}")
        check_plan_result(result, batch, self.system.input_dim,
                          f"Controller: {getattr(self.planner, 'name', type(self.planner).__name__)}")
        u = result.input
        self.last_plan = result
        self.raw_input = u.detach()
        self._input = self.system.clip_input(self.raw_input)
        self.k = k
        return self._input

    def _prior(self, k: int):
        """The belief predicted to step k with the last input (before the first input: the belief itself)."""
        return self.belief if self._input is None else self.estimator.predict(self.belief, self._input, k - 1)

    def filtered(self, y: Tensor, k: int):
        """The belief after the last input and the measurement y [B, p] of step k (not kept: ``commit``); before
        the first input, the update of the current belief alone."""
        with torch.no_grad():
            prior = self._prior(k)
            return self.estimator.update(prior, y, k)

    def folded(self, y: Tensor, k: int, finite: Tensor):
        """``filtered``, and [B] bool: the rows whose measurement was used. A row whose measurement is not finite
        ([B] bool ``finite`` False), beyond the ``gate``, or whose update gives no usable estimate (non-finite or
        invalid), is only predicted."""
        with torch.no_grad():
            prior = self._prior(k)
            safe = y if bool(finite.all()) else torch.where(finite[:, None], y, torch.zeros_like(y))
            if self.gate is not None:  # an outlier would move the belief where no later measurement brings it back
                prediction = self._predictor.predict_measurement(self.estimator.estimate(prior), k)
                spread = prediction.cov.diagonal(dim1=-2, dim2=-1).clamp_min(torch.finfo(y.dtype).tiny).sqrt()
                finite = finite & ((safe - prediction.mean).abs() <= self.gate * spread).all(-1)
            updated = self.estimator.update(prior, safe, k)
            estimate = self.estimator.estimate(updated)
            used = finite & estimate.valid & torch.isfinite(estimate.mean).all(-1) & \
                torch.isfinite(estimate.cov).flatten(-2).all(-1)
            return (updated if bool(used.all()) else updated.where(used, prior)), used

    def commit(self, belief, rows: Tensor) -> None:
        """Take ``belief`` [B] as the controller's belief for the ``rows`` [B] bool; the others keep theirs."""
        self.belief = belief.where(rows, self.belief)

    @property
    def estimate(self) -> Gaussian:
        """The filter's Gaussian estimate of the current belief [B]."""
        return self.estimator.estimate(self.belief)


def same_model(a: System, b: System) -> bool:
    """Whether two systems are the same model as far as a filter or a planner can tell: the same object, or the same
    dimensions, dtype and device, and the same f and h (values and shapes) for one robot at the initial mean of ``a``,
    at its input bounds and their midpoint, steps 0 and 1. Two calls of ``tc.systems.tunnel()`` are the same model;
    the tunnel and the unknown-gain integrator are not (their cost, noise and bounds may differ: a planner may plan
    on its own). Where the functions cannot be compared so (one raises), they are taken to be the same."""
    if a is b:
        return True
    if (a.state_dim, a.input_dim, a.measurement_dim, a.dtype, a.device) != \
            (b.state_dim, b.input_dim, b.measurement_dim, b.dtype, b.device):
        return False
    x = a.initial_mean[None]
    low, high = (bound.clamp(-1e3, 1e3)[None] for bound in (a.input_lower, a.input_upper))

    def close(p: Tensor, q: Tensor) -> bool:
        return p.shape == q.shape and torch.allclose(p, q, rtol=1e-9, atol=1e-12, equal_nan=True)
    try:
        with torch.no_grad():
            return all(close(a.dynamics(x, u, k), b.dynamics(x, u, k)) and close(a.measure(x, k), b.measure(x, k))
                       for u in (low, high, 0.5 * (low + high)) for k in (0, 1))
    except Exception:  # noqa: BLE001 - a function that cannot take this probe: no verdict, no refusal
        return True


def _generators(*owners) -> list[torch.Generator]:
    """The torch generators among the attributes of ``owners`` and of their attributes (a filter's, one it wraps)."""
    found, seen = [], set()
    for owner in owners:
        for value in getattr(owner, "__dict__", {}).values():
            for item in [value, *getattr(value, "__dict__", {}).values()] if not isinstance(value, Tensor) else [value]:
                if isinstance(item, torch.Generator) and id(item) not in seen:
                    seen.add(id(item))
                    found.append(item)
    return found
