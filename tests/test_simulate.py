"""The closed-loop simulator: common random numbers, reproducibility, safety stops, interruption."""

import math

import pytest
import torch

import torchclf as tc
from torchclf.planners import LQG, DiscreteCLF, DiscreteCLFSettings, Planner
from torchclf.sim.closed_loop import paired_difference, simulate, standard_normal_draws


def fields(result):
    return {name: getattr(result, name) for name in ("true_states", "means", "covs", "inputs", "stage_costs",
                                                     "expected_costs", "statuses", "stop_step")}


def test_common_random_numbers_for_different_planners():
    system = tc.systems.tunnel()
    a = simulate(system, LQG(system), runs=6, steps=5, seed=7)
    b = simulate(system, DiscreteCLF(system, DiscreteCLFSettings(horizon=1)), runs=6, steps=5, seed=7)
    torch.testing.assert_close(a.true_states[:, 0], b.true_states[:, 0], rtol=0, atol=0)
    # the process noise is additive and constant: x_{k+1} - f(x_k, u_k) is the same draw for both
    noise = [r.true_states[:, 1:] - system.dynamics(r.true_states[:, :-1], r.inputs, 0) for r in (a, b)]
    torch.testing.assert_close(noise[0], noise[1], rtol=0, atol=1e-12)
    assert not torch.equal(a.inputs, b.inputs)  # the planners differ, the noise does not
    z0, _, _ = standard_normal_draws(6, 5, 2, 1, 7)
    factor = torch.linalg.cholesky(system.initial_cov)
    torch.testing.assert_close(a.true_states[:, 0], system.initial_mean + z0 @ factor.T)


def test_same_seed_is_bit_identical_and_another_seed_is_not():
    system = tc.systems.tunnel()
    first, second = (simulate(system, LQG(system), runs=4, steps=8, seed=3) for _ in range(2))
    for name, value in fields(first).items():
        assert torch.equal(value.nan_to_num(123.0), fields(second)[name].nan_to_num(123.0)), name
    other = simulate(system, LQG(system), runs=4, steps=8, seed=4)
    assert not torch.equal(first.true_states, other.true_states)


def test_safety_stops_freeze_a_run_and_the_others_continue():
    system = tc.systems.tunnel(crash_limit=5.5)  # starts at 5 cm: some runs cross 5.5 cm quickly
    result = simulate(system, LQG(system), runs=30, steps=10, seed=0)
    stopped = result.stop_step >= 0
    assert 0 < result.safety_stops < 30 and result.safety_stops == int(stopped.sum())
    for run in torch.nonzero(stopped).flatten().tolist():
        step = int(result.stop_step[run])
        assert result.true_states[run, step, 0].abs() > 5.5  # the crossing state is kept ...
        assert torch.isnan(result.true_states[run, step + 1:]).all()  # ... and nothing after it
        assert torch.isnan(result.means[run, step:]).all()
        assert torch.isnan(result.stage_costs[run, step:]).all() and (result.statuses[run, step:] == -1).all()
        assert step == 0 or (result.true_states[run, :step, 0].abs() <= 5.5).all()
    assert result.stage_costs[~stopped].isfinite().all()


class InterruptingPlanner(Planner):
    name = "interrupting"

    def __init__(self, system, after):
        self.inner, self.after, self.calls = LQG(system), after, 0

    def plan(self, belief, k):
        self.calls += 1
        if self.calls > self.after:
            raise KeyboardInterrupt
        return self.inner.plan(belief, k)


def test_interrupt_keeps_the_completed_steps():
    system = tc.systems.tunnel()
    partial = simulate(system, InterruptingPlanner(system, after=3), runs=5, steps=20, seed=1)
    full = simulate(system, LQG(system), runs=5, steps=20, seed=1)
    assert not partial.complete and full.complete
    assert partial.steps == 3 and partial.true_states.shape == (5, 4, 2)
    torch.testing.assert_close(partial.stage_costs, full.stage_costs[:, :3], rtol=0, atol=0)
    torch.testing.assert_close(partial.true_states, full.true_states[:, :4], rtol=0, atol=0)


def test_summary_and_paired_difference():
    system = tc.systems.tunnel()
    a = simulate(system, LQG(system), runs=8, steps=6, seed=2)
    b = simulate(system, DiscreteCLF(system, DiscreteCLFSettings(horizon=1)), runs=8, steps=6, seed=2)
    summary = a.summary()
    totals = a.stage_costs.nan_to_num(0).sum(-1)
    assert math.isclose(summary["total_cost_mean"], totals.mean().item())
    half = 1.96 * totals.std().item() / math.sqrt(8)
    assert summary["total_cost_ci95"] == pytest.approx([totals.mean().item() - half, totals.mean().item() + half])
    assert len(summary["mean_det_cov_per_step"]) == 7 and len(summary["stage_cost_per_step"]) == 6
    det0 = torch.linalg.det(system.initial_cov).item()
    assert summary["mean_det_cov_per_step"][0] == pytest.approx(det0)
    assert summary["median_planning_time_s"] > 0
    difference = paired_difference(a, b)
    assert difference["mean"] == pytest.approx((totals - b.stage_costs.nan_to_num(0).sum(-1)).mean().item())
    with pytest.raises(ValueError, match="not paired"):
        paired_difference(a, simulate(system, LQG(system), runs=8, steps=6, seed=3))


def test_bad_arguments():
    system = tc.systems.tunnel()
    with pytest.raises(ValueError, match="runs and steps"):
        simulate(system, LQG(system), runs=0, steps=5, seed=0)
