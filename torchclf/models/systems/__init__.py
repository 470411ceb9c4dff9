"""Concrete models: the paper's tunnel walker, URDF robots through pytorch-kinematics, the integrator with unknown gain."""

from .kinematics import Scene, URDFRobot, walker, walker_urdf
from .tunnel import tunnel
from .unknown_gain import unknown_gain

SYSTEMS = {"tunnel": tunnel, "unknown_gain": unknown_gain}
"""Factories that scenario files name in ``[system] name``; each takes its constants as keywords plus dtype, device."""
DEFAULT_SYSTEM = "tunnel"
"""The system of a scenario file without ``[system] name``: the paper's walker."""

__all__ = ["DEFAULT_SYSTEM", "SYSTEMS", "Scene", "URDFRobot", "tunnel", "unknown_gain", "walker", "walker_urdf"]
