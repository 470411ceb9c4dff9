"""Replaying a finished simulation: the measurements it drew, any filter run on them, and the point of no return.

A ``SimulationResult`` keeps the true states and the applied inputs, and the common random numbers follow from
its seed, so the measurements every run's filter was given can be rebuilt exactly (``rebuild_measurements``).
Any filter can then be run on them with the recorded inputs (``replay``): the method's own filter reproduces the
recorded estimates, and a large particle filter gives the exact posterior to compare them with, e.g. how much
weight the belief put on the true side of the tunnel before a safety stop. ``escape_lost`` finds the steps from
which no constant input at the bounds keeps the noise-free true state safe.

Shapes: R runs, T steps, n states, m inputs, p measurements.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..beliefs.gaussian import Gaussian
from ..beliefs.mixture import GaussianMixture
from ..filters.particle import ParticleBelief
from ..models.system import System
from .closed_loop import SimulationResult, measured, standard_normal_draws


@dataclass(frozen=True)
class HalfSpace:
    """The event a'x > b for a state x [n]: e.g. ``HalfSpace.coordinate(0, 2)``, the tunnel's right half x > 0."""

    normal: tuple[float, ...]
    """a [n]."""
    offset: float = 0.0
    """b."""

    def __post_init__(self) -> None:
        normal = tuple(float(v) for v in self.normal)
        if not normal or not all(math.isfinite(v) for v in normal) or not any(normal):
            raise ValueError(f"HalfSpace.normal: must be finite numbers, not all zero, got {self.normal!r}")
        if isinstance(self.offset, bool) or not math.isfinite(float(self.offset)):
            raise ValueError(f"HalfSpace.offset: must be a finite number, got {self.offset!r}")
        object.__setattr__(self, "normal", normal)
        object.__setattr__(self, "offset", float(self.offset))

    @classmethod
    def coordinate(cls, index: int, dim: int, threshold: float = 0.0) -> "HalfSpace":
        """x[index] > threshold for states of ``dim`` entries."""
        if not (isinstance(index, int) and 0 <= index < dim):
            raise ValueError(f"HalfSpace.coordinate: index must be in 0..{dim - 1}, got {index!r}")
        return cls(tuple(1.0 if i == index else 0.0 for i in range(dim)), threshold)

    def _a(self, like: Tensor) -> Tensor:
        if like.shape[-1] != len(self.normal):
            raise ValueError(f"HalfSpace: the normal has {len(self.normal)} entries, the states {like.shape[-1]}")
        return torch.tensor(self.normal, dtype=like.dtype, device=like.device)

    def holds(self, x: Tensor) -> Tensor:
        """[...] bool for states x [..., n]."""
        return x @ self._a(x) > self.offset  # a product, not (x * a).sum(-1): a particle cloud's reduction is slow

    def probability(self, belief) -> Tensor:
        """P(a'x > b) [...] under a Gaussian, a GaussianMixture (closed form per component) or a ParticleBelief."""
        if isinstance(belief, ParticleBelief):
            return belief.probability(self.holds)
        if isinstance(belief, Gaussian):
            belief = GaussianMixture.from_gaussian(belief)
        a = self._a(belief.means)

        def tail(means: Tensor, covs: Tensor) -> Tensor:
            spread = (a @ covs @ a).clamp_min(0).sqrt()
            margin = (means * a).sum(-1) - self.offset
            z = margin / spread.clamp_min(torch.finfo(spread.dtype).tiny)
            tail = torch.where(spread > 0, 0.5 * torch.erfc(-z / math.sqrt(2)), (margin > 0).to(means.dtype))
            return torch.where(torch.isfinite(spread) & torch.isfinite(margin), tail, math.nan)  # no verdict on NaN

        return belief.probability(tail)


def _seed_of(result: SimulationResult) -> int:
    if not isinstance(result.seed, int) or isinstance(result.seed, bool):
        raise ValueError(f"replay: a result of one seed is needed, got seed {result.seed!r} (split pooled results "
                         "by seed first)")
    if not result.complete:
        raise ValueError("replay: an interrupted simulation (complete = False) holds fewer steps than its noise was "
                         "drawn for, so its measurements cannot be rebuilt; resume it first")
    return result.seed


def ran(result: SimulationResult) -> Tensor:
    """[R, T] bool: the run applied step k's input and its filter took the measurement of step k + 1 (not after a
    safety stop, nor at or after a numerical failure)."""
    applied = torch.isfinite(result.inputs).all(-1).cpu()
    if result.failed_step is not None:
        failed = result.failed_step.cpu()[:, None]
        applied = applied & ~((failed >= 0) & (torch.arange(result.steps)[None, :] >= failed))
    return applied


def rebuild_measurements(system: System, result: SimulationResult) -> Tensor:
    """[R, T, p]: entry k is the measurement of step k + 1 that a run's filter took after step k's input, rebuilt
    from ``result``'s seed and recorded true states with ``system`` (the true system it ran on); NaN where the run
    did not take it (``ran``)."""
    seed = _seed_of(result)
    runs, steps = result.runs, result.steps
    if result.true_states.shape[-1] != system.state_dim:
        raise ValueError(f"rebuild_measurements: the result has {result.true_states.shape[-1]} states, the system "
                         f"{system.state_dim}")
    _, _, zv = standard_normal_draws(runs, steps, system.state_dim, system.measurement_dim, seed)
    zv = zv.to(dtype=system.dtype, device=system.device)
    states = result.true_states.to(dtype=system.dtype, device=system.device)
    ys = torch.full((runs, steps, system.measurement_dim), math.nan, dtype=system.dtype, device=system.device)
    taken = ran(result).to(system.device)
    for k in range(steps):
        y, _ = measured(system, states[:, k + 1], zv[:, k], k + 1)
        ys[:, k] = torch.where(taken[:, k, None], y, math.nan)
    return ys


@dataclass(frozen=True)
class Replay:
    """A filter run again on a simulation's measurements and inputs. NaN where a run had ended."""

    means: Tensor
    """[R, T+1, n] the estimate at step k (the belief after the measurement of step k), as ``SimulationResult``."""
    covs: Tensor
    """[R, T+1, n, n]"""
    probability: Tensor | None
    """[R, T+1] P(event) under the belief at step k; None without an event."""


def replay(estimator, result: SimulationResult, measurements: Tensor, event: HalfSpace | None = None,
           prior: Gaussian | None = None, chunk: int | None = None) -> Replay:
    """Run ``estimator`` (a UKF, Gaussian-sum or particle filter on the planner's model) from ``prior`` (default:
    the model's initial belief) on ``measurements`` [R, T, p] (``rebuild_measurements``) with the recorded inputs,
    as the simulation did: a run's own UKF or Gaussian-sum filter reproduces ``result.means`` and ``result.covs``
    bit for bit. A particle filter does not, once a run has ended: its resampling draws random numbers for the
    whole batch, and an ended run is fed zeros here where the simulation fed it its planner's input. ``chunk``:
    runs per batch (a large particle filter's memory; one random stream runs through the chunks, and the particle
    noise depends on the chunk size); None: all at once."""
    runs, steps = result.runs, result.steps
    if measurements.shape[:2] != (runs, steps):
        raise ValueError(f"replay: measurements of shape {tuple(measurements.shape)} for a result of {runs} runs x "
                         f"{steps} steps")
    if chunk is not None and not (isinstance(chunk, int) and not isinstance(chunk, bool) and chunk >= 1):
        raise ValueError(f"replay: chunk must be an integer >= 1 or None, got {chunk!r}")
    system: System = estimator.system
    if measurements.shape[-1] != system.measurement_dim or result.true_states.shape[-1] != system.state_dim:
        raise ValueError(f"replay: the estimator's system has {system.state_dim} states and {system.measurement_dim} "
                         f"measurements, the result {result.true_states.shape[-1]} and the measurements "
                         f"{measurements.shape[-1]}")
    if prior is None:
        prior = Gaussian(system.initial_mean, system.initial_cov)
    if prior.batch_shape != ():
        raise ValueError(f"replay: the prior must be one belief [n] for every run, got batch shape "
                         f"{tuple(prior.batch_shape)}")
    estimator.reset(_seed_of(result))  # once: the chunks continue one stream of the filter's own random numbers
    size = chunk or runs
    parts = [_replay_rows(estimator, result, measurements, event, prior, slice(i, min(i + size, runs)))
             for i in range(0, runs, size)]
    probability = None if event is None else torch.cat([p[2] for p in parts])
    return Replay(torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]), probability)


def _replay_rows(estimator, result, measurements, event, prior: Gaussian, rows: slice):
    system: System = estimator.system
    dtype, device = system.dtype, system.device
    taken = ran(result)[rows].to(device)
    inputs = torch.nan_to_num(result.inputs[rows].to(dtype=dtype, device=device), nan=0.0)
    ys = torch.nan_to_num(measurements[rows].to(dtype=dtype, device=device), nan=0.0)
    count, steps, n = taken.shape[0], result.steps, system.state_dim
    belief = estimator.initial(Gaussian(prior.mean.expand(count, n), prior.cov.expand(count, n, n)))
    means = torch.full((count, steps + 1, n), math.nan, dtype=dtype, device=device)
    covs = torch.full((count, steps + 1, n, n), math.nan, dtype=dtype, device=device)
    probability = torch.full((count, steps + 1), math.nan, dtype=dtype, device=device)
    stops = result.stop_step[rows].to(device)
    alive = stops != 0  # a run that started unsafe never ran
    with torch.no_grad():
        for k in range(steps + 1):
            estimate = estimator.estimate(belief)
            means[:, k] = torch.where(alive[:, None], estimate.mean, math.nan)
            covs[:, k] = torch.where(alive[:, None, None], estimate.cov, math.nan)
            if event is not None:
                probability[:, k] = torch.where(alive, event.probability(belief), math.nan)
            if k == steps:
                break
            alive = alive & taken[:, k] & (stops != k + 1)  # the estimate after a stop is not kept
            posterior = estimator.update(estimator.predict(belief, inputs[:, k], k), ys[:, k], k + 1)
            belief = posterior.where(alive, belief)
    return means, covs, probability


def recorded_probability(result: SimulationResult, event: HalfSpace) -> Tensor:
    """[R, T] P(event) under the belief a run's filter held at step k, from the recorded mixture (its moments for a
    Gaussian filter); NaN after a run ended."""
    if result.mixture_weights is not None:
        weights, means, covs = result.mixture_weights, result.mixture_means, result.mixture_covs
    else:  # a Gaussian filter: its moments, as a one-component mixture
        means, covs = result.means[:, :-1, None], result.covs[:, :-1, None]
        weights = torch.where(torch.isfinite(means).all(-1), 1.0, math.nan).to(means.dtype)
    # an ended run's NaN entries become an unused component, so that the probability is NaN there and only there
    log_weights = torch.where(weights > 0, weights.clamp_min(torch.finfo(weights.dtype).tiny).log(), -math.inf)
    eye = torch.eye(means.shape[-1], dtype=means.dtype, device=means.device)
    mixture = GaussianMixture(torch.nan_to_num(log_weights, nan=-math.inf), torch.nan_to_num(means),
                              torch.where(torch.isfinite(covs), covs, eye))
    return torch.where(torch.isfinite(weights).all(-1), event.probability(mixture), math.nan)


def escape_lost(system: System, states: Tensor, k: int, steps: int) -> Tensor:
    """[...] bool for true states x_k [..., n]: every constant input at a corner of the input bounds, applied from
    step k without noise, leaves ``system``'s safe set by step ``steps`` (a sufficient sign that the run was lost
    by step k, not a proof: a varying input might still escape). Needs finite input bounds."""
    lower, upper = system.input_lower, system.input_upper
    if not (torch.isfinite(lower).all() and torch.isfinite(upper).all()):
        raise ValueError("escape_lost: the system's input bounds must be finite (the corners are the inputs tried)")
    states = states.to(dtype=system.dtype, device=system.device)
    corners = torch.tensor(list(itertools.product(*zip(lower.tolist(), upper.tolist()))), dtype=system.dtype,
                           device=system.device)                                             # [C, m]
    x = states.unsqueeze(-2).expand(*states.shape[:-1], corners.shape[0], states.shape[-1])  # [..., C, n]
    left = torch.zeros(x.shape[:-1], dtype=torch.bool, device=system.device)
    with torch.no_grad():
        for j in range(k, steps):
            x = system.dynamics(x, corners.expand(*x.shape[:-1], corners.shape[-1]), j)
            unsafe = ~system.safe(x, j + 1) if system.has_safety_check else system.violates(x, j + 1)
            if unsafe is None:
                raise ValueError("escape_lost: the system has neither a safety check nor state constraints")
            left = left | unsafe
    return left.all(-1)
