"""Simulation and the online loop: the online ``Controller`` (filter and planner), the closed loop of true system, filter and planner on common random numbers, its records, and
the statistics that compare two methods on the same noise; replaying a finished simulation (its measurements, any
filter on them, the point of no return)."""

from .closed_loop import SimulationResult, simulate
from .controller import Controller, StepInfo
from .replay import HalfSpace, Replay, escape_lost, rebuild_measurements, recorded_probability, replay

__all__ = ["Controller", "HalfSpace", "Replay", "SimulationResult", "StepInfo", "escape_lost", "rebuild_measurements",
           "recorded_probability", "replay", "simulate"]
