"""ApproxCLF, the paper's planner: its settings, the homotopy, the multi-start candidates and the plan."""

from .planner import OLF, ApproxCLF, TreeProblem
from .settings import AUTO_COMPILE_CALLS, CANDIDATE_KINDS, ApproxCLFSettings

__all__ = ["AUTO_COMPILE_CALLS", "ApproxCLF", "ApproxCLFSettings", "CANDIDATE_KINDS", "OLF", "TreeProblem"]
