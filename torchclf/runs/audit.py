"""``torchclf audit DIR --method NAME``: how well a method's filter tracked the exact posterior, and its stops.

For every seed file of the method in a results folder it rebuilds the measurements the runs were given
(``sim.replay``), runs a large particle filter on them with the recorded inputs as the reference posterior, and
compares P(event) under the filter's recorded belief with it at every step: the tunnel's event is x > 0, the
side of the tunnel. For every safety stop it lists the steps before the point of no return (from which no
constant input at the bounds keeps the noise-free true state safe) with the weight each put on the true side.
Nothing in DIR is written.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from ..filters.particle import ParticleFilter
from ..sim.closed_loop import SimulationResult
from ..sim.replay import HalfSpace, escape_lost, rebuild_measurements, recorded_probability, replay
from .check import config_from_record
from .config import ConfigError
from .experiment import methods_of, slug
from .provenance import check_seal
from .store import ResultsError

TOLERANCE = 0.05
"""The agreement in P(event) that ``audit`` counts steps by."""


@dataclass(frozen=True)
class SeedAudit:
    """One seed's comparison. errors [R, T]: |P_filter - P_reference| at each step a run ran (NaN elsewhere)."""

    seed: int
    errors: torch.Tensor
    result: SimulationResult
    system: object
    """The true system the runs ran on."""
    event: HalfSpace
    reference: torch.Tensor
    """[R, T+1] the particle filter's P(event)."""
    recorded: torch.Tensor
    """[R, T] the filter's P(event)."""


def seed_files(folder: Path, method: str) -> list[Path]:
    """The seed files of ``method`` in a results folder; ConfigError naming the methods there if it has none."""
    folder = Path(folder)
    root = folder / "methods"
    if not root.is_dir():
        raise ConfigError(f"{folder}: no methods/ folder of simulation files (not a results folder of torchclf run)")
    files = sorted((root / slug(method)).glob("seed-*.json"), key=lambda p: int(p.stem.split("-")[1]))
    if not files:
        present = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise ConfigError(f"{folder}: no simulation files of method {method!r} (folders there: {', '.join(present)})")
    return files


def audit_seed(path: Path, particles: int, event: HalfSpace | None = None, chunk: int = 10) -> SeedAudit:
    """Compare one seed file's recorded beliefs with a particle filter of ``particles`` on its measurements."""
    try:
        record = json.loads(Path(path).read_text())
        check_seal(record, path, ResultsError)
        result = SimulationResult.from_dict(record["result"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ResultsError(f"{path}: not a readable simulation file ({error})") from None
    config = config_from_record(record["config"], str(path))
    system = config.make_system()
    if event is None:
        event = HalfSpace.coordinate(system.scenario.plotted_state if system.scenario else 0, system.state_dim)
    measurements = rebuild_measurements(system, result)
    reference = replay(ParticleFilter(system.model, particles, seed=1), result, measurements, event, chunk=chunk)
    recorded = recorded_probability(result, event)
    return SeedAudit(int(record["seed"]), (recorded - reference.probability[:, :-1]).abs(), result, system, event,
                     reference.probability, recorded)


def stop_rows(audit: SeedAudit, before: int = 10) -> list[dict]:
    """For every stopped run: the ``before`` steps up to its point of no return (and the steps after it), with
    P(true side) under the reference and under the filter."""
    result, system, event, rows = audit.result, audit.system, audit.event, []
    steps = result.steps
    for run in torch.nonzero(result.stop_step > 0).flatten().tolist():
        stop = int(result.stop_step[run])
        states = result.true_states[run, :stop].to(system.dtype)
        lost = torch.stack([escape_lost(system, states[k:k + 1], k, steps)[0] for k in range(stop)])
        first = int(torch.nonzero(lost).flatten()[0]) if bool(lost.any()) else None
        true_side = event.holds(states)
        for k in range(max(0, (first if first is not None else stop) - before), stop):
            side = lambda p: float(p) if bool(true_side[k]) else 1.0 - float(p)  # noqa: E731
            rows.append({"seed": audit.seed, "run": run, "stop": stop, "k": k, "no_return_from": first,
                         "state": states[k].tolist(), "reference_true_side": side(audit.reference[run, k]),
                         "filter_true_side": side(audit.recorded[run, k])})
    return rows


def audit_markdown(folder: Path, method: str, particles: int = 100_000) -> str:
    """The audit of ``method`` in ``folder`` as markdown (see the module docstring)."""
    lines = [f"# Audit of {method} in {folder}", "",
             f"Reference: a bootstrap particle filter of {particles:,} particles on the rebuilt measurements. "
             f"Error: |P_filter(event) - P_reference(event)| at every step a run ran.", "",
             f"| seed | steps | within {TOLERANCE} | runs with an error > 0.1 | largest error |", "|---|---|---|---|---|"]
    stops, pooled = [], []
    for path in seed_files(folder, method):
        audit = audit_seed(path, particles)
        ok = torch.isfinite(audit.errors)
        errors = audit.errors[ok]
        pooled.append(errors)
        worst = audit.errors.nan_to_num(0).amax(1)
        lines.append(f"| {audit.seed} | {int(ok.sum())} | {float((errors <= TOLERANCE).double().mean()):.4f} | "
                     f"{int((worst > 0.1).sum())} of {audit.result.runs} | {float(errors.max()):.3f} |")
        stops.extend(stop_rows(audit))
    everything = torch.cat(pooled)
    lines.append(f"| all | {everything.numel()} | {float((everything <= TOLERANCE).double().mean()):.4f} | | "
                 f"{float(everything.max()):.3f} |")
    lines += ["", "## Safety stops", ""]
    if not stops:
        lines.append("None.")
    else:
        lines += ["P(true side) is the weight on the side of the tunnel the robot was on. 'No return' marks the steps "
                  "from which no constant input at the bounds keeps the noise-free true state safe.", "",
                  "| seed | run | stop | k | state | reference P(true side) | filter P(true side) | |",
                  "|---|---|---|---|---|---|---|---|"]
        for row in stops:
            lost = row["no_return_from"] is not None and row["k"] >= row["no_return_from"]
            lines.append(f"| {row['seed']} | {row['run']} | {row['stop']} | {row['k']} | "
                         f"{', '.join(f'{v:.2f}' for v in row['state'])} | {row['reference_true_side']:.3f} | "
                         f"{row['filter_true_side']:.3f} | {'no return' if lost else ''} |")
    return "\n".join(lines) + "\n"
