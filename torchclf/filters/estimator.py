"""Which filter a simulation runs: the UKF, the Gaussian-sum UKF or the particle filter.

All three share the estimator interface of ``simulate``: ``initial(Gaussian)``,
``predict``, ``update``, ``estimate(belief) -> Gaussian`` (what the records
keep) and ``planning_belief(belief)`` (what the planner sees: the Gaussian, the
mixture, or a mixture fitted to the particles).
"""

from __future__ import annotations

from dataclasses import dataclass

from .gaussian_sum import GaussianSumSettings, GaussianSumUKF
from .particle import ParticleFilter
from ..models.system import System
from .ukf import UKF, UnscentedSettings

FILTER_TYPES = ("ukf", "gaussian-sum", "particle")
FILTER_KEYS = {"ukf": (), "gaussian-sum": ("max_components", "split_threshold", "prune", "planning_components"),
               "particle": ("particles", "planning_components", "seed")}
"""The ``FilterSettings`` fields each filter type reads (besides ``type``)."""
PARTICLE_PLANNING_COMPONENTS = 4
"""Gaussians fitted to the particles for the planner, unless ``planning_components`` says otherwise."""


@dataclass(frozen=True)
class FilterSettings:
    """The filter of a method ([estimator] type and its keys); the unscented transform is set beside it."""

    type: str = "ukf"
    """"ukf", "gaussian-sum" (a bank of UKFs) or "particle" (bootstrap particle filter)."""
    max_components: int = 6
    """gaussian-sum: components K kept after each update."""
    split_threshold: float = 0.01
    """gaussian-sum: split a component when its measurement nonlinearity exceeds this."""
    prune: float = 1e-4
    """gaussian-sum: drop components lighter than this times the heaviest."""
    particles: int = 2000
    """particle: particles per run."""
    planning_components: int | None = None
    """The mixture components the planner sees: gaussian-sum: the mixture reduced to this many (None: all
    max_components); particle: the Gaussians fitted to the particles (None: 4)."""
    seed: int = 0
    """particle: seed of the filter's own random numbers."""

    def __post_init__(self) -> None:
        if self.type not in FILTER_TYPES:
            raise ValueError(f"FilterSettings.type: expected one of {FILTER_TYPES}, got {self.type!r}")
        for name, minimum in (("max_components", 1), ("particles", 2), ("planning_components", 1)):
            value = getattr(self, name)
            if value is None and name == "planning_components":
                continue
            if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
                raise ValueError(f"FilterSettings.{name}: must be an integer >= {minimum}, got {value!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed < 2**63:
            raise ValueError(f"FilterSettings.seed: must be an integer in [0, 2**63), got {self.seed!r}")
        GaussianSumSettings(self.max_components, self.split_threshold, self.prune,
                            planning_components=self.planning_components if self.type == "gaussian-sum" else None)

    @staticmethod
    def unused_keys(type: str, keys) -> list[str]:
        """The names among ``keys`` that the filter ``type`` does not read (``FILTER_KEYS``)."""
        return [key for key in keys if key != "type" and key not in FILTER_KEYS.get(type, ())]

    @property
    def planner_components(self) -> int:
        """K of the beliefs a planner is handed: 1 for the UKF."""
        if self.type == "gaussian-sum":
            return self.planning_components or self.max_components
        if self.type == "particle":
            return self.planning_components or PARTICLE_PLANNING_COMPONENTS
        return 1

    @property
    def mixture(self) -> bool:
        """True if the planner sees a GaussianMixture."""
        return self.type != "ukf"


def make_estimator(system: System, unscented: UnscentedSettings, settings: FilterSettings | None = None):
    """The filter for ``system``: a UKF, GaussianSumUKF or ParticleFilter."""
    settings = settings or FilterSettings()
    if settings.type == "gaussian-sum":
        return GaussianSumUKF(system, unscented, GaussianSumSettings(settings.max_components, settings.split_threshold,
                                                                     settings.prune,
                                                                     planning_components=settings.planning_components))
    if settings.type == "particle":
        return ParticleFilter(system, settings.particles, seed=settings.seed,
                              planning_components=settings.planner_components)
    return UKF(system, unscented)
