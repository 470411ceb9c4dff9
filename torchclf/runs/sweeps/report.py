"""A sweep folder's report: the task records pooled per cell and per axis value, sweep.md and sweep.png.

Pooling follows the scenario tables: a method's cost is the mean over all runs of the pooled seeds
(and, in an axis table of a grid with several axes, of the other axes' cells), with a 95% CI; paired
differences against the reference method are formed run by run within each (cell, seed), on the
same noise, and then pooled the same way. Everything is read back from the task files, in the
sweep's task order, so the report does not depend on the backend or on the order tasks finished.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from ..config import ConfigError
from ..experiment import slug
from ..provenance import digest, seal, seal_problem, summary_inconsistency
from ..store import SCHEMA_VERSION, write_json_atomic
from ...report.stats import RECORD_KEYS, bootstrap_interval, holm, mean_and_error, paired_statistics, seed_spread
from ...report.tables import last_value
from ...sim.closed_loop import json_ready
from .spec import task_key


def _load(out: Path) -> tuple[dict, dict, list, list]:
    """sweep.json's definition, the finished records by (cell, method, seed), the failures, and the files that are
    not pooled with the reason (unreadable; another task's or another sweep's provenance; placed at another task's
    path; edited or damaged after they were written; internally inconsistent)."""
    try:
        content = json.loads((out / "sweep.json").read_text())
        definition = content["sweep"]
        problem = seal_problem(content)
        if problem:
            raise ConfigError(f"{out / 'sweep.json'}: {problem}; rebuild it from its task files with `torchclf sweep "
                              f"SWEEP.toml --resume {out}`")
    except (OSError, ValueError, KeyError, TypeError) as error:
        if isinstance(error, ConfigError):
            raise
        hint = (f"rebuild it from its task files with `torchclf sweep SWEEP.toml --resume {out}`"
                if (out / "tasks").is_dir() else "run `torchclf sweep` first")
        raise ConfigError(f"{out}: no readable sweep.json ({hint})") from None
    if content.get("schema") != SCHEMA_VERSION:
        raise ConfigError(f"{out / 'sweep.json'}: schema version {content.get('schema')!r}, this torchclf reads "
                          f"{SCHEMA_VERSION} (its task records lack what the report needs): run the sweep again into "
                          "a new --out folder")
    expected = definition.get("task_provenance")
    if not isinstance(expected, dict):
        raise ConfigError(f"{out}: sweep.json holds no task provenance (written by an older torchclf): its task "
                          "files cannot be checked; run the sweep again into a new --out folder")
    records, failures, refused = {}, [], []
    for path in sorted((out / "tasks").glob("cell-*/*/seed-*.json")):
        name = str(path.relative_to(out))
        try:
            content = json.loads(path.read_text())
            task = content.get("task", {})
            key = (task.get("cell"), task.get("method"), task.get("seed"))
            expected_path = f"tasks/cell-{int(key[0]):03d}/{slug(str(key[1]))}/seed-{int(key[2])}"
        except (OSError, ValueError, AttributeError, TypeError):
            refused.append({"file": name, "reason": "not a readable task record"})
            continue
        if path.name.endswith(".failed.json"):
            failures.append({**task, "error": content.get("error"), "file": name})
            continue
        problem = None
        if not name.startswith(expected_path + "."):
            problem = f"it is the record of another task (cell {key[0]}, {key[1]}, seed {key[2]})"
        elif expected.get(task_key(*key)) != digest(content.get("provenance")):
            problem = "its provenance is not this sweep's for that task (another sweep, version or setting)"
        elif content.get("schema") != SCHEMA_VERSION:
            problem = f"its schema version is {content.get('schema')!r}, not {SCHEMA_VERSION}"
        elif content.get("complete", True) is not True:
            problem = "its simulation was interrupted (complete: false)"
        else:
            problem = seal_problem(content) or summary_inconsistency(content)
        if problem:
            refused.append({"file": name, "reason": problem})
        else:
            records[key] = content
    return definition, records, failures, refused


def _totals(records: list[dict], cost: str = "executed") -> torch.Tensor:
    """[runs] the per-run ``cost`` ("executed" or "stop-adjusted") of the task records, in order."""
    return torch.tensor([math.nan if v is None else v for r in records for v in r[RECORD_KEYS[cost]]],
                        dtype=torch.float64)


def _strata(records: list[dict]) -> torch.Tensor:
    """[runs] the task each run belongs to: the bootstrap resamples runs within a (cell, seed) task."""
    return torch.tensor([index for index, r in enumerate(records) for _ in r["total_costs"]], dtype=torch.int64)


def _tree(records: list[dict]) -> dict:
    """What the method plans over: branches per node, tree nodes per root, and the mean det(P) of the last step
    (over the runs of ``records``, each seed weighted by its runs)."""
    if not records:
        return {}
    finals = [(last_value(r["summary"]["mean_det_cov_per_step"]), r["summary"]["runs"]) for r in records]
    finals = [(value, runs) for value, runs in finals if value is not None and math.isfinite(value)]
    weight = sum(runs for _, runs in finals)
    return {"branches": records[0].get("branches"), "tree_nodes_per_root": records[0].get("tree_nodes_per_root"),
            "det_cov_last": sum(v * runs for v, runs in finals) / weight if weight else math.nan}


def _pool(definition: dict, records: dict, cells: list[int]) -> dict:
    """Per method over ``cells`` x seeds: the executed and the stop-adjusted cost (mean and 95% CI), the median and
    the bootstrap interval of the stop-adjusted cost, stops, runs and tasks; paired against the reference on the
    stop-adjusted cost, with the bootstrap p-value that ``holm`` marks per table."""
    reference = definition["reference"]
    out = {}
    for method in definition["methods"]:
        keys = [(c, method, s) for c in cells for s in definition["seeds"]]
        done = [records[k] for k in keys if k in records]
        totals = _totals(done)
        finite = totals[torch.isfinite(totals)]
        n = finite.shape[0]
        mean = float(finite.mean()) if n else math.nan
        half = 1.96 * float(finite.std()) / math.sqrt(n) if n > 1 else math.nan
        adjusted = _totals(done, "stop-adjusted")
        kept = adjusted[torch.isfinite(adjusted)]
        adjusted_mean = float(kept.mean()) if kept.numel() else math.nan
        adjusted_half = 1.96 * float(kept.std()) / math.sqrt(kept.numel()) if kept.numel() > 1 else math.nan
        boot = bootstrap_interval(adjusted, _strata(done)) if done else {"low": math.nan, "high": math.nan}
        row = {"tasks": len(keys), "tasks_done": len(done), "runs": int(totals.shape[0]),
               "failed_runs": int(totals.shape[0] - n), "cost_mean": mean, "cost_ci95": [mean - half, mean + half],
               "stop_adjusted_mean": adjusted_mean,
               "stop_adjusted_ci95": [adjusted_mean - adjusted_half, adjusted_mean + adjusted_half],
               "stop_adjusted_median": float(kept.median()) if kept.numel() else math.nan,
               "stop_adjusted_bootstrap_ci95": [boot["low"], boot["high"]],
               "stops": sum(r["summary"]["safety_stops"] for r in done), **_tree(done),
               "seed_spread": _seed_spread(definition, records, cells, method)}
        if method != reference:
            pairs = [(records[(c, method, s)], records[(c, reference, s)]) for c in cells for s in definition["seeds"]
                     if (c, method, s) in records and (c, reference, s) in records]
            if pairs:
                mine, theirs = [a for a, _ in pairs], [b for _, b in pairs]
                row["paired_vs_reference"] = paired_statistics(_totals(mine, "stop-adjusted"),
                                                               _totals(theirs, "stop-adjusted"), _strata(mine))
                row["paired_tasks"] = [len(pairs), len(keys)]  # pairs formed of the (cell, seed) tasks asked for
        out[method] = row
    return out


def _seed_spread(definition: dict, records: dict, cells: list[int], method: str) -> dict | None:
    """``seed_spread`` of the method's stop-adjusted cost in one cell: per seed, the mean and standard error of its
    task (a seed whose task is missing is left out). None over several cells: there the within-seed errors would
    hold the differences between the cells, and predict too wide a spread."""
    if len(cells) != 1:
        return None
    done = [(seed, records[(cells[0], method, seed)]) for seed in definition["seeds"] if (cells[0], method, seed) in records]
    blocks = [mean_and_error(_totals([record], "stop-adjusted"))[:2] for _, record in done]
    return seed_spread([mean for mean, _ in blocks], [se for _, se in blocks])


def _mark(tables: list[dict]) -> None:
    """Holm over one table's comparisons (every method row of ``tables``, each {method: row}): the rows' paired
    differences get "significant"."""
    tested = [row["paired_vs_reference"] for methods in tables for row in methods.values()
              if isinstance((row.get("paired_vs_reference") or {}).get("mean"), float)
              and math.isfinite(row["paired_vs_reference"]["mean"])]
    for paired, significant in zip(tested, holm([math.nan if p.get("p_value") is None else p["p_value"]
                                                 for p in tested])):
        paired["significant"] = significant


def summarize(out: str | Path) -> dict:
    """sweep.json's content: the definition, the task status, the pooled results per cell and per axis value."""
    out = Path(out)
    definition, records, failures, refused = _load(out)
    cells = definition["cells"]
    total = len(cells) * len(definition["methods"]) * len(definition["seeds"])
    failed_keys = {(f.get("cell"), f.get("method"), f.get("seed")) for f in failures}
    axes = {}
    for axis, values in definition["axes"].items():
        axes[axis] = [{"value": value, "methods": _pool(definition, records, [
            c["index"] for c in cells if json.dumps(c["values"][axis]) == json.dumps(value)])} for value in values]
    if not cells:
        raise ConfigError(f"{out}: the sweep has no cells")
    pooled_cells = [{**c, "methods": _pool(definition, records, [c["index"]])} for c in cells]
    for entries in axes.values():  # each table of the report is one family of comparisons
        _mark([e["methods"] for e in entries])
    _mark([c["methods"] for c in pooled_cells])
    return json_ready({
        "schema": SCHEMA_VERSION, "kind": "sweep", "sweep": definition,
        "status": {"tasks": total, "done": len(records), "failed": len(failed_keys - set(records)),
                   "missing": total - len(records) - len(failed_keys - set(records)), "files_not_pooled": len(refused)},
        "cells": pooled_cells,
        "axes": axes,
        "failures": [f for f in failures if (f.get("cell"), f.get("method"), f.get("seed")) not in records],
        "not_pooled": refused,
    })


def _cost(row: dict, prefix: str = "cost") -> str:
    if not row["tasks_done"]:
        return "-"
    if row.get(f"{prefix}_mean") is None:
        return "no run in the cost (every run failed)"
    low, high = row[f"{prefix}_ci95"]
    ci = "" if low is None or high is None else f" [{low:.2f}, {high:.2f}]"
    return f"{row[f'{prefix}_mean']:.2f}{ci}"


def _interval(values) -> str:
    return "-" if not values or values[0] is None or values[1] is None else f"[{values[0]:.2f}, {values[1]:.2f}]"


def _paired(row: dict, significant: bool) -> str:
    paired = row.get("paired_vs_reference")
    if not paired or paired["mean"] is None:
        return ""
    se = "" if paired["se"] is None else f" ({paired['se']:.2f})"
    formed, asked = row.get("paired_tasks", (None, None))
    subset = f", over {formed} of {asked} tasks" if formed is not None and formed < asked else ""
    return f"{paired['mean']:+.2f}{se} {_interval(paired.get('bootstrap_ci95'))}{' *' if significant else ''}{subset}"


def timing_markdown(summary: dict, times: dict) -> str:
    """timing.md: the median planning time per step of every cell and method (``planning_times``)."""
    rows = [[f"{c['index']}", method, str(row.get("tree_nodes_per_root", "-")),
             f"{1e3 * times[(c['index'], method)]:.0f} ms"]
            for c in summary["cells"] for method, row in c["methods"].items() if (c["index"], method) in times]
    return "\n".join([f"# Planning time of {summary['sweep']['path']}", "", *_table(
        ["cell", "method", "tree nodes per root", "median planning time per step"], rows), "",
        "One batched plan call for all runs of a task: the median over its steps, then over the seeds, on the "
        "machine that ran the task (from timing.json: wall times differ from run to run and are kept out of the "
        "sealed sweep.json and sweep.md).", ""])


def _number(value, spec: str) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), *("| " + " | ".join(r) + " |" for r in rows)]


def _spread(row: dict) -> str:
    spread = row.get("seed_spread") or {}
    if spread.get("between_seed_std") is None or not math.isfinite(spread["between_seed_std"]):
        return "-"
    return f"{spread['between_seed_std']:.2f} ({spread['predicted_std']:.2f}){' **!**' if spread['warn'] else ''}"


def _rows(entries: list[tuple[list[str], dict]]) -> list[list[str]]:
    """One table's rows (``_mark`` has set the Holm marks of its paired differences)."""
    return [[*labels, method, _cost(row), _cost(row, "stop_adjusted"), _number(row.get("stop_adjusted_median"), ".2f"),
             _interval(row.get("stop_adjusted_bootstrap_ci95")), f"{row['stops']} of {row['runs']}",
             f"**{row['failed_runs']} of {row['runs']}**" if row["failed_runs"] else "0",
             f"{row['tasks_done']}/{row['tasks']}", _spread(row),
             _paired(row, bool((row.get("paired_vs_reference") or {}).get("significant")))]
            for labels, methods in entries for method, row in methods.items()]


def planning_times(out: Path) -> dict:
    """{(cell, method): median planning time per step in s}, the median over the seeds' tasks, from timing.json
    (this machine's wall times: kept out of the sealed sweep.json); {} where it is missing or unreadable."""
    try:
        tasks = json.loads((Path(out) / "timing.json").read_text())["tasks"]
        per = {}
        for key, timing in tasks.items():
            cell, rest = key.split("/", 1)  # cell/method/seed, and a method's label may hold a "/"
            method = rest.rsplit("/", 1)[0]
            per.setdefault((int(cell), method), []).append(float(timing["median_planning_time_s"]))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}
    return {key: sorted(values)[len(values) // 2] for key, values in per.items()}


def sweep_markdown(summary: dict) -> str:
    """sweep.md: the status, one table per axis (a table of the cells too, with several axes), what each method
    plans over, the failures. Everything in it comes from the task records: the same whichever backend ran them."""
    d, status = summary["sweep"], summary["status"]
    reference = d["reference"]
    lines = [f"# Sweep {d['path']}", "",
             f"Base scenario `{d['base']}`, mode {d['mode']}, {len(d['cells'])} cells x {len(d['methods'])} methods x "
             f"{len(d['seeds'])} seeds (seeds {', '.join(map(str, d['seeds']))}).", "",
             f"Tasks: {status['tasks']}; **{status['done']} done, {status['failed']} failed, {status['missing']} "
             "not run**" + (f"; **{status['files_not_pooled']} task files not pooled** (below)" if
                            status.get("files_not_pooled") else "") + ".", "",
             "Executed cost: mean total realized cost over the pooled runs, with its 95% CI. Stop-adjusted cost: a "
             "run that made a safety stop is also charged, for each step it did not run, the stage cost of standing "
             "where it stopped with zero input; its median and its bootstrap 95% interval (runs resampled within "
             "each cell and seed) beside. Failed runs (a NaN or inf in the system, estimator or planner) are not in "
             f"the cost and are counted apart; stops: safety stops. Paired: method - {reference} in stop-adjusted "
             "cost, run by run on the same noise within each cell and seed, pooled (standard error, bootstrap 95% "
             "interval; * where significant at 5% after a Holm correction over the table's comparisons, on the "
             "bootstrap p-values). Between-seed SD (per cell; - where a row pools several cells): the standard "
             "deviation of the method's seed means of the stop-adjusted cost, with the one their standard errors "
             "predict in brackets; **!** where a chi-square test rejects at 1% (a heavy tail, or a setting unstable "
             "across seeds).", ""]
    columns = ["method", "executed cost [95% CI]", "stop-adjusted cost [95% CI]", "median", "bootstrap 95%", "stops",
               "failed runs", "tasks", "between-seed SD (predicted)", f"paired vs {reference} (SE) [bootstrap 95%]"]
    several = len(d["axes"]) > 1
    if d["mode"] == "grid":
        for axis, entries in summary["axes"].items():
            pooled = " (pooled over the seeds and the other axes)" if several else " (pooled over the seeds)"
            lines += [f"## {axis}{pooled}", "", *_table([axis, *columns], _rows(
                [([json.dumps(e["value"])], e["methods"]) for e in entries])), ""]
    if several or d["mode"] == "zip" or not d["axes"]:
        lines += ["## Cells", "", *_table(["cell", *d["axes"], *columns], _rows(
            [([f"{c['index']}", *(json.dumps(c["values"][a]) for a in d["axes"])], c["methods"])
             for c in summary["cells"]])), ""]
    planning = [[f"{c['index']}", method, str(row.get("branches") or "-"), str(row.get("tree_nodes_per_root", "-")),
                 _number(row.get("det_cov_last"), ".3g")]
                for c in summary["cells"] for method, row in c["methods"].items() if row["tasks_done"]]
    if planning:
        lines += ["## What each method plans over", "", *_table(
            ["cell", "method", "L", "tree nodes per root", "mean det(P) last step"], planning), "",
            "L: branches per tree node (- for a planner without anticipated measurements); the planning times are in "
            "timing.md.", ""]
    if summary["failures"]:
        lines += ["## Failed tasks", "", *_table(["cell", "method", "seed", "error", "file"], [
            [str(f.get("cell")), str(f.get("method")), str(f.get("seed")), str(f.get("error")).splitlines()[0]
             if f.get("error") else "", f"`{f['file']}`"] for f in summary["failures"]]), ""]
    if summary.get("not_pooled"):
        lines += ["## Task files not pooled", "", *_table(["file", "why"], [
            [f"`{f['file']}`", f["reason"]] for f in summary["not_pooled"]]), ""]
    return "\n".join(lines)


def methods_figure(summary: dict, path: Path, times: dict | None = None) -> Path:
    """sweep.png of a sweep without axes: per method, the stop-adjusted cost with its 95% CI, the safety stops, the mean det(P)
    at the last step and (with ``times``) the median planning time, each labelled with its tree size."""
    import numpy as np
    from matplotlib.figure import Figure

    rows = summary["cells"][0]["methods"]
    labels = list(rows)
    x = np.arange(len(labels))
    number = lambda v: np.nan if v is None else v  # noqa: E731
    mean = np.array([number(rows[m]["stop_adjusted_mean"]) for m in labels], dtype=float)
    low = np.array([number(rows[m]["stop_adjusted_ci95"][0]) for m in labels], dtype=float)
    high = np.array([number(rows[m]["stop_adjusted_ci95"][1]) for m in labels], dtype=float)
    times = times or {}
    figure = Figure(figsize=(11, 7), layout="constrained")
    grid = figure.subplots(2, 2)
    grid[0, 0].errorbar(x, mean, yerr=[mean - low, high - mean], fmt="o", capsize=4)
    grid[0, 0].set_title("stop-adjusted cost (mean, 95% CI)", fontsize=9)
    grid[0, 1].bar(x, [rows[m]["stops"] for m in labels], color="tab:red")
    grid[0, 1].set_title("safety stops", fontsize=9)
    grid[0, 1].yaxis.get_major_locator().set_params(integer=True)
    grid[1, 0].bar(x, [number(rows[m].get("det_cov_last")) for m in labels], color="tab:purple")
    grid[1, 0].set_title("mean det(P) at the last step (linear scale, from 0)", fontsize=9)
    timed = [1e3 * times.get((summary["cells"][0]["index"], m), np.nan) for m in labels]
    grid[1, 1].bar(x, timed, color="tab:gray")
    if np.isfinite(timed).any():
        grid[1, 1].set_yscale("log")
    grid[1, 1].set_title("median planning time per step (ms, all runs batched)", fontsize=9)
    for ax in grid.flat:
        ax.set_xticks(x, [f"{m}\n({rows[m].get('tree_nodes_per_root', '?')} nodes)" for m in labels], fontsize=7,
                      rotation=20)
        ax.grid(alpha=0.3)
    figure.suptitle(f"{summary['sweep']['path']}: what each method buys and costs", fontsize=10)
    figure.savefig(path, dpi=110)
    return path


def sweep_figure(summary: dict, path: Path, times: dict | None = None) -> Path:
    """sweep.png: per axis, the pooled stop-adjusted cost with its 95% CI (top) and the stops (bottom) against the value
    (a sweep without axes: ``methods_figure``)."""
    import numpy as np
    from matplotlib.figure import Figure

    if not summary["axes"]:
        return methods_figure(summary, path, times)
    methods = summary["sweep"]["methods"]
    axes = summary["axes"]
    figure = Figure(figsize=(4.2 * len(axes), 6.0), layout="constrained")
    grid = figure.subplots(2, len(axes), squeeze=False)
    for column, (axis, entries) in enumerate(axes.items()):
        values = [e["value"] for e in entries]
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        x = np.array(values, dtype=float) if numeric else np.arange(len(values), dtype=float)
        width = np.ptp(x) if len(x) > 1 and numeric else 1.0
        for index, method in enumerate(methods):
            points = [(x[i], e["methods"][method]) for i, e in enumerate(entries) if method in e["methods"]]
            at = np.array([p for p, _ in points]) + (index - (len(methods) - 1) / 2) * 0.03 * width
            number = lambda v: np.nan if v is None else v  # noqa: E731
            mean = np.array([number(r["stop_adjusted_mean"]) for _, r in points])
            low = np.array([number(r["stop_adjusted_ci95"][0]) for _, r in points])
            high = np.array([number(r["stop_adjusted_ci95"][1]) for _, r in points])
            grid[0, column].errorbar(at, mean, yerr=[mean - low, high - mean], marker="o", capsize=3, label=method,
                                     color=f"C{index}")
            grid[1, column].plot(at, [r["stops"] for _, r in points], marker="o", color=f"C{index}")
        for row in (0, 1):
            grid[row, column].set_xticks(x, [f"{v:g}" if numeric else str(v) for v in values])
            grid[row, column].grid(alpha=0.3)
        grid[1, column].yaxis.get_major_locator().set_params(integer=True)
        grid[0, column].set_title(axis, fontsize=9)
        grid[0, column].set_ylabel("stop-adjusted cost (mean, 95% CI)")
        grid[1, column].set_ylabel("safety stops")
        grid[1, column].set_xlabel(axis)
    grid[0, 0].legend(fontsize=8)
    figure.savefig(path, dpi=110)
    return path


def write_sweep_report(out: str | Path) -> dict:
    """Rewrite sweep.json's results, sweep.md and sweep.png (and timing.md from timing.json) from the task files;
    returns sweep.json's content.

    Refuses (ConfigError, nothing written) where fewer task files are there than the sweep.json already there
    reports finished, e.g. in a copy of the report without its ``tasks/`` folder. (Files that are there but fail
    their checks are reported as not pooled.)"""
    out = Path(out)
    summary = summarize(out)
    try:
        before = json.loads((out / "sweep.json").read_text()).get("status", {}).get("done", 0)
    except (OSError, ValueError, AttributeError):
        before = 0
    present = summary["status"]["done"] + summary["status"]["files_not_pooled"]
    if present < before:  # files that are there but not pooled are reported as such; missing ones would be lost
        raise ConfigError(
            f"{out}: its task files give {summary['status']['done']} finished tasks, but its sweep.json reports "
            f"{before} ({'no tasks/ folder' if not (out / 'tasks').is_dir() else 'task files are missing'}"
            "); the report is left as it is")
    write_json_atomic(out / "sweep.json", seal(summary))
    (out / "sweep.md").write_text(sweep_markdown(summary))
    times = planning_times(out)
    if times:
        (out / "timing.md").write_text(timing_markdown(summary, times))
    sweep_figure(summary, out / "sweep.png", times)
    return summary
