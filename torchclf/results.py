"""Result files: what produced them (versions, machine) and atomic writes."""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch


def environment() -> dict:
    """Library versions and machine facts recorded with every result file."""
    from . import __version__

    return {
        "torchclf": __version__, "torch": torch.__version__, "numpy": np.__version__,
        "python": sys.version.split()[0], "platform": platform.platform(), "machine": platform.machine(),
        "processor": platform.processor(), "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
    }


def write_json_atomic(path: str | Path, data) -> Path:
    """Write ``data`` as JSON via a temporary file and a rename, so a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "w") as handle:
            json.dump(data, handle, indent=2, sort_keys=False)
            handle.write("\n")
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


PAPER_TABLE_I = {  # Chlebek & Hanebeck, Table I: "phi cost" and safety stops of 50 runs
    "ApproxCLF": (8.47, 0), "DiscreteCLF": (9.39, 0), "LQG": (16.75, 12),
}

COST_DEFINITION = (
    "Our cost is the realized cost on the true state: the sum over the executed steps of "
    "g(x_k, u_k) = x_k' diag(0.1, 1) x_k + u_k^2 (total), and that total divided by the number of "
    "steps (per step). A run with a safety stop contributes the steps it executed. The paper does not "
    "define its 'average cost', and its values cannot be a 50-step sum of this stage cost (the "
    "noise-free, known-state optimum from x0 = [5, 0] is already about 13.5), so compare ratios and "
    "orderings, not absolute values.")


def last_value(values: list) -> float:
    """The last entry that is not None (NaN if none)."""
    return next((v for v in reversed(values) if v is not None), float("nan"))


def _mean_abs_x(summary: dict, start: int) -> float:
    """Mean over steps >= start of the across-run mean |estimate x| (state 0)."""
    values = [row[0] for row in summary.get("mean_abs_estimate_per_step", [])[start:] if row[0] is not None]
    return sum(values) / len(values) if values else float("nan")


def _paper_key(label: str) -> str | None:
    return next((key for key in PAPER_TABLE_I if label == key or label.startswith(key + " ")), None)


def table_markdown(results: dict) -> str:
    """Table I side by side with the paper's numbers, the paired differences and the cost definition."""
    main = {k: v for k, v in results["methods"].items() if v["settings"]["group"] == "main"}
    ex = results["config"]["experiment"]
    reference = main.get("ApproxCLF", {}).get("summary", {}).get("total_cost_mean")
    urdf = results["config"]["system"].get("robot") == "urdf"
    stops_header = "safety stops (footprint) | centre-based stops" if urdf else "safety stops"
    lines = [f"# Table I: {ex['runs']} runs x {ex['steps']} steps, seed {results['seed']}, common random numbers", "",
             f"| method | total cost (mean, 95% CI) | per step | ratio to ApproxCLF | {stops_header} | paper cost | paper ratio "
             "| paper stops | mean det P, last step | mean abs(estimate x), k >= 10 |",
             "|---|---|---|---|---|---|---|---|---|---|" + ("---|" if urdf else "")]
    for label, record in main.items():
        s = record["summary"]
        key = _paper_key(label)
        paper_cost, paper_stops = PAPER_TABLE_I.get(key, (None, None))
        ratio = f"{s['total_cost_mean'] / reference:.2f}" if reference else "-"
        paper_ratio = f"{paper_cost / PAPER_TABLE_I['ApproxCLF'][0]:.2f}" if paper_cost else "-"
        lines.append(f"| {label} | {s['total_cost_mean']:.2f} [{s['total_cost_ci95'][0]:.2f}, {s['total_cost_ci95'][1]:.2f}] "
                     f"| {s['mean_cost_per_step']:.3f} | {ratio} | {s['safety_stops']} of {s['runs']} "
                     + (f"| {record.get('centre_stops')} of {s['runs']} " if urdf else "") +
                     f"| {paper_cost if paper_cost is not None else '-'} | {paper_ratio} "
                     f"| {f'{paper_stops} of 50' if paper_stops is not None else '-'} "
                     f"| {last_value(s['mean_det_cov_per_step']):.3g} | {_mean_abs_x(s, 10):.2f} |")
    lines += ["", "Paired differences of total realized cost (a - b), same noise for both:", "",
              "| a | b | mean | standard error | 95% CI | significant at 5% |", "|---|---|---|---|---|---|"]
    for d in results.get("paired_differences", []):
        if d["a"] in main and d["b"] in main and d["se"] is not None:
            lines.append(f"| {d['a']} | {d['b']} | {d['mean']:.2f} | {d['se']:.2f} | [{d['ci95'][0]:.2f}, {d['ci95'][1]:.2f}] "
                         f"| {'yes' if d['significant'] else 'no'} |")
    lines += ["", "**How the cost is defined.** " + COST_DEFINITION, ""]
    if urdf:
        lines += ["**Safety stops with the URDF walker** are footprint-based: a run stops when a leg tip of the "
                  "rotated body crosses a wall. 'Centre-based stops' counts the runs whose centre passed the "
                  "paper's |x| > 12 cm limit before that; the difference is the runs stopped by rotation.", ""]
    differing = [label for label, record in main.items()
                 if _paper_key(label) and record["summary"]["safety_stops"] * 50 != PAPER_TABLE_I[_paper_key(label)][1] * record["summary"]["runs"]]
    if differing:
        def example(label):
            stopped = [(run, step) for run, step in enumerate(main[label]["stop_steps"]) if step is not None and step >= 0]
            if not stopped:
                return "none of our runs stopped"
            run, step = stopped[0]
            return f"e.g. run {run} stopped at step {step}, see fig3_tunnel.png"
        lines.append("**Safety stops that differ from the paper** (as a fraction of runs): " + "; ".join(
            f"{label}: {main[label]['summary']['safety_stops']} of {main[label]['summary']['runs']} vs the paper's "
            f"{PAPER_TABLE_I[_paper_key(label)][1]} of 50 ({example(label)})" for label in differing) + ".")
        lines.append("")
    return "\n".join(lines)


def branching_markdown(results: dict, accounting: list[dict] | None = None) -> str:
    """The measurement-branching comparison table and what it means."""
    methods = {k: v for k, v in results["methods"].items() if v["settings"]["group"] == "branching"}
    lines = ["# Measurement branching", "",
             "| method | L | tree nodes per root | total cost (mean, 95% CI) | safety stops | mean det(P) last step | median planning time per step |",
             "|---|---|---|---|---|---|---|"]
    for label, record in methods.items():
        s = record["summary"]
        det = last_value(s["mean_det_cov_per_step"])
        lines.append(f"| {label} | {record['branches']} | {record['tree_nodes_per_root']} | {s['total_cost_mean']:.2f} "
                     f"[{s['total_cost_ci95'][0]:.2f}, {s['total_cost_ci95'][1]:.2f}] | {s['safety_stops']} of {s['runs']} "
                     f"| {det:.3g} | {1e3 * s['median_planning_time_s']:.0f} ms |")
    lines += ["", "All methods use the same horizon, per-node tree controls and the same noise. Planning time is one "
              "batched plan call for all runs.", ""]
    if accounting:
        lines += ["## Where the value of information goes (law of total variance)", "",
                  "One UKF step from the belief below, then the expected quadratic state cost "
                  "E_j[m_j' Q m_j + tr(Q P_j)] over the rule's branches j:", "",
                  "| rule | L | E_j tr(Q P_j) | spread of branch means E_j (m_j - m)' Q (m_j - m) | sum | no measurement |",
                  "|---|---|---|---|---|---|"]
        for row in accounting:
            lines.append(f"| {row['rule']} | {row['branches']} | {row['posterior_trace']:.5f} | {row['spread']:.5f} "
                         f"| {row['total']:.5f} | {row['no_measurement']:.5f} |")
        lines += ["", f"Belief: {accounting[0]['belief']}.", "",
                  "With L >= 2 the branch means spread by exactly the covariance that the update removes "
                  "(for a Gaussian-sum rule that matches S: E_j[K (y_j - y) (y_j - y)' K'] = K S K'), so the one-step "
                  "expected cost equals the no-measurement cost: information has no value by itself. It pays "
                  "only through better *future* control in each branch, which needs per-node controls and a "
                  "horizon long enough for the branches to act differently. L = 1 (the expected measurement) has "
                  "no spread, so it books the covariance drop K S K' as a gain: that is what makes the paper's "
                  "configuration seek information cheaply, and also what makes it optimistic.", ""]
    return "\n".join(lines)
