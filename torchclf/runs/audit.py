"""``torchclf audit DIR --method NAME``: how well a method's filter tracked the exact posterior, and its stops.

For every seed file of the method in a results folder it rebuilds the measurements the runs were given
(``sim.replay``), runs a large particle filter on them with the recorded inputs as the reference posterior, and
compares P(event) under the filter's recorded belief with it at every step: the tunnel's event is x > 0, the
side of the tunnel. For every safety stop it lists the steps before the point of no return (from which no
constant input at the bounds keeps the noise-free true state safe) with the weight each put on the true side, and,
where the planner recorded it (a chance-constrained ApproxCLF), what its plan predicted it risked there: the largest
P(violation | component) over the horizon among the components of the belief it planned on that lie on the true side.
Nothing in DIR is changed: for a tree planner the last 10 plans before each stop are explained (``explain``) into new
folders under DIR/explain/ (``--no-explain``: not), and the report links them.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import torch

from ..beliefs.mixture import GaussianMixture
from ..filters.particle import ParticleFilter
from ..sim.closed_loop import SimulationResult
from ..sim.replay import HalfSpace, escape_lost, rebuild_measurements, recorded_probability, replay
from .check import config_from_record
from .config import ConfigError
from .experiment import _what_it_runs, methods_of, slug
from .provenance import check_seal, seal_problem
from .store import ResultsError, load_results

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
    own_filter: float | None
    """The largest difference of the method's own filter, replayed, from its records; None for a particle filter
    (whose recorded belief is the mixture fitted to its particles for the planner)."""
    planning_belief: object = None
    """The method's estimator's ``planning_belief``: the belief its planner was handed, from the recorded one (None:
    the recorded one, as for a particle filter)."""
    keeps_trees: bool = False
    """Whether the method's planner builds a belief tree (``torchclf explain`` can draw its plans)."""


def seed_files(folder: Path, method: str) -> list[Path]:
    """The seed files of ``method`` in a results folder; ConfigError naming the methods there if it has none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: " + ("is a file, not a results folder" if folder.exists() else "no such folder"))
    root = folder / "methods"
    if not root.is_dir():
        raise ConfigError(f"{folder}: no methods/ folder of simulation files (not a results folder of torchclf run)")
    files = sorted((p for p in (root / slug(method)).glob("seed-*.json") if re.fullmatch(r"seed-\d+\.json", p.name)),
                   key=lambda p: int(p.stem.split("-")[1]))
    if not files:
        present = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise ConfigError(f"{folder}: no simulation files of method {method!r} (folders there: {', '.join(present)})")
    return files


def own_files(folder: Path, method: str, files: list[Path]) -> tuple[list[Path], list[str]]:
    """Split ``files`` (``method``'s seed files in ``folder``) into the folder's own and the others, as ``table`` and
    ``--resume`` would: a file is the folder's own if its provenance names this results.json's config (its hash),
    resolved system, the method and the seed of its name, the seed is one results.json pools for the method (one of
    the run's seeds, where the method has no record yet), and its seal holds. Returns (own files, "path (why not)" for each other file); ResultsError without a results.json."""
    stored = load_results(Path(folder) / "results.json")
    config_hash = hashlib.sha256(json.dumps(_what_it_runs(stored["config"]), sort_keys=True).encode()).hexdigest()
    record = stored["methods"].get(method)
    # a method whose record is not written yet (a run cut before all its seeds finished): the run's seeds
    pooled = set(record.get("seeds", []) if isinstance(record, dict) else stored.get("seeds") or [])
    own, others = [], []
    for path in files:
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as error:
            others.append(f"{path} (not readable: {error})")
            continue
        found = data.get("provenance") if isinstance(data, dict) else None
        found = found if isinstance(found, dict) else {}
        seed = int(path.stem.split("-")[1])
        why = ("another config" if found.get("config_hash") != config_hash else
               "another resolved system" if found.get("system") != stored.get("system_resolved") else
               "another method" if found.get("label") != method else
               "another seed than its name" if found.get("seed") != seed else
               "a copy under another name" if path.name != f"seed-{seed}.json" else
               "a seed results.json does not pool" if seed not in pooled else
               seal_problem(data))
        if why:
            others.append(f"{path} ({why})")
        else:
            own.append(path)
    return own, others


def audit_seed(path: Path, particles: int, event: HalfSpace | None = None, chunk: int = 10) -> SeedAudit:
    """Compare one seed file's recorded beliefs with a particle filter of ``particles`` on its measurements, after
    checking that the method's own filter, replayed on them, reproduces its records (ResultsError if not)."""
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, ValueError) as error:
        raise ResultsError(f"{path}: not a readable simulation file ({error})") from None
    check_seal(record, path, ResultsError)
    try:
        result = SimulationResult.from_dict(record["result"])
        seed, label, config_record = int(record["seed"]), record["label"], record["config"]
    except (KeyError, TypeError, ValueError) as error:
        raise ResultsError(f"{path}: not a simulation file of torchclf run ({type(error).__name__}: {error})") from None
    if not result.complete:
        raise ResultsError(f"{path}: an interrupted simulation; resume the run before auditing it")
    config = config_from_record(config_record, str(path))
    system = config.make_system()
    if event is None:
        event = HalfSpace.coordinate(system.scenario.plotted_state if system.scenario else 0, system.state_dim)
    method = next((m for m in methods_of(config) if m.label == label), None)
    if method is None:
        raise ResultsError(f"{path}: its method {label!r} is not among its config's methods")
    measurements = rebuild_measurements(system, result)
    own = None
    estimator = method.build_estimator(system.model)
    if method.filter.type != "particle":  # a particle filter's own random stream is not reproduced (sim.replay)
        again = replay(estimator, result, measurements)
        own = _largest_difference(again, result)
        if not own <= 1e-9:
            raise ResultsError(f"{path}: the method's own filter, replayed on the rebuilt measurements, misses its "
                               f"recorded estimates by {own:.3g}: the system or the filter has changed since the file "
                               "was written, so the comparison would be on other measurements")
    reference_filter = ParticleFilter(system.model, particles, seed=1)
    reference_filter.check_size(min(chunk, result.runs))
    reference = replay(reference_filter, result, measurements, event, chunk=chunk).probability.cpu()
    recorded = recorded_probability(result, event).cpu()
    # a particle filter's recorded mixture is already the one fitted for its planner
    planning_belief = None if method.filter.type == "particle" else estimator.planning_belief
    try:
        keeps_trees = bool(getattr(method.build(system.model), "keeps_trees", False))
    except (ImportError, ValueError):  # a peer whose optional package is missing: explain could not replan it either
        keeps_trees = False
    return SeedAudit(seed, (recorded - reference[:, :-1]).abs(), result, system, event, reference, recorded, own,
                     planning_belief, keeps_trees)


def _largest_difference(replayed, result: SimulationResult) -> float:
    """The largest difference between replayed and recorded estimate means and covariances (inf where one of them
    has an estimate the other lacks)."""
    worst = 0.0
    for mine, theirs in ((replayed.means.cpu(), result.means.cpu()), (replayed.covs.cpu(), result.covs.cpu())):
        if not torch.equal(torch.isfinite(mine), torch.isfinite(theirs)):
            return math.inf
        finite = torch.isfinite(theirs)
        if bool(finite.any()):
            worst = max(worst, float((mine[finite] - theirs[finite]).abs().max()))
    return worst


def stop_rows(audit: SeedAudit, before: int = 10) -> list[dict]:
    """For every stopped run: the ``before`` steps up to its point of no return (and the steps after it), with
    P(true side) under the reference and under the filter, and the plan's predicted risk on the true side
    (``planned_true_side``; None where the planner did not record it)."""
    result, system, event, rows = audit.result, audit.system, audit.event, []
    steps = result.steps
    for run in torch.nonzero(result.stop_step > 0).flatten().tolist():
        stop = int(result.stop_step[run])
        states = result.true_states[run, :stop].to(system.dtype)
        lost = torch.stack([escape_lost(system, states[k:k + 1], k, steps)[0] for k in range(stop)]).cpu()
        first = int(torch.nonzero(lost).flatten()[0]) if bool(lost.any()) else None
        true_side = event.holds(states).cpu()
        for k in range(max(0, (first if first is not None else stop) - before), stop):
            side = lambda p: float(p) if bool(true_side[k]) else 1.0 - float(p)  # noqa: E731
            rows.append({"seed": audit.seed, "run": run, "stop": stop, "k": k, "no_return_from": first,
                         "lost": bool(lost[k]),
                         "state": states[k].tolist(), "reference_true_side": side(audit.reference[run, k]),
                         "filter_true_side": side(audit.recorded[run, k]),
                         "planned_true_side": _planned_true_side(audit, run, k, bool(true_side[k]))})
    return rows


STOP_CLASSES = ("irreducible", "avoidable, filter", "avoidable, planner", "avoidable, planner (side known)",
                "unclassified")
"""The classes of ``classify_stop``, in the order they are tested."""


def classify_stop(rows: list[dict]) -> dict:
    """The class of one stopped run from its ``stop_rows`` (one run's rows), judged at the decisive step: the last
    step before its point of no return (the step before the stop where none was found; step 0 where the run was lost
    from its start). With r the reference's P(true side) and f the filter's there:

    - "irreducible": r <= 0.1, the exact posterior at least 0.9 on the wrong side;
    - "avoidable, filter": |f - r| > 0.1, the filter off the exact posterior;
    - "avoidable, planner": 0.2 <= r <= 0.8, the posterior undecided while the state went where no input saves it;
    - "avoidable, planner (side known)": r > 0.8, the exact posterior and the filter both on the true side;
    - "unclassified": 0.1 < r < 0.2 (between the classes), or no reference at that step.

    Returns {"seed", "run", "stop", "k", "reference", "filter", "class"}."""
    first = rows[0]["no_return_from"]
    by_step = {row["k"]: row for row in rows}
    k = max(first - 1, 0) if first is not None else rows[0]["stop"] - 1
    row = by_step.get(k, rows[-1])
    r, f = row["reference_true_side"], row["filter_true_side"]
    if not (math.isfinite(r) and math.isfinite(f)):
        kind = "unclassified"
    elif r <= 0.1:
        kind = "irreducible"
    elif abs(f - r) > 0.1:
        kind = "avoidable, filter"
    elif 0.2 <= r <= 0.8:
        kind = "avoidable, planner"
    elif r > 0.8:
        kind = "avoidable, planner (side known)"
    else:
        kind = "unclassified"
    return {"seed": row["seed"], "run": row["run"], "stop": row["stop"], "k": row["k"], "reference": r, "filter": f,
            "class": kind}


def classified_stops(stops: list[dict]) -> list[dict]:
    """``classify_stop`` of every stopped run among ``stop_rows`` (of any seeds), in their order."""
    runs: dict[tuple, list[dict]] = {}
    for row in stops:
        runs.setdefault((row["seed"], row["run"]), []).append(row)
    return [classify_stop(rows) for rows in runs.values()]


def _planned_true_side(audit: SeedAudit, run: int, k: int, side: bool) -> float | None:
    """The largest planned P(violation | component) at step k of a run among the planned-on belief's components on
    the true state's side of the event (NaN if none lies there). A plan on one Gaussian (a Gaussian estimator's) reports
    its own; one on the heaviest component of a mixture (``mixture = "dominant"``) counts where that component lies.
    None where not recorded."""
    result = audit.result
    if result.planned_violations is None:
        return None
    planned = result.planned_violations[run, k].double()
    if result.mixture_weights is None:
        return float(planned.nan_to_num(-1).max()) if bool(torch.isfinite(planned).any()) else math.nan
    recorded = GaussianMixture(result.mixture_weights[run, k].log()[None], result.mixture_means[run, k][None],
                               result.mixture_covs[run, k][None])
    belief = audit.planning_belief(recorded) if audit.planning_belief is not None else recorded
    means = belief.means[0] if planned.numel() == belief.components else belief.dominant().mean
    on_side = audit.event.holds(means).cpu() == side
    if on_side.numel() != planned.numel():
        raise ResultsError(f"seed {audit.seed}, run {run}, step {k}: the plan recorded {planned.numel()} components' "
                           f"risks, but the belief it was handed has {on_side.numel()}")
    values = planned[on_side.reshape(planned.shape).to(planned.device) & torch.isfinite(planned)]
    return float(values.max()) if values.numel() else math.nan


def _share(errors: torch.Tensor) -> str:
    return f"{float((errors <= TOLERANCE).double().mean()):.4f}" if errors.numel() else "-"


def _largest(errors: torch.Tensor) -> str:
    return f"{float(errors.max()):.3f}" if errors.numel() else "-"


def audit_markdown(folder: Path, method: str, particles: int = 100_000, explain: bool = True) -> str:
    """The audit of ``method`` in ``folder`` as markdown (see the module docstring). With ``explain`` (and a tree
    planner) each stopped run's last 10 plans before its stop are explained into ``folder/explain/`` (new folders
    only: one that holds files already is linked as it is)."""
    lines = [f"# Audit of {method} in {folder}", "",
             f"Reference: a bootstrap particle filter of {particles:,} particles on the rebuilt measurements. "
             "Error: |P_filter(event) - P_reference(event)| at every step a run ran, the event a'x > b below. "
             "'Own filter' is the largest difference of the method's filter, replayed on the same measurements, from "
             "its recorded estimates (a particle filter's own random numbers are not replayed, and its recorded "
             "belief is the mixture fitted to its particles for the planner).", "",
             f"| seed | steps | within {TOLERANCE} | runs with an error > 0.1 | largest error | own filter |",
             "|---|---|---|---|---|---|"]
    stops, pooled, started_unsafe, event, explainable = [], [], 0, None, False
    unexplained: dict[int, str | None] = {}  # seed: why its stops could not be explained (None: they were)
    to_explain: list[tuple[SeedAudit, list[dict]]] = []
    files, foreign = own_files(folder, method, seed_files(folder, method))
    seeds = set(seed_files(folder, method))
    foreign += [f"{path} (not a seed file)" for path in sorted((Path(folder) / "methods" / slug(method)).iterdir())
                if path not in seeds]
    if not files:
        raise ConfigError(f"{folder}: none of the simulation files of {method} was produced by this folder's "
                          f"results.json: {'; '.join(foreign)}")
    for path in files:
        audit = audit_seed(path, particles)
        event = audit.event
        ok = torch.isfinite(audit.errors)
        errors = audit.errors[ok]
        pooled.append(errors)
        worst = audit.errors.nan_to_num(0).amax(1)
        own = "not replayed" if audit.own_filter is None else f"{audit.own_filter:.1e}"
        lines.append(f"| {audit.seed} | {int(ok.sum())} | {_share(errors)} | {int((worst > 0.1).sum())} of "
                     f"{audit.result.runs} | {_largest(errors)} | {own} |")
        rows = stop_rows(audit)
        stops.extend(rows)
        explainable = audit.keeps_trees
        if explain and explainable and rows:
            to_explain.append((audit, rows))
        started_unsafe += int((audit.result.stop_step == 0).sum())
    for audit, rows in to_explain:  # only once every seed has been read and audited
        unexplained[audit.seed] = _explain_stops(folder, method, audit, rows)
    everything = torch.cat(pooled)
    lines.append(f"| all | {everything.numel()} | {_share(everything)} | | {_largest(everything)} | |")
    if foreign:  # listed apart, never pooled
        lines += ["", "Not audited (not produced by this folder's results.json): " + "; ".join(foreign) + "."]
    lines += ["", f"Event: a = {list(event.normal)}, b = {event.offset:g}.", "", "## Safety stops", ""]
    if started_unsafe:
        lines += [f"{started_unsafe} run(s) started outside the safe set (a stop at step 0) and are not listed.", ""]
    if not stops:
        lines.append("None after step 0.")
    else:
        lines += ["P(true side) is the weight on the side of the event's boundary that the true state was on. 'No "
                  "return' marks the steps from which no constant input at the bounds keeps the noise-free true "
                  "state safe. 'Planned risk, true side' is the largest P(violation | component) that the plan of that "
                  "step predicted over its horizon for the components on the true side of the belief it planned on "
                  "('-' where the planner did not record it: only a chance-constrained ApproxCLF does).", "",
                  "| seed | run | stop | k | state | reference P(true side) | filter P(true side) | planned risk, true "
                  "side | |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for row in stops:
            planned = "-" if row["planned_true_side"] is None else f"{row['planned_true_side']:.3f}"
            lines.append(f"| {row['seed']} | {row['run']} | {row['stop']} | {row['k']} | "
                         f"{', '.join(f'{v:.2f}' for v in row['state'])} | {row['reference_true_side']:.3f} | "
                         f"{row['filter_true_side']:.3f} | {planned} | {'no return' if row['lost'] else ''} |")
    if stops:
        classes = classified_stops(stops)
        counts = {kind: sum(1 for c in classes if c["class"] == kind) for kind in STOP_CLASSES}
        lines += ["", "### Each stop classified", "",
                  "At the decisive step (the last before the point of no return; the step before the stop where none "
                  "was found), with r the reference's P(true side) and f the filter's: irreducible where r <= 0.1; "
                  "avoidable by the filter where |f - r| > 0.1; by the planner where 0.2 <= r <= 0.8, or with the side "
                  "known where r > 0.8; unclassified between (0.1 < r < 0.2).", "",
                  "| class | stops |", "|---|---|"] + [f"| {kind} | {count} |" for kind, count in counts.items()] + [
                  "", "| seed | run | stop | decisive step | reference P(true side) | filter P(true side) | class |",
                  "|---|---|---|---|---|---|---|"] + [
                  f"| {c['seed']} | {c['run']} | {c['stop']} | {c['k']} | {c['reference']:.3f} | {c['filter']:.3f} | "
                  f"{c['class']} |" for c in classes]
    if stops and explainable:
        lines += ["", "### What the planner anticipated before each stop", "",
                  "The 10 plans before each stop, replanned bit for bit by `torchclf explain` (each plan's tree as a "
                  "figure and a note, and an animation), in the folder named here:", ""]
        for seed, run, stop in sorted({(row["seed"], row["run"], row["stop"]) for row in stops}):
            out = explain_folder(folder, method, seed, run)
            why = unexplained.get(seed)
            state = ("written" if (out / f"step-{stop - 1:03d}.md").exists() else
                     "holds another window of steps (torchclf explain --steps); left as it is" if _holds_files(out) else
                     f"not written: {why}" if why else "not written (audit --no-explain)")
            lines.append(f"- seed {seed}, run {run}, stop at step {stop}: [{out}]({out}/step-{stop - 1:03d}.md) "
                         f"({state}); `torchclf explain {shlex.quote(str(folder))} --method {shlex.quote(method)} "
                         f"--seed {seed} --run {run}`")
    return "\n".join(lines) + "\n"


def explain_folder(folder: Path, method: str, seed: int, run: int) -> Path:
    """Where ``torchclf explain`` and ``audit`` write a run's explanation by default."""
    return Path(folder) / "explain" / f"{slug(method)}-seed-{seed}-run-{run}"


def _explain_stops(folder: Path, method: str, audit: SeedAudit, rows: list[dict]) -> str | None:
    """Explain the last 10 plans before each stop of ``audit``'s seed whose folder is not written yet (one
    simulation for all of them, with the audit's particle filter as the reference). Returns None, or why not."""
    from .explain import explain_seed

    runs = sorted({row["run"] for row in rows})
    outs = {run: explain_folder(folder, method, audit.seed, run) for run in runs}
    todo = {run: None for run, out in outs.items() if not _holds_files(out)}
    if not todo:
        return None
    try:
        explain_seed(folder, method, audit.seed, todo, {run: outs[run] for run in todo},
                     reference=(audit.reference, audit.event))
    except KeyboardInterrupt:
        raise
    except Exception as error:  # the audit's report stands without the explanation; say why in it
        return f"{type(error).__name__}: {error}"
    return None


def _holds_files(folder: Path) -> bool:
    try:
        return folder.is_dir() and any(folder.iterdir())
    except OSError:
        return False
