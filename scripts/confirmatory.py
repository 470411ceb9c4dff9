"""The registered analysis of the confirmatory study (docs/results/confirmatory.md), committed with the
registration before any confirmatory run: the five tests, Holm over them, the verdicts, the stop rates.

    python scripts/confirmatory.py results/confirmatory          # prints the registered results as markdown

It reads only the folder's results.json, refuses a folder that is not the registered study (another config's
methods or seeds, an incomplete method), and changes nothing there.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

from torchclf.report.stats import holm, paired_statistics, record_costs, stratum_means

SEEDS = list(range(1000, 1020))
"""The registered seed block."""
RUNS_PER_SEED = 50
D1, D2 = "ApproxCLF-GM N=15", "ApproxCLF-GM"
TESTS = {"H1a": (D1, "LQG-GM"), "H1b": (D2, "LQG-GM"), "H2": ("ApproxCLF", "LQG"), "H4a": (D1, "MPPI-GM"),
         "H4b": (D1, "NMPC-GM")}
"""The registered family: each hypothesis is "a has a lower stop-adjusted cost than b", tested on a - b."""
ALPHA = 0.05
MAX_DROPPED = 10
"""A test whose difference lost more than this many of its 1,000 pairs to failed runs is not done (p = NaN)."""
STOP_RATES = (D1, D2)


def clopper_pearson(stops: int, runs: int, level: float = 0.95) -> tuple[float, float]:
    """The exact two-sided ``level`` interval of a binomial rate, by bisection on the binomial tail."""
    def tail(p: float, k: int, upper: bool) -> float:  # P(X <= k) (upper) or P(X >= k) under p
        terms = range(0, k + 1) if upper else range(k, runs + 1)
        if p <= 0.0 or p >= 1.0:
            return float(upper) if p <= 0.0 else float(not upper)
        return sum(math.exp(math.lgamma(runs + 1) - math.lgamma(i + 1) - math.lgamma(runs - i + 1)
                            + i * math.log(p) + (runs - i) * math.log1p(-p)) for i in terms)

    def solve(target, k, upper):
        low, high = 0.0, 1.0
        for _ in range(200):
            mid = 0.5 * (low + high)
            value = tail(mid, k, upper)
            if (value > target) == upper:  # P(X <= k) falls as p grows; P(X >= k) rises
                low = mid
            else:
                high = mid
        return 0.5 * (low + high)

    half = (1.0 - level) / 2
    lower = 0.0 if stops == 0 else solve(half, stops, upper=False)
    upper = 1.0 if stops == runs else solve(half, stops, upper=True)
    return lower, upper


def check_study(results: dict) -> None:
    """ValueError naming the problem unless ``results`` (a results.json) holds every registered method complete on
    the registered seeds with the registered runs."""
    methods = results.get("methods", {})
    needed = sorted({name for pair in TESTS.values() for name in pair})
    missing = [name for name in needed if name not in methods]
    if missing:
        raise ValueError(f"not the registered study: no record of {', '.join(missing)}")
    for name in needed:
        record = methods[name]
        if not record.get("complete", False):
            raise ValueError(f"{name}: its record is incomplete; finish the run with --resume before the analysis")
        if record.get("seeds") != SEEDS:
            raise ValueError(f"{name}: seeds {record.get('seeds')}, not the registered {SEEDS[0]}-{SEEDS[-1]}")
        if len(record["stop_adjusted_costs"]) != RUNS_PER_SEED * len(SEEDS):
            raise ValueError(f"{name}: {len(record['stop_adjusted_costs'])} runs, not {RUNS_PER_SEED} per seed")


def analyse(results: dict) -> dict:
    """The registered tests of a results.json: per hypothesis the paired statistics of a - b (stop-adjusted, strata
    the seeds), the pairs dropped to failed runs, the per-seed means, Holm's rejection over the family and the
    verdict ("confirmed": rejected with a negative mean); the stop rates of D1 and D2 with their intervals."""
    check_study(results)
    methods = results["methods"]
    rows = {}
    for name, (a, b) in TESTS.items():
        x, strata = record_costs(methods[a])
        y, _ = record_costs(methods[b])
        dropped = int((~(torch.isfinite(x) & torch.isfinite(y))).sum())
        stats = paired_statistics(x, y, strata)
        if dropped > MAX_DROPPED:
            stats["p_value"] = math.nan  # not done: counts in Holm's m, never rejected
        rows[name] = {"a": a, "b": b, **stats, "dropped_pairs": dropped,
                      "per_seed": stratum_means(x - y, strata, SEEDS)}
    rejected = holm([rows[name]["p_value"] for name in TESTS], ALPHA)
    for name, reject in zip(TESTS, rejected):
        rows[name]["holm_rejected"] = reject
        rows[name]["verdict"] = "confirmed" if reject and rows[name]["mean"] < 0 else "not confirmed"
    rates = {}
    for name in STOP_RATES:
        stops = sum(1 for step in methods[name]["stop_steps"] if step is not None and step > 0)
        runs = len(methods[name]["stop_steps"])
        low, high = clopper_pearson(stops, runs)
        rates[name] = {"stops": stops, "runs": runs, "rate": stops / runs, "ci95": [low, high]}
    return {"tests": rows, "stop_rates": rates}


def markdown(analysis: dict) -> str:
    lines = ["| | a - b | mean (SE) | 95% CI | bootstrap 95% | p | pairs (dropped) | Holm | verdict |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, row in analysis["tests"].items():
        lines.append(f"| {name} | {row['a']} - {row['b']} | {row['mean']:+.2f} ({row['se']:.2f}) | "
                     f"[{row['ci95'][0]:.2f}, {row['ci95'][1]:.2f}] | [{row['bootstrap_ci95'][0]:.2f}, "
                     f"{row['bootstrap_ci95'][1]:.2f}] | {row['p_value']:.4g} | {row['pairs']} ({row['dropped_pairs']})"
                     f" | {'rejected' if row['holm_rejected'] else 'not rejected'} | {row['verdict']} |")
    lines += ["", "| H3 | stops | rate | exact 95% interval |", "|---|---|---|---|"]
    for name, rate in analysis["stop_rates"].items():
        lines.append(f"| {name} | {rate['stops']} of {rate['runs']} | {100 * rate['rate']:.2f}% | "
                     f"[{100 * rate['ci95'][0]:.2f}%, {100 * rate['ci95'][1]:.2f}%] |")
    lines += ["", "Per seed, mean (SE) of each tested difference:", "",
              "| seed | " + " | ".join(analysis["tests"]) + " |", "|---|" + "---|" * len(analysis["tests"])]
    for i, seed in enumerate(SEEDS):
        cells = [analysis["tests"][name]["per_seed"][i] for name in analysis["tests"]]
        lines.append(f"| {seed} | " + " | ".join(f"{c['mean']:+.2f} ({c['se']:.2f})" for c in cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, help="the study's results folder (its results.json is read)")
    args = parser.parse_args(argv)
    path = args.results / "results.json"
    try:
        results = json.loads(path.read_text())
        print(markdown(analyse(results)), end="")
    except (OSError, ValueError) as error:
        print(f"confirmatory: {path}: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
