"""What produced a number: the resolved settings of everything a result depends on, and record seals.

A result names its producer by *resolved* values, not by the file the user wrote. A scenario file that
says only ``name = "tunnel"`` depends on every default of ``systems.tunnel``; if a default changes in
the code, a file written before must not be pooled with one written after. So:

- ``system_record(config)``: the system factory's keywords with its defaults filled in, and a
  fingerprint of the built system's behaviour: dynamics, measurement, noise covariances, cost,
  input bounds, state constraints, safety check and initial belief, evaluated at fixed probe points
  and time steps (of the planning model too, where the scenario has one). Values are rounded to
  ``SIGNIFICANT`` digits, so the last bit of a float (another BLAS, another machine) does not count.
- ``method_record(config, method)``: the method's planner type and every field of its settings, its
  unscented transform and its filter, and the experiment's runs, steps, dtype and device.
- ``seal(record)`` / ``check_seal(record, path)``: a digest of a record's content, stored in it, so
  a file whose numbers were edited or damaged after it was written is refused with its path.

Code changes inside a model's functions that the probes do not reach are covered by the torchclf
version, which every provenance also holds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import math
from pathlib import Path

import torch

SIGNIFICANT = 10
"""Significant digits of the probed values in the system fingerprint."""
PROBE_STEPS = (0, 1, 5, 17)
"""Time steps at which a system is probed (time-variant noise and constraints)."""
SEAL_KEY = "seal"
"""The key of a sealed record that holds its digest."""


def digest(value) -> str:
    """sha256 (hex) of a JSON-ready value, with sorted keys."""
    return hashlib.sha256(json.dumps(value, sort_keys=True, default=repr).encode()).hexdigest()


def _plain(value):
    """A JSON-ready, rounded form of probe outputs and factory arguments."""
    if isinstance(value, torch.Tensor):
        if value.is_floating_point() and torch.finfo(value.dtype).bits < 64:  # float32: 6 of its ~7 digits
            return [f"{v:.6g}" for v in value.detach().cpu().double().flatten().tolist()]
        return _plain(value.detach().cpu().double().tolist() if value.is_floating_point() else value.cpu().tolist())
    if isinstance(value, int) and not isinstance(value, bool):
        value = float(value)  # 1 and 1.0 are the same setting
    if isinstance(value, float):
        return f"{value:.{SIGNIFICANT}g}" if math.isfinite(value) else str(value)
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {type(value).__name__: _plain(dataclasses.asdict(value))}
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return f"<{type(value).__module__}.{type(value).__qualname__}>"


def _probe(function):
    """The rounded value of ``function()``, or the name of the error it raised."""
    try:
        with torch.no_grad():
            return _plain(function())
    except Exception as error:  # noqa: BLE001 - a probe that fails is part of the behaviour
        return f"raises {type(error).__name__}"


SCENARIO_TEXT = ("state_label", "limit_stop_label", "cost_description", "notes")
"""The scenario's words for the report: a reworded description changes no number, so it is not behaviour."""


def behaviour(system) -> dict:
    """The rounded outputs of every function of ``system`` at fixed probe points (3 states and inputs around the
    initial mean, the steps ``PROBE_STEPS``), its bounds and the numbers of its scenario (not its texts)."""
    mean, cov = system.initial_mean, system.initial_cov
    n, m = system.state_dim, system.input_dim
    spread = cov.diagonal().clamp_min(0).sqrt().clamp_min(1e-3)
    pattern = torch.tensor([[0.0] * n, [0.5 + 0.25 * i for i in range(n)], [-0.75 + 0.1 * i for i in range(n)]],
                           dtype=mean.dtype, device=mean.device)
    x = mean + pattern * spread
    raw = torch.tensor([[0.0] * m, [0.1 * (i + 1) for i in range(m)], [-0.07] * m], dtype=mean.dtype, device=mean.device)
    u = system.clip_input(raw)
    record = {"name": system.name, "initial_mean": _plain(mean), "initial_cov": _plain(cov),
              "input_lower": _plain(system.input_lower), "input_upper": _plain(system.input_upper),
              "scenario": _plain({k: v for k, v in system.scenario.to_dict().items() if k not in SCENARIO_TEXT}),
              "steps": {}}
    constraints = system.state_constraints
    for k in PROBE_STEPS:
        record["steps"][str(k)] = {
            "dynamics": _probe(lambda: system.dynamics(x, u, k)),
            "measure": _probe(lambda: system.measure(x, k)),
            "process_cov": _probe(lambda: system.process_cov(x, k)),
            "measurement_cov": _probe(lambda: system.measurement_cov(x, k)),
            "stage_cost": _probe(lambda: system.cost.stage(x, u, k)),
            "safe": _probe(lambda: system.safe(x, k)),
            "constraints": None if constraints is None else _probe(lambda: constraints.at(k, n, mean.dtype, mean.device)),
        }
    record["terminal_cost"] = _probe(lambda: system.cost.terminal(x))
    return record


def system_record(config, system=None) -> dict:
    """The resolved system of ``config``: its factory, every keyword with the defaults filled in, and the digest of
    its ``behaviour`` (and of its planning model's, where that is another system). ``system``: the built system, if
    the caller has it."""
    from ..models.systems import SYSTEMS

    options = dict(config.system)
    name = options.pop("name")
    factory = SYSTEMS[name]
    bound = inspect.signature(factory).bind_partial(**options)
    bound.apply_defaults()
    arguments = {k: v for k, v in bound.arguments.items() if k not in ("dtype", "device")}
    system = system if system is not None else config.make_system()
    qualified = getattr(factory, "__qualname__", type(factory).__name__)  # e.g. a functools.partial
    record = {"name": name, "factory": f"{getattr(factory, '__module__', None)}.{qualified}",
              "arguments": _plain(arguments), "behaviour": digest(behaviour(system))}
    if system.model is not system:
        record["model_behaviour"] = digest(behaviour(system.model))
    return record


def method_record(config, method) -> dict:
    """Everything of one method of ``config`` that its numbers depend on, besides the system and the seed."""
    from ..filters.estimator import filter_record
    from .config import settings_record

    ex = config.experiment
    return _plain({  # numbers rounded as in the system's record: 1 and 1.0 are the same setting
        "type": method.kind, "settings": settings_record(method.settings),
        "estimator": dataclasses.asdict(method.estimator), "filter": filter_record(method.filter),
        "experiment": {"runs": ex.runs, "steps": ex.steps, "dtype": ex.dtype, "device": ex.device}})


def seal(record: dict) -> dict:
    """``record`` with the digest of its content under ``SEAL_KEY``."""
    from ..sim.closed_loop import json_ready

    content = json_ready({k: v for k, v in record.items() if k != SEAL_KEY})  # NaN as null, as it is written
    return {**content, SEAL_KEY: digest(json.loads(json.dumps(content)))}  # as it reads back (keys as strings)


def seal_problem(record: dict) -> str | None:
    """None if ``record`` carries its own digest and matches it; else what is wrong."""
    if not isinstance(record, dict) or SEAL_KEY not in record:
        return "it carries no seal (not written by this torchclf, or cut)"
    content = {k: v for k, v in record.items() if k != SEAL_KEY}
    if digest(json.loads(json.dumps(content))) != record[SEAL_KEY]:
        return "its content does not match its seal (edited or damaged after it was written)"
    return None


def check_seal(record: dict, path: str | Path, error=ValueError) -> None:
    """Raise ``error`` naming ``path`` unless the record matches its seal."""
    problem = seal_problem(record)
    if problem:
        raise error(f"{path}: {problem}; it is not used. Move it away (or delete it) to run that part again")


def summary_inconsistency(record: dict) -> str | None:
    """None if a method record's summary (runs, runs in the cost, safety stops, mean, std and 95% CI of the executed
    and of the stop-adjusted cost) agrees with its per-run ``total_costs``, ``stop_adjusted_costs`` and
    ``stop_steps``; else how it does not."""
    try:
        totals = [math.nan if v is None else float(v) for v in record["total_costs"]]
        summary = record["summary"]
        n = sum(1 for v in totals if math.isfinite(v))
        stops = sum(1 for step in record["stop_steps"] if step is not None and step >= 0)
        counts = (("runs", len(totals)), ("runs_in_cost", n), ("safety_stops", stops))
        for key, value in counts:
            if key in summary and int(summary[key]) != value:
                return f"its summary's {key} is {summary[key]}, its per-run records give {value}"
        for runs_key, prefix in (("total_costs", "total_cost"), ("stop_adjusted_costs", "stop_adjusted_cost")):
            if runs_key not in record and prefix == "stop_adjusted_cost":
                continue
            values = [math.nan if v is None else float(v) for v in record[runs_key]]
            if len(values) != len(totals):
                return f"its {runs_key} hold {len(values)} runs, its total_costs {len(totals)}"
            problem = _moments_problem(summary, prefix, [v for v in values if math.isfinite(v)], runs_key)
            if problem:
                return problem
    except (KeyError, TypeError, ValueError) as error:
        return f"it misses its summary or per-run records ({type(error).__name__}: {error})"
    return None


def _moments_problem(summary: dict, prefix: str, finite: list[float], source: str) -> str | None:
    """How the summary's ``prefix``_mean, _std and _ci95 differ from the moments of ``finite``, or None."""
    if summary.get(f"{prefix}_mean") is None and prefix != "total_cost":
        return None  # not known for this record (a stopped run of an old record)
    n = len(finite)
    mean = sum(finite) / n if n else math.nan
    std = math.sqrt(sum((v - mean) ** 2 for v in finite) / (n - 1)) if n > 1 else math.nan
    half = 1.96 * std / math.sqrt(n) if n > 1 else math.nan
    stated = summary.get(f"{prefix}_ci95") or [None, None]
    for key, expected, value in ((f"{prefix}_mean", mean, summary.get(f"{prefix}_mean")),
                                 (f"{prefix}_std", std, summary.get(f"{prefix}_std") if n > 1 else None),
                                 (f"{prefix}_ci95", mean - half, stated[0] if n > 1 else None),
                                 (f"{prefix}_ci95", mean + half, stated[1] if n > 1 else None)):
        value = math.nan if value is None else float(value)
        if math.isnan(expected) and math.isnan(value):
            continue
        if not abs(expected - value) <= 1e-9 * max(1.0, abs(expected)):
            return f"its summary's {key} {value} is not the {expected} of its per-run {source}"
    return None
