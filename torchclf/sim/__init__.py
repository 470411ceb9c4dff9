"""Simulation: the closed loop of true system, filter and planner on common random numbers, its records, and
the statistics that compare two methods on the same noise."""

from .closed_loop import SimulationResult, simulate

__all__ = ["SimulationResult", "simulate"]
