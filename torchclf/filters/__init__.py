"""Filters: how a belief follows the system. The UKF, a bank of UKFs over a mixture (Gaussian-sum filter),
a particle filter, and ``make_estimator``, the one place that turns filter settings into a filter."""

from .estimator import make_estimator
from .gaussian_sum import GaussianSumSettings, GaussianSumUKF
from .particle import ParticleBelief, ParticleFilter
from .ukf import UKF, MeasurementPrediction, UnscentedSettings

__all__ = ["GaussianSumSettings", "GaussianSumUKF", "MeasurementPrediction", "ParticleBelief", "ParticleFilter", "UKF",
           "UnscentedSettings", "make_estimator"]
