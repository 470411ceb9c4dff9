"""The statistics of the tables: the stop-adjusted cost, the stratified bootstrap, Holm's correction, the
seed-to-seed spread."""

import math

import pytest
import torch

import torchclf as tc
from torchclf.report.stats import (bootstrap_interval, bootstrap_means, chi2_quantile, cost_statistics, holm,
                                   paired_differences, paired_statistics, seed_spread)
from torchclf.sim.closed_loop import SimulationResult, paired_difference, simulate, stop_charges_of


def _record(system, true_states, stage_costs, stop_step):
    runs, steps = stage_costs.shape
    n, m = true_states.shape[-1], system.input_dim
    nan = torch.full((runs, steps), float("nan"), dtype=torch.float64)
    return SimulationResult(
        method="hand", seed=0, true_states=true_states, means=true_states.clone(),
        covs=torch.zeros(runs, steps + 1, n, n, dtype=torch.float64), inputs=torch.zeros(runs, steps, m,
                                                                                         dtype=torch.float64),
        stage_costs=stage_costs, expected_costs=nan, statuses=torch.zeros(runs, steps, dtype=torch.int64),
        planning_time=torch.zeros(steps, dtype=torch.float64), stop_step=stop_step, complete=True,
        stop_charges=stop_charges_of(system, true_states, stop_step, steps))


def test_the_stop_adjusted_cost_of_a_hand_built_record_equals_the_hand_computation():
    system = tc.systems.tunnel()  # stage cost x' Q x + u' R u
    q = system.cost.state_weight
    steps = 5
    nan = float("nan")
    # run 0 stops at step 3 (x_3 crossed the limit; steps 0, 1, 2 executed); run 1 does not stop
    true_states = torch.tensor([[[0.0, 0.0], [1.0, 0.1], [5.0, 0.2], [12.5, 0.3], [nan, nan], [nan, nan]],
                                [[0.0, 0.0], [0.5, 0.0], [0.4, 0.0], [0.3, 0.0], [0.2, 0.0], [0.1, 0.0]]],
                               dtype=torch.float64)
    stage_costs = torch.tensor([[1.0, 2.0, 3.0, nan, nan], [1.0, 1.0, 1.0, 1.0, 1.0]], dtype=torch.float64)
    result = _record(system, true_states, stage_costs, torch.tensor([3, -1]))
    x = true_states[0, 3]
    standing = float(x @ q @ x)  # by hand: the state weight at the stop state, zero input costs nothing
    assert standing > 0
    assert result.total_cost.tolist() == [6.0, 5.0]
    assert result.stop_adjusted_cost[0].item() == pytest.approx(6.0 + 2 * standing)  # steps 3 and 4 charged
    assert result.stop_adjusted_cost[1].item() == 5.0  # no stop: both costs equal
    assert torch.isnan(result.stop_charges[0, :3]).all() and torch.isnan(result.stop_charges[1]).all()
    assert result.cost("executed").tolist() == [6.0, 5.0]
    with pytest.raises(ValueError, match="cost must be one of"):
        result.cost("realized")
    summary = result.summary()
    assert summary["stop_adjusted_cost_mean"] == pytest.approx((6.0 + 2 * standing + 5.0) / 2)
    assert summary["total_cost_mean"] == 5.5


def test_a_stop_at_the_first_step_is_charged_every_step_and_one_at_the_end_nothing():
    system = tc.systems.tunnel()
    x0 = torch.tensor([13.0, 0.0], dtype=torch.float64)
    true_states = torch.full((2, 4, 2), float("nan"), dtype=torch.float64)
    true_states[0, 0] = x0
    true_states[1] = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [12.2, 0.0]], dtype=torch.float64)
    stage_costs = torch.tensor([[float("nan")] * 3, [1.0, 1.0, 1.0]], dtype=torch.float64)
    result = _record(system, true_states, stage_costs, torch.tensor([0, 3]))
    standing = float(x0 @ system.cost.state_weight @ x0)
    assert result.stop_adjusted_cost.tolist() == pytest.approx([3 * standing, 3.0])


def test_a_simulation_without_stops_has_equal_costs_and_one_with_stops_pays_more():
    system = tc.systems.tunnel()
    result = simulate(system, tc.LQG(system), runs=50, steps=50, seed=0)
    stopped = result.stop_step >= 0
    assert stopped.any() and (~stopped).any()
    assert torch.equal(result.stop_adjusted_cost[~stopped], result.total_cost[~stopped])
    assert (result.stop_adjusted_cost[stopped] > result.total_cost[stopped]).all()
    back = SimulationResult.from_dict(result.to_dict())
    assert torch.equal(back.stop_adjusted_cost, result.stop_adjusted_cost)
    difference = paired_difference(result, result)
    assert difference["cost"] == "stop-adjusted" and difference["mean"] == 0


def test_an_old_record_without_stop_charges_has_no_stop_adjusted_cost_for_its_stopped_runs():
    system = tc.systems.tunnel()
    result = simulate(system, tc.LQG(system), runs=50, steps=50, seed=0)
    old = SimulationResult(**{**{name: getattr(result, name) for name in SimulationResult.FIELDS},
                              "method": result.method, "seed": result.seed, "complete": True, "stop_charges": None})
    with pytest.raises(ValueError, match="safety stops but no stop_charges"):
        old.stop_adjusted_cost
    with pytest.raises(ValueError, match="safety stops but no stop_charges"):
        paired_difference(old, old)
    assert paired_difference(old, old, "executed")["mean"] == 0
    assert old.summary()["stop_adjusted_cost_mean"] is None and old.summary()["total_cost_mean"] > 0
    unstopped = SimulationResult(**{**{name: getattr(old, name) for name in SimulationResult.FIELDS}, "method": "x",
                                    "seed": 0, "complete": True, "stop_step": torch.full_like(old.stop_step, -1)})
    assert torch.equal(unstopped.stop_adjusted_cost, unstopped.total_cost)


def test_the_bootstrap_interval_covers_the_true_mean_at_the_nominal_rate():
    generator = torch.Generator().manual_seed(1)
    samples, size, covered = 1000, 40, 0
    data = torch.randn(samples, size, generator=generator, dtype=torch.float64) * 2.0 + 3.0  # N(3, 4)
    strata = torch.arange(size) % 2  # two "seeds" of 20 runs each
    for sample in data:
        interval = bootstrap_interval(sample, strata, reps=1000, seed=int(sample.abs().sum() * 1e6) % 2**31)
        covered += interval["low"] <= 3.0 <= interval["high"]
    # nominal 0.95; the Monte Carlo standard error of a rate from 1000 samples is 0.0069, and the percentile
    # interval of a mean of 40 is a little short (its spread is the plug-in one): within 3 standard errors
    assert abs(covered / samples - 0.95) <= 3 * math.sqrt(0.95 * 0.05 / samples) + 0.01


def test_small_seeds_keep_the_bootstrap_interval_honest():
    """Two runs a seed: the plain within-seed bootstrap halves the variance (coverage about 0.83); rescaled, it
    keeps the variance. One run a seed: nothing to resample within, so the runs are resampled as one block."""
    generator = torch.Generator().manual_seed(2)
    strata = torch.arange(10).repeat_interleave(2)
    covered = sum(interval["low"] <= 0.0 <= interval["high"] for interval in (
        bootstrap_interval(torch.randn(20, generator=generator, dtype=torch.float64), strata, reps=1000, seed=i)
        for i in range(400)))
    assert covered / 400 >= 0.89  # a percentile interval of 20 values falls a little short of 0.95 (t against z)
    noise = torch.randn(5, generator=generator, dtype=torch.float64)
    single = bootstrap_interval(noise, torch.arange(5))
    assert single == bootstrap_interval(noise) and single["high"] - single["low"] > 0.5
    values = torch.tensor([1.0, 3.0] * 3, dtype=torch.float64)
    means = bootstrap_means(values, torch.tensor([0, 0, 1, 1, 2, 2]), reps=20000)
    # each seed's mean has the unbiased variance s^2 / 2 = 1; the mean of three such: 1 / 3 (plain: 1 / 6)
    assert float(means.var()) == pytest.approx(1 / 3, rel=0.05)


def test_the_bootstrap_is_bit_identical_for_a_seed_and_resamples_within_strata():
    values = torch.tensor([1.0, 2.0, 3.0, 100.0, 101.0, 102.0], dtype=torch.float64)
    strata = torch.tensor([0, 0, 0, 1, 1, 1])
    first, second = bootstrap_interval(values, strata), bootstrap_interval(values, strata)
    assert first == second
    assert torch.equal(bootstrap_means(values, strata), bootstrap_means(values, strata))
    assert not torch.equal(bootstrap_means(values, strata, seed=1), bootstrap_means(values, strata))
    # within strata each resample keeps three runs of each block: its sums stay in [3, 9] and [300, 306],
    # widened by sqrt(3 / 2) about their centres 6 and 303, so the mean stays in [50.27, 52.73]
    means = bootstrap_means(values, strata, reps=2000)
    assert means.min() >= 50.27 and means.max() <= 52.73
    unstratified = bootstrap_means(values, None, reps=2000)
    assert unstratified.min() < 40 and unstratified.max() > 60
    with pytest.raises(ValueError, match="one stratum per value"):
        bootstrap_means(values, torch.tensor([0, 1]))


def test_paired_statistics_drop_failed_pairs_and_give_a_p_value():
    a = torch.tensor([1.0, 2.0, float("nan"), 4.0, 5.0, 6.0], dtype=torch.float64)
    b = a - 1.0 + torch.tensor([0.1, -0.1, 0.0, 0.05, -0.05, 0.0], dtype=torch.float64)
    out = paired_statistics(a, b)
    assert out["pairs"] == 5 and out["mean"] == pytest.approx(1.0)
    assert out["bootstrap_ci95"][0] > 0.9 and 0 < out["p_value"] <= 2 / 10_001  # no resample near 0: normal tail
    same = paired_statistics(a, a)
    assert same["mean"] == 0 and same["p_value"] == 1.0


def test_holm_against_a_hand_worked_example():
    # m = 4, alpha = 0.05: sorted p 0.01 <= 0.05/4 = 0.0125 (reject), 0.015 <= 0.05/3 = 0.0167 (reject),
    # 0.03 > 0.05/2 = 0.025 (stop): 0.03 and 0.04 are kept although 0.04 <= 0.05 alone
    assert holm([0.04, 0.01, 0.03, 0.015]) == [False, True, False, True]
    assert holm([0.001, 0.2]) == [True, False]
    assert holm([0.03, 0.04]) == [False, False]  # 0.03 > 0.025: nothing, where uncorrected both would be
    assert holm([0.01, 0.02]) == [True, True]  # 0.01 <= 0.025, then 0.02 <= 0.05
    assert holm([float("nan"), 0.001]) == [False, True]  # a missing test counts in m but is never rejected
    assert holm([]) == []


def test_the_chi_square_quantile_matches_tables():
    assert chi2_quantile(0.95, 1) == pytest.approx(3.841459, abs=1e-5)
    assert chi2_quantile(0.95, 2) == pytest.approx(5.991465, abs=1e-5)
    assert chi2_quantile(0.99, 2) == pytest.approx(9.210340, abs=1e-5)
    assert chi2_quantile(0.5, 10) == pytest.approx(9.341818, abs=1e-5)


def test_the_seed_spread_warns_only_when_the_seed_means_spread_beyond_their_errors():
    quiet = seed_spread([10.0, 10.5, 9.6], [0.5, 0.5, 0.5])
    assert not quiet["warn"] and quiet["predicted_std"] == pytest.approx(0.5)
    loud = seed_spread([10.0, 14.0, 6.0], [0.5, 0.5, 0.5])
    assert loud["warn"] and loud["between_seed_std"] == pytest.approx(4.0)
    # the threshold: 2 s^2 / 0.25 > 9.21 (chi-square, 2 degrees of freedom, 1%) from s > 1.073
    assert seed_spread([0.0, 1.06, 2 * 1.06], [0.5] * 3)["warn"] is False
    assert seed_spread([0.0, 1.08, 2 * 1.08], [0.5] * 3)["warn"] is True
    assert seed_spread([3.0], [0.5])["warn"] is False
    assert seed_spread([1.0, 1.0, 1.0], [0.0, 0.0, 0.0])["warn"] is False  # no spread, none predicted
    assert seed_spread([1.0, 2.0, 1.0], [0.0, 0.0, 0.0])["warn"] is True


def test_paired_differences_of_records_are_holm_marked_and_use_the_chosen_cost():
    def record(label, executed, adjusted):
        return {"label": label, "seeds": [0, 1], "complete": True, "total_costs": executed,
                "stop_adjusted_costs": adjusted}
    base = [float(v) for v in range(20)]
    records = {"A": record("A", base, base), "B": record("B", [v + 5 for v in base], [v + 5 for v in base]),
               "C": record("C", [v + 0.01 * (-1) ** i for i, v in enumerate(base)],
                           [v + 30 if i == 0 else v for i, v in enumerate(base)])}
    adjusted = {(r["a"], r["b"]): r for r in paired_differences(records)}
    executed = {(r["a"], r["b"]): r for r in paired_differences(records, "executed")}
    assert adjusted["A", "B"]["significant"] and adjusted["A", "B"]["mean"] == -5
    assert adjusted["A", "C"]["mean"] == pytest.approx(-1.5) and not adjusted["A", "C"]["significant"]
    assert executed["A", "C"]["mean"] == pytest.approx(0.0, abs=1e-12)
    assert all(row["cost"] == "executed" for row in executed.values())
    statistics = cost_statistics(torch.tensor(records["C"]["stop_adjusted_costs"]), torch.tensor([0] * 10 + [1] * 10))
    assert statistics["median"] == pytest.approx(10.0) and statistics["mean"] == pytest.approx(11.0)


@pytest.mark.parametrize("alpha", [float("nan"), 0.0, 1.0, 5, -0.1, "0.05", True, None])
def test_holm_refuses_an_alpha_outside_zero_one_instead_of_rejecting_everything(alpha):
    from torchclf.report.stats import holm, paired_differences

    with pytest.raises(ValueError, match="alpha must be a number between 0 and 1"):
        holm([0.01, 0.5], alpha)
    with pytest.raises(ValueError, match="alpha must be a number between 0 and 1"):
        paired_differences({}, alpha=alpha)


def test_statistics_refuse_p_values_levels_and_resample_counts_out_of_range():
    from torchclf.report.stats import bootstrap_interval, bootstrap_means, holm, seed_spread

    assert holm([0.001, 0.04, float("nan")], 0.05) == [True, False, False]
    for bad in ([1.5], [-0.1], ["0.01"]):
        with pytest.raises(ValueError, match="p-values must lie in"):
            holm(bad)
    values = torch.tensor([1.0, 2.0, 3.0])
    for level in (0.0, 1.0, 95, float("nan")):
        with pytest.raises(ValueError, match="level must be a number between 0 and 1"):
            bootstrap_interval(values, level=level)
        with pytest.raises(ValueError, match="level must be a number between 0 and 1"):
            seed_spread([1.0, 2.0], [0.1, 0.1], level=level)
    for reps in (0, -5, 2.5, True):
        with pytest.raises(ValueError, match="reps must be an integer >= 1"):
            bootstrap_means(values, reps=reps)
    with pytest.raises(ValueError, match=r"expected one value per run, a 1-D \[n\] array; got shape \(2, 3\)"):
        cost_statistics(torch.ones(2, 3))  # seeds x runs: the runs of several seeds are not flattened for it
    for infinite in (bootstrap_interval, cost_statistics, bootstrap_means):  # a diverged run does not vanish
        with pytest.raises(ValueError, match=r"1 of 3 values are infinite \(at \[1\]\)"):
            infinite(torch.tensor([1.0, float("inf"), 2.0]))
    assert cost_statistics(torch.tensor([1.0, float("nan"), 2.0, 4.0]))["runs"] == 3  # a failed run (NaN) is dropped
    with pytest.raises(ValueError, match=r"1 of 4 values are infinite \(at \[2\]\)"):  # both diverged: not a NaN pair
        paired_statistics(torch.tensor([1.0, 2.0, float("inf"), 4.0]), torch.tensor([1.5, 2.5, float("inf"), 3.0]))
    with pytest.raises(ValueError, match=r"a and b must pair run for run.*shapes \(2,\) and \(3,\)"):
        paired_statistics(torch.tensor([1.0, 2.0]), torch.tensor([1.0, 2.0, 3.0]))


def test_a_bootstrap_p_value_needs_enough_resamples_and_seed_spread_one_error_per_seed():
    from torchclf.report.stats import MIN_INTERVAL_REPS, bootstrap_interval, holm, seed_spread

    values = torch.tensor([-1.0, 1.0, -2.0, 2.0, -3.0, 3.0, 0.5, -0.5])
    for reps in (1, 2, MIN_INTERVAL_REPS - 1):
        with pytest.raises(ValueError, match=f"reps must be an integer >= {MIN_INTERVAL_REPS}"):
            bootstrap_interval(values, reps=reps)
    assert bootstrap_interval(values, reps=MIN_INTERVAL_REPS)["p_value"] > 0.5
    with pytest.raises(ValueError, match="3 means and 2 standard errors"):
        seed_spread([1.0, 2.0, 30.0], [0.1, 0.1])
    with pytest.raises(ValueError, match="standard errors must be >= 0"):
        seed_spread([1.0, 2.0], [0.1, -0.1])
    assert holm(torch.tensor([0.001, 0.5])) == [True, False]  # a tensor of p-values reads as its numbers


def test_the_statistics_name_a_wrong_kind_of_argument():
    from torchclf.report.stats import bootstrap_means, chi2_quantile

    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        bootstrap_means(torch.tensor([1.0, 2.0]), seed="a")
    with pytest.raises(ValueError, match="probability must be a number between 0 and 1"):
        chi2_quantile("0.5", 3)
    with pytest.raises(ValueError, match="df must be an integer >= 1"):
        chi2_quantile(0.5, True)
    assert chi2_quantile(0.5, 2) == pytest.approx(1.3862943611, rel=1e-6)


def test_strata_are_integer_labels():
    from torchclf.report.stats import bootstrap_means

    values = torch.tensor([1.0, 2.0, 3.0, 4.0])
    with pytest.raises(ValueError, match="strata must be integer labels"):
        bootstrap_means(values, torch.tensor([0.5, 0.5, 1.5, 1.5]))
    assert torch.equal(bootstrap_means(values, torch.tensor([0.0, 0.0, 1.0, 1.0])),
                       bootstrap_means(values, torch.tensor([0, 0, 1, 1])))
