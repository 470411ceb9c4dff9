"""torchclf: dual, approximately closed-loop MPC with batched UKF belief trees.

The data flow is ``System -> Gaussian (or GaussianMixture) -> UKF (or a bank of
UKFs, or a particle filter) -> expand_tree -> planners -> simulate``; see the
README and docs/architecture.md.
"""

from .models.cost import Cost, QuadraticCost
from .beliefs.gaussian import Gaussian, robust_cholesky
from .tree.rules import Expected, GaussHermite, Hypotheses, MeasurementRule, NoMeasurement, SigmaPoints, aggregate
from .models.system import ReferenceResults, Scenario, System
from .tree.kernel import BeliefTree, expand_tree, tree_control_count, tree_nodes
from .filters.ukf import UKF, MeasurementPrediction, UnscentedSettings
from .beliefs.mixture import GaussianMixture
from .filters.gaussian_sum import GaussianSumSettings, GaussianSumUKF
from .filters.particle import ParticleBelief, ParticleFilter
from .filters.estimator import FilterSettings, make_estimator
from .models import systems

__version__ = "0.1.0"

__all__ = [
    "BeliefTree", "Cost", "Expected", "Gaussian", "GaussHermite", "GaussianMixture", "GaussianSumSettings",
    "GaussianSumUKF", "FilterSettings", "Hypotheses", "MeasurementPrediction", "ParticleBelief", "ParticleFilter",
    "MeasurementRule", "NoMeasurement", "QuadraticCost", "ReferenceResults", "Scenario", "SigmaPoints", "System",
    "UKF", "UnscentedSettings", "aggregate", "expand_tree", "make_estimator", "robust_cholesky", "systems", "tree_control_count", "tree_nodes",
]
