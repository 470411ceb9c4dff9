"""Simulation and the online loop: the online ``Controller`` (filter and planner), the closed loop of true system, filter and planner on common random numbers, its records, and
the statistics that compare two methods on the same noise."""

from .closed_loop import SimulationResult, simulate
from .controller import Controller, StepInfo

__all__ = ["Controller", "SimulationResult", "StepInfo", "simulate"]
