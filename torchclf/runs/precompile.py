"""``torchclf compile CONFIG``: compile a scenario's belief trees once, so that later runs load them from disk.

Every method of the config whose planner can compile its trees (ApproxCLF and its variants) is built with
``compile = true`` and plans a short closed loop (one run of a few steps, on the config's system and the method's
own filter), which compiles each case its plans meet: the chain blocks (``tree.CompiledChain``) or the depth step
(``tree.CompiledDepthStep``) for Gaussian and mixture beliefs. Inductor keeps the artifacts in torchclf's cache
folder (``tree.kernel.use_cache_folder``); a later process that compiles the same graphs loads them from there.
"""

from __future__ import annotations

import dataclasses
import time

from torch._dynamo.utils import counters

from ..sim.closed_loop import simulate
from ..tree.kernel import use_cache_folder
from .config import Config, ConfigError
from .experiment import methods_of

STEPS = 3
"""Closed-loop steps each method plans to meet its cases (the first belief, and mixtures once measured)."""


def precompile(config: Config) -> list[dict]:
    """Compile what each method of ``config`` compiles, one method after the other. Returns one row per method:
    its label, whether it compiles at all, the compiled parts (what, cases, seconds) and the inductor cache hits
    and misses it caused (a hit: loaded from disk)."""
    system = config.make_system()
    model = system.model
    folder = use_cache_folder()
    rows = []
    for method in methods_of(config):
        if "compile" not in {field.name for field in dataclasses.fields(method.settings)}:
            rows.append({"method": method.label, "compiles": False, "parts": [], "seconds": 0.0})
            continue
        method = dataclasses.replace(method, settings=dataclasses.replace(method.settings, compile=True))
        hits, misses = counters["inductor"]["fxgraph_cache_hit"], counters["inductor"]["fxgraph_cache_miss"]
        tick = time.perf_counter()
        try:  # as ``torchclf run`` does, a method that cannot be built or run is the config's error
            planner = method.build(model)
            before = _compiled_so_far(model)
            simulate(system, planner, 1, min(STEPS, config.experiment.steps), config.experiment.seed_list[0],
                     estimator=method.build_estimator(model))
        except (ValueError, ImportError) as error:
            raise ConfigError(f"{config.source}: [planners.{method.label}] {error}") from None
        parts = []
        for part in planner.compiled_parts:  # parts shared with an earlier method count what they compiled now
            seconds, cases = before.get(id(getattr(part, "graph", part)), (0.0, []))
            parts.append({"part": type(part).__name__, "what": _what(part),
                          "cases": [case for case in part.compiled_cases if case not in cases],
                          "compiled_before": list(cases), "compile_s": part.compile_seconds - seconds})
        rows.append({"method": method.label, "compiles": True, "parts": parts, "seconds": time.perf_counter() - tick,
                     "cache_hits": counters["inductor"]["fxgraph_cache_hit"] - hits,
                     "cache_misses": counters["inductor"]["fxgraph_cache_miss"] - misses,
                     "cache": None if folder is None else str(folder)})
    return rows


def _compiled_so_far(model) -> dict:
    """{id: (compile seconds, cases)} of every compiled graph shared on ``model`` so far (a chain's: its block's)."""
    from ..tree.kernel import _SHARED_STEPS

    return {id(part): (part.compile_seconds, list(part.compiled_cases))
            for part in _SHARED_STEPS.get(model, {}).values() if not hasattr(part, "graph")}


def _what(part) -> str:
    if hasattr(part, "block"):
        return f"chain block of {part.block} depths (horizon {part.horizon}, {type(part.rule).__name__})"
    return f"depth step ({type(part.rule).__name__})"


def report(rows: list[dict]) -> str:
    """The rows of ``precompile`` as lines for the terminal."""
    lines = []
    for row in rows:
        if not row["compiles"]:
            lines.append(f"{row['method']}: runs eagerly (nothing to compile)")
            continue
        parts = "; ".join(f"{part['what']}: " + (f"{', '.join(part['cases'])} in {part['compile_s']:.1f} s"
                                                 if part["cases"] else
                                                 f"{', '.join(part['compiled_before'])} compiled before")
                          for part in row["parts"]) or "no exact-model tree met"
        lines.append(f"{row['method']}: {parts} ({row['cache_hits']} graphs loaded from the cache, "
                     f"{row['cache_misses']} compiled; {row['seconds']:.1f} s in all)")
    folder = next((row["cache"] for row in rows if row.get("cache")), None)
    if folder:
        lines.append(f"cache: {folder}")
    return "\n".join(lines) + "\n"
