"""The Oracle, pooled seeds, scenario descriptions and the second scenario (the unknown-gain integrator)."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import torchclf as tc
from torchclf.runs import cli
from torchclf.runs.config import ConfigError, config_from_dict, load_config, tomllib
from torchclf.runs.experiment import methods_of, run_experiment
from torchclf.planners import LQG, OLF, ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings, Oracle
from torchclf.sim.closed_loop import Failure, SimulationResult, simulate
from torchclf.report.tables import table_markdown
from torchclf.runs.store import load_results
from torchclf import NewtonCG, ProjectedNewton

ROOT = Path(__file__).resolve().parents[1]


def linear_system(x0=(2.0, -1.0)):
    A = torch.tensor([[1.0, 0.2], [0.0, 0.9]], dtype=torch.float64)
    B = torch.tensor([[0.0], [0.3]], dtype=torch.float64)
    return tc.System(dynamics=lambda x, u, k: x @ A.T + u @ B.T, measure=lambda x, k: x[..., :1],
                     process_noise=[[0.04, 0.0], [0.0, 0.02]], measurement_noise=0.5,
                     input_lower=[-math.inf], input_upper=[math.inf],
                     cost=tc.QuadraticCost([[1.0, 0.0], [0.0, 0.5]], 0.2), initial_mean=list(x0),
                     initial_cov=[[0.3, 0.1], [0.1, 0.2]]), A.numpy(), B.numpy()


def test_oracle_on_a_linear_system_has_the_closed_form_known_state_lqr_cost():
    system, A, B = linear_system()
    Q, R, W = np.diag([1.0, 0.5]), np.array([[0.2]]), np.diag([0.04, 0.02])
    P = Q.copy()
    for _ in range(2000):  # Riccati iteration to the fixed point, independently of torchclf's doubling
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    closed = A - B @ K
    steps, mean, second = 15, np.array([2.0, -1.0]), np.array([[0.3, 0.1], [0.1, 0.2]])
    expected = 0.0
    second = second + np.outer(mean, mean)  # E{x x'}
    for _ in range(steps):
        expected += np.trace((Q + K.T @ R @ K) @ second)
        second = closed @ second @ closed.T + W
    result = simulate(system, Oracle(system), runs=4000, steps=steps, seed=3)
    total = result.total_cost
    assert abs(float(total.mean()) - expected) < 4 * float(total.std()) / math.sqrt(4000)
    gain, _, ok = Oracle(system).gain(torch.zeros(1, 2, dtype=torch.float64), 0)
    assert bool(ok) and np.allclose(gain[0].numpy(), K, atol=1e-9)


def test_oracle_plans_on_the_true_state_and_lqg_on_the_estimate():
    system, _, _ = linear_system()
    oracle, lqg = simulate(system, Oracle(system), 6, 8, seed=1), simulate(system, LQG(system), 6, 8, seed=1)
    gain, _, _ = LQG(system).gain(torch.zeros(1, 2, dtype=torch.float64), 0)
    torch.testing.assert_close(oracle.inputs, -(oracle.true_states[:, :-1] @ gain[0].mT))
    torch.testing.assert_close(lqg.inputs, -(lqg.means[:, :-1] @ gain[0].mT))
    tunnel = tc.systems.tunnel()
    assert Oracle.perfect_information and not Oracle(tunnel).dual and not LQG(tunnel).dual
    assert ApproxCLF(tunnel).dual and DiscreteCLF(tunnel).dual and not OLF(tunnel).dual
    assert not ApproxCLF(tunnel, ApproxCLFSettings(measurement_rule=tc.NoMeasurement())).dual


SMALL = """
[experiment]
runs = 4
steps = 5
seeds = [3, 4]
methods = ["LQG", "ApproxCLF", "Oracle"]
[estimator]
preset = "isas"
[system]
crash_limit = 5.5  # the runs start at 5 cm: some stop
[planners.ApproxCLF]
horizon = 2
continuation_steps = 1
"""


def test_pooled_statistics_equal_a_hand_computation_from_per_seed_runs(tmp_path):
    config = config_from_dict(tomllib.loads(SMALL), "small.toml")
    results = run_experiment(config, tmp_path, progress=None)
    single = {seed: {m.label: simulate(config.make_system(), m.build(config.make_system()), 4, 5, seed,
                                       estimator=tc.UKF(config.make_system(), m.estimator))
                     for m in methods_of(config)}
              for seed in (3, 4)}
    for label in ("LQG", "ApproxCLF", "Oracle"):
        record = results["methods"][label]
        totals = np.concatenate([single[seed][label].total_cost.numpy() for seed in (3, 4)])
        s = record["summary"]
        assert record["total_costs"] == totals.tolist() and record["seeds"] == [3, 4]
        stops = [single[seed][label].safety_stops for seed in (3, 4)]
        assert s["runs"] == 8 and s["safety_stops"] == sum(stops) and [p["safety_stops"] for p in record["per_seed"]] == stops
        assert record["stop_steps"] == single[3][label].stop_step.tolist() + single[4][label].stop_step.tolist()
        assert s["total_cost_mean"] == pytest.approx(totals.mean(), rel=1e-12)
        half = 1.96 * totals.std(ddof=1) / math.sqrt(8)
        assert s["total_cost_ci95"] == pytest.approx([totals.mean() - half, totals.mean() + half], rel=1e-12)
        assert [p["total_cost_mean"] for p in record["per_seed"]] == pytest.approx(
            [float(single[seed][label].total_cost.mean()) for seed in (3, 4)], rel=1e-12)
    assert results["methods"]["LQG"]["summary"]["safety_stops"] > 0  # the stops are pooled, not only zeros
    difference = next(d for d in results["paired_differences"] if (d["a"], d["b"]) == ("LQG", "ApproxCLF"))
    by_run = np.concatenate([(single[s]["LQG"].total_cost - single[s]["ApproxCLF"].total_cost).numpy() for s in (3, 4)])
    assert difference["mean"] == pytest.approx(by_run.mean(), rel=1e-12)
    assert difference["se"] == pytest.approx(by_run.std(ddof=1) / math.sqrt(8), rel=1e-12)
    assert [p["mean"] for p in difference["per_seed"]] == pytest.approx([by_run[:4].mean(), by_run[4:].mean()])
    assert results["config"]["estimator"] == {"alpha": 1.0, "beta": 0.0, "kappa": 0.5}
    table = (cli.write_report(tmp_path), (tmp_path / "table.md").read_text())[1]
    assert "seeds 3, 4 pooled" in table and "| seed 3 | seed 4 |" in table and "of 8" in table
    assert "Oracle (perfect state information" in table


def test_resume_reruns_only_missing_or_foreign_seed_files(tmp_path, caplog):
    config = config_from_dict(tomllib.loads(SMALL), "small.toml")
    full = run_experiment(config, tmp_path / "a", progress=None)
    (tmp_path / "a" / "methods" / "ApproxCLF" / "seed-4.json").unlink()
    foreign = tmp_path / "a" / "methods" / "LQG" / "seed-3.json"
    record = json.loads(foreign.read_text())
    foreign.write_text(json.dumps({**record, "provenance": {**record["provenance"], "seed": 99}}))
    with caplog.at_level("INFO"):
        resumed = run_experiment(config, tmp_path / "a", resume=True, progress=None)
    assert "ApproxCLF seed 3 already complete" in caplog.text and "Oracle already complete on every seed" in caplog.text
    assert "was produced by another seed; running it again" in caplog.text
    assert {k: v["total_costs"] for k, v in resumed["methods"].items()} == {k: v["total_costs"] for k, v in full["methods"].items()}


def test_seed_on_the_command_line_replaces_the_files_seeds():
    config = config_from_dict(tomllib.loads(SMALL), "small.toml", overrides={"seed": 7})
    assert config.experiment.seed_list == (7,)
    assert config_from_dict(tomllib.loads(SMALL), "s", overrides={"seeds": (1, 2)}).experiment.seed_list == (1, 2)
    with pytest.raises(ConfigError, match="seeds must be a non-empty list of distinct integers"):
        config_from_dict(tomllib.loads(SMALL.replace("seeds = [3, 4]", "seeds = [3, 3]")), "s")


def test_simulation_records_round_trip_through_json_bit_for_bit():
    system = tc.systems.tunnel()
    bank = tc.GaussianSumUKF(system, gaussian_sum=tc.GaussianSumSettings(max_components=3))
    for estimator in (None, bank):  # a Gaussian-sum filter adds the mixture records
        result = simulate(system, LQG(system), 5, 6, seed=2, estimator=estimator)
        back = SimulationResult.from_dict(json.loads(json.dumps(result.to_dict())))
        for name in SimulationResult.FIELDS:
            a, b = getattr(result, name), getattr(back, name)
            if a is None:  # LQG has no chance constraint, so no planned violations (round trip: test_chance.py)
                assert b is None and ((estimator is None and name.startswith("mixture_"))
                                      or name == "planned_violations"), name
                continue
            assert a.dtype == b.dtype and torch.equal(a.nan_to_num(-7.0), b.nan_to_num(-7.0)), name


def test_simulate_records_invalid_estimator_updates():
    system = tc.systems.tunnel()
    ok = simulate(system, LQG(system), 3, 4, seed=0)
    assert ok.estimator_valid.all() and ok.summary()["invalid_estimator_updates"] == 0

    class Broken(tc.UKF):  # an estimator whose update loses positive definiteness in run 1 from step 2 on
        def update(self, belief, y, k):
            posterior = super().update(belief, y, k)
            valid = posterior.valid.clone()
            valid[1] = k < 3
            return tc.Gaussian(posterior.mean, posterior.cov, valid)
    result = simulate(system, LQG(system), 3, 4, seed=0, estimator=Broken(system))
    # the update after step 2 breaks run 1's belief: it is counted, and the run ends there as a failed run
    assert result.estimator_valid[1].tolist() == [True, True, False, True] and result.estimator_valid[[0, 2]].all()
    assert result.summary()["invalid_estimator_updates"] == 1 and result.summary()["runs_with_invalid_estimator_update"] == 1
    assert result.failure.tolist() == [0, int(Failure.ESTIMATOR), 0] and result.failed_step.tolist() == [-1, 2, -1]


def test_plan_history_marks_each_column_with_its_gamma_and_pads_converged_elements_with_nan():
    system = tc.systems.tunnel()
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=3, gammas=(0.0, 0.5, 1.0), optimizer=ProjectedNewton(tolerance=1e-3, fallback=NewtonCG(tolerance=1e-3))))
    belief = tc.Gaussian(torch.tensor([[5.0, 0.0], [0.0, 0.0]], dtype=torch.float64), system.initial_cov.expand(2, 2, 2))
    result = planner.plan(belief, 0)
    gammas = result.history_gamma.tolist()
    assert result.history.shape[1] == len(gammas) and sorted(gammas) == gammas and set(gammas) <= {0.0, 0.5, 1.0}
    for b in range(2):
        row = result.history[b]
        for gamma in set(gammas):  # within one gamma, an element iterates, then (converged) only NaN follows
            values = row[torch.tensor(gammas) == gamma]
            finite = torch.isfinite(values)
            assert not (finite[1:] & ~finite[:-1]).any()
    assert torch.isfinite(result.history).sum(-1).tolist() == result.iterations.tolist()


def test_discrete_input_set_comes_from_the_scenario_or_the_bounds():
    assert DiscreteCLF(tc.systems.tunnel()).inputs[:, 0].tolist() == [-0.2, -0.1, 0.0, 0.1, 0.2]
    assert DiscreteCLF(tc.systems.unknown_gain(input_bound=1.0)).inputs[:, 0].tolist() == [-1.0, -0.5, 0.0, 0.5, 1.0]
    system, _, _ = linear_system()
    with pytest.raises(ValueError, match="bounds are not finite"):
        DiscreteCLF(system)
    assert DiscreteCLF(system, DiscreteCLFSettings(inputs=((0.5,),))).tree_nodes() == 1 + 1 + 1 + 1


def test_unknown_gain_scenario_runs_end_to_end(tmp_path, capsys):
    path = tmp_path / "ug.toml"
    text = (ROOT / "configs" / "unknown_gain.toml").read_text()
    assert text.count("horizon = 5") == 2 and text.count("horizon = 4") == 1  # the ApproxCLF-type tables, made small
    small = "horizon = 2\ncontinuation_steps = 1"
    text = text.replace('optimizer = "gradient"', 'optimizer = { type = "gradient", iterations = 2 }')
    path.write_text(text.replace("horizon = 5", small).replace("horizon = 4", small).replace("horizon = 3", "horizon = 2"))
    assert cli.main(["run", str(path), "--runs", "3", "--steps", "6", "--seeds", "0", "1", "--out", str(tmp_path / "r")]) == 0
    results = json.loads((tmp_path / "r" / "results.json").read_text())
    assert list(results["methods"]) == ["ApproxCLF", "ApproxCLF GH-3", "DiscreteCLF", "DiscreteCLF GH-3", "LQG", "OLF",
                                        "Oracle"]
    assert results["scenario"]["safety_limits"] == [-10.0, 10.0] and results["config"]["system"]["name"] == "unknown_gain"
    assert all(r["complete"] and r["summary"]["runs"] == 6 for r in results["methods"].values())
    table = (tmp_path / "r" / "table.md").read_text()
    assert "Chlebek" not in table and "ratio to ApproxCLF" in table and "x_k^2" in table
    for name in ("fig3_runs.png", "fig4_trajectories.png", "fig5_covariance.png"):
        assert (tmp_path / "r" / name).stat().st_size > 0
    system = load_config(path).make_system()
    x = torch.tensor([[1.0, 0.5], [2.0, -1.0]], dtype=torch.float64)
    torch.testing.assert_close(system.dynamics(x, torch.tensor([[2.0], [1.0]], dtype=torch.float64), 0),
                               torch.tensor([[2.0, 0.5], [1.0, -1.0]], dtype=torch.float64))


GENERIC = ["runs/config.py", "runs/experiment.py", "runs/store.py", "report/tables.py", "report/figures.py"]
# what the tunnel is made of: its name, its walls and crash limit, its cost and start, the paper's stop counts
TUNNEL = [r"tunnel", r"\b17\b", r"\b12(\.0)?\b", r"crash", r"\bwalls? at\b", r"0\.1, 1", r"\[5, 0\]", r"of 50",
          r"Chlebek", r"-0\.2", r"8\.47|9\.39|16\.75", r"\bcentre\b", r"urdf"]


@pytest.mark.parametrize("module", GENERIC)
def test_no_tunnel_constant_in_the_generic_stages(module):
    text = (ROOT / "torchclf" / module).read_text()
    found = [pattern for pattern in TUNNEL if re.search(pattern, text, re.IGNORECASE)]
    assert not found, f"torchclf/{module} names the tunnel: {found}"


def test_ctrl_c_in_a_later_seed_keeps_the_finished_seeds_and_resume_completes(tmp_path):
    config = config_from_dict(tomllib.loads(SMALL.replace('"LQG", "ApproxCLF", "Oracle"', '"LQG"')), "small.toml")

    def interrupt_in_seed_4(label):
        def progress(done, steps, stops):
            if label.endswith("s4") and done == 2:
                raise KeyboardInterrupt
        return progress
    with pytest.raises(KeyboardInterrupt, match="interrupted during LQG seed 4"):
        run_experiment(config, tmp_path, progress=interrupt_in_seed_4)
    partial = json.loads((tmp_path / "results.json").read_text())["methods"]["LQG"]
    assert partial["complete"] is False and partial["seeds"] == [3] and partial["summary"]["runs"] == 4
    table = table_markdown(load_results(tmp_path / "results.json"))  # the row says it holds seed 3 alone
    assert "**An interrupted run**: LQG (partial: seed 3 of 3, 4)" in table and "| LQG (partial: seed 3 of 3, 4) |" in table
    assert "seeds 3, 4 pooled" in table
    assert json.loads((tmp_path / "methods" / "LQG" / "seed-4.json").read_text())["complete"] is False
    resumed = run_experiment(config, tmp_path, resume=True, progress=None)["methods"]["LQG"]
    fresh = run_experiment(config, tmp_path / "fresh", progress=None)["methods"]["LQG"]
    assert resumed["complete"] and resumed["total_costs"] == fresh["total_costs"] and resumed["wall_time_s"] > 0


@pytest.mark.parametrize("field, value, message", [
    ("plotted_state", 2, r"Scenario.plotted_state: must be an index in 0..1"),
    ("plotted_input", 1, r"Scenario.plotted_input: must be an index in 0..0"),
    ("safety_limits", (3.0, -3.0), r"Scenario.safety_limits: must be \(lower, upper\)"),
    ("walls", (1.0,), r"Scenario.walls"),
    ("input_set", ((0.1, 0.2),), r"Scenario.input_set: must be a non-empty list of inputs with 1 values"),
    ("probe_belief", ((1.0,), (1.0,)), r"Scenario.probe_belief: must be \(mean \[2\], variances \[2\]\)"),
    ("planning_model", "fast", r"Scenario.planning_model: expected a System"),
])
def test_a_scenario_that_does_not_fit_the_system_is_rejected_at_construction(field, value, message):
    with pytest.raises(ValueError, match=message):
        tc.systems.tunnel().replace(scenario=tc.Scenario(**{field: value}))


def test_system_keywords_from_the_command_line(tmp_path):
    config = tmp_path / "ug.toml"
    config.write_text('[experiment]\nruns = 2\nsteps = 2\nmethods = ["LQG"]\n[system]\nname = "unknown_gain"\n')
    assert cli.main(["run", str(config), "--system", "gain=0.25", "limit=4", "--out", str(tmp_path / "r")]) == 0
    assert json.loads((tmp_path / "r" / "results.json").read_text())["config"]["system"] == {
        "name": "unknown_gain", "gain": 0.25, "limit": 4}
    with pytest.raises(ConfigError, match=r"unknown key 'robot' \(set on the command line\) for system 'unknown_gain'"):
        load_config(config, overrides={"system": {"robot": "urdf"}})
    assert cli.main(["run", str(config), "--system", "gain"]) == 2


def _turnoff_runs(method_label: str, monkeypatch, nudge: float, gain: float | None = None, runs: int = 10,
                  steps: int = 15) -> SimulationResult:
    """One method of configs/unknown_gain_turnoff.toml on seed 0, the gain estimate of the filter's first update
    moved by ``nudge`` (0: untouched)."""
    from torchclf.beliefs.gaussian import Gaussian
    from torchclf.runs.experiment import run_method
    from torchclf.sim.controller import Controller

    overrides = {"runs": runs, "steps": steps, **({} if gain is None else {"system": {"gain": gain}})}
    config = load_config(Path(__file__).parent.parent / "configs" / "unknown_gain_turnoff.toml", overrides)
    method = next(m for m in methods_of(config) if m.label == method_label)
    filtered = Controller.filtered

    def nudged(self, y, k):
        belief = filtered(self, y, k)
        if k == 1:  # the update after the first input
            belief = Gaussian(belief.mean + torch.tensor([0.0, nudge], dtype=belief.mean.dtype), belief.cov)
        return belief
    with monkeypatch.context() as patch:
        patch.setattr(Controller, "filtered", nudged)
        return run_method(config, method, 0)


@pytest.mark.parametrize("label", ["LQG", "DiscreteCLF", "DiscreteCLF GH-3", "Oracle",
                                   pytest.param("OLF", marks=pytest.mark.slow),
                                   pytest.param("ApproxCLF", marks=pytest.mark.slow),
                                   pytest.param("ApproxCLF GH-3", marks=pytest.mark.slow)])
def test_the_unknown_gain_turnoff_records_do_not_change_when_the_first_update_moves_by_1e_16(label, monkeypatch):
    runs, steps = (10, 15) if label not in ("ApproxCLF", "ApproxCLF GH-3", "OLF") else (4, 10)
    plain = _turnoff_runs(label, monkeypatch, 0.0, runs=runs, steps=steps)
    for nudge in (1e-16, -1e-16):
        moved = _turnoff_runs(label, monkeypatch, nudge, runs=runs, steps=steps)
        assert torch.equal(moved.stop_step, plain.stop_step) and torch.equal(moved.statuses, plain.statuses)
        assert torch.allclose(moved.inputs, plain.inputs, rtol=0, atol=1e-9), label
        assert torch.allclose(moved.total_cost, plain.total_cost, rtol=1e-10, atol=0), label


def test_at_a_prior_gain_estimate_of_exactly_zero_the_same_nudge_changes_lqg(monkeypatch):
    """The check above can fail: at b_hat = 0 the certainty-equivalent Riccati equation is singular, and the sign
    of a 1e-16 gain estimate decides which way LQG bursts (or whether it acts at all)."""
    plain = _turnoff_runs("LQG", monkeypatch, 0.0, gain=0.0)
    changes = [float((_turnoff_runs("LQG", monkeypatch, nudge, gain=0.0).total_cost - plain.total_cost).abs().max())
               for nudge in (1e-16, -1e-16)]
    assert max(changes) > 1.0
