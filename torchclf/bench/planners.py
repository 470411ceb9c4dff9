"""``scripts/benchmark.py --planners``: latency and optimum quality of every planner of a configuration.

Beliefs come from closed-loop runs (LQG on each method's own filter, the
config's seeds pooled, 50 runs), taken at a few time steps, half of them near
the centre of the plotted state (|estimate| < ``NEAR``) and half away from it.
Each tree-optimizing planner (ApproxCLF, OLF) is then run with its reference
optimizer (the configured one), with "gradient, 40 iterations per gamma", and
with the other optimizers (Newton, Newton-CG), all on the same beliefs from a cold start:

- latency: the median plan time for one robot (one belief per call) and for
  ``BATCH`` robots batched;
- quality: the final objective (the planner's own expected cost at gamma = 1)
  relative to the reference, J / J_ref - 1, per belief: its mean, its worst,
  and the share of beliefs where it is no higher than the reference.

Planners without an optimizer (LQG, DiscreteCLF, the Oracle) get their latency.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from pathlib import Path

import torch

from ..optimizers.gradient import GradientDescent
from ..runs.config import OPTIMIZERS, Config, load_config, optimizer_label, optimizer_of
from ..runs.experiment import Method, methods_of
from ..beliefs.gaussian import Gaussian
from ..beliefs.mixture import GaussianMixture
from ..planners import LQG
from ..runs.store import check_new_output, environment, write_json_atomic
from ..sim.closed_loop import simulate
from ..models.system import System

STEPS = (5, 15, 25, 35)
"""Time steps at which beliefs are taken from the closed-loop runs."""
PER_STEP = 18
"""Beliefs per seed and time step (half near the centre, half away from it, as far as the runs allow)."""
NEAR = 2.0
"""|estimate of the plotted state| below this counts as near the centre."""
BATCH = 50
"""Robots of the batched latency measurement."""
SINGLE = 10
"""One-robot plan calls timed (the median is reported)."""
LONG_GRADIENT = "gradient, 40 iterations per gamma"
"""The variant every other optimizer's quality is also measured against."""
RELATIVE_TIE = 1e-9
"""Objectives within this relative distance of the reference count as equal."""


def variants(method: Method, compiled: bool = False) -> list[tuple[str, Method]]:
    """The optimizer variants of a tree-optimizing method; the first is the reference. The other optimizer runs
    with its own default gamma schedule (a configured schedule was chosen for the configured optimizer). With
    ``compiled``, every variant is measured eagerly and then compiled (``compile = true``), side by side."""
    settings = method.settings
    if not hasattr(settings, "optimizer"):
        return [("as configured", method)]
    if compiled:
        return [item for name, variant in variants(method) for item in (
            (f"{name}, eager", dataclasses.replace(variant, settings=dataclasses.replace(variant.settings, compile=False))),
            (f"{name}, compiled", dataclasses.replace(variant, settings=dataclasses.replace(variant.settings,
                                                                                           compile=True))))]
    # compared with every other optimizer (Newton is "not applicable" where its Hessian is too large)
    configured = optimizer_label(settings.optimizer)
    others = [name for name in OPTIMIZERS if name != configured]
    long = dataclasses.replace(settings.optimizer, iterations=40) if isinstance(settings.optimizer, GradientDescent) \
        else GradientDescent(iterations=40)
    chosen = [("reference: " + configured, method),
              (LONG_GRADIENT, dataclasses.replace(method, settings=dataclasses.replace(settings, optimizer=long))),
              *((other, dataclasses.replace(method, settings=dataclasses.replace(
                  settings, optimizer=optimizer_of(other), continuation_steps=None, gammas=None)))  # its own schedule
                for other in others)]
    return chosen


def sample_beliefs(config: Config, method: Method, truth: System, system: System) -> list[tuple[int, object]]:
    """[(k, planning beliefs [b])]: closed-loop beliefs of ``method``'s filter (on the planning model ``system``,
    the true system ``truth``), grouped by time step."""
    estimator = method.build_estimator(system)
    index = system.scenario.plotted_state
    groups: dict[int, list] = {k: [] for k in STEPS}
    generator = torch.Generator().manual_seed(0)
    for seed in config.experiment.seed_list:
        result = simulate(truth, LQG(system), BATCH, max(STEPS) + 1, seed=seed, estimator=estimator)
        for k in STEPS:
            alive = torch.isfinite(result.means[:, k, index])
            near = alive & (result.means[:, k, index].abs() < NEAR)
            pools = [torch.nonzero(pool).flatten() for pool in (near, alive & ~near)]
            pools = [pool[torch.randperm(len(pool), generator=generator)] for pool in pools]
            # half near the centre and half away from it; a short pool is filled from the other
            take_near = min(len(pools[0]), max(PER_STEP // 2, PER_STEP - len(pools[1])))
            runs = torch.cat([pools[0][:take_near], pools[1][:PER_STEP - take_near]])
            if result.mixture_weights is None:
                belief = Gaussian(result.means[runs, k], result.covs[runs, k])
            else:
                belief = estimator.planning_belief(GaussianMixture(
                    result.mixture_weights[runs, k].log(), result.mixture_means[runs, k], result.mixture_covs[runs, k]))
            groups[k].append(belief)
    return [(k, _cat(parts)) for k, parts in groups.items()]


def _cat(parts):
    if isinstance(parts[0], GaussianMixture):
        return GaussianMixture(*(torch.cat([getattr(p, f) for p in parts]) for f in ("log_weights", "means", "covs")))
    return Gaussian(torch.cat([p.mean for p in parts]), torch.cat([p.cov for p in parts]))


def measure(planner, groups, keep_tree: bool = False) -> dict:
    """Objectives on every belief (cold starts), one-robot and batched latency; every plan with ``keep_tree``."""
    options = {"keep_tree": True} if keep_tree else {}
    objectives, statuses = [], []
    for k, belief in groups:
        planner.reset()
        result = planner.plan(belief, k, **options)
        objectives.append(result.expected_cost)
        statuses.append(result.status)
    single = []
    k, belief = groups[0]
    compiles = getattr(planner, "compiles", False)
    calls = planner.compiled_calls if compiles else 0
    for row in range(min(SINGLE, belief.batch_shape[0])):
        planner.reset()
        one = belief[torch.tensor([row])]
        tick = time.perf_counter()
        planner.plan(one, k, **options)
        single.append(time.perf_counter() - tick)
    calls_per_plan = (planner.compiled_calls - calls) / len(single) if compiles else None  # None: runs eagerly
    batched = []
    pooled = _cat([belief for _, belief in groups])
    batch = pooled[torch.arange(min(BATCH, pooled.batch_shape[0]))]
    for _ in range(3):
        planner.reset()
        tick = time.perf_counter()
        planner.plan(batch, k, **options)
        batched.append(time.perf_counter() - tick)
    return {"objectives": torch.cat(objectives), "statuses": torch.cat(statuses),
            "single_ms": 1e3 * statistics.median(single), "batch_ms": 1e3 * statistics.median(batched),
            "compiled_calls_per_plan": calls_per_plan}


def quality(objectives: torch.Tensor, reference: torch.Tensor) -> dict:
    """The relative change J / J_ref - 1 [beliefs] summarized; both objectives on the same beliefs."""
    if objectives.shape != reference.shape:
        raise ValueError(f"quality: objectives {tuple(objectives.shape)} and reference {tuple(reference.shape)} "
                         "are not on the same beliefs")
    finite = torch.isfinite(objectives) & torch.isfinite(reference)
    change = (objectives / reference - 1.0)[finite]  # a failed plan on either side is counted, not averaged
    return {"failed_plans": int((~finite).sum()), **_summary(change)}


def _summary(change: torch.Tensor) -> dict:
    if change.numel() == 0:
        return {"mean_change": float("nan"), "worst_change": float("nan"), "best_change": float("nan"),
                "quantiles_change": [], "share_not_higher": float("nan")}
    return {"mean_change": float(change.mean()), "worst_change": float(change.max()), "best_change": float(change.min()),
            "quantiles_change": [float(q) for q in torch.quantile(change, torch.tensor([0.01, 0.1, 0.5, 0.9, 0.99],
                                                                                      dtype=change.dtype))],
            "share_not_higher": float((change <= RELATIVE_TIE).double().mean())}


def planner_job(config_path: Path, out: Path, method_names=None, compiled: bool = False) -> dict:
    config = load_config(config_path)
    check_new_output(Path(out), ("planners.json", "planners.md"))
    truth = config.make_system()
    system = truth.model
    methods = [m for m in methods_of(config)
               if method_names is None or m.label in method_names]
    started = time.perf_counter()
    rows = []
    for method in methods:
        groups = sample_beliefs(config, method, truth, system)
        reference = None
        measured_rows = []  # (row, measurement) of this method, for the comparison with 40 gradient iterations
        for position, (name, variant) in enumerate(variants(method, compiled)):
            try:
                planner = variant.build(system)
            except ValueError as error:  # e.g. a tree too large for Newton's Hessian
                rows.append({"method": method.label, "optimizer": name, "not_applicable": str(error)})
                print(f"{method.label:18s} {name:36s} not applicable: {error}", flush=True)
                if position == 0:
                    break  # no reference: the other variants would have nothing to be compared with
                continue
            measured = measure(planner, groups)
            row = {"method": method.label, "optimizer": name, "beliefs": int(measured["objectives"].numel()),
                   "single_robot_ms": measured["single_ms"], f"batch_{BATCH}_ms": measured["batch_ms"],
                   "compiled_calls_per_plan": measured["compiled_calls_per_plan"]}
            if reference is None:
                reference = measured
            else:
                row.update(quality(measured["objectives"], reference["objectives"]))
                row["latency_ratio_single"] = measured["single_ms"] / reference["single_ms"]
                row["latency_ratio_batch"] = measured["batch_ms"] / reference["batch_ms"]
            rows.append(row)
            measured_rows.append((row, measured))
            print(_line(row), flush=True)
            if position == 0 and getattr(planner, "keeps_trees", False) and not compiled:
                # what keep_tree costs: the same plans, each also returning its PlanTree
                kept = measure(planner, groups, keep_tree=True)
                row = {"method": method.label, "optimizer": f"{name}, keep_tree=True",
                       "beliefs": int(kept["objectives"].numel()), "single_robot_ms": kept["single_ms"],
                       f"batch_{BATCH}_ms": kept["batch_ms"], "compiled_calls_per_plan": None,
                       **quality(kept["objectives"], reference["objectives"]),
                       "latency_ratio_single": kept["single_ms"] / reference["single_ms"],
                       "latency_ratio_batch": kept["batch_ms"] / reference["batch_ms"]}
                rows.append(row)
                print(_line(row), flush=True)
        long = next((m for row, m in measured_rows if row["optimizer"] == LONG_GRADIENT), None)
        for row, measured in measured_rows if long is not None else ():  # the quality goal's yardstick
            if row["optimizer"] != LONG_GRADIENT:
                row["share_not_higher_than_gradient_40"] = quality(measured["objectives"],
                                                                   long["objectives"])["share_not_higher"]
    result = {"job": "planners", "config": config.to_dict(), "config_file": str(config_path),
              "seeds": list(config.experiment.seed_list), "steps": list(STEPS), "per_step": PER_STEP, "near": NEAR,
              "environment": environment(), "wall_time_s": time.perf_counter() - started, "rows": rows}
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "planners.json", result)
    (out / "planners.md").write_text(markdown(result))
    return result


def _line(row: dict) -> str:
    text = f"{row['method']:18s} {row['optimizer']:36s} one robot {row['single_robot_ms']:8.1f} ms   " \
           f"B={BATCH} {row[f'batch_{BATCH}_ms']:8.1f} ms"
    if row.get("compiled_calls_per_plan") is not None:
        text += f"   {row['compiled_calls_per_plan']:.0f} compiled calls per plan"
    if "mean_change" in row:
        text += (f"   objective vs reference: mean {row['mean_change']:+.2e}, worst {row['worst_change']:+.2e}, "
                 f"not higher on {100 * row['share_not_higher']:.1f}%")
    if "share_not_higher_than_gradient_40" in row:
        text += f", than gradient x 40 on {100 * row['share_not_higher_than_gradient_40']:.1f}%"
    return text


def markdown(result: dict) -> str:
    lines = [f"# Planner latency and optimum quality ({result['config_file']})", "",
             f"{next((r['beliefs'] for r in result['rows'] if 'beliefs' in r), 0)} beliefs per method from closed-loop LQG runs on "
             f"each method's filter (seeds {', '.join(map(str, result['seeds']))}; steps "
             f"{', '.join(map(str, result['steps']))}; half with |estimate| < {result['near']}), cold starts. "
             "Objective: the planner's expected cost at gamma = 1, relative to the reference optimizer (J / J_ref - 1).",
             "", f"| method | optimizer | one robot (ms) | B = {BATCH} (ms) | ratio one / batch | mean change | worst | "
             "1% / 50% / 99% | not higher | not higher than gradient x 40 |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        if "not_applicable" in r:
            lines.append(f"| {r['method']} | {r['optimizer']} | not applicable: {r['not_applicable']} | | | | | | | |")
            continue
        ratio = (f"{r['latency_ratio_single']:.2f} / {r['latency_ratio_batch']:.2f}" if "latency_ratio_single" in r
                 else "1 / 1" if "share_not_higher" in r or r["optimizer"].startswith("reference") else "-")
        if "mean_change" in r:
            q = r["quantiles_change"]
            quality_cells = (f"{r['mean_change']:+.2e} | {r['worst_change']:+.2e} | {q[0]:+.1e} / {q[2]:+.1e} / "
                             f"{q[4]:+.1e} | {100 * r['share_not_higher']:.1f}%")
        else:
            quality_cells = "- | - | - | -"
        long_share = r.get("share_not_higher_than_gradient_40")
        quality_cells += " | -" if long_share is None else f" | {100 * long_share:.1f}%"
        lines.append(f"| {r['method']} | {r['optimizer']} | {r['single_robot_ms']:.1f} | {r[f'batch_{BATCH}_ms']:.1f} "
                     f"| {ratio} | {quality_cells} |")
    calls = [f"{r['optimizer']}: {r['compiled_calls_per_plan']:.0f}" for r in result["rows"]
             if r.get("compiled_calls_per_plan") is not None]
    if calls:
        lines += ["", "Compiled depth-step calls per one-robot plan (forward; each with its backward): "
                  + "; ".join(calls) + "."]
    lines += ["", f"Wall time {result['wall_time_s']:.0f} s. Machine: {result['environment'].get('machine', '')}."]
    return "\n".join(lines) + "\n"
