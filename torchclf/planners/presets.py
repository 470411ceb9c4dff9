"""The planner settings that evidence supports, each reachable in one line.

``mixture_dual(system)`` is the dual method the confirmatory study (docs/results/confirmatory.md) confirmed on
1,000 fresh runs of the tunnel: ApproxCLF over a Gaussian-sum UKF whose mixture the planner sees reduced to two
components, with the default optimizer (projected Newton) and the expected measurement.

    planner, estimator = tc.mixture_dual(system)
    result = tc.simulate(system, planner, runs=50, steps=50, seed=0, estimator=estimator)
"""

from __future__ import annotations

from typing import NamedTuple

from ..filters.gaussian_sum import GaussianSumSettings, GaussianSumUKF
from ..filters.ukf import UKF, UnscentedSettings
from ..models.system import System
from .approx_clf import ApproxCLF, ApproxCLFSettings

MIXTURE_DUAL_HORIZON = 10
"""N of the confirmed mixture dual method (D2 of the confirmatory study)."""
MIXTURE_DUAL_COMPONENTS = 2
"""The components the planner sees: one per mirror hypothesis of the tunnel."""


class DualSetup(NamedTuple):
    """A planner and the filter that feeds it, for ``simulate(..., estimator=)`` or ``Controller``."""

    planner: ApproxCLF
    estimator: GaussianSumUKF


def mixture_dual(system: System, horizon: int = MIXTURE_DUAL_HORIZON,
                 unscented: UnscentedSettings | None = None) -> DualSetup:
    """ApproxCLF over a Gaussian-sum UKF (``GaussianSumSettings`` defaults, the planner's view reduced to
    ``MIXTURE_DUAL_COMPONENTS``), N = ``horizon``, the default optimizer, on the ``unscented`` transform (default
    ``UnscentedSettings.isas()``, the study's). Both are built on ``system.model`` (the planning model where the
    system's scenario names one), as ``torchclf run`` builds them. With the defaults (and ``horizon=15``) they are
    the study's methods "ApproxCLF-GM" (and "ApproxCLF-GM N=15") of ``configs/confirmatory.toml``, bit for bit.

    The settings were confirmed on the tunnel, whose mirror pair two components hold; on another system they are a
    starting point, not evidence."""
    if not isinstance(system, System):
        raise ValueError(f"mixture_dual: expected a tc.System, got {type(system).__name__}")
    unscented = UnscentedSettings.isas() if unscented is None else unscented
    if not isinstance(unscented, UnscentedSettings):
        raise ValueError(f"mixture_dual: unscented must be UnscentedSettings, got {type(unscented).__name__}")
    model = system.model
    filter_settings = GaussianSumSettings(planning_components=MIXTURE_DUAL_COMPONENTS)
    planner = ApproxCLF(model, ApproxCLFSettings(horizon=horizon), UKF(model, unscented),
                        components=filter_settings.planner_components)
    planner.name = "ApproxCLF-GM" if horizon == MIXTURE_DUAL_HORIZON else f"ApproxCLF-GM N={horizon}"
    return DualSetup(planner, filter_settings.build(model, unscented))
