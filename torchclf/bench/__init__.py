"""Timing jobs of ``scripts/benchmark.py``: ``planners`` (latency and optimum quality of every planner)."""
