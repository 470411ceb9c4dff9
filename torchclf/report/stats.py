"""Statistics of per-run costs that survive heavy tails: the median, a stratified bootstrap of the mean and of
paired differences, Holm's step-down correction over a table's comparisons, and the seed-to-seed spread.

Runs are resampled *within* their seed (the stratum): each seed is its own block of common random numbers, and a
method's pooled mean weights every seed by its runs. The bootstrap is seeded, so a table is bit-identical when it
is written again from the same records.
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor

from ..sim.closed_loop import check_cost_kind

BOOTSTRAP_REPS = 10_000
"""Bootstrap resamples per interval: enough for a p-value resolution of 2e-4, below Holm's smallest threshold for
the 28 comparisons of an 8-method table (0.05 / 28 = 1.8e-3)."""
BOOTSTRAP_SEED = 0
"""The generator seed of every bootstrap: the same records give the same intervals."""
SPREAD_LEVEL = 0.01
"""The seed-to-seed spread is flagged when a chi-square test of the seed means against the within-seed standard
errors rejects at this level (one test per method, so rare by chance)."""


MIN_INTERVAL_REPS = 100
"""The fewest resamples of a bootstrap interval and its p-value (whose resolution is 2 / (reps + 1))."""


def check_probability(name: str, value, owner: str) -> float:
    """``value`` as a float if it is a number strictly between 0 and 1 (a level, a significance, a quantile); a
    ValueError naming ``owner`` and ``name`` otherwise (NaN, 0, 1, 5 and non-numbers included)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 < float(value) < 1:
        raise ValueError(f"{owner}: {name} must be a number between 0 and 1 (exclusive), got {value!r}")
    return float(value)


def check_count(name: str, value, owner: str, least: int = 1) -> int:
    """``value`` if it is an integer of at least ``least``; a ValueError naming ``owner`` and ``name`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < least:
        raise ValueError(f"{owner}: {name} must be an integer >= {least}, got {value!r}")
    return int(value)


def _check_not_infinite(values: Tensor) -> None:
    """NaN marks a failed run, which the statistics drop; an infinite cost is refused rather than dropped with them
    (a diverged run would vanish from the mean)."""
    infinite = torch.isinf(values)
    if bool(infinite.any()):
        raise ValueError(f"statistics: {int(infinite.sum())} of {values.numel()} values are infinite (at "
                         f"{torch.nonzero(infinite).flatten().tolist()[:5]}); a failed run is NaN, which is dropped: "
                         "record a diverged run as failed, or cap its cost")


def _finite(values: Tensor, strata: Tensor) -> tuple[Tensor, Tensor]:
    _check_not_infinite(values)
    keep = torch.isfinite(values)
    return values[keep].double(), strata[keep]


def _strata(values: Tensor, strata) -> Tensor:
    if strata is None:
        return torch.zeros(values.shape[0], dtype=torch.int64)
    given = torch.as_tensor(strata)
    if given.is_floating_point() and not bool((given == given.round()).all()):
        raise ValueError(f"strata must be integer labels (e.g. the seed of each run), got {given.tolist()[:5]}")
    strata = given.to(torch.int64)
    if strata.shape != values.shape:
        raise ValueError(f"strata must give one stratum per value: {tuple(strata.shape)} for {tuple(values.shape)}")
    return strata


def bootstrap_means(values: Tensor, strata=None, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> Tensor:
    """[reps] means of resamples of ``values`` [n] (NaN dropped), drawn with replacement within each stratum
    (``strata`` [n] integer labels, e.g. the seed of each run; None: one stratum), each stratum keeping its size.

    Each stratum's resampled deviation from its own mean is scaled by sqrt(n_s / (n_s - 1)), so that the
    resampled mean has the unbiased variance sum_s n_s^2 (s_s^2 / n_s) / n^2 however small the strata (the plain
    within-stratum bootstrap shrinks it by (n_s - 1) / n_s: 0.5 for two runs a seed). Where a stratum holds a
    single value nothing can be resampled within it, and all values are resampled as one stratum."""
    check_count("reps", reps, "bootstrap_means")
    check_count("seed", seed, "bootstrap_means", 0)
    values = torch.as_tensor(values, dtype=torch.float64)
    values, strata = _finite(values, _strata(values, strata))
    if values.numel() == 0:
        return torch.full((reps,), math.nan, dtype=torch.float64)
    labels = torch.unique(strata)  # sorted labels: the draws do not depend on the order of the runs
    if int(min((strata == label).sum() for label in labels)) < 2:
        strata, labels = torch.zeros_like(strata), torch.zeros(1, dtype=torch.int64)
    generator = torch.Generator().manual_seed(seed)
    total = torch.zeros(reps, dtype=torch.float64)
    for label in labels.tolist():
        block = values[strata == label]
        size = block.shape[0]
        picks = torch.randint(size, (reps, size), generator=generator)
        center = block.sum()
        total += center + math.sqrt(size / (size - 1)) * (block[picks].sum(-1) - center) if size > 1 else center
    return total / values.shape[0]


def bootstrap_interval(values: Tensor, strata=None, level: float = 0.95, reps: int = BOOTSTRAP_REPS,
                       seed: int = BOOTSTRAP_SEED) -> dict:
    """The percentile bootstrap interval of the mean of ``values`` [n], resampled within ``strata``
    (``bootstrap_means``), and the two-sided bootstrap p-value of "mean = 0": twice the smaller share of
    resampled means on either side of 0, with the +1 correction; where no resample falls on the far side, the
    normal tail of the resampled means beyond 0 (at most the share's floor 2 / (reps + 1)), so that a large table
    can still pass Holm's smallest threshold. {"low", "high", "p_value"}; NaN where fewer than two values are
    finite."""
    check_probability("level", level, "bootstrap_interval")
    check_count("reps", reps, "bootstrap_interval", MIN_INTERVAL_REPS)
    values = torch.as_tensor(values, dtype=torch.float64)
    _check_not_infinite(values)
    if int(torch.isfinite(values).sum()) < 2:
        return {"low": math.nan, "high": math.nan, "p_value": math.nan}
    means = bootstrap_means(values, strata, reps, seed)
    tail = (1.0 - level) / 2
    low, high = torch.quantile(means, torch.tensor([tail, 1.0 - tail], dtype=torch.float64)).tolist()
    below, above = int((means <= 0).sum()), int((means >= 0).sum())
    p_value = min(1.0, 2 * (min(below, above) + 1) / (reps + 1))
    spread = float(means.std())
    if min(below, above) == 0 and spread > 0:
        p_value = min(p_value, math.erfc(abs(float(means.mean())) / spread / math.sqrt(2)))
    elif min(below, above) == 0:
        p_value = 0.0 if float(means.mean()) != 0 else 1.0  # every resample the same nonzero mean
    return {"low": low, "high": high, "p_value": p_value}


def mean_and_error(values: Tensor) -> tuple[float, float, int]:
    """The mean and standard error of the finite ``values`` [n] (NaN, a failed run, dropped; an infinite one refused),
    and how many."""
    _check_not_infinite(values)
    finite = values[torch.isfinite(values)]
    n = finite.numel()
    return (float(finite.mean()) if n else math.nan, float(finite.std()) / math.sqrt(n) if n > 1 else math.nan, n)


def stratum_means(values: Tensor, strata: Tensor, labels) -> list[dict]:
    """Per label of ``labels``: {"seed", "mean", "se"} of the finite ``values`` [n] whose ``strata`` [n] has it."""
    out = []
    for label in labels:
        mean, se, _ = mean_and_error(values[strata == label])
        out.append({"seed": label, "mean": mean, "se": se})
    return out


def cost_statistics(values: Tensor, strata=None) -> dict:
    """Mean, standard error, normal 95% CI, median, the bootstrap 95% interval of the mean of ``values`` [n] (NaN,
    a failed run, dropped; resampled within ``strata``) and the bootstrap p-value of "mean = 0"."""
    values = torch.as_tensor(values, dtype=torch.float64)
    if values.ndim != 1:
        raise ValueError(f"cost_statistics: expected one value per run, a 1-D [n] array; got shape {tuple(values.shape)}"
                         " (flatten the runs of several seeds, and pass the seed of each run as strata)")
    strata = _strata(values, strata)
    mean, se, n = mean_and_error(values)
    boot = bootstrap_interval(values, strata)
    return {"mean": mean, "se": se, "ci95": [mean - 1.96 * se, mean + 1.96 * se],
            "median": float(values[torch.isfinite(values)].median()) if n else math.nan,
            "bootstrap_ci95": [boot["low"], boot["high"]], "p_value": boot["p_value"], "runs": n}


def paired_statistics(a: Tensor, b: Tensor, strata=None) -> dict:
    """``cost_statistics`` of a - b [n] over paired runs (the same noise), pairs resampled within ``strata``; a
    pair with a NaN (a failed run) is left out and ``pairs`` counts the pairs used. "significant" is left to
    ``holm`` over a table's comparisons."""
    a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(f"paired_statistics: a and b must pair run for run, two 1-D [n] arrays of one length; got "
                         f"shapes {tuple(a.shape)} and {tuple(b.shape)}")
    _check_not_infinite(a)  # inf - inf would be a NaN, dropped as a failed pair
    _check_not_infinite(b)
    difference = a - b
    out = cost_statistics(difference, strata)
    out["pairs"] = out.pop("runs")
    return out


def holm(p_values: list[float], alpha: float = 0.05) -> list[bool]:
    """Holm's step-down procedure: which hypotheses are rejected with family-wise error rate ``alpha``.

    Sort the m p-values ascending; reject the i-th smallest (i = 1..m) while p_(i) <= alpha / (m - i + 1), and
    stop at the first that is not. A NaN p-value (no test possible) is never rejected but counts in m; a p-value
    outside [0, 1], or an ``alpha`` outside (0, 1), is refused."""
    alpha = check_probability("alpha", alpha, "holm")
    p_values = [float(p) if isinstance(p, Tensor) and p.numel() == 1 and not p.dtype == torch.bool else p
                for p in list(p_values)]
    bad = [p for p in p_values if isinstance(p, bool) or not isinstance(p, numbers.Real)
           or not (math.isnan(p) or 0 <= p <= 1)]
    if bad:
        raise ValueError(f"holm: p-values must lie in [0, 1] (or be NaN: no test), got {bad[0]!r}")
    m = len(p_values)
    order = sorted(range(m), key=lambda i: (math.isnan(p_values[i]), p_values[i]))
    rejected = [False] * m
    for rank, index in enumerate(order):
        p = p_values[index]
        if math.isnan(p) or p > alpha / (m - rank):
            break
        rejected[index] = True
    return rejected


def chi2_quantile(probability: float, df: int) -> float:
    """The ``probability`` quantile of the chi-square distribution with ``df`` degrees of freedom (bisection on
    its CDF, the regularized lower incomplete gamma function)."""
    check_probability("probability", probability, "chi2_quantile")
    df = check_count("df", df, "chi2_quantile")
    half = torch.tensor(df / 2, dtype=torch.float64)
    low, high = 0.0, max(4.0 * df, 100.0)
    for _ in range(200):
        middle = (low + high) / 2
        if float(torch.special.gammainc(half, torch.tensor(middle / 2, dtype=torch.float64))) < probability:
            low = middle
        else:
            high = middle
    return (low + high) / 2


def seed_spread(means: list[float], standard_errors: list[float], level: float = SPREAD_LEVEL) -> dict:
    """How far a method's per-seed means spread, against what their within-seed standard errors predict.

    ``between_seed_std``: the standard deviation of the S seed means; ``predicted_std``: the root mean square of
    their standard errors (the spread independent seeds would show). Under that prediction
    (S - 1) s^2 / mean(SE^2) is about chi-square with S - 1 degrees of freedom; ``warn`` is True when it exceeds
    the 1 - ``level`` quantile: a heavy tail (one seed drew a rare, costly run) or a setting that is unstable
    across seeds. NaN and False with fewer than two seeds."""
    level = check_probability("level", level, "seed_spread")
    if len(means) != len(standard_errors):
        raise ValueError(f"seed_spread: {len(means)} means and {len(standard_errors)} standard errors; expected one "
                         "of each per seed")
    if any(se is not None and se < 0 for se in standard_errors):
        raise ValueError(f"seed_spread: standard errors must be >= 0, got {list(standard_errors)}")
    pairs = [(m, se) for m, se in zip(means, standard_errors)
             if m is not None and se is not None and math.isfinite(m) and math.isfinite(se)]
    if len(pairs) < 2:
        return {"between_seed_std": math.nan, "predicted_std": math.nan, "ratio": math.nan, "warn": False}
    values = torch.tensor([m for m, _ in pairs], dtype=torch.float64)
    between = float(values.std())
    predicted = math.sqrt(sum(se * se for _, se in pairs) / len(pairs))
    df = len(pairs) - 1
    ratio = between / predicted if predicted > 0 else (0.0 if between == 0 else math.inf)
    return {"between_seed_std": between, "predicted_std": predicted, "ratio": ratio,
            "warn": bool(df * ratio ** 2 > chi2_quantile(1 - level, df))}


RECORD_KEYS = {"stop-adjusted": "stop_adjusted_costs", "executed": "total_costs"}
"""Where a method record of results.json keeps each kind of per-run cost (``sim.closed_loop.COST_KINDS``)."""


def record_costs(record: dict, cost: str = "stop-adjusted") -> tuple[Tensor, Tensor]:
    """A method record's per-run costs [n] (seeds in order, None as NaN) and the seed of each run [n]."""
    key = RECORD_KEYS[check_cost_kind(cost)]
    if key not in record:
        raise ValueError(f"the record of {record.get('label', 'a method')!r} holds no {key!r} (written by an older "
                         "torchclf)")
    values = torch.tensor([math.nan if v is None else float(v) for v in record[key]], dtype=torch.float64)
    seeds = record.get("seeds") or [0]
    per_seed = values.shape[0] // max(len(seeds), 1)
    strata = torch.tensor([seed for seed in seeds for _ in range(per_seed)], dtype=torch.int64)
    if strata.shape != values.shape:
        raise ValueError(f"the record of {record.get('label', 'a method')!r} holds {values.shape[0]} runs, not a "
                         f"multiple of its {len(seeds)} seeds")
    return values, strata


def paired_differences(records: dict[str, dict], cost: str = "stop-adjusted", alpha: float = 0.05) -> list[dict]:
    """Paired differences of ``cost`` between every two complete method records with the same seeds and runs:
    paired run by run within each seed (the same noise), then pooled (``paired_statistics``, resampled within
    seeds), with the per-seed means and standard errors beside. "significant": rejected by ``holm`` over all the
    rows at family-wise level ``alpha``."""
    check_probability("alpha", alpha, "paired_differences")
    labels = [label for label, r in records.items() if r.get("complete", True)]
    costs = {label: record_costs(records[label], cost) for label in labels}
    rows = []
    for i, a in enumerate(labels):
        for b in labels[i + 1:]:
            (x, strata), (y, other) = costs[a], costs[b]
            if records[a]["seeds"] != records[b]["seeds"] or x.shape != y.shape:
                continue
            per_seed = stratum_means(x - y, strata, records[a]["seeds"])
            rows.append({"a": a, "b": b, "cost": cost, **paired_statistics(x, y, strata), "per_seed": per_seed})
    for row, significant in zip(rows, holm([row["p_value"] for row in rows], alpha)):
        row["significant"] = significant
    return rows
