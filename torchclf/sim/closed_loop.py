"""Closed-loop Monte Carlo: true system, noisy sensor, UKF estimator and planner, all runs batched.

Common random numbers: the standard-normal draws (initial state, process and
measurement noise) depend only on the seed, the number of runs and steps, and
the dimensions, never on the planner. Every method therefore meets the same
noise, and paired differences between methods have small variance.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from enum import IntEnum
from typing import Callable

import torch
from torch import Tensor

from ..beliefs.gaussian import Gaussian, robust_cholesky
from ..beliefs.mixture import GaussianMixture
from ..planners.base import Planner, PlanStatus
from ..models.system import System
from ..filters.ukf import UKF
from .controller import Controller

log = logging.getLogger(__name__)
Progress = Callable[[int, int, int], None]  # (steps done, steps, safety stops so far)


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """Records of a closed-loop simulation. After a run's safety stop its entries are NaN."""

    method: str
    seed: int | list[int]
    """The seed of the common random numbers (a list for pooled results, one per block of runs)."""
    true_states: Tensor
    """[runs, steps+1, n] x_0 .. x_T; a stopped run's last entry is the state that crossed the limit."""
    means: Tensor
    """[runs, steps+1, n] estimate means (index k: the estimate the planner saw at step k)."""
    covs: Tensor
    """[runs, steps+1, n, n] estimate covariances."""
    inputs: Tensor
    """[runs, steps, m] applied inputs."""
    stage_costs: Tensor
    """[runs, steps] realized g_k(x_k, u_k) on the true state."""
    expected_costs: Tensor
    """[runs, steps] the planner's own expected cost at each step."""
    statuses: Tensor
    """[runs, steps] PlanStatus codes (-1 after a stop)."""
    planning_time: Tensor
    """[steps] wall time (s) of the batched plan call at each step, for all runs together."""
    stop_step: Tensor
    """[runs] int64: the step k whose true state x_k crossed the safety limit, -1 if none."""
    complete: bool
    """False if the simulation was interrupted; the records then hold the steps completed."""
    estimator_valid: Tensor | None = None
    """[runs, steps] bool: the estimator's update after step k kept a positive definite covariance
    (True after a stop); None for records that predate it."""
    failure: Tensor | None = None
    """[runs] int64 ``Failure`` code: 0 for a run that ended normally or with a safety stop; else the
    part that produced NaN or inf (the true system, the estimator or the planner). None: no failures."""
    failed_step: Tensor | None = None
    """[runs] int64: the step at which a failed run was stopped, -1 if it did not fail."""
    mixture_weights: Tensor | None = None
    """[runs, steps, K] for a mixture estimator: the normalized component weights at step k (0 for an
    unused slot) of the Gaussian-sum filter's own mixture, or of the mixture a particle filter's particles
    were fitted by for the planner; None for a Gaussian estimator. ``means`` and ``covs`` are its moments."""
    mixture_means: Tensor | None = None
    """[runs, steps, K, n] the component means."""
    mixture_covs: Tensor | None = None
    """[runs, steps, K, n, n] the component covariances."""
    violations: Tensor | None = None
    """[runs, steps+1] float64: 1 where the true state x_k violates the system's state constraints, 0 where
    it keeps them, NaN once the run has stopped; None for a system without state constraints."""
    stop_charges: Tensor | None = None
    """[runs, steps] what a stopped run is charged for each step it did not run: the stage cost g_k(x_s, 0) at the
    state x_s where it stopped, with zero input (clipped to the input bounds): the robot stands at the safety
    limit. NaN for the steps a run executed and for runs that did not stop (``stop_charges_of``). None for
    records written before the stop-adjusted cost existed."""

    planned_violations: Tensor | None = None
    """[runs, steps, K] what the plan of step k predicted it risks: the largest P(violation | component i) over its
    horizon, per component of the belief the planner saw (``PlanResult.violation``; K = 1 for a Gaussian); NaN after
    a stop. None for a planner that does not report it (one without a chance constraint) and for older records."""

    trees: dict | None = None
    """{k: the ``PlanTree`` of every run [runs]} at the steps ``simulate(keep_trees=...)`` named (stopped runs
    included: their plans are not applied); in memory only, not written with the records. None: none kept."""

    FIELDS = ("true_states", "means", "covs", "inputs", "stage_costs", "expected_costs", "statuses",
              "planning_time", "stop_step", "estimator_valid", "failure", "failed_step",
              "mixture_weights", "mixture_means", "mixture_covs", "violations", "stop_charges", "planned_violations")

    @property
    def failed(self) -> Tensor:
        """[runs] bool: the run ended in a numerical failure (kept out of the cost statistics)."""
        if self.failure is None:
            return torch.zeros(self.runs, dtype=torch.bool)
        return self.failure > 0

    def to_dict(self) -> dict:
        """Every record as nested lists (NaN as None), lossless through JSON: ``from_dict`` inverts it."""
        out = {"method": self.method, "seed": self.seed, "complete": self.complete,
               "dtype": str(self.true_states.dtype).removeprefix("torch.")}
        for name in self.FIELDS:
            value = getattr(self, name)
            out[name] = None if value is None else json_ready(value.cpu().tolist())
        return out

    @classmethod
    def from_dict(cls, data: dict) -> "SimulationResult":
        """Rebuild the tensors written by ``to_dict`` (bit for bit)."""
        dtype = getattr(torch, data["dtype"])
        kinds = {"statuses": torch.int64, "stop_step": torch.int64, "estimator_valid": torch.bool,
                 "planning_time": torch.float64, "failure": torch.int64, "failed_step": torch.int64,
                 "violations": torch.float64}
        values = {}
        for name in cls.FIELDS:
            raw = data.get(name)
            if raw is None:
                values[name] = None
                continue
            kind = kinds.get(name, dtype)
            values[name] = torch.tensor(_from_json(raw) if kind.is_floating_point else raw, dtype=kind)
        return cls(method=data["method"], seed=data["seed"], complete=data["complete"], **values)

    @staticmethod
    def concatenate(results: list["SimulationResult"], method: str | None = None) -> "SimulationResult":
        """Pool results of the same method and sizes (e.g. one per seed) into one, runs stacked in order.
        ``seed`` becomes the list of seeds; ``planning_time`` [steps * len(results)] all plan calls."""
        if len({(r.steps, r.true_states.shape[1]) for r in results}) != 1:
            raise ValueError("SimulationResult.concatenate: the results differ in their number of steps")
        cat = lambda name, dim=0: torch.cat([getattr(r, name) for r in results], dim)  # noqa: E731
        optional = lambda name: None if any(getattr(r, name) is None for r in results) else cat(name)  # noqa: E731
        return SimulationResult(
            method=method or results[0].method, seed=[r.seed for r in results], true_states=cat("true_states"),
            means=cat("means"), covs=cat("covs"), inputs=cat("inputs"), stage_costs=cat("stage_costs"),
            expected_costs=cat("expected_costs"), statuses=cat("statuses"), planning_time=cat("planning_time"),
            stop_step=cat("stop_step"), complete=all(r.complete for r in results),
            estimator_valid=optional("estimator_valid"), failure=optional("failure"), failed_step=optional("failed_step"),
            mixture_weights=optional("mixture_weights"), mixture_means=optional("mixture_means"),
            mixture_covs=optional("mixture_covs"), violations=optional("violations"),
            stop_charges=optional("stop_charges"), planned_violations=optional("planned_violations"))

    @property
    def runs(self) -> int:
        return self.stage_costs.shape[0]

    @property
    def steps(self) -> int:
        return self.stage_costs.shape[1]

    @property
    def total_cost(self) -> Tensor:
        """[runs] realized cost sum_k g_k(x_k, u_k) over the steps each run executed; NaN for a failed run."""
        total = self.stage_costs.nan_to_num(0.0).sum(-1)
        return torch.where(self.failed.to(total.device), torch.full_like(total, float("nan")), total)

    @property
    def stop_adjusted_cost(self) -> Tensor:
        """[runs] the stop-adjusted cost: ``total_cost`` plus, for a run that stopped, the stage cost of standing at
        the state where it stopped, with zero input, for every remaining step (``stop_charges``). Equals
        ``total_cost`` for runs that did not stop; NaN for a failed run. ValueError for an old record that has
        stopped runs but no ``stop_charges`` (its stop-adjusted cost is unknown: rerun it)."""
        total = self.total_cost
        if self.stop_charges is None:
            if self._charged_stops():
                raise ValueError(f"{self.method}: the record has safety stops but no stop_charges (written before the "
                                 "stop-adjusted cost existed); rerun it, or use cost='executed'")
            return total
        return total + self.stop_charges.nan_to_num(0.0).sum(-1).to(total.dtype)

    def _charged_stops(self) -> bool:
        """Whether some run stopped before the last recorded step (a stop the stop-adjusted cost charges)."""
        return bool(((self.stop_step >= 0) & (self.stop_step < self.steps)).any())

    def cost(self, kind: str = "stop-adjusted") -> Tensor:
        """[runs] ``stop_adjusted_cost`` ("stop-adjusted") or ``total_cost`` ("executed")."""
        return {"stop-adjusted": lambda: self.stop_adjusted_cost, "executed": lambda: self.total_cost}[
            check_cost_kind(kind)]()

    @property
    def safety_stops(self) -> int:
        return int((self.stop_step >= 0).sum())

    def summary(self) -> dict:
        """Across runs: total realized cost (mean, std, 95% CI), per-step costs, stops, det(cov),
        mean |estimate mean| per step and state [steps+1][n], planning time.

        The 95% CI is mean +- 1.96 std / sqrt(runs) (normal approximation).
        In ``total_cost_*`` stopped runs contribute the cost of the steps they executed; ``stop_adjusted_cost_*``
        (None for an old record without ``stop_charges``) charges them for standing where they stopped for the
        remaining steps. Failed runs are counted and listed, and kept out of the cost statistics.
        """
        runs = self.runs
        failed = self.failed
        total = self.total_cost.double()[~failed.to(self.total_cost.device)]
        counted = total.shape[0]
        std = float(total.std()) if counted > 1 else (0.0 if counted else float("nan"))
        half_width = 1.96 * std / math.sqrt(counted) if counted > 1 else float("nan")
        adjusted_known = counted > 0 and (self.stop_charges is not None or not self._charged_stops())
        adjusted = (self.stop_adjusted_cost if adjusted_known else self.total_cost).double()[
            ~failed.to(self.total_cost.device)]
        adjusted_std = float(adjusted.std()) if counted > 1 else 0.0
        adjusted_half = 1.96 * adjusted_std / math.sqrt(counted) if counted > 1 else float("nan")
        codes = [] if self.failure is None else self.failure.tolist()
        statuses = self.statuses[self.statuses >= 0]
        det = torch.linalg.det(self.covs.double().nan_to_num(0.0))
        det = torch.where(torch.isnan(self.covs.flatten(-2)).any(-1), torch.full_like(det, float("nan")), det)
        return {
            "method": self.method, "seed": self.seed, "runs": runs, "steps": self.steps, "complete": self.complete,
            "total_cost_mean": float(total.mean()) if counted else float("nan"), "total_cost_std": std,
            "total_cost_ci95": [float(total.mean()) - half_width, float(total.mean()) + half_width],
            "mean_cost_per_step": float(total.mean()) / max(self.steps, 1),
            "total_cost_median": float(total.median()) if counted else float("nan"),
            "stop_adjusted_cost_mean": float(adjusted.mean()) if adjusted_known else None,
            "stop_adjusted_cost_std": adjusted_std if adjusted_known else None,
            "stop_adjusted_cost_ci95": [float(adjusted.mean()) - adjusted_half, float(adjusted.mean()) + adjusted_half]
            if adjusted_known else None,
            "stop_adjusted_cost_median": float(adjusted.median()) if adjusted_known else None,
            "stage_cost_per_step": self.stage_costs.double().nanmean(0).tolist(),
            "safety_stops": self.safety_stops,
            "stop_steps": self.stop_step.tolist(),
            "mean_det_cov_per_step": det.nanmean(0).tolist(),
            "mean_abs_estimate_per_step": self.means.double().abs().nanmean(0).tolist(),
            "median_planning_time_s": float(self.planning_time.median()) if self.steps else float("nan"),
            "failed_runs": int(failed.sum()), "failed_run_indices": torch.nonzero(failed).flatten().tolist(),
            "failures_by_cause": {cause.name.lower(): codes.count(int(cause)) for cause in Failure if cause},
            "runs_in_cost": counted,
            "plan_status_counts": {status.name: int((statuses == int(status)).sum()) for status in PlanStatus},
            "invalid_estimator_updates": None if self.estimator_valid is None else int((~self.estimator_valid).sum()),
            "runs_with_invalid_estimator_update": None if self.estimator_valid is None
            else int((~self.estimator_valid).any(-1).sum()),
            **self._violation_summary(),
        }

    def _violation_summary(self) -> dict:
        """The realized constraint violations: the rate per step (over the runs still going at step k), its
        largest value, and the runs that violated at some step. Nothing for a system without constraints."""
        if self.violations is None:
            return {}
        rate = self.violations.nanmean(0)
        return {"violation_rate_per_step": rate.tolist(),
                "violation_rate_max": float(rate.nan_to_num(0.0).max()) if rate.numel() else 0.0,
                "runs_with_violation": int((self.violations.nan_to_num(0.0) > 0).any(-1).sum())}


class Failure(IntEnum):
    """Why a run ended as a failed run (``SimulationResult.failure``)."""

    NONE = 0
    SYSTEM = 1
    """The true system's state or measurement became NaN or inf, or its noise covariance lost definiteness."""
    ESTIMATOR = 2
    """The estimator's mean or covariance became NaN or inf, or its update lost positive definiteness."""
    PLANNER = 3
    """The planner's input or the realized stage cost was not finite."""


def json_ready(values):
    """Nested lists, tuples and dicts with NaN/inf replaced by None (valid JSON)."""
    if isinstance(values, (list, tuple)):
        return [json_ready(v) for v in values]
    if isinstance(values, dict):
        return {k: json_ready(v) for k, v in values.items()}
    if isinstance(values, float) and not math.isfinite(values):
        return None
    return values


def _from_json(values):
    """Inverse of ``json_ready`` for float records: None -> NaN."""
    if isinstance(values, list):
        return [_from_json(v) for v in values]
    return float("nan") if values is None else values


def paired_normal_statistics(a: Tensor, b: Tensor) -> dict:
    """Normal theory for one comparison: mean of a - b [runs] over paired runs, its standard error, 95% CI and
    whether it excludes 0 (a table of many comparisons uses ``report.stats``: bootstrap and Holm).
    A pair with a NaN (a failed run) is left out; ``pairs`` counts the pairs used."""
    difference = (a - b).double()
    difference = difference[torch.isfinite(difference)]
    pairs = difference.shape[0]
    mean = float(difference.mean()) if pairs else float("nan")
    se = float(difference.std() / math.sqrt(pairs)) if pairs > 1 else float("nan")
    return {"mean": mean, "se": se, "ci95": [mean - 1.96 * se, mean + 1.96 * se], "significant": abs(mean) > 1.96 * se,
            "pairs": pairs}


COST_KINDS = ("stop-adjusted", "executed")
"""The per-run costs a comparison can use: the stop-adjusted cost (the default) or the executed cost."""


def check_cost_kind(kind: str) -> str:
    """``kind`` if it is one of ``COST_KINDS``; ValueError naming them otherwise."""
    if kind not in COST_KINDS:
        raise ValueError(f"cost must be one of {', '.join(map(repr, COST_KINDS))}, got {kind!r}")
    return kind


def paired_difference(a: SimulationResult, b: SimulationResult, cost: str = "stop-adjusted") -> dict:
    """``paired_normal_statistics`` of a's cost minus b's, run by run: the same seed, so the same noise in each pair.
    ``cost``: "stop-adjusted" (``stop_adjusted_cost``, the default) or "executed" (``total_cost``)."""
    check_cost_kind(cost)
    if a.runs != b.runs or a.seed != b.seed:
        raise ValueError(f"paired_difference: results are not paired (runs {a.runs} vs {b.runs}, seed {a.seed} vs {b.seed})")
    return {"a": a.method, "b": b.method, "cost": cost, **paired_normal_statistics(a.cost(cost), b.cost(cost))}


def stop_charges_of(system: System, true_states: Tensor, stop_step: Tensor, steps: int) -> Tensor:
    """[runs, steps] the charge of each step a stopped run did not run: g_k(x_s, u0) for k >= s, where s is its stop
    step, x_s [n] the state that crossed the limit (``true_states`` [runs, >= s+1, n]) and u0 zero input clipped to
    the input bounds; NaN for steps k < s and for runs that did not stop (s = -1)."""
    runs, n = true_states.shape[0], true_states.shape[-1]
    stopped = (stop_step >= 0) & (stop_step < steps)
    index = stop_step.clamp(0, true_states.shape[1] - 1).to(true_states.device)
    x_stop = true_states.gather(1, index.view(runs, 1, 1).expand(runs, 1, n)).squeeze(1).nan_to_num(0.0)
    u0 = system.clip_input(torch.zeros(runs, system.input_dim, dtype=true_states.dtype, device=true_states.device))
    charges = torch.full((runs, steps), float("nan"), dtype=true_states.dtype, device=true_states.device)
    with torch.no_grad():
        for k in range(steps):
            charged = (stopped & (k >= stop_step)).to(true_states.device)
            charges[:, k] = torch.where(charged, system.cost.stage(x_stop, u0, k), float("nan"))
    return charges


def standard_normal_draws(runs: int, steps: int, state_dim: int, measurement_dim: int, seed: int):
    """The common random numbers: z0 [runs, n], process [runs, steps, n], measurement [runs, steps, p]."""
    generator = torch.Generator().manual_seed(seed)
    initial = torch.randn(runs, state_dim, generator=generator, dtype=torch.float64)
    process = torch.randn(runs, steps, state_dim, generator=generator, dtype=torch.float64)
    measurement = torch.randn(runs, steps, measurement_dim, generator=generator, dtype=torch.float64)
    return initial, process, measurement


def _stopped_at(stop_step: Tensor, k: int, device) -> Tensor:
    """[runs, 1] True for the runs whose safety stop is at step k: their crossing state is recorded."""
    return (stop_step == k).to(device).unsqueeze(-1)


def _scaled(cov: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
    """A draw of N(0, cov) from standard normals z [..., d] (cov [d, d] or [..., d, d]), and whether
    cov was positive definite ([...] bool; a noise model can turn indefinite at run time)."""
    factor, ok = robust_cholesky(cov)
    return (factor @ z.unsqueeze(-1)).squeeze(-1), ok


def measured(system: System, x: Tensor, z: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """The measurement y = h(x, k) + v of true states x [R, n] at step k, with v drawn from the standard normals
    z [R, p] (``standard_normal_draws``), and [R] bool: R(x, k) was positive definite."""
    noise, ok = _scaled(system.measurement_cov(x, k), z)
    return system.measure(x, k) + noise, ok


def simulate(system: System, planner: Planner, runs: int, steps: int, seed: int, estimator: UKF | None = None,
             progress: Progress | None = None, keep_trees=None, stop_after: int | None = None) -> SimulationResult:
    """Simulate ``runs`` closed loops of ``steps`` steps, all as one batch.

    The simulator is the true system plus a ``Controller`` (the filter and the planner, as a robot runs them).
    Each step: plan on the current estimate; apply the input to the true
    system with process noise; measure with measurement noise; UKF predict and
    update. A run whose true state fails ``system.safe`` (``is_safe``, else the state constraints) stops there; the
    others go on. Ctrl-C returns the steps completed, marked incomplete.

    A planner with ``perfect_information`` (the Oracle) plans on the true state;
    the estimator still runs, so its records stay comparable.

    ``keep_trees``: steps (integers in 0..steps-1) whose plans keep every run's ``PlanTree`` (``result.trees``; a
    tree planner's, ``Planner.keeps_trees``); the plans are the same. ``stop_after``: simulate only the first
    ``stop_after`` steps of the ``steps``-step simulation (its noise is drawn for all ``steps``, so those steps
    are the full simulation's, bit for bit); the result holds them and is marked incomplete.
    """
    if not isinstance(runs, int) or runs < 1 or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"simulate: runs and steps must be integers >= 1, got runs={runs!r}, steps={steps!r}")
    if stop_after is not None and (isinstance(stop_after, bool) or not isinstance(stop_after, int)
                                   or not 1 <= stop_after <= steps):
        raise ValueError(f"simulate: stop_after must be an integer in 1..{steps} or None, got {stop_after!r}")
    if isinstance(keep_trees, (int, str)) or (keep_trees is not None and not hasattr(keep_trees, "__iter__")):
        raise ValueError(f"simulate: keep_trees must be a collection of steps (e.g. range(3, 6)) or None, got "
                         f"{keep_trees!r}")
    keep_trees = set() if keep_trees is None else set(keep_trees)
    if any(isinstance(k, bool) or not isinstance(k, int) or not 0 <= k < steps for k in keep_trees):
        raise ValueError(f"simulate: keep_trees must be steps in 0..{steps - 1}, got {sorted(keep_trees, key=str)}")
    if keep_trees and not getattr(planner, "keeps_trees", False):
        raise ValueError(f"simulate: {planner.name} builds no belief tree, so keep_trees has none to keep")
    lookahead = getattr(getattr(planner, "settings", None), "horizon", 0) or 0  # the planners' look beyond steps
    for checked in {id(system): system, id(system.model): system.model}.values():
        checked.check_constraints(steps + lookahead)
    ukf = estimator or UKF(system)
    controller = Controller(system, planner, ukf)  # the filter and the planner, as on a robot
    dtype, device = system.dtype, system.device
    n, m, p = system.state_dim, system.input_dim, system.measurement_dim
    z0, zw, zv = (t.to(dtype=dtype, device=device) for t in standard_normal_draws(runs, steps, n, p, seed))
    nan = float("nan")
    true_states = torch.full((runs, steps + 1, n), nan, dtype=dtype, device=device)
    means, covs = torch.full_like(true_states, nan), torch.full((runs, steps + 1, n, n), nan, dtype=dtype, device=device)
    inputs = torch.full((runs, steps, m), nan, dtype=dtype, device=device)
    stage_costs = torch.full((runs, steps), nan, dtype=dtype, device=device)
    expected_costs = torch.full_like(stage_costs, nan)
    statuses = torch.full((runs, steps), -1, dtype=torch.int64)
    estimator_valid = torch.ones((runs, steps), dtype=torch.bool)
    failure = torch.zeros(runs, dtype=torch.int64)
    failed_step = torch.full((runs,), -1, dtype=torch.int64)
    planning_time = torch.full((steps,), nan, dtype=torch.float64)
    stop_step = torch.full((runs,), -1, dtype=torch.int64)
    mixtures: dict[str, Tensor] = {}  # the mixture records, allocated at the first step that has one
    planned: dict[str, Tensor] = {}  # the plans' predicted violations, allocated at the first plan that reports them

    x = system.initial_mean + _scaled(system.initial_cov, z0)[0]
    controller.reset(Gaussian(system.initial_mean.expand(runs, n), system.initial_cov.expand(runs, n, n)), seed)
    estimate = controller.estimate
    active = torch.ones(runs, dtype=torch.bool, device=device)
    violations = None if system.state_constraints is None else torch.full((runs, steps + 1), nan, dtype=torch.float64)
    if system.has_safety_check:
        unsafe = ~system.safe(x, 0)
        stop_step[unsafe.cpu()] = 0
        active = active & ~unsafe
    planner.prepare(steps)
    done, complete = 0, True
    trees: dict[int, tuple] = {}
    try:
        for k in range(steps if stop_after is None else stop_after):
            keep = active.unsqueeze(-1)
            _record_violations(violations, system, x, k, active | _stopped_at(stop_step, k, device).squeeze(-1))
            true_states[:, k] = torch.where(keep | _stopped_at(stop_step, k, device), x, nan)
            means[:, k] = torch.where(keep, estimate.mean, nan)
            covs[:, k] = torch.where(keep.unsqueeze(-1), estimate.cov, nan)
            # a perfect-information reference (Oracle) is handed the true state, with zero covariance
            belief = controller.belief
            seen = Gaussian(x, torch.zeros_like(estimate.cov)) if planner.perfect_information else ukf.planning_belief(belief)
            _record_mixture(mixtures, belief if isinstance(belief, GaussianMixture) else seen, k, steps, active)
            tick = time.perf_counter()
            u = controller.plan(seen, k, keep_tree=k in keep_trees)
            planning_time[k] = time.perf_counter() - tick
            result = controller.last_plan
            if k in keep_trees:
                trees[k] = result.trees
            with torch.no_grad():
                inputs[:, k] = torch.where(keep, u, nan)
                stage_costs[:, k] = torch.where(active, system.cost.stage(x, u, k), nan)
                expected_costs[:, k] = torch.where(active, result.expected_cost.detach(), nan)
                statuses[:, k] = torch.where(active.cpu(), result.status.cpu(), -1)
                if result.violation is not None:
                    _record_step(planned, "violations", result.violation.detach(), k, steps, active)

                predicted_true = system.dynamics(x, u, k)
                process, process_ok = _scaled(system.process_cov(predicted_true, k), zw[:, k])
                x_next = predicted_true + process
                y, noise_ok = measured(system, x_next, zv[:, k], k + 1)
                posterior = controller.filtered(y, k + 1)
                posterior_estimate = ukf.estimate(posterior)
                estimator_valid[:, k] = (posterior_estimate.valid | ~active).cpu()
                # a run that breaks numerically ends here as a failed run, never as a cheap total
                causes = [(Failure.PLANNER, ~torch.isfinite(u).all(-1) | ~torch.isfinite(stage_costs[:, k])),
                          (Failure.SYSTEM, ~(torch.isfinite(x_next).all(-1) & torch.isfinite(y).all(-1)
                                             & process_ok & noise_ok)),
                          (Failure.ESTIMATOR, ~(torch.isfinite(posterior_estimate.mean).all(-1) & posterior_estimate.valid
                                                & torch.isfinite(posterior_estimate.cov).flatten(-2).all(-1)))]
                for cause, broken in causes:
                    newly = (active & broken).cpu() & (failure == 0)
                    failure[newly] = int(cause)
                    failed_step[newly] = k
                active = active & (failure == 0).to(device)
                keep = active.unsqueeze(-1)
                x = torch.where(keep, x_next, x)
                controller.commit(posterior, active)
                estimate = posterior_estimate.where(active, estimate)
                if system.has_safety_check:
                    crashed = active & ~system.safe(x, k + 1)
                    stop_step[crashed.cpu()] = k + 1
                    active = active & ~crashed
            done = k + 1
            if progress is not None:
                progress(done, steps, int((stop_step >= 0).sum()))
    except KeyboardInterrupt:
        complete = False
        log.warning("simulation of %s interrupted after %d of %d steps", planner.name, done, steps)
    complete = complete and done == steps
    keep = active.unsqueeze(-1)
    _record_violations(violations, system, x, done, active | _stopped_at(stop_step, done, device).squeeze(-1))
    true_states[:, done] = torch.where(keep | _stopped_at(stop_step, done, device), x, nan)
    means[:, done] = torch.where(keep, estimate.mean, nan)
    covs[:, done] = torch.where(keep.unsqueeze(-1), estimate.cov, nan)
    return SimulationResult(
        method=planner.name, seed=seed, true_states=true_states[:, :done + 1], means=means[:, :done + 1],
        covs=covs[:, :done + 1], inputs=inputs[:, :done], stage_costs=stage_costs[:, :done],
        expected_costs=expected_costs[:, :done], statuses=statuses[:, :done], planning_time=planning_time[:done],
        stop_step=stop_step, complete=complete, estimator_valid=estimator_valid[:, :done], failure=failure,
        failed_step=failed_step, **{f"mixture_{name}": value[:, :done] for name, value in mixtures.items()},
        violations=None if violations is None else violations[:, :done + 1],
        stop_charges=stop_charges_of(system, true_states[:, :done + 1], stop_step, done),
        planned_violations=planned["violations"][:, :done] if "violations" in planned else None,
        trees=trees or None)


def _record_violations(records: Tensor | None, system: System, x: Tensor, k: int, alive: Tensor) -> None:
    """records[:, k] = 1 where x [runs, n] violates the state constraints at step k, 0 where not; NaN where not alive."""
    if records is None:
        return
    with torch.no_grad():
        violated = system.violates(x, k).to(torch.float64)
        records[:, k] = torch.where(alive.cpu(), violated.cpu(), float("nan"))


def _record_mixture(records: dict[str, Tensor], belief, k: int, steps: int, active: Tensor) -> None:
    """Keep the mixture of step k (weights, means, covariances; NaN for stopped runs), if ``belief`` is one."""
    if not isinstance(belief, GaussianMixture):
        return
    with torch.no_grad():
        for name, value in {"weights": belief.weights, "means": belief.means, "covs": belief.covs}.items():
            _record_step(records, name, value, k, steps, active)


def _record_step(records: dict[str, Tensor], name: str, value: Tensor, k: int, steps: int, active: Tensor) -> None:
    """records[name][:, k] = value [runs, ...] (NaN for stopped runs), allocated [runs, steps, ...] at its first step."""
    if name not in records:
        records[name] = torch.full((value.shape[0], steps, *value.shape[1:]), float("nan"), dtype=value.dtype,
                                   device=value.device)
    mask = active.reshape(-1, *([1] * (value.ndim - 1)))
    records[name][:, k] = torch.where(mask, value, float("nan"))
