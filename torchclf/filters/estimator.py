"""Which filter a simulation runs: the UKF, the Gaussian-sum UKF or the particle filter.

All three share the estimator interface of ``simulate``: ``initial(Gaussian)``,
``predict``, ``update``, ``estimate(belief) -> Gaussian`` (what the records
keep) and ``planning_belief(belief)`` (what the planner sees: the Gaussian, the
mixture, or a mixture fitted to the particles).

Each filter type has its own settings class holding only its fields: ``SingleUKF`` (none),
``GaussianSumSettings`` and ``ParticleSettings``. Each names its ``type`` (as scenario files write it), says
whether the planner sees a mixture and with how many components, and builds its filter.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar, Union

from ..models.system import System
from .gaussian_sum import GaussianSumSettings
from .particle import ParticleSettings
from .ukf import UKF, UnscentedSettings


@dataclass(frozen=True)
class SingleUKF:
    """One UKF (filter type "ukf"): the planner sees its Gaussian."""

    type: ClassVar[str] = "ukf"
    mixture: ClassVar[bool] = False
    planner_components: ClassVar[int] = 1

    def build(self, system: System, unscented: UnscentedSettings) -> UKF:
        """The filter for ``system`` with the ``unscented`` transform."""
        return UKF(system, unscented)


FilterSettings = Union[SingleUKF, GaussianSumSettings, ParticleSettings]
"""The settings of one filter type."""
FILTERS = {settings.type: settings for settings in (SingleUKF, GaussianSumSettings, ParticleSettings)}
"""The filter types as scenario files name them ([estimator] type = ...)."""


def filter_keys(type: str) -> tuple[str, ...]:
    """The keys the filter ``type`` reads besides ``type``."""
    return tuple(f.name for f in dataclasses.fields(FILTERS[type]))


def filter_record(settings: FilterSettings) -> dict:
    """A JSON-ready record: the type and its fields."""
    return {"type": settings.type, **dataclasses.asdict(settings)}


def make_estimator(system: System, unscented: UnscentedSettings, settings: FilterSettings | None = None):
    """The filter for ``system``: a UKF (the default), GaussianSumUKF or ParticleFilter."""
    return (settings or SingleUKF()).build(system, unscented)
