"""Run a scenario: every method on the same noise, one results file per method, resumable.

Results are written after each method finishes, atomically (temporary file,
then rename), to ``OUT/methods/<method>.json``, and ``OUT/results.json`` is
rewritten with everything completed so far. ``resume=True`` skips methods whose
file is complete; simulations are deterministic for a seed, so a resumed run
gives the same results as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .config import PLANNER_TYPES, Config, ConfigError, parse_rule, rule_name
from .planners import ApproxCLFSettings
from .results import environment, write_json_atomic
from .simulate import SimulationResult, paired_statistics, simulate
from .tree import tree_nodes
from .ukf import UKF

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Method:
    """One entry of a comparison: a label, a planner type and its settings."""

    label: str
    kind: str
    settings: object
    group: str = "main"
    """"main" (Table I) or "branching"."""

    def branches(self, measurement_dim: int) -> int | None:
        """L, the representative measurements per step (None for LQG)."""
        if self.kind == "LQG":
            return None
        return 1 if self.kind == "OLF" else self.settings.measurement_rule.branches(measurement_dim)

    def tree_nodes(self, measurement_dim: int) -> int | None:
        """Nodes per root of the planner's tree (all depths), or None for LQG."""
        s = self.settings
        if self.kind == "LQG":
            return None
        if self.kind == "DiscreteCLF":
            return sum(tree_nodes(s.horizon, s.measurement_rule.branches(measurement_dim), len(s.inputs)))
        rule = parse_rule("none") if self.kind == "OLF" else s.measurement_rule
        return sum(tree_nodes(s.horizon, rule.branches(measurement_dim)))


def methods_of(config: Config, branching: bool) -> list[Method]:
    """The main methods of the config, then (if asked and configured) the branching comparison."""
    methods = [Method(name, *config.planner_spec(name)) for name in config.experiment.methods]
    if branching:
        if config.branching is None:
            raise ConfigError(f"{config.source}: --branching needs a [branching] table")
        b = config.branching
        for text in b.rules:
            rule = parse_rule(text)
            settings = ApproxCLFSettings(**{**b.settings, "horizon": b.horizon, "measurement_rule": rule, "policy": "tree"})
            methods.append(Method(f"ApproxCLF {text}", "ApproxCLF", settings, "branching"))
        if b.olf:
            settings = ApproxCLFSettings(**{**b.settings, "horizon": b.horizon})
            methods.append(Method("OLF (no anticipation)", "OLF", settings, "branching"))
    labels = [m.label for m in methods]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"{config.source}: method names repeat: {labels}")
    return methods


def _finite(values):
    """Nested lists with NaN/inf replaced by None (valid JSON)."""
    if isinstance(values, list):
        return [_finite(v) for v in values]
    if isinstance(values, float) and not math.isfinite(values):
        return None
    return values


def _settings_record(method: Method) -> dict:
    out = {"type": method.kind, "group": method.group}
    for f in dataclasses.fields(method.settings):
        value = getattr(method.settings, f.name)
        out[f.name] = rule_name(value) if hasattr(value, "branches") else value
    return out


def method_record(method: Method, result: SimulationResult, wall_time: float, measurement_dim: int,
                  crash_limit: float = 12.0) -> dict:
    """What results.json keeps of one method: summary, per-run totals and stops, trajectories for the figures.

    ``centre_stops`` counts the runs whose centre passed the crash limit |x| > crash_limit: the paper's
    centre-based stop, beside the system's own safety check (the footprint, for the URDF walker).
    """
    std = result.covs[..., 0, 0].clamp_min(0).sqrt()
    centre_stops = int((result.true_states[..., 0].abs() > crash_limit).any(-1).sum())
    return _finite({
        "label": method.label, "settings": _settings_record(method), "complete": result.complete,
        "wall_time_s": wall_time, "tree_nodes_per_root": method.tree_nodes(measurement_dim),
        "branches": method.branches(measurement_dim), "centre_stops": centre_stops,
        "summary": result.summary(), "total_costs": result.total_cost.tolist(), "stop_steps": result.stop_step.tolist(),
        "trajectories": {"true_x": result.true_states[..., 0].tolist(), "estimate_x": result.means[..., 0].tolist(),
                         "estimate_std_x": std.tolist(), "input": result.inputs[..., 0].tolist()},
    })


def slug(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("_")


class ProgressLine:
    """A one-line progress bar on stderr: method, steps, stops so far, elapsed time."""

    def __init__(self, label: str, stream=sys.stderr, width: int = 30):
        self.label, self.stream, self.width, self.start = label, stream, width, time.perf_counter()

    def __call__(self, done: int, steps: int, stops: int) -> None:
        interactive = getattr(self.stream, "isatty", lambda: False)()
        if not interactive and done != steps and done % max(steps // 5, 1):
            return  # in a log file: a line every fifth of the way, not a carriage-return storm
        filled = int(self.width * done / steps)
        bar = "#" * filled + "." * (self.width - filled)
        elapsed = time.perf_counter() - self.start
        line = f"{self.label:<28} [{bar}] {done:>3}/{steps} steps  stops so far {stops:<3} {elapsed:6.1f}s"
        self.stream.write(f"\r{line}" + ("\n" if done == steps else "") if interactive else line + "\n")
        self.stream.flush()


def run_experiment(config: Config, out: Path, *, branching: bool = False, resume: bool = False,
                   progress: Callable[[str], Callable] | None = ProgressLine) -> dict:
    """Simulate every method of the config (common random numbers) and write the results. Returns results.json's content."""
    out = Path(out)
    methods = methods_of(config, branching)
    header = {"config": config.to_dict(), "seed": config.experiment.seed, "environment": environment(),
              "branching": branching, "information_accounting": information_accounting(config) if branching else None}
    results_path = out / "results.json"
    if resume:
        if not results_path.exists():
            raise ConfigError(f"--resume {out}: no results.json there")
        previous = json.loads(results_path.read_text())
        if previous["config"] != json.loads(json.dumps(header["config"])) or previous.get("branching") != branching:
            raise ConfigError(f"--resume {out}: its config differs from the one given now")
    system, model = config.make_system(), config.make_model_system()
    crash_limit = float(config.system.get("crash_limit", 12.0))
    ex = config.experiment
    records: dict[str, dict] = {}
    for method in methods:
        path = out / "methods" / f"{slug(method.label)}.json"
        if resume and path.exists():
            record = json.loads(path.read_text())
            if record.get("complete"):
                log.info("resume: %s already complete", method.label)
                records[method.label] = {k: v for k, v in record.items() if k not in header}
                continue
        planner = PLANNER_TYPES[method.kind][0](model, method.settings)
        planner.name = method.label
        started = time.perf_counter()
        result = simulate(system, planner, ex.runs, ex.steps, ex.seed, estimator=UKF(model),
                          progress=progress(method.label) if progress else None)
        record = method_record(method, result, time.perf_counter() - started, system.measurement_dim, crash_limit)
        write_json_atomic(path, {**record, **header})  # each file says what produced it
        records[method.label] = record
        write_json_atomic(results_path, {**header, "methods": records, "paired_differences": paired(records)})
        if not result.complete:
            raise KeyboardInterrupt(f"interrupted during {method.label}; partial results saved in {out}")
    content = {**header, "methods": records, "paired_differences": paired(records)}
    write_json_atomic(results_path, content)
    return content


def paired(records: dict[str, dict]) -> list[dict]:
    """Paired differences of total realized cost between every two completed methods."""
    import torch

    labels = [label for label, r in records.items() if r["complete"]]
    totals = {label: torch.tensor(records[label]["total_costs"], dtype=torch.float64) for label in labels}
    return [_finite({"a": a, "b": b, **paired_statistics(totals[a], totals[b])})
            for i, a in enumerate(labels) for b in labels[i + 1:]]


def information_accounting(config: Config, mean=(1.0, 0.0), variances=(1.0, 0.03)) -> list[dict]:
    """One UKF step per rule from a belief near the centre: expected posterior trace vs spread of branch means.

    Shows the law of total variance in numbers: for rules matching S the two
    add up to the no-measurement value; the expected measurement (L = 1) has no spread.
    """
    import torch

    from .gaussian import Gaussian
    from .ukf import UKF

    system = config.make_system()
    ukf = UKF(system)
    Q = system.cost.state_weight
    options = dict(dtype=system.dtype, device=system.device)
    belief = Gaussian(torch.tensor([mean], **options), torch.diag(torch.tensor(variances, **options))[None])
    u = torch.zeros(1, system.input_dim, **options)
    predicted = ukf.predict(belief, u, 0)
    prediction = ukf.predict_measurement(predicted, 1)
    no_measurement = float(system.cost.expected_terminal(predicted.mean, predicted.cov))
    rules = config.branching.rules if config.branching else ("expected", "gauss-hermite-3")
    rows = []
    for text in rules:
        rule = parse_rule(text)
        ys, weights = rule.points(ukf, predicted, prediction, 1)
        posterior = ukf.correct_branches(predicted, prediction, ys)  # [1, L]
        centre = predicted.mean.unsqueeze(-2)
        offset = posterior.mean - centre
        spread = float((((offset @ Q) * offset).sum(-1) * weights).sum())
        trace = float(((Q * posterior.cov).sum((-2, -1)) * weights).sum())
        mean_term = float((((centre @ Q) * centre).sum(-1)).sum())
        rows.append({"rule": text, "branches": int(weights.shape[0]), "posterior_trace": trace, "spread": spread,
                     "total": trace + spread + mean_term, "no_measurement": no_measurement,
                     "belief": f"mean {list(mean)}, covariance diag{tuple(variances)}, u = 0"})
    return rows
