"""torchclf: dual, approximately closed-loop MPC with batched UKF belief trees.

The packages follow the data flow ``models -> beliefs -> filters -> tree -> optimizers -> planners -> sim``,
with ``report``, ``runs`` and ``bench`` on top; see docs/architecture.md.
"""

from .models import systems
from .models.cost import Cost, QuadraticCost
from .models.system import ReferenceResults, Scenario, StateConstraints, System
from .beliefs.chance import ChanceConstraint
from .beliefs.gaussian import Gaussian, robust_cholesky
from .beliefs.mixture import GaussianMixture
from .filters.estimator import SingleUKF, make_estimator
from .filters.gaussian_sum import GaussianSumSettings, GaussianSumUKF
from .filters.particle import ParticleBelief, ParticleFilter, ParticleSettings
from .filters.ukf import UKF, MeasurementPrediction, UnscentedSettings
from .tree.kernel import BeliefTree, expand_tree, tree_control_count, tree_nodes
from .tree.rules import Expected, FirstDepths, GaussHermite, Hypotheses, MeasurementRule, NoMeasurement, SigmaPoints, aggregate
from .optimizers.base import OptimizerResult
from .optimizers.gradient import GradientDescent
from .optimizers.newton import NewtonCG, ProjectedNewton
from .planners import (OLF, LQG, ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings, DualSetup, LQGSettings,
                       Oracle, PlanResult, PlanStatus, Planner, mixture_dual)
from .sim import Controller, SimulationResult, simulate

__version__ = "0.1.0"

__all__ = [
    "ApproxCLF", "ApproxCLFSettings", "BeliefTree", "ChanceConstraint", "Controller", "Cost", "DiscreteCLF", "DiscreteCLFSettings", "DualSetup",
    "Expected", "Gaussian", "GaussHermite", "GaussianMixture", "GaussianSumSettings",
    "FirstDepths", "GaussianSumUKF", "GradientDescent", "Hypotheses", "LQG", "LQGSettings", "MeasurementPrediction",
    "MeasurementRule", "NewtonCG", "NoMeasurement", "OLF", "OptimizerResult", "Oracle", "ParticleBelief",
    "ParticleFilter", "ParticleSettings", "PlanResult", "PlanStatus", "Planner", "ProjectedNewton", "QuadraticCost",
    "ReferenceResults", "Scenario", "SigmaPoints", "SingleUKF", "SimulationResult", "StateConstraints", "System",
    "UKF", "UnscentedSettings", "aggregate", "expand_tree", "make_estimator", "mixture_dual", "robust_cholesky", "simulate", "systems",
    "tree_control_count", "tree_nodes",
]
