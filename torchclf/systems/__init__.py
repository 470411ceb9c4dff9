"""Concrete models: the paper's tunnel walker, URDF robots through pytorch-kinematics, the integrator with unknown gain."""

from .kinematics import Scene, URDFRobot, walker, walker_urdf
from .tunnel import tunnel
from .unknown_gain import unknown_gain

__all__ = ["Scene", "URDFRobot", "tunnel", "unknown_gain", "walker", "walker_urdf"]
