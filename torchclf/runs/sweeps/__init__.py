"""Sweeps: a scenario file varied along axes x methods x seeds, each simulation an independent task,
run serially in-process or on Ray (``torchclf sweep``; docs/guide.md, "Sweeps and clusters")."""

from .report import summarize, sweep_markdown, write_sweep_report
from .run import BACKENDS, run_sweep, run_task
from .spec import Cell, Sweep, Task, load_sweep

__all__ = ["BACKENDS", "Cell", "Sweep", "Task", "load_sweep", "run_sweep", "run_task", "summarize", "sweep_markdown",
           "write_sweep_report"]
