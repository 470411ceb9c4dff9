"""The tables of a results file: Table I beside the scenario's reference numbers, the per-seed block, the paired
differences, and the one-step information accounting (Markdown)."""

from __future__ import annotations

import math


from ..sim.closed_loop import check_cost_kind
from .stats import cost_statistics, paired_differences, record_costs, seed_spread, stratum_means

COST_NAMES = {"stop-adjusted": "stop-adjusted cost", "executed": "executed cost"}
STOP_ADJUSTED_DEFINITION = ("**Stop-adjusted cost**: a run that makes a safety stop at step s is charged, besides the "
                            "cost of the steps it executed, the stage cost of standing at the state where it stopped, "
                            "with zero input, for each remaining step s, ..., T-1; a run without a stop keeps its "
                            "executed cost. A stop therefore costs what standing at the limit costs, and a method "
                            "that stops often is not flattered by the steps it did not run.")

class ResultsError(ValueError):
    """A results file that cannot be used (not, or no longer, a torchclf results file, or one with nothing to
    tabulate); the message names the file and the problem."""


FIG3_RUNS = 10
"""Runs of the first seed drawn per method in Fig. 3."""


def last_value(values: list) -> float:
    """The last entry that is not None (NaN if none)."""
    return next((v for v in reversed(values) if v is not None), float("nan"))


def _mean_abs_state(summary: dict, state: int, start: int) -> float:
    """Mean over steps >= start of the across-run mean |estimate| of one state component."""
    values = [row[state] for row in summary.get("mean_abs_estimate_per_step", [])[start:] if row[state] is not None]
    return sum(values) / len(values) if values else float("nan")


def _reference_key(label: str, reference: dict | None) -> str | None:
    """The reference entry of a method: its label exactly (a variant such as "ApproxCLF N=5" has none)."""
    return label if reference and label in reference["costs"] else None


def _stops(record: dict) -> str:
    s = record["summary"]
    return f"{s['safety_stops']} of {s['runs']}"


def _number(value, spec: str, missing: str = "-") -> str:
    """``value`` formatted by ``spec``; ``missing`` for None or NaN (a JSON null: no run to average)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return missing
    return format(value, spec)


def _ci(s: dict, prefix: str = "total_cost") -> str:
    """"mean [low, high]" of the summary's ``prefix`` cost; a single run has no interval; no run in the cost (all
    failed) has no mean, and "-" where the cost is not known (the stop-adjusted cost of an old record)."""
    if s.get("runs_in_cost") == 0 or (s[f"{prefix}_mean"] is None and prefix == "total_cost"):
        return "no run in the cost"
    if s.get(f"{prefix}_mean") is None:
        return "-"
    low, high = s[f"{prefix}_ci95"]
    interval = " (one run: no interval)" if s.get("runs_in_cost", s["runs"]) == 1 else ""
    return f"{s[f'{prefix}_mean']:.2f}" + (interval if low is None or high is None else f" [{low:.2f}, {high:.2f}]")


def _escape(text: str) -> str:
    """A label safe inside a Markdown table cell."""
    return str(text).replace("\\", "\\\\").replace("|", "\\|").replace("\r", " ").replace("\n", " ")


def _failed_runs(record: dict, shown: int = 5) -> str:
    """"(seed, run), ..." of a method's failed runs, pooled order mapped back to seeds."""
    s = record["summary"]
    seeds = record.get("seeds") or [None]
    per_seed = max(s["runs"] // max(len(seeds), 1), 1)
    pairs = [f"({seeds[i // per_seed]}, {i % per_seed})" for i in s.get("failed_run_indices", [])]
    return ", ".join(pairs[:shown]) + (f", ... ({len(pairs)} in all)" if len(pairs) > shown else "")


def partial_label(label: str, record: dict, seeds: list) -> str:
    """``label``, marked where the method holds fewer seeds than the run (an interrupted run)."""
    held = record.get("seeds") or []
    if list(held) == list(seeds) and record.get("complete", True):
        return label
    return f"{label} (partial: seed{'s' if len(held) != 1 else ''} {', '.join(map(str, held)) or 'none'} of " \
           f"{', '.join(map(str, seeds))})"


def _seeds_text(results: dict) -> str:
    seeds = results.get("seeds", [results.get("seed")])
    return f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {', '.join(str(v) for v in seeds)} pooled"


def _interval(values) -> str:
    low, high = values
    return "-" if low is None or high is None or math.isnan(low) or math.isnan(high) else f"[{low:.2f}, {high:.2f}]"


def _per_seed(record: dict, cost: str) -> list[dict]:
    """Per seed of a method record: the mean and standard error of ``cost``, and its stops."""
    values, strata = record_costs(record, cost)
    summaries = record.get("per_seed") or []
    return [{**block, "stops": summary.get("safety_stops"), "runs": summary.get("runs")}
            for block, summary in zip(stratum_means(values, strata, record.get("seeds") or []), summaries)]


def table_markdown(results: dict, cost: str = "stop-adjusted") -> str:
    """Table I (pooled over seeds) beside the scenario's reference numbers, a per-seed block with the seed-to-seed
    spread, the paired differences (bootstrap intervals, Holm-marked) and the cost definition. ``cost``: the cost
    that the median, the bootstrap interval, the ratios, the per-seed block and the paired differences use,
    "stop-adjusted" (the default) or "executed". Everything scenario-specific comes from results["scenario"]."""
    check_cost_kind(cost)
    cost_name = COST_NAMES[cost]
    scenario = results.get("scenario") or {}
    reference = scenario.get("reference")
    state = scenario.get("plotted_state", 0)
    state_name = (scenario.get("state_label") or "x").split(" (")[0]
    limit_label = scenario.get("limit_stop_label")
    main = results["methods"]
    if not main:
        raise ResultsError("no method has finished yet (the run was interrupted in its first method): nothing to "
                           "tabulate; continue it with --resume")
    ex = results["config"]["experiment"]
    seeds = results.get("seeds", [results.get("seed")])
    late = min(10, ex["steps"] // 2)  # "late" steps: from 10 on, or the second half of a shorter run
    baseline = next((label for label in main if reference and _reference_key(label, reference) == reference["baseline"]),
                    next((label for label, r in main.items() if r.get("dual")), next(iter(main), None)))
    statistics = {label: cost_statistics(*record_costs(record, cost)) for label, record in main.items()}
    base_cost = statistics[baseline]["mean"] if baseline else None
    ref_head = (f" {reference['source']} cost | its ratio | its stops |" if reference else "")
    head = (f"| method | executed cost (mean, 95% CI) | stop-adjusted cost (mean, 95% CI) | median | bootstrap 95% "
            f"| per step | ratio to {baseline} | safety stops |"
            + (f" {limit_label} |" if limit_label else "") + ref_head
            + f" mean det P, last step | mean abs(estimate {state_name}), k >= {late} |")
    lines = [f"# Table I: {ex['runs']} runs x {ex['steps']} steps per seed, {_seeds_text(results)}, common random numbers",
             ""]
    partial = [partial_label(label, record, seeds) for label, record in main.items()
               if partial_label(label, record, seeds) != label]
    if partial:
        lines += [f"**An interrupted run**: {'; '.join(partial)}. Those rows pool only the seeds named; the other "
                  "rows pool every seed. Continue it with --resume.", ""]
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for label, record in main.items():
        s = record["summary"]
        comparable = partial_label(label, record, seeds) == label and partial_label(baseline, main[baseline], seeds) == baseline
        chosen = statistics[label]
        ratio = (f"{chosen['mean'] / base_cost:.2f}" if base_cost and math.isfinite(chosen["mean"]) and comparable
                 else "-")  # a ratio over different seeds would compare different noise
        name = partial_label(label, record, seeds) + (" (perfect state information: a floor, not a controller)"
                                                      if record.get("perfect_information") else "")
        row = (f"| {_escape(name)} | {_ci(s)} | {_ci(s, 'stop_adjusted_cost')} | {_number(chosen['median'], '.2f')} | "
               f"{_interval(chosen['bootstrap_ci95'])} | {_number(chosen['mean'] / max(ex['steps'], 1), '.3f')} | "
               f"{ratio} | {_stops(record)} |")
        if limit_label:
            row += f" {record.get('limit_stops')} of {s['runs']} |"
        if reference:
            key = _reference_key(label, reference)
            if key is None:
                row += " - | - | - |"
            else:
                published = reference["costs"][key]
                row += (f" {published} | {published / reference['costs'][reference['baseline']]:.2f} | "
                        f"{reference['stops'][key]} of {reference['runs']} |")
        row += (f" {_number(last_value(s['mean_det_cov_per_step']), '.3g')} | "
                f"{_number(_mean_abs_state(s, state, late), '.2f')} |")
        lines.append(row)
    lines += ["", STOP_ADJUSTED_DEFINITION + f" The median, the bootstrap interval, the per-step cost, the ratios and "
              f"the paired differences below are of the **{cost_name}**. 95% CI: mean +- 1.96 standard errors (normal "
              "theory); bootstrap 95%: the percentile interval of the mean from 10,000 resamples of the runs, drawn "
              "within each seed (seeded: the same records give the same interval), which heavy tails do not fool "
              "as easily."]
    at_start = {label: sum(1 for step in r.get("stop_steps", []) if step == 0) for label, r in main.items()}
    if any(at_start.values()):
        lines += ["", "**Runs stopped at step 0** (their initial state was already outside the safety limits, so "
                  "their cost covers no step: check the system's limits): " + ", ".join(
                      f"{_escape(label)} {count} of {main[label]['summary']['runs']}"
                      for label, count in at_start.items() if count) + "."]
    if any(r["summary"].get("failed_runs") for r in main.values()):
        lines += ["", "**Failed runs are kept out of the cost statistics**: the cost columns average the runs that "
                  "ended normally or with a safety stop (see the run outcomes below)."]
    lines += ["", "Run outcomes: failed runs (a NaN or inf in the true system, the estimator or the planner) and the "
              "planner's status over all plan calls:", "",
              "| method | runs in the cost | failed runs (system / estimator / planner) | failed (seed, run) "
              "| converged | max iterations | numerical failure | invalid estimator updates |",
              "|---|---|---|---|---|---|---|---|"]
    for label, record in main.items():
        s = record["summary"]
        causes = s.get("failures_by_cause") or {}
        counts = s.get("plan_status_counts") or {}
        lines.append(f"| {_escape(label)} | {s.get('runs_in_cost', s['runs'])} of {s['runs']} | {s.get('failed_runs', 0)} "
                     f"({causes.get('system', 0)} / {causes.get('estimator', 0)} / {causes.get('planner', 0)}) "
                     f"| {_failed_runs(record) or '-'} | {counts.get('CONVERGED', '-')} | {counts.get('MAX_ITERATIONS', '-')} "
                     f"| {counts.get('NUMERICAL_FAILURE', '-')} | {s.get('invalid_estimator_updates', '-')} |")
    constrained = {label: r for label, r in main.items() if r["summary"].get("violation_rate_per_step") is not None}
    if constrained:
        lines += ["", "Realized state-constraint violations (the true state outside the system's state_constraints), "
                  "beside the safety stops: the rate per step is over the runs still going at that step:", "",
                  "| method | safety stops | runs with a violation | largest rate per step (at step) | mean rate per step |",
                  "|---|---|---|---|---|"]
        for label, record in constrained.items():
            s = record["summary"]
            rates = [v for v in s["violation_rate_per_step"] if v is not None]
            peak = max(range(len(s["violation_rate_per_step"])),
                       key=lambda i: -1.0 if s["violation_rate_per_step"][i] is None else s["violation_rate_per_step"][i])
            mean = sum(rates) / len(rates) if rates else float("nan")
            lines.append(f"| {_escape(label)} | {_stops(record)} | {s['runs_with_violation']} of {s['runs']} | "
                         f"{s['violation_rate_max']:.4f} ({peak}) | {mean:.4f} |")
    if len(seeds) > 1:
        lines += ["", f"Per seed ({cost_name}: mean [95% CI], safety stops), and the seed-to-seed spread: the standard "
                  "deviation of the seed means against the one their within-seed standard errors predict:", "",
                  "| method | " + " | ".join(f"seed {v}" for v in seeds) + " | between-seed SD | predicted |",
                  "|---|" + "---|" * (len(seeds) + 2)]
        flagged = []
        for label, record in main.items():
            blocks = _per_seed(record, cost)
            cells = [f"{_number(b['mean'], '.2f')} {_interval([b['mean'] - 1.96 * b['se'], b['mean'] + 1.96 * b['se']])}"
                     f", {b['stops']} of {b['runs']}" for b in blocks]
            spread = seed_spread([b["mean"] for b in blocks], [b["se"] for b in blocks])
            if spread["warn"]:
                flagged.append(f"{_escape(label)} ({spread['between_seed_std']:.2f} against {spread['predicted_std']:.2f})")
            lines.append(f"| {_escape(label)} | " + " | ".join(cells) + f" | {_number(spread['between_seed_std'], '.2f')}"
                         f"{' **!**' if spread['warn'] else ''} | {_number(spread['predicted_std'], '.2f')} |")
        if flagged:
            lines += ["", "**The seed means spread more than their standard errors predict** (a chi-square test at 1%, "
                      "one per method) for " + "; ".join(flagged) + ": a heavy tail (one seed drew rare, costly runs) "
                      "or a setting that is unstable across seeds. The normal-theory interval of the pooled mean "
                      "understates the uncertainty there; prefer the bootstrap interval and more seeds."]
        else:
            lines += ["", "No method's seed means spread more than their standard errors predict (a chi-square test "
                      "at 1%, one per method)."]
    family = paired_differences(main, cost)
    paired_rows = [d for d in family if d["se"] is not None and math.isfinite(d["se"])]
    if not paired_rows:
        lines += ["", "Paired differences: none, they need two methods that completed the same seeds"
                  + (" (an interrupted method is left out)" if partial else "") + "."]
    else:
        lines += ["", f"Paired differences of the {cost_name} (a - b): paired run by run within each seed (the same "
                  "noise), then pooled over all runs:", "",
                  "| a | b | mean | standard error | 95% CI | bootstrap 95% | median | p (bootstrap) | significant (Holm) |"
                  + (" per-seed means |" if len(seeds) > 1 else ""),
                  "|---|---|---|---|---|---|---|---|---|" + ("---|" if len(seeds) > 1 else "")]
        for d in paired_rows:
            row = (f"| {_escape(d['a'])} | {_escape(d['b'])} | {d['mean']:.2f} | {d['se']:.2f} | {_interval(d['ci95'])} "
                   f"| {_interval(d['bootstrap_ci95'])} | {d['median']:.2f} | {_number(d['p_value'], '.4f')} "
                   f"| {'yes' if d['significant'] else 'no'} |")
            if len(seeds) > 1:
                row += " " + " / ".join(f"{p['mean']:.2f}" for p in d.get("per_seed", [])) + " |"
            lines.append(row)
        lines += ["", f"**Significant** means significant at 5% family-wise after Holm's step-down correction over "
                  f"the table's {len(family)} comparisons (every pair of methods that completed the same seeds"
                  + (f"; {len(family) - len(paired_rows)} with fewer than two pairs are not shown and never "
                     "significant" if len(family) > len(paired_rows) else "") + "), on the bootstrap p-values "
                  "(pairs resampled within seeds): a difference significant on its own may not be here."]
    if scenario.get("cost_description"):
        lines += ["", "**How the cost is defined.** Our cost is " + scenario["cost_description"]]
    if any(r.get("perfect_information") for r in main.values()):
        lines += ["", "**Oracle** applies the LQR gain to the *true* state (perfect state information) on the same "
                  "noise. With the state known only the process noise is left to fight, so it marks the floor of "
                  "the cost scale. Two caveats: its gain is the infinite-horizon one, so over a few steps a planner "
                  "can come out cheaper; and in the executed cost a stopped run contributes only the steps "
                  "it executed, so a method that stops often can undercut it there (not in the stop-adjusted "
                  "cost). It is a reference, not a dual method or a feasible controller."]
    lines.append("")
    lines += [note + "\n" for note in scenario.get("notes", ())]
    if reference:
        differing = [label for label, record in main.items() if _reference_key(label, reference)
                     and record["summary"]["safety_stops"] * reference["runs"]
                     != reference["stops"][_reference_key(label, reference)] * record["summary"]["runs"]]
        if differing:
            def example(label):
                record = main[label]
                runs = record["summary"]["runs"] // max(len(record.get("seeds", [0])), 1)
                stopped = [(index, step) for index, step in enumerate(record["stop_steps"]) if step is not None and step >= 0]
                if not stopped:
                    return "none of our runs stopped"
                index, step = stopped[0]
                seed, run = record.get("seeds", [None])[index // runs], index % runs
                shown = index < runs and run < FIG3_RUNS
                return f"e.g. seed {seed}, run {run} stopped at step {step}" + (", see fig3_runs.png" if shown else "")
            lines.append(f"**Safety stops that differ from {reference['source']}** (as a fraction of runs): " + "; ".join(
                f"{label}: {_stops(main[label])} vs {reference['stops'][_reference_key(label, reference)]} of "
                f"{reference['runs']} ({example(label)})" for label in differing) + ".")
            lines.append("")
    return "\n".join(lines)


def information_markdown(accounting: list[dict]) -> str:
    """The one-step information accounting of ``experiment.information_accounting`` and what it means."""
    lines = ["# Where the value of information goes (law of total variance)", "",
             "One UKF step from the belief below, then the expected quadratic state cost "
             "E_j E{g_N(x) | branch j} over the rule's branches j (for a quadratic cost E_j[m_j' Q m_j + tr(Q P_j)]; "
             "m is the predicted mean):", "",
             "| rule | L | covariance part E_j [E g(x_j) - g(m_j)] | branch means E_j g(m_j) - g(m) | sum | no measurement |",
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
              "no spread, so it books the covariance drop K S K' as a gain: that is what makes the expected-"
              "measurement configuration seek information cheaply, and also what makes it optimistic. (Its one branch "
              "mean moves only where y = h(E{x}) differs from the unscented mean of h, e.g. at a kink of h "
              "that the sigma points straddle.)", ""]
    return "\n".join(lines)
