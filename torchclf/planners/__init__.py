"""Planners behind one interface: ``plan(belief [B], k) -> PlanResult``."""

from .approx_clf import OLF, ApproxCLF, ApproxCLFSettings
from .base import Planner, PlanInfo, PlanResult, PlanStatus
from .discrete_clf import DiscreteCLF, DiscreteCLFSettings
from .lqg import LQG, LQGSettings, Oracle
from .presets import DualSetup, mixture_dual

__all__ = ["ApproxCLF", "ApproxCLFSettings", "DiscreteCLF", "DiscreteCLFSettings", "DualSetup", "LQG", "LQGSettings", "OLF",
           "Oracle", "PlanInfo", "PlanResult", "PlanStatus", "Planner", "mixture_dual"]
