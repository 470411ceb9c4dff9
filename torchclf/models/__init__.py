"""Models: what the world is. A ``System`` (dynamics, measurement, noise, bounds, cost), the costs, and the shipped
systems (the paper's tunnel walker, URDF robots, the integrator with unknown gain)."""

from . import systems
from .cost import Cost, QuadraticCost
from .system import ReferenceResults, Scenario, StateConstraints, System

__all__ = ["Cost", "QuadraticCost", "ReferenceResults", "Scenario", "StateConstraints", "System", "systems"]
