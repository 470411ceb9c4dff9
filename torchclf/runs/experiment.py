"""Run a scenario: every method on the same noise, per seed, one results file per (method, seed), resumable.

Each simulation's full record is written as soon as it finishes, atomically
(temporary file, then rename), to ``OUT/methods/<method>/seed-<s>.json``, and
``OUT/results.json`` is rewritten with everything completed so far: per
method the summary pooled over all seeds, the per-seed summaries beside it,
and paired differences computed within each seed and then pooled.
``resume=True`` skips the (method, seed) simulations whose file is complete and
was produced by the same method settings; simulations are deterministic for a
seed, so a resumed run gives the same results as an uninterrupted one.

Nothing here knows a particular system: limits, plotted state and reference
numbers come from the system's ``Scenario``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .config import PLANNER_TYPES, Config, ConfigError, parse_rule, settings_record
from ..planners import Planner
from .store import (SCHEMA_VERSION, DamagedResults, ResultsError, check_writable, environment, folder_contents,
                    load_results, write_json_atomic)
from ..sim.closed_loop import SimulationResult, json_ready as _finite, simulate
from ..report.stats import paired_differences
from .progress import ProgressBar
from .provenance import SEAL_KEY, check_seal, seal, seal_problem, system_record
from ..models.system import System
from ..filters.estimator import FilterSettings, SingleUKF, filter_record, make_estimator
from ..filters.ukf import UKF, UnscentedSettings

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Method:
    """One entry of a comparison: a label, a planner type, its settings and its estimator."""

    label: str
    kind: str
    settings: object
    estimator: UnscentedSettings = UnscentedSettings()
    """The unscented settings of this method's filter and of its planner's model."""
    filter: FilterSettings = SingleUKF()
    """The filter of the simulation: the UKF, the Gaussian-sum UKF or the particle filter."""

    def build(self, model: System) -> Planner:
        """The planner on ``model``; tree planners get this method's UKF as their model of the filter."""
        kind = PLANNER_TYPES[self.kind][0]
        if kind.models_the_filter:  # a tree planner predicts this method's filter on the model
            planner = kind(model, self.settings, UKF(model, self.estimator), components=self.filter.planner_components)
        else:
            planner = kind(model, self.settings)
        planner.name = self.label
        if self.filter.mixture and planner.mixture_view == "refuse" and not planner.perfect_information:
            raise ValueError(f"{self.kind} plans on Gaussian beliefs only; the estimator type "
                             f"{self.filter.type!r} gives it mixtures")
        return planner

    def build_estimator(self, model: System):
        """This method's filter on ``model``."""
        return make_estimator(model, self.estimator, self.filter)


def methods_of(config: Config) -> list[Method]:
    """The methods of the config's [experiment] methods, in order."""
    methods = [Method(name, *config.planner_spec(name), estimator=config.estimator_of(name), filter=config.filter_of(name))
               for name in config.experiment.methods]
    labels = [m.label for m in methods]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"{config.source}: method names repeat: {labels}")
    folders = [slug(label) for label in labels]
    if len(set(folders)) != len(folders):
        clash = next(label for label, folder in zip(labels, folders) if folders.count(folder) > 1)
        raise ConfigError(f"{config.source}: method names {[l for l in labels if slug(l) == slug(clash)]} would share "
                          f"the result folder {slug(clash)!r}; rename one")
    return methods


def _settings_record(method: Method) -> dict:
    out = {"type": method.kind, **settings_record(method.settings)}
    return json.loads(json.dumps(out))  # tuples as lists: comparable with a record read back


def _seed_summary(summary: dict) -> dict:
    """The headline numbers of one seed's summary (its per-step lists stay in the seed's file)."""
    keys = ("seed", "runs", "total_cost_mean", "total_cost_std", "total_cost_ci95", "total_cost_median",
            "stop_adjusted_cost_mean", "stop_adjusted_cost_std", "stop_adjusted_cost_ci95", "stop_adjusted_cost_median",
            "safety_stops", "failed_runs",
            "failed_run_indices", "runs_in_cost", "plan_status_counts", "invalid_estimator_updates",
            "median_planning_time_s")
    out = {key: summary[key] for key in keys if key in summary}
    out["final_mean_det_cov"] = next((v for v in reversed(summary["mean_det_cov_per_step"]) if v == v), None)
    return out


def run_method(config: Config, method: Method, seed: int, *, system: System | None = None,
               planner: Planner | None = None, progress: Callable | None = None) -> SimulationResult:
    """One simulation of ``method`` of ``config`` on ``seed``: ``config.experiment.runs`` closed loops of its
    ``steps`` on the true system (``system``, built from the config if not given), planned on its model by
    ``planner`` (built from the method if not given) with the method's own filter. ``torchclf run`` and the sweeps'
    tasks simulate through it (the planner benchmark's LQG runs only sample beliefs to plan on)."""
    system = system if system is not None else config.make_system()
    model = system.model
    planner = planner if planner is not None else method.build(model)
    ex = config.experiment
    return simulate(system, planner, ex.runs, ex.steps, seed, estimator=method.build_estimator(model), progress=progress)


def limit_stops(result: SimulationResult, system: System) -> int | None:
    """Runs whose plotted state passed the scenario's safety limits (None if it declares none)."""
    limits = system.scenario.safety_limits
    if limits is None:
        return None
    state = result.true_states[..., system.scenario.plotted_state]
    return int(((state < limits[0]) | (state > limits[1])).any(-1).sum())


def method_record(method: Method, planner: Planner, results: list[SimulationResult], wall_time: float,
                  system: System) -> dict:
    """What results.json keeps of one method: the summary pooled over its seeds, the per-seed
    summaries, per-run totals and stops (seeds in order), and one seed's trajectories for the figures."""
    pooled = SimulationResult.concatenate(results, method.label)
    i = system.scenario.plotted_state
    first = results[0]
    std = first.covs[..., i, i].clamp_min(0).sqrt()
    return _finite({
        "label": method.label, "settings": _settings_record(method), "estimator": dataclasses.asdict(method.estimator),
        "filter": filter_record(method.filter),
        "dual": planner.dual, "perfect_information": planner.perfect_information, "complete": pooled.complete,
        "wall_time_s": wall_time, "tree_nodes_per_root": planner.tree_nodes(), "branches": planner.branches(),
        "limit_stops": limit_stops(pooled, system), "seeds": [r.seed for r in results],
        "summary": pooled.summary(), "per_seed": [_seed_summary(r.summary()) for r in results],
        "total_costs": pooled.total_cost.tolist(), "stop_adjusted_costs": pooled.stop_adjusted_cost.tolist(),
        "stop_steps": pooled.stop_step.tolist(),
        "trajectories": {"seed": first.seed, "true_state": first.true_states[..., i].tolist(),
                         "estimate": first.means[..., i].tolist(), "estimate_std": std.tolist(),
                         "input": first.inputs[..., system.scenario.plotted_input].tolist(),
                         **({} if first.mixture_weights is None else {"mixture": {
                             "weights": first.mixture_weights.tolist(), "means": first.mixture_means[..., i].tolist(),
                             "stds": first.mixture_covs[..., i, i].clamp_min(0).sqrt().tolist()}})},
    })


def slug(label: str) -> str:
    """A folder name for a method label; labels that would give "", "." or ".." get a hashed name."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", label).strip("_")
    if name.strip(".") == "":
        name = "method-" + hashlib.sha256(label.encode()).hexdigest()[:10]
    return name


class ProgressLine:
    """A simulation's progress on stderr: method, steps, stops so far, elapsed time (``progress.ProgressBar``)."""

    def __init__(self, label: str, stream=None):
        self.label, self.bar = label, ProgressBar(stream)

    def __call__(self, done: int, steps: int, stops: int) -> None:
        if not self.bar.interactive and done != steps and done % max(steps // 5, 1):
            return  # in a log file: a line every fifth of the way, not a carriage-return storm
        self.bar(done, steps, f"steps  stops so far {stops:<3} {self.bar.elapsed:6.1f}s", prefix=f"{self.label:<28} ")


def _seed_path(out: Path, method: Method, seed: int) -> Path:
    return out / "methods" / slug(method.label) / f"seed-{seed}.json"


def _what_it_runs(config_record: dict) -> dict:
    """A config record without where it was read from (the same file under another path spelling runs the same)."""
    return {k: v for k, v in config_record.items() if k != "source"}


def _differing_paths(before, now, prefix: str = "") -> list[str]:
    """The dotted keys at which two JSON-ready records differ."""
    if isinstance(before, dict) and isinstance(now, dict):
        return [path for key in sorted(set(before) | set(now), key=str)
                for path in _differing_paths(before.get(key), now.get(key), f"{prefix}{key}.")]
    return [] if before == now else [prefix.rstrip(".") or "the whole record"]


def config_hash(config: Config) -> str:
    """sha256 of the configuration as recorded in results.json, without its source path."""
    return hashlib.sha256(json.dumps(_what_it_runs(config.to_dict()), sort_keys=True).encode()).hexdigest()


def provenance(config: Config, method: Method, seed: int, system: dict | None = None) -> dict:
    """What produced one simulation file; resume accepts the file only if all of it matches. ``system``: the
    config's ``provenance.system_record`` (resolved system), if the caller has it."""
    from .. import __version__

    return {"schema": SCHEMA_VERSION, "config_hash": config_hash(config), "label": method.label, "settings": _settings_record(method),
            "estimator": dataclasses.asdict(method.estimator), "seed": seed, "torchclf": __version__,
            "system": system if system is not None else system_record(config),
            **({} if isinstance(method.filter, SingleUKF) else {"filter": filter_record(method.filter)})}


def _load_seed(path: Path, expected: dict) -> tuple[SimulationResult | None, float]:
    """A complete simulation with exactly the ``expected`` provenance from an earlier run (or None), and its
    wall time. A file that cannot be read, was cut or left incomplete by an interrupt is run again (replaced only
    when its rerun is written). ConfigError, naming the file, for a file of this producer whose content no longer
    matches its seal (edited or damaged), and for an intact finished result of *another* producer (seed, config,
    resolved system, settings or version): resume never overwrites a finished result."""
    if not path.exists():
        return None, 0.0
    try:
        record = json.loads(path.read_text())
    except (ValueError, TypeError, RecursionError) as error:
        log.warning("resume: %s is not a readable simulation record (%s); running it again", path, error)
        return None, 0.0
    found = record.get("provenance") if isinstance(record, dict) else None
    if found != json.loads(json.dumps(expected)):
        differing = sorted(k for k in expected if not isinstance(found, dict) or found.get(k) != expected[k])
        intact = SEAL_KEY not in record or seal_problem(record) is None  # sealed and matching, or from before seals
        if isinstance(found, dict) and record.get("complete") is True and intact:
            raise ConfigError(f"--resume: {path} is the finished result of another {', '.join(differing)}; resuming "
                              "would overwrite it. Nothing was changed; run into a new --out folder")
        log.warning("resume: %s was produced by another %s; running it again", path, ", ".join(differing) or "record")
        return None, 0.0
    check_seal(record, path, ConfigError)
    if not record.get("complete"):
        return None, 0.0
    try:
        return SimulationResult.from_dict(record["result"]), float(record.get("wall_time_s", 0.0))
    except (ValueError, KeyError, TypeError, AttributeError, RecursionError) as error:
        raise ConfigError(f"{path}: its seal matches but its result cannot be read ({error})") from None


def _prepare_output(out: Path, resume: bool) -> None:
    """Refuse a non-empty --out folder (it is --resume's job; a --resume folder without results.json may hold
    only simulation files) and prove the folder is writable, before any simulation."""
    if resume and not Path(out).is_dir():
        raise ConfigError(f"--resume {out}: " + ("is a file, not a results folder" if Path(out).exists() else
                                                 f"no such folder to continue; to start a run there, give --out {out}"))
    contents = folder_contents(out)
    if not resume and contents:
        raise ConfigError(f"--out {out}: the folder is not empty; continue it with --resume {out}, "
                          "or choose a new folder")
    if resume and not (out / "results.json").exists() and set(contents) - {"methods"}:
        raise ConfigError(f"--resume {out}: no results.json there, and the folder holds other files "
                          f"({', '.join(contents[:3])}); it is not an interrupted torchclf run")
    check_writable(out)


def run_experiment(config: Config, out: Path, *, resume: bool = False,
                   progress: Callable[[str], Callable] | None = ProgressLine, workers: int = 1) -> dict:
    """Simulate every method of the config on every seed (common random numbers) and write the results.
    Returns results.json's content.

    ``workers`` > 1 runs the (method, seed) simulations in that many worker processes (``pool.py``), one torch
    thread each; the records are the same bit for bit as in-process, and each is written as it returns."""
    from .pool import WORKER_THREADS, check_workers

    workers = check_workers(workers)
    if workers > 1 and config.experiment.device != "cpu":
        raise ConfigError(f"--workers {workers}: worker processes share out CPU cores; a run on "
                          f"{config.experiment.device} plans on one device in one process (--workers 1)")
    out = Path(out)
    methods = methods_of(config)
    system = config.make_system()
    model = system.model
    seeds = config.experiment.seed_list
    resolved_system = system_record(config, system)
    header = {"schema": SCHEMA_VERSION, "config": config.to_dict(), "system_resolved": resolved_system, "seed": seeds[0],
              "seeds": list(seeds), "environment": environment(), "scenario": system.scenario.to_dict()}
    results_path = out / "results.json"
    previous = None
    if resume and results_path.exists():
        try:
            previous = load_results(results_path)
        except ResultsError as error:
            if not (out / "methods").is_dir() or not isinstance(error, DamagedResults):
                raise ConfigError(f"--resume {out}: {error}; start again with a new --out folder") from None
            # a damaged results.json is rebuilt from the simulation files, each checked on its own
            log.warning("resume: %s; rebuilding it from the simulation files under %s", error, out / "methods")
    if previous is not None:
        same = isinstance(previous.get("config"), dict) and _what_it_runs(previous["config"]) == \
            _what_it_runs(json.loads(json.dumps(header["config"])))
        if not same:
            before_config = previous.get("config") if isinstance(previous.get("config"), dict) else {}
            paths = _differing_paths(_what_it_runs(before_config), _what_it_runs(json.loads(json.dumps(header["config"]))))
            raise ConfigError(f"--resume {out}: its config differs from the one given now in {', '.join(paths[:5])}"
                              + (f" and {len(paths) - 5} more" if len(paths) > 5 else "")
                              + " (the same file with another default in the code resolves differently too)")
        before = previous.get("system_resolved")
        if before != json.loads(json.dumps(resolved_system)):
            parts = sorted(k for k in resolved_system if not isinstance(before, dict) or before.get(k) != resolved_system[k])
            raise ConfigError(f"--resume {out}: the same config resolves to another system now ({', '.join(parts)} "
                              "differ: a default of the system changed in the code, or a torchclf that fingerprints "
                              "systems differently wrote it: see the changelog); its results would not pool "
                              "with new ones: run into a new --out folder")
    planners = {}
    for method in methods:  # every planner is built and size-checked before anything is written
        try:
            planners[method.label] = method.build(model)  # an optional package it needs is named here
            planners[method.label].check_size(config.experiment.runs)
            horizon = getattr(method.settings, "horizon", 0) or 0
            for checked in (system, model):  # every step's constraints
                checked.check_constraints(config.experiment.steps + horizon)
            estimator = method.build_estimator(model)  # a filter that cannot be built is found now, not mid-run
            if hasattr(estimator, "check_size"):
                estimator.check_size(config.experiment.runs)
        except (ValueError, ImportError) as error:
            raise ConfigError(f"{config.source}: [planners.{method.label}] {error}") from None
    _prepare_output(out, resume)
    if resume and not results_path.exists():
        log.info("resume: no results.json in %s yet; continuing from its simulation files", out)
    records: dict[str, dict] = {}

    def save() -> dict:
        ordered = {m.label: records[m.label] for m in methods if m.label in records}  # the config's order
        content = seal({**header, "methods": ordered, "paired_differences": paired(ordered)})
        write_json_atomic(results_path, content)
        return content

    finished = {}  # every earlier simulation is checked before the first new one runs
    for method in methods:
        for seed in seeds if resume else ():
            path = _seed_path(out, method, seed)
            finished[method.label, seed] = _load_seed(path, provenance(config, method, seed, resolved_system))
        asked = {_seed_path(out, method, seed).name for seed in seeds}
        others = sorted(p.name for p in _seed_path(out, method, 0).parent.glob("seed-*.json") if p.name not in asked)
        if resume and others:
            log.warning("resume: %s holds %s of seeds this run does not ask for (seeds %s); they are kept, not pooled",
                        _seed_path(out, method, 0).parent, ", ".join(others), ", ".join(map(str, seeds)))
    for method in methods:  # the methods already finished go into the first results.json, which a complete one
        done = [finished.get((method.label, seed), (None, 0.0)) for seed in seeds]  # may be replacing
        if all(result is not None for result, _ in done):
            records[method.label] = method_record(method, planners[method.label], [r for r, _ in done],
                                                  sum(t for _, t in done), system)
    save()
    done = {key: value for key, value in finished.items() if value[0] is not None}  # (label, seed) -> (result, s)
    for method in methods:
        if method.label in records:
            log.info("resume: %s already complete on every seed", method.label)
            continue
        for seed in seeds:
            if (method.label, seed) in done:
                log.info("resume: %s seed %d already complete", method.label, seed)
    by_label = {method.label: method for method in methods}
    cut: set[str] = set()  # methods with an incomplete (interrupted) simulation: their record is partial

    def finish(label: str, seed: int, result: SimulationResult, elapsed: float) -> bool:
        """Write one simulation's file; once a method has every seed, its record and results.json; where a
        simulation was interrupted, a partial record of the seeds its method finished. Returns whether it is
        complete."""
        method = by_label[label]
        write_json_atomic(_seed_path(out, method, seed),
                          seal({"schema": SCHEMA_VERSION, "provenance": provenance(config, method, seed, resolved_system),
                                "label": label, "seed": seed, "complete": result.complete, "wall_time_s": elapsed,
                                "config": header["config"], "environment": header["environment"],
                                "result": result.to_dict()}), indent=None)
        done[label, seed] = result, elapsed
        kept = [done[label, s] for s in seeds if (label, s) in done and done[label, s][0].complete]
        if len(kept) == len(seeds):
            records[label] = method_record(method, planners[label], [r for r, _ in kept], sum(t for _, t in kept),
                                           system)
            save()
        elif not result.complete or label in cut:  # keep the seeds finished before the interruption
            cut.add(label)
            if kept:
                records[label] = {**method_record(method, planners[label], [r for r, _ in kept],
                                                  sum(t for _, t in kept), system), "complete": False}
            save()
        return result.complete

    todo = [(method.label, seed) for method in methods if method.label not in records for seed in seeds
            if (method.label, seed) not in done]
    if workers > 1 and todo:  # even one task runs in a worker: every simulation of the run on one thread
        from .pool import WorkerLost, run_in_workers

        def cost(task):  # the largest trees first, a mixture filter before a single one: the longest tasks start first
            method = by_label[task[0]]
            return -(planners[method.label].tree_nodes() or 0) * (2 if method.filter.mixture else 1)

        header["environment"]["torch_threads"] = WORKER_THREADS  # the simulations' own, which --check reproduces
        try:
            run_in_workers(config, sorted(todo, key=cost), workers, finish,
                           None if progress is None else lambda label, seed: progress(_task_label(label, seed, seeds)))
        except WorkerLost as error:
            raise WorkerLost(f"{error}; rerun with --resume {out} to finish the job") from None
        except KeyboardInterrupt as interrupt:
            raise KeyboardInterrupt(f"{interrupt}; partial results saved in {out}") from None
    else:
        for label, seed in todo:
            started = time.perf_counter()
            result = run_method(config, by_label[label], seed, system=system, planner=planners[label],
                                progress=progress(_task_label(label, seed, seeds)) if progress else None)
            if not finish(label, seed, result, time.perf_counter() - started):
                raise KeyboardInterrupt(f"interrupted during {label} seed {seed}; partial results saved in {out}")
    return save()


def _task_label(label: str, seed: int, seeds) -> str:
    return label if len(seeds) == 1 else f"{label} s{seed}"


def paired(records: dict[str, dict]) -> list[dict]:
    """results.json's paired differences: ``report.stats.paired_differences`` of the stop-adjusted cost, Holm-marked."""
    return [_finite(row) for row in paired_differences(records, "stop-adjusted")]


def information_accounting(config: Config, rules: tuple[str, ...] = ("expected", "gauss-hermite-3")) -> list[dict]:
    """One UKF step per rule from the scenario's probe belief: expected posterior cost split into the
    covariance part and the spread of the branch means, against no measurement.

    Shows the law of total variance in numbers: for rules matching S the two add up to the
    no-measurement value; the expected measurement (L = 1) has no spread. Costs come from the
    ``Cost`` API (closed form, or sigma points for other costs).
    """
    import torch

    from ..beliefs.gaussian import Gaussian

    system = config.make_system().model
    ukf = UKF(system, config.estimator)
    options = dict(dtype=system.dtype, device=system.device)
    probe = system.scenario.probe_belief
    if probe is None:
        mean, cov = system.initial_mean[None], system.initial_cov[None]
    else:
        mean, cov = torch.tensor([probe[0]], **options), torch.diag(torch.tensor(probe[1], **options))[None]
    belief = Gaussian(mean, cov)
    u = system.clip_input(torch.zeros(1, system.input_dim, **options))
    predicted = ukf.predict(belief, u, 0)
    prediction = ukf.predict_measurement(predicted, 1)
    no_measurement = float(ukf.expected_terminal_cost(predicted)[0])
    at_mean = float(system.cost.terminal(predicted.mean)[0])
    rows = []
    for text in rules:
        rule = parse_rule(text).at_depth(0)  # one step: the rule of the tree's first depth
        ys, weights = rule.points(ukf, predicted, prediction, 1)
        posterior = ukf.correct_branches(predicted, prediction, ys)  # [1, L]
        expected = ukf.expected_terminal_cost(posterior)[0]          # E g_N under each branch [L]
        at_branch_means = system.cost.terminal(posterior.mean)[0]    # g_N at each branch mean [L]
        total = float((expected * weights).sum())
        spread = float((at_branch_means * weights).sum()) - at_mean
        rows.append({"rule": text, "branches": int(weights.shape[0]), "posterior_trace": total - spread - at_mean,
                     "spread": spread, "total": total, "no_measurement": no_measurement,
                     "belief": f"mean {mean[0].tolist()}, covariance diag{tuple(cov[0].diagonal().tolist())}, "
                               f"u = {u[0].tolist()}"})
    return rows
