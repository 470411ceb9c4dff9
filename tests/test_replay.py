"""Replaying a finished simulation: rebuilt measurements, the method's own filter reproducing its records, a particle
filter as the reference posterior, and the point of no return."""

import math
from dataclasses import replace

import pytest
import torch

import torchclf as tc
from torchclf.filters.particle import ParticleBelief, ParticleFilter
from torchclf.planners import LQG
from torchclf.runs.store import ResultsError
from torchclf.sim.closed_loop import SimulationResult, simulate
from torchclf.sim.replay import HalfSpace, escape_lost, rebuild_measurements, recorded_probability, replay


def gaussian_sum(system, **settings):
    return tc.GaussianSumUKF(system, tc.UnscentedSettings.isas(), tc.GaussianSumSettings(**settings))


@pytest.mark.parametrize("mixture", [False, True], ids=["ukf", "gaussian-sum"])
def test_the_methods_own_filter_reproduces_its_records_bit_for_bit(mixture):
    system = tc.systems.tunnel(crash_limit=5.6)  # a narrow tunnel: runs stop at the start, midway and at the end
    estimator = gaussian_sum(system) if mixture else tc.UKF(system, tc.UnscentedSettings.isas())
    seed = 7 if mixture else 5  # seeds whose runs stop at the start, midway and at the last step
    result = simulate(system, LQG(system), runs=12, steps=40, seed=seed, estimator=estimator)
    stops = set(result.stop_step.tolist())
    assert 0 in stops and 40 in stops and len(stops - {-1, 0, 40}) >= 1
    measurements = rebuild_measurements(system, result)
    assert measurements.shape == (12, 40, 1)
    again = replay(gaussian_sum(system) if mixture else tc.UKF(system, tc.UnscentedSettings.isas()), result,
                   measurements, HalfSpace.coordinate(0, 2))
    assert torch.equal(torch.isnan(again.means), torch.isnan(result.means))
    assert torch.equal(torch.nan_to_num(again.means), torch.nan_to_num(result.means))
    assert torch.equal(torch.nan_to_num(again.covs), torch.nan_to_num(result.covs))
    recorded = recorded_probability(result, HalfSpace.coordinate(0, 2))
    assert torch.equal(torch.isnan(recorded), torch.isnan(again.probability[:, :-1]))
    assert torch.allclose(torch.nan_to_num(recorded), torch.nan_to_num(again.probability[:, :-1]), atol=1e-12, rtol=0)
    # in chunks of runs: the same rows
    chunked = replay(gaussian_sum(system) if mixture else tc.UKF(system, tc.UnscentedSettings.isas()), result,
                     measurements, chunk=5)
    assert torch.allclose(torch.nan_to_num(chunked.means), torch.nan_to_num(result.means), atol=1e-12, rtol=0)
    assert chunked.probability is None


def test_measurements_are_the_ones_the_filter_was_given():
    """Rebuilt from the seed, they equal what a recording controller saw (a wrong seed gives others)."""
    system = tc.systems.tunnel()
    seen = []

    class Recording(tc.UKF):
        def update(self, belief, y, k):
            seen.append(y.clone())
            return super().update(belief, y, k)

    result = simulate(system, LQG(system), runs=4, steps=6, seed=11, estimator=Recording(system))
    rebuilt = rebuild_measurements(system, result)
    assert torch.equal(rebuilt, torch.stack(seen, 1))
    other = rebuild_measurements(system, type(result)(**{**result.__dict__, "seed": 12}))
    assert not torch.allclose(other, rebuilt)


def test_a_large_particle_filter_agrees_with_the_kalman_filter_on_a_linear_system():
    """On a linear-Gaussian system the UKF is the exact posterior: the particle filter's P(x_1 > 0) within its
    Monte Carlo error of it."""
    system = tc.System(dynamics=lambda x, u, k: torch.stack([x[..., 0] + 0.1 * x[..., 1], x[..., 1] + u[..., 0]], -1),
                       measure=lambda x, k: x[..., :1], process_noise=[[0.05, 0.0], [0.0, 0.01]],
                       measurement_noise=0.4, input_lower=[-1.0], input_upper=[1.0],
                       cost=tc.QuadraticCost([[1.0, 0.0], [0.0, 0.1]], 1.0),
                       initial_mean=[0.3, 0.0], initial_cov=[[0.5, 0.0], [0.0, 0.2]])
    result = simulate(system, LQG(system), runs=3, steps=15, seed=2)
    measurements = rebuild_measurements(system, result)
    event = HalfSpace.coordinate(0, 2)
    exact = replay(tc.UKF(system), result, measurements, event).probability
    particles = replay(ParticleFilter(system, 100_000, seed=3), result, measurements, event).probability
    assert (particles - exact).abs().max() < 0.02
    assert (particles - exact).abs().max() > 0  # a different filter, not a copy


def test_half_space_probability_under_each_belief():
    mean = torch.tensor([[0.5, 1.0]], dtype=torch.float64)
    cov = torch.tensor([[[2.0, 0.3], [0.3, 1.0]]], dtype=torch.float64)
    event = HalfSpace((1.0, -1.0), 0.2)  # x1 - x2 > 0.2
    spread = math.sqrt(2.0 + 1.0 - 2 * 0.3)
    expected = 0.5 * math.erfc(-((0.5 - 1.0 - 0.2) / spread) / math.sqrt(2))
    gaussian = event.probability(tc.Gaussian(mean, cov))
    assert gaussian.item() == pytest.approx(expected, abs=1e-12)
    mixture = tc.GaussianMixture(torch.log(torch.tensor([[0.25, 0.75]], dtype=torch.float64)), torch.stack([mean, -mean], 1),
                                 torch.stack([cov, cov], 1))
    mirrored = 0.5 * math.erfc(-((-0.5 + 1.0 - 0.2) / spread) / math.sqrt(2))
    assert event.probability(mixture).item() == pytest.approx(0.25 * expected + 0.75 * mirrored, abs=1e-12)
    draws = mean + torch.randn(400_000, 2, generator=torch.Generator().manual_seed(0),
                               dtype=torch.float64) @ torch.linalg.cholesky(cov[0]).mT
    cloud = ParticleBelief(draws[None], torch.full((1, 400_000), -math.log(400_000), dtype=torch.float64))
    assert event.probability(cloud).item() == pytest.approx(expected, abs=4 * math.sqrt(0.25 / 400_000))
    point = tc.Gaussian(torch.tensor([[0.5, 0.0]], dtype=torch.float64), torch.zeros(1, 2, 2, dtype=torch.float64))  # no spread: the indicator
    assert event.probability(point).item() == 1.0
    with pytest.raises(ValueError, match="normal"):
        HalfSpace((0.0, 0.0))
    with pytest.raises(ValueError, match="3 entries"):
        HalfSpace((1.0, 0.0, 0.0)).probability(tc.Gaussian(mean, cov))


def test_escape_lost_by_hand_on_the_tunnel():
    system = tc.systems.tunnel()  # |x| <= 12, |u| <= 0.2, x' = x + sin(phi + u)
    states = torch.tensor([[0.0, 0.0], [11.0, 1.2], [11.0, -1.2], [-11.5, -1.0], [6.0, 1.0]], dtype=torch.float64)
    lost = escape_lost(system, states, 0, 10)
    # at 11 heading 1.2 toward the wall: turning away at 0.2 a step, x grows by sin(1.0) + sin(0.8) + ... > 1 at once
    assert lost.tolist() == [False, True, False, True, False]
    # x = 11 heading 1.2 with one step left: x' = 11 + sin(1.2 -+ 0.2) <= 11.99 stays inside
    assert not escape_lost(system, states[1:2], 9, 10).item()
    # two steps left: turning away still gives 11 + sin(1.0) + sin(0.8) = 12.56 > 12
    assert 11 + math.sin(1.0) + math.sin(0.8) > 12 and escape_lost(system, states[1:2], 8, 10).item()


def test_bad_input_is_refused_before_any_work():
    system = tc.systems.tunnel()
    result = simulate(system, LQG(system), runs=2, steps=3, seed=0)
    with pytest.raises(ValueError, match="one seed"):
        rebuild_measurements(system, SimulationResult.concatenate([result, simulate(system, LQG(system), runs=2, steps=3, seed=1)]))
    with pytest.raises(ValueError, match="measurements of shape"):
        replay(tc.UKF(system), result, torch.zeros(2, 4, 1))
    with pytest.raises(ValueError, match="chunk"):
        replay(tc.UKF(system), result, rebuild_measurements(system, result), chunk=0)
    unbounded = system.replace(input_lower=[-math.inf], input_upper=[math.inf])
    with pytest.raises(ValueError, match="finite"):
        escape_lost(unbounded, torch.zeros(1, 2, dtype=torch.float64), 0, 3)


AUDITED = """
[experiment]
runs = 12
steps = 40
seeds = [5]
methods = ["LQG-GM"]
[estimator]
preset = "isas"
[system]
name = "tunnel"
crash_limit = 5.6
[planners.LQG-GM]
type = "LQG"
[planners.LQG-GM.estimator]
type = "gaussian-sum"
"""


def test_audit_compares_the_recorded_beliefs_with_a_particle_filter_and_lists_the_stops(tmp_path, capsys):
    from torchclf.runs import cli
    from torchclf.runs.audit import audit_seed, stop_rows

    (tmp_path / "small.toml").write_text(AUDITED)
    assert cli.main(["run", str(tmp_path / "small.toml"), "--out", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    before = {p: p.read_bytes() for p in (tmp_path / "a").rglob("*") if p.is_file()}
    assert cli.main(["audit", str(tmp_path / "a"), "--method", "LQG-GM", "--particles", "4000"]) == 0
    report = capsys.readouterr().out
    assert {p: p.read_bytes() for p in (tmp_path / "a").rglob("*") if p.is_file()} == before  # only read
    assert "| 5 | " in report and "## Safety stops" in report
    assert "torchclf explain" not in report  # LQG builds no tree to draw
    audit = audit_seed(tmp_path / "a" / "methods" / "LQG-GM" / "seed-5.json", 4000)
    assert audit.own_filter == 0.0  # the Gaussian-sum filter replayed reproduces the records bit for bit
    assert "| 0.0e+00 |" in report
    ran = torch.isfinite(audit.errors)
    assert int(ran.sum()) == int(torch.isfinite(audit.result.inputs[..., 0]).sum())
    rows = stop_rows(audit)
    stopped = {run for run in range(12) if audit.result.stop_step[run] > 0}
    assert stopped and {row["run"] for row in rows} == stopped
    classes = report.split("### Each stop classified")[1].split("| seed |")[0]  # every stopped run, once
    counts = [int(line.split("|")[2]) for line in classes.splitlines() if line.startswith("| ") and "class |" not in line
              and "---" not in line]
    assert len(counts) == 5 and sum(counts) == len(stopped)
    for row in rows:  # the filter's weight on the true side, from the records
        p = float(audit.recorded[row["run"], row["k"]])
        assert row["filter_true_side"] == pytest.approx(p if row["state"][0] > 0 else 1 - p, abs=1e-12)
        assert f"| 5 | {row['run']} | {row['stop']} | {row['k']} |" in report
    assert all(row["planned_true_side"] is None for row in rows) and "planned risk, true side" in report
    # a planner that records its predicted risk: the largest over the planned-on components on the true side, of
    # the belief it was handed (here reduced to two components) or, planning on the heaviest alone, that one's
    reduced = replace(audit, planning_belief=tc.GaussianSumUKF(
        audit.system.model, gaussian_sum=tc.GaussianSumSettings(planning_components=2)).planning_belief)
    def handed(run, k):
        recorded = tc.GaussianMixture(audit.result.mixture_weights[run, k].log()[None],
                                      audit.result.mixture_means[run, k][None], audit.result.mixture_covs[run, k][None])
        return reduced.planning_belief(recorded)
    generator = torch.Generator().manual_seed(0)
    for components in (2, 1):
        planned = torch.rand(*audit.result.inputs.shape[:2], components, generator=generator, dtype=torch.float64)
        outcomes = set()
        for row in stop_rows(replace(reduced, result=replace(audit.result, planned_violations=planned))):
            run, k = row["run"], row["k"]
            belief = handed(run, k)
            means = belief.means[0, :, 0] if components == 2 else belief.dominant().mean[0, :1]
            side = (means > 0) == (row["state"][0] > 0)
            expected = float(planned[run, k][side].max()) if bool(side.any()) else math.nan
            assert row["planned_true_side"] == pytest.approx(expected, nan_ok=True)
            outcomes.add(tuple(side.tolist()))
        assert len(outcomes) > 1  # the components on the true side differ between steps
    with pytest.raises(ResultsError, match="components' risks"):
        stop_rows(replace(reduced, result=replace(audit.result, planned_violations=planned.repeat(1, 1, 3))))
    assert cli.main(["audit", str(tmp_path / "a"), "--method", "LQG"]) == 2
    assert "LQG-GM" in capsys.readouterr().err  # the methods there
    assert cli.main(["audit", str(tmp_path / "a"), "--method", "LQG-GM", "--particles", "1"]) == 2


def test_an_interrupted_record_and_a_nan_covariance_give_no_numbers():
    system = tc.systems.tunnel()
    result = simulate(system, LQG(system), runs=2, steps=6, seed=0)
    cut = SimulationResult(**{**result.__dict__, "complete": False})
    with pytest.raises(ValueError, match="interrupted"):
        rebuild_measurements(system, cut)
    nan = tc.Gaussian(torch.zeros(1, 2, dtype=torch.float64), torch.full((1, 2, 2), math.nan, dtype=torch.float64))
    assert math.isnan(HalfSpace.coordinate(0, 2).probability(nan).item())


def test_chunks_of_a_particle_replay_continue_one_random_stream():
    """Runs with the same inputs and measurements in different chunks get different particle noise."""
    system = tc.systems.tunnel()
    one = simulate(system, LQG(system), runs=1, steps=8, seed=4)
    fields = {name: getattr(one, name) for name in SimulationResult.FIELDS if getattr(one, name) is not None}
    repeated = SimulationResult(**{**one.__dict__, **{name: value.repeat(4, *([1] * (value.ndim - 1)))
                                                      for name, value in fields.items() if name != "planning_time"}})
    measurements = rebuild_measurements(system, one).repeat(4, 1, 1)
    means = replay(ParticleFilter(system, 200, seed=0), repeated, measurements, chunk=2).means
    assert not torch.equal(means[0], means[2]) and not torch.equal(means[0], means[1])
    again = replay(ParticleFilter(system, 200, seed=0), repeated, measurements, chunk=2).means
    assert torch.equal(means, again)  # seeded


def test_audit_of_a_folder_where_every_run_started_unsafe(tmp_path, capsys):
    from torchclf.runs import cli

    (tmp_path / "unsafe.toml").write_text(AUDITED.replace("crash_limit = 5.6", "crash_limit = 3.0")
                                          .replace("runs = 12", "runs = 3").replace("steps = 40", "steps = 4"))
    assert cli.main(["run", str(tmp_path / "unsafe.toml"), "--out", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    assert cli.main(["audit", str(tmp_path / "a"), "--method", "LQG-GM", "--particles", "100"]) == 0
    report = capsys.readouterr().out
    assert "| 5 | 0 | - | 0 of 3 | - |" in report and "3 run(s) started outside the safe set" in report


def test_audit_refuses_measurements_that_do_not_reproduce_the_records(tmp_path, capsys, monkeypatch):
    from torchclf.runs import audit, cli

    (tmp_path / "small.toml").write_text(AUDITED.replace("runs = 12", "runs = 3").replace("steps = 40", "steps = 6"))
    assert cli.main(["run", str(tmp_path / "small.toml"), "--out", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    rebuilt = audit.rebuild_measurements
    monkeypatch.setattr(audit, "rebuild_measurements", lambda system, result: rebuilt(system, result) + 1e-6)
    assert cli.main(["audit", str(tmp_path / "a"), "--method", "LQG-GM", "--particles", "100"]) == 2
    assert "misses its recorded estimates" in capsys.readouterr().err


@pytest.mark.slow
def test_in_closed_loop_the_mixture_stays_within_005_of_a_large_particle_filter_at_99_percent_of_steps():
    """50 closed-loop runs of LQG on the heaviest component, with the default filter, which tests the nonlinearity
    at the posterior too and splits into seven Gauss-Hermite children (settings chosen by replaying Table I's
    ApproxCLF-GM records of seeds 0-2: 0.9919 of the steps there, 0.9927 on seeds 3-5). P(x > 0) under the recorded
    mixture against a 100,000-particle filter run on the rebuilt measurements. Measured on this seed: 0.9956 of 2500
    steps; the earlier defaults (split threshold 0.01, the prior check, three-way children), replayed on the same
    runs, 0.9288. About 100 s."""
    system = tc.systems.tunnel()
    result = simulate(system, LQG(system), runs=50, steps=50, seed=7, estimator=gaussian_sum(system))
    measurements, event = rebuild_measurements(system, result), HalfSpace.coordinate(0, 2)
    exact = replay(ParticleFilter(system, 100_000, seed=1), result, measurements, event, chunk=10).probability[:, :-1]
    steps = torch.isfinite(exact)
    assert int(steps.sum()) > 1000  # most runs last long enough to cross the centre more than once

    def share_within(probability):
        return float(((probability - exact).abs()[steps] <= 0.05).double().mean())

    assert share_within(recorded_probability(result, event)) >= 0.99
    earlier = gaussian_sum(system, split_threshold=0.01, split_check="prior", split_library="three-way")
    assert share_within(replay(earlier, result, measurements, event).probability[:, :-1]) < 0.99


def test_audit_pools_only_the_folders_own_simulation_files_and_lists_the_others(tmp_path, capsys):
    """A seed file of another config (or an edited one) copied into a results folder is listed apart, with its
    path and why, never pooled; a folder of only foreign files is refused."""
    import shutil

    from torchclf.runs import cli

    small = AUDITED.replace("runs = 12", "runs = 2").replace("steps = 40", "steps = 4")
    (tmp_path / "a.toml").write_text(small)
    (tmp_path / "b.toml").write_text(small.replace("steps = 4", "steps = 5"))
    assert cli.main(["run", str(tmp_path / "a.toml"), "--out", str(tmp_path / "a")]) == 0
    assert cli.main(["run", str(tmp_path / "b.toml"), "--out", str(tmp_path / "b"), "--seeds", "7"]) == 0
    own = sorted((tmp_path / "a" / "methods" / "LQG-GM").glob("seed-*.json"))
    foreign = tmp_path / "a" / "methods" / "LQG-GM" / "seed-7.json"
    shutil.copy(tmp_path / "b" / "methods" / "LQG-GM" / "seed-7.json", foreign)
    copy = own[0].with_name(own[0].name.replace("seed-", "seed-0"))  # the folder's own file under another name
    shutil.copy(own[0], copy)
    notes = own[0].with_name("notes.json")
    notes.write_text("garbage{")
    capsys.readouterr()
    assert cli.main(["audit", str(tmp_path / "a"), "--method", "LQG-GM", "--particles", "100"]) == 0
    report = capsys.readouterr().out
    assert f"Not audited (not produced by this folder's results.json): {copy} (a copy under another name); " \
           f"{foreign} (another config); {notes} (not a seed file)" in report
    assert "| 7 |" not in report and len(own) == 1 and f"| {own[0].stem.split('-')[1]} |" in report
    for path in own + [copy]:
        path.unlink()
    assert cli.main(["audit", str(tmp_path / "a"), "--method", "LQG-GM", "--particles", "100"]) == 2
    assert "none of the simulation files of LQG-GM" in capsys.readouterr().err


def test_each_stop_is_classified_at_the_last_step_before_its_point_of_no_return():
    from torchclf.runs.audit import STOP_CLASSES, classified_stops, classify_stop

    def rows(reference, filter_, no_return_from=3, stop=6, run=0):
        return [{"seed": 1, "run": run, "stop": stop, "k": k, "no_return_from": no_return_from,
                 "reference_true_side": reference if k == (no_return_from or stop) - 1 else 0.5,
                 "filter_true_side": filter_ if k == (no_return_from or stop) - 1 else 0.5} for k in range(stop)]

    cases = {(0.05, 0.0): "irreducible", (0.5, 0.9): "avoidable, filter", (0.5, 0.45): "avoidable, planner",
             (0.95, 0.99): "avoidable, planner (side known)", (0.15, 0.12): "unclassified",
             (0.99, 0.3): "avoidable, filter", (0.1, 0.9): "irreducible"}
    for (reference, filter_), kind in cases.items():
        found = classify_stop(rows(reference, filter_))
        assert found["class"] == kind and found["k"] == 2, (reference, filter_, found)
        assert classify_stop(rows(reference, filter_, no_return_from=None))["k"] == 5  # none found: before the stop
    assert classify_stop(rows(0.05, 0.0, no_return_from=0))["k"] == 0  # lost from its first step
    assert classify_stop(rows(math.nan, 0.5))["class"] == "unclassified"
    both = classified_stops(rows(0.05, 0.0, run=3) + rows(0.5, 0.45, run=4))
    assert [(c["run"], c["class"]) for c in both] == [(3, "irreducible"), (4, "avoidable, planner")]
    assert set(cases.values()) <= set(STOP_CLASSES)
