"""Check a results folder: rerun the configuration it records, resolved, and compare the fresh numbers with the
stored ones, method by method.

On the platform that produced them (the same operating system, machine, processor and torch) a seeded run is
bit-for-bit reproducible, so anything but identical per-run costs and stops is a defect. Elsewhere floating-point
rounding may differ; the check then asks whether the fresh pooled mean lies inside the stored bootstrap interval.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from ..report.stats import cost_statistics, paired_statistics, record_costs
from .config import Config, ConfigError, config_from_dict, with_added_keys
from .experiment import _differing_paths, run_experiment
from .provenance import system_record
from .store import environment, load_results, write_json_atomic

PLATFORM_KEYS = ("platform", "machine", "processor", "cpu_model", "python", "torch", "numpy", "torch_threads")
"""The environment entries that must agree for bit-identical numbers to be expected (on the CPU: a run on another
device is compared by its interval)."""


def _without_none(value):
    if isinstance(value, dict):
        return {key: _without_none(item) for key, item in value.items() if item is not None or key == "kappa"}
    return value


def config_from_record(record: dict, source: str) -> Config:
    """The Config that a results file's resolved ``config`` record describes. Its None entries are defaults left
    out, its filter tables are flattened into their [estimator] tables, a None kappa is "3-n". ConfigError, naming
    the keys, where the rebuilt config would record anything else: the check must rerun exactly what was run.
    A filter key added since the record was written reads as the value that reproduces the older filter
    (``FILTER_KEYS_ADDED``, ``CHANCE_KEYS_ADDED``)."""
    record = with_added_keys(record)
    document = _without_none({key: value for key, value in record.items() if key != "source"})
    own = [p["estimator"] for p in document.get("planners", {}).values() if p.get("estimator") is not None]
    for table in [document.get("estimator") or {}, *own]:
        table.update(table.pop("filter", {"type": "ukf"}))  # a record without a filter table is the plain UKF
        if "kappa" in table and table["kappa"] is None:
            table["kappa"] = "3-n"
    try:
        config = config_from_dict(document, source)
    except ConfigError as error:
        raise ConfigError(f"{source}: its recorded config cannot be read back ({error})") from None
    rebuilt = {key: value for key, value in json.loads(json.dumps(config.to_dict())).items() if key != "source"}
    differing = _differing_paths({key: value for key, value in record.items() if key != "source"}, rebuilt)
    if differing:
        raise ConfigError(f"{source}: its recorded config reads back differently at {', '.join(differing[:5])}: it "
                          "cannot be rerun exactly by this torchclf")
    return config


def _same_platform(stored: dict, here: dict, device: str | None) -> bool:
    """Both on the CPU, and every ``PLATFORM_KEYS`` entry recorded and the same (an entry the stored environment
    lacks is unknown: not the same platform, so a rounding difference is not called a defect)."""
    on_cpu = device is None or str(device).startswith("cpu")
    return on_cpu and all(key in stored and stored[key] == here.get(key) for key in PLATFORM_KEYS)


def compare(stored: dict, fresh: dict, same_platform: bool) -> list[dict]:
    """Per method of the stored results: "identical" (every run's executed and stop-adjusted cost and stop step
    equal), "differs" (on the same platform: a defect), "within interval" / "outside interval" (another platform:
    the fresh pooled stop-adjusted mean against the stored bootstrap 95% interval; the stops are shown beside),
    "missing" (the fresh run has no such complete method), or "not compared" (the stored method is incomplete, or
    has no interval to compare with). Across platforms a method passes only where the fresh pooled mean lies in
    the stored bootstrap interval *and* the run-by-run difference fresh - stored (the same seeds, so the same
    noise) has a bootstrap 95% interval that holds 0: a shift that every run shares fails even when it is small
    against the spread between runs."""
    rows = []
    for label, record in stored["methods"].items():
        again = fresh["methods"].get(label)
        if not record.get("complete", True):
            rows.append({"method": label, "verdict": "not compared", "why": "incomplete in the stored results"})
            continue
        if again is None or not again.get("complete", True):
            rows.append({"method": label, "verdict": "missing", "why": "not complete in the fresh run"})
            continue
        identical = all(record[key] == again[key] for key in ("total_costs", "stop_adjusted_costs", "stop_steps"))
        (stored_costs, strata), (fresh_costs, _) = record_costs(record), record_costs(again)
        before, after = cost_statistics(stored_costs, strata), cost_statistics(fresh_costs, strata)
        low, high = before["bootstrap_ci95"]
        shift = paired_statistics(fresh_costs, stored_costs, strata)
        row = {"method": label, "stored_mean": before["mean"], "fresh_mean": after["mean"],
               "stored_bootstrap_ci95": [low, high], "shift_bootstrap_ci95": shift["bootstrap_ci95"],
               "stored_stops": record["summary"]["safety_stops"],
               "fresh_stops": again["summary"]["safety_stops"],
               "largest_run_difference": max((abs(a - b) for a, b in zip(*(
                   [math.nan if v is None else v for v in r["stop_adjusted_costs"]] for r in (record, again)))
                   if math.isfinite(a - b)), default=0.0)}
        if identical:
            row["verdict"] = "identical"
        elif same_platform:
            row["verdict"] = "differs"
        elif not (math.isfinite(low) and math.isfinite(high)):
            row["verdict"], row["why"] = "not compared", "no interval (fewer than two runs in the cost)"
        else:
            shift_low, shift_high = shift["bootstrap_ci95"]
            inside = low <= after["mean"] <= high and not (shift_low > 0 or shift_high < 0)
            row["verdict"] = "within interval" if inside else "outside interval"
        rows.append(row)
    return rows


def check_results(results_dir: Path, out: Path, progress=None) -> dict:
    """Rerun the configuration of ``results_dir``/results.json into the new folder ``out`` and compare (``compare``),
    with the torch thread count the stored run recorded. Writes ``out``/check.json and check.md; returns
    check.json's content. Nothing in ``results_dir`` is written."""
    results_dir, out = Path(results_dir), Path(out)
    if not results_dir.is_dir():
        raise ConfigError(f"--check {results_dir}: " + ("a file; give the results folder that holds it"
                                                        if results_dir.exists() else "no such folder"))
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: is a file; --check reruns into a new folder")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"--out {out}: not an empty folder; --check reruns into a new one (it never resumes)")
    if results_dir.resolve() == out.resolve() or results_dir.resolve() in out.resolve().parents:
        raise ConfigError(f"--out {out}: the fresh run must go outside {results_dir}, which is only read")
    stored = load_results(results_dir / "results.json")
    config = config_from_record(stored["config"], str(results_dir / "results.json"))
    resolved = json.loads(json.dumps(system_record(config)))
    if resolved != stored.get("system_resolved"):
        parts = sorted(k for k in resolved if (stored.get("system_resolved") or {}).get(k) != resolved[k])
        raise ConfigError(f"{results_dir}: its config resolves to another system now ({', '.join(parts)} differ: a "
                          "default changed in the code?); its numbers cannot be reproduced by this torchclf")
    threads = torch.get_num_threads()
    stored_threads = (stored.get("environment") or {}).get("torch_threads")
    try:  # the same torch thread count as the stored run: a reduction split otherwise rounds otherwise
        if isinstance(stored_threads, int) and stored_threads >= 1:
            torch.set_num_threads(stored_threads)
        fresh = run_experiment(config, out, **({} if progress is None else {"progress": progress}))
        here = environment()
    finally:
        torch.set_num_threads(threads)
    same = _same_platform(stored.get("environment") or {}, here, config.experiment.device)
    report = {"kind": "check", "results": str(results_dir), "fresh": str(out), "same_platform": same,
              "stored_environment": {k: (stored.get("environment") or {}).get(k) for k in PLATFORM_KEYS},
              "environment": {k: here.get(k) for k in PLATFORM_KEYS}, "methods": compare(stored, fresh, same)}
    write_json_atomic(out / "check.json", report)
    (out / "check.md").write_text(check_markdown(report))
    return report


def passed(report: dict) -> bool:
    """True where at least one method was compared and every compared method is identical, or within its interval
    on another platform; a method missing from the fresh run fails."""
    verdicts = [row["verdict"] for row in report["methods"]]
    return any(v in ("identical", "within interval") for v in verdicts) and \
        all(v in ("identical", "within interval", "not compared") for v in verdicts)


def _pair(values) -> str:
    low, high = values
    return "-" if not (math.isfinite(low) and math.isfinite(high)) else f"[{low:.3g}, {high:.3g}]"


def check_markdown(report: dict) -> str:
    """check.md: per method the verdict, the stored and fresh stop-adjusted means, the stops."""
    expectation = ("the same platform as the stored results: every number must be identical, bit for bit" if
                   report["same_platform"] else "another platform than the stored results (" + ", ".join(
                       f"{k} {report['stored_environment'][k]} there, {report['environment'][k]} here"
                       for k in PLATFORM_KEYS if report["stored_environment"][k] != report["environment"][k])
                   + "; an entry not recorded there is unknown): rounding may differ, so a method passes where its "
                   "fresh mean lies inside the stored bootstrap 95% interval and the run-by-run shift's interval "
                   "holds 0")
    lines = [f"# Check of {report['results']}", "", f"Rerun into {report['fresh']} on {expectation}.", "",
             "| method | verdict | stored mean | fresh mean | stored bootstrap 95% | fresh - stored, bootstrap 95% "
             "| stops (stored / fresh) | largest per-run difference |", "|---|---|---|---|---|---|---|---|"]
    for row in report["methods"]:
        if row["verdict"] in ("not compared", "missing"):
            lines.append(f"| {row['method']} | {row['verdict']} ({row['why']}) | - | - | - | - | - | - |")
            continue
        low, high = row["stored_bootstrap_ci95"]
        lines.append(f"| {row['method']} | **{row['verdict']}** | {row['stored_mean']:.4f} | {row['fresh_mean']:.4f} "
                     f"| [{low:.2f}, {high:.2f}] | {_pair(row['shift_bootstrap_ci95'])} "
                     f"| {row['stored_stops']} / {row['fresh_stops']} "
                     f"| {row['largest_run_difference']:.3g} |")
    lines += ["", "Means: the stop-adjusted cost pooled over the seeds. " + (
        "Passed." if passed(report) else "**Failed**: see the verdicts above (nothing compared fails too)."), ""]
    return "\n".join(lines)
