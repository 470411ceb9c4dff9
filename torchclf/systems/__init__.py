"""Concrete models: the paper's tunnel walker, and URDF robots through pytorch-kinematics."""

from .kinematics import Scene, URDFRobot, walker, walker_urdf
from .tunnel import tunnel

__all__ = ["Scene", "URDFRobot", "tunnel", "walker", "walker_urdf"]
