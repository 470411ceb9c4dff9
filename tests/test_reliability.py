"""No silent wrong numbers: each test reproduces a failure found by probing as a careless user would."""

import json
import math
import re

import pytest
import torch

import torchclf as tc
from torchclf.runs import cli
from torchclf.runs.config import ConfigError, config_from_dict, load_config, tomllib
from torchclf.runs.experiment import run_experiment
from torchclf.planners import LQG, OLF, ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings, Oracle, PlanStatus
from torchclf.planners.base import fallback_input
from torchclf.sim.closed_loop import Failure, paired_normal_statistics, simulate
from torchclf.tree.kernel import check_tree_size

SMALL = '[experiment]\nruns = 3\nsteps = 10\nseed = 0\nmethods = ["LQG", "OLF"]\n[planners.OLF]\nhorizon = 2\n'


def small(**experiment):
    return config_from_dict(tomllib.loads(SMALL), "small.toml", overrides=experiment)


# 1. --resume must never mix results of different seeds (or configs, settings, versions)
def test_out_into_a_finished_folder_is_refused(tmp_path):
    run_experiment(small(), tmp_path / "x", progress=None)
    with pytest.raises(ConfigError, match=r"--out .*x: the folder is not empty; continue it with --resume"):
        run_experiment(small(seed=1), tmp_path / "x", progress=None)
    with pytest.raises(ConfigError, match=r"its config differs from the one given now in experiment.seed \("):
        run_experiment(small(seed=1), tmp_path / "x", resume=True, progress=None)


def test_a_simulation_file_from_another_seed_is_never_pooled_nor_overwritten_on_resume(tmp_path, caplog):
    run_experiment(small(), tmp_path / "a", progress=None)
    fresh = run_experiment(small(seed=1), tmp_path / "b", progress=None)
    # the failure: OLF's file in the seed-1 folder is seed 0's finished result
    foreign = (tmp_path / "a" / "methods" / "OLF" / "seed-0.json").read_text()
    (tmp_path / "b" / "methods" / "OLF" / "seed-1.json").write_text(foreign)
    before = (tmp_path / "b" / "results.json").read_text()
    with pytest.raises(ConfigError, match=r"OLF/seed-1.json is the finished result of another config_hash, seed; "
                                          r"resuming would overwrite it"):
        run_experiment(small(seed=1), tmp_path / "b", resume=True, progress=None)
    assert (tmp_path / "b" / "methods" / "OLF" / "seed-1.json").read_text() == foreign
    assert (tmp_path / "b" / "results.json").read_text() == before
    # a cut or interrupted file of another producer is no finished result: it is run again
    (tmp_path / "b" / "methods" / "OLF" / "seed-1.json").write_text(foreign[:200])
    with caplog.at_level("WARNING"):
        resumed = run_experiment(small(seed=1), tmp_path / "b", resume=True, progress=None)
    assert "not a readable simulation record" in caplog.text
    assert resumed["methods"]["OLF"]["total_costs"] == fresh["methods"]["OLF"]["total_costs"]
    record = json.loads((tmp_path / "b" / "methods" / "OLF" / "seed-1.json").read_text())
    assert set(record["provenance"]) == {"schema", "config_hash", "label", "settings", "estimator", "seed", "torchclf",
                                         "system"}


def test_a_file_from_another_torchclf_version_or_broken_is_run_again(tmp_path, caplog):
    run_experiment(small(), tmp_path, progress=None)
    path = tmp_path / "methods" / "LQG" / "seed-0.json"
    record = json.loads(path.read_text())
    path.write_text(json.dumps({**record, "provenance": {**record["provenance"], "torchclf": "0.0.1"}}))
    (tmp_path / "methods" / "OLF" / "seed-0.json").write_text("{not json")
    with caplog.at_level("WARNING"):
        run_experiment(small(), tmp_path, resume=True, progress=None)
    assert "another torchclf" in caplog.text and "not a readable simulation record" in caplog.text


def test_resume_of_a_folder_killed_before_results_json_starts_from_nothing(tmp_path):
    (tmp_path / "methods").mkdir()
    results = run_experiment(small(), tmp_path, resume=True, progress=None)
    assert results["methods"]["LQG"]["complete"] and results["methods"]["OLF"]["complete"]


# 2. a NaN mid-run is a failed run, never a cheap total
def nan_at_step_2(base, above=4.5):
    def dynamics(x, u, k):
        out = base.dynamics(x, u, k)
        return torch.where((k == 2) & (x[..., :1] > above), torch.full_like(out, math.nan), out)
    return base.replace(dynamics=dynamics)


def test_a_run_that_turns_nan_is_counted_as_failed_and_kept_out_of_the_cost():
    system = nan_at_step_2(tc.systems.tunnel())
    result = simulate(system, LQG(system), 6, 5, seed=0)
    failed = result.failure > 0
    assert int(failed.sum()) >= 2 and bool((~failed).any()) and result.complete
    assert torch.isnan(result.total_cost[failed]).all() and torch.isfinite(result.total_cost[~failed]).all()
    assert (result.failed_step[failed] == 2).all() and (result.failure[failed] == int(Failure.SYSTEM)).any()
    summary = result.summary()
    assert summary["failed_runs"] == int(failed.sum()) and summary["runs_in_cost"] == 6 - int(failed.sum())
    assert summary["total_cost_mean"] == pytest.approx(float(result.total_cost[~failed].mean()))
    assert summary["failed_run_indices"] == torch.nonzero(failed).flatten().tolist()
    assert result.safety_stops == 0  # a NaN state is not a crash into the wall
    assert paired_normal_statistics(result.total_cost, result.total_cost * 0)["pairs"] == 6 - int(failed.sum())


def test_failed_runs_and_plan_statuses_reach_results_json_and_table_md(tmp_path, monkeypatch):
    config = small()
    monkeypatch.setattr(type(config), "make_system", lambda self: nan_at_step_2(tc.systems.tunnel()))
    results = run_experiment(config, tmp_path, progress=None)
    summary = results["methods"]["LQG"]["summary"]
    assert summary["failed_runs"] > 0 and summary["plan_status_counts"]["CONVERGED"] > 0
    assert set(summary["plan_status_counts"]) == {"CONVERGED", "MAX_ITERATIONS", "NUMERICAL_FAILURE", "DEADLINE"}
    cli.write_report(tmp_path)
    table = (tmp_path / "table.md").read_text()
    assert "Failed runs are kept out of the cost statistics" in table and "| numerical failure |" in table
    assert f"| LQG | {summary['runs_in_cost']} of 3 | {summary['failed_runs']} (" in table


# 3. every planner returns a finite, in-bounds input for a bad belief, and the others are unaffected
BAD = {"nan mean": lambda m, c: (m.index_fill(0, torch.tensor([1]), math.nan), c),
       "inf cov": lambda m, c: (m, c.index_fill(0, torch.tensor([1]), math.inf)),
       "not positive definite": lambda m, c: (m, torch.cat([c[:1], torch.tensor([[[1.0, 2.0], [2.0, 1.0]]],
                                                                                 dtype=c.dtype), c[2:]]))}


PLANNERS = {"LQG": LQG, "Oracle": Oracle, "DiscreteCLF": DiscreteCLF,
            "ApproxCLF": lambda s: ApproxCLF(s, ApproxCLFSettings(horizon=2)),
            "OLF": lambda s: OLF(s, ApproxCLFSettings(horizon=2))}


# the Oracle plans on the state alone, its belief has P = 0 by design: a non-PD covariance is not bad for it
@pytest.mark.parametrize("kind, name", [(kind, name) for kind in sorted(BAD) for name in PLANNERS
                                        if not (name == "Oracle" and kind == "not positive definite")])
def test_a_bad_belief_gets_the_fallback_input_and_numerical_failure(kind, name):
    system = tc.systems.tunnel()
    mean = torch.tensor([[1.0, 0.0], [2.0, 0.1], [3.0, -0.1]], dtype=torch.float64)
    cov = system.initial_cov.expand(3, 2, 2).clone()
    planner = PLANNERS[name](system)
    good = planner.plan(tc.Gaussian(mean, cov), 0)
    planner.reset()
    bad = planner.plan(tc.Gaussian(*BAD[kind](mean, cov)), 0)
    assert torch.isfinite(bad.input).all() and (bad.input.abs() <= 0.2).all()
    assert bad.status[1] == int(PlanStatus.NUMERICAL_FAILURE) and torch.equal(bad.input[1], fallback_input(system))
    torch.testing.assert_close(bad.input[[0, 2]], good.input[[0, 2]])
    assert (bad.status[[0, 2]] == good.status[[0, 2]]).all()


def test_a_planner_numerical_failure_on_a_finite_belief_also_gets_the_fallback():
    system = tc.systems.tunnel()
    belief = tc.Gaussian(torch.tensor([[1e300, 0.0], [1.0, 0.0]], dtype=torch.float64), system.initial_cov.expand(2, 2, 2))
    result = DiscreteCLF(system).plan(belief, 0)  # every value is inf at 1e300: its argmin would be a bound
    assert result.status.tolist()[0] == int(PlanStatus.NUMERICAL_FAILURE) and result.input[0].tolist() == [0.0]
    assert result.status.tolist()[1] == int(PlanStatus.CONVERGED)


def test_the_fallback_input_is_the_midpoint_or_zero_projected():
    assert fallback_input(tc.systems.tunnel()).tolist() == [0.0]
    wide = tc.systems.tunnel().replace(input_lower=[0.1], input_upper=[0.5])
    assert fallback_input(wide).tolist() == pytest.approx([0.3])
    half = tc.systems.tunnel().replace(input_lower=[0.1], input_upper=[math.inf])
    assert fallback_input(half).tolist() == [0.1]


# 4. callable noise is checked at every call
def test_an_indefinite_process_noise_is_caught_even_when_the_predicted_covariance_stays_positive():
    base = tc.systems.tunnel()
    system = base.replace(process_noise=lambda mean, k: torch.where(
        (mean[..., 0] > 7)[..., None, None], torch.tensor([[0.3, 0.0], [0.0, -0.0005]], dtype=mean.dtype),
        torch.tensor([[0.3, 0.0], [0.0, 0.001]], dtype=mean.dtype)))
    ukf = tc.UKF(system)
    belief = tc.Gaussian(torch.tensor([[1.0, 0.0], [8.0, 0.0]], dtype=torch.float64), base.initial_cov.expand(2, 2, 2))
    predicted = ukf.predict(belief, torch.zeros(2, 1, dtype=torch.float64), 0)
    assert bool(torch.linalg.cholesky_ex(predicted.cov)[1].eq(0).all())  # still positive definite ...
    assert predicted.valid.tolist() == [True, False]                      # ... but Q itself was not


def test_indefinite_noise_of_the_true_system_ends_the_run_as_failed():
    base = tc.systems.tunnel()
    system = base.replace(measurement_noise=lambda mean, k: torch.where(
        (mean[..., 0] < 4.5)[..., None, None], -0.5, 0.5).to(mean.dtype) * torch.ones(1, 1, dtype=mean.dtype))
    result = simulate(system, LQG(system), 4, 6, seed=0)
    assert bool((result.failure == int(Failure.SYSTEM)).any() | (result.failure == int(Failure.ESTIMATOR)).any())
    assert result.summary()["failed_runs"] == int((result.failure > 0).sum()) > 0


@pytest.mark.parametrize("field", ["measurement_noise", "process_noise"])
def test_a_noise_model_that_turns_negative_at_run_time_marks_the_branch_invalid(field):
    base = tc.systems.tunnel(initial_mean=(1.0, 0.0))
    dim = 1 if field == "measurement_noise" else 2

    def noise(mean, k):  # fine at the construction probe (x = 1), negative beyond x = 3
        sign = torch.where(mean[..., 0] > 3, -1.0, 1.0).to(mean.dtype)
        return 0.5 * sign[..., None, None] * torch.eye(dim, dtype=mean.dtype)
    system = base.replace(**{field: noise})
    ukf = tc.UKF(system)
    belief = tc.Gaussian(torch.tensor([[1.0, 0.0], [5.0, 0.0]], dtype=torch.float64), base.initial_cov.expand(2, 2, 2))
    posterior = ukf.update(ukf.predict(belief, torch.zeros(2, 1, dtype=torch.float64), 0),
                           torch.tensor([[16.0], [12.0]], dtype=torch.float64), 1)
    assert posterior.valid.tolist() == [True, False]


# 5. NaN (and other nonsense) in a config or settings is rejected at construction
@pytest.mark.parametrize("make, message", [
    (lambda: DiscreteCLFSettings(inputs=((math.nan,), (0.1,))), "every value must be a finite number"),
    (lambda: tc.UnscentedSettings(beta=math.nan), "UnscentedSettings.beta"),
    (lambda: tc.UnscentedSettings(kappa=math.nan), "UnscentedSettings.kappa"),
    (lambda: tc.UnscentedSettings(alpha=math.inf), "UnscentedSettings.alpha"),
    (lambda: tc.systems.tunnel().replace(input_lower=[math.inf], input_upper=[math.inf]), "wrong infinity"),
    (lambda: tc.systems.tunnel().replace(input_lower=[-math.inf], input_upper=[-math.inf]), "wrong infinity"),
    (lambda: ApproxCLFSettings(horizon=True), "ApproxCLFSettings.horizon"),
])
def test_nonsense_settings_are_rejected_at_construction(make, message):
    with pytest.raises(ValueError, match=message):
        make()


# 6. float32 far from the origin loses the covariance: flagged, not trusted
def test_float32_precision_loss_with_a_tiny_alpha_is_flagged_even_near_the_origin():
    system = tc.systems.tunnel(dtype=torch.float32)
    tiny = tc.UKF(system, tc.UnscentedSettings(alpha=1e-3, beta=2.0, kappa=0.0))
    belief = tc.Gaussian(system.initial_mean[None], system.initial_cov[None])
    assert not bool(tiny.predict(belief, torch.zeros(1, 1), 0).valid[0])  # float32 gives 0.49 instead of 0.43
    assert bool(tc.UKF(system.to(torch.float64), tiny.settings).predict(belief.to(torch.float64),
                                                                        torch.zeros(1, 1, dtype=torch.float64), 0).valid[0])


def test_float32_precision_loss_far_from_the_origin_is_flagged():
    for dtype, expect_valid in [(torch.float32, False), (torch.float64, True)]:
        system = tc.systems.tunnel(dtype=dtype, initial_mean=(1e7, 0.0))
        ukf = tc.UKF(system)
        belief = tc.Gaussian(system.initial_mean[None], system.initial_cov[None])
        posterior = ukf.update(ukf.predict(belief, torch.zeros(1, 1, dtype=dtype), 0), system.measure(belief.mean, 1), 1)
        assert bool(posterior.valid[0]) == expect_valid
    near = tc.systems.tunnel(dtype=torch.float32)
    ukf = tc.UKF(near)
    belief = tc.Gaussian(near.initial_mean[None], near.initial_cov[None])
    assert bool(ukf.predict(belief, torch.zeros(1, 1), 0).valid[0])


# the bullets: late or unclear crashes
def test_an_unwritable_output_folder_is_found_before_any_simulation(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    calls = []
    with pytest.raises(ConfigError, match=r"--out .*file/out: cannot write there"):
        run_experiment(small(), blocker / "out", progress=lambda label: calls.append(label))
    assert calls == []


@pytest.mark.parametrize("change, message", [
    (dict(initial_mean=torch.tensor([5.0, 0.0], dtype=torch.float32)), r"System.cost: .*float32"),
    (dict(dynamics=lambda x, u, k: torch.stack([x[..., 0], x[..., 1]], -1).int()), r"System.dynamics: .*torch.int32"),
    (dict(dynamics=lambda x, u, k: x.float()), r"System.dynamics: .*torch.float32"),
    (dict(measure=lambda x, k: x[..., :1] > 0), r"System.measure: .*torch.bool"),
    (dict(measure=lambda x, k: x[..., :1].float()), r"System.measure: .*torch.float32"),
    (dict(process_noise=lambda m, k: torch.eye(2).expand(*m.shape[:-1], 2, 2)), r"System.process_noise\(mean, k\): .*float32"),
])
def test_dtype_mismatches_are_rejected_at_construction_naming_the_field(change, message):
    with pytest.raises(ValueError, match=message):
        tc.systems.tunnel().replace(**change)


def write_results(tmp_path, text):
    (tmp_path / "results.json").write_text(text)
    return cli.main(["table", str(tmp_path)])


@pytest.mark.parametrize("text, message", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "expected a JSON object, got list"),
    ('{"schema": 1}', "schema version 1"),
    ('{"schema": 4, "config": {}, "methods": {}, "seeds": [0]}', "missing key 'scenario'"),
    ('{"schema": 4, "config": {"experiment": {"runs": 1, "steps": 1}}, "methods": {"A": {"label": "A"}}, '
     '"seeds": [0], "scenario": {}}', "methods\\['A'\\] misses 'settings'"),
    ("[" * 100000 + "]" * 100000, "nested too deeply"),
])
def test_a_corrupted_or_foreign_results_json_names_the_file_and_the_problem(tmp_path, capsys, text, message):
    assert write_results(tmp_path, text) == 2
    error = capsys.readouterr().err
    assert "results.json" in error and re.search(message, error)


def test_labels_are_escaped_in_markdown(tmp_path):
    text = SMALL.replace('methods = ["LQG", "OLF"]', 'methods = ["a|b"]') + '[planners."a|b"]\ntype = "LQG"\n'
    run_experiment(config_from_dict(tomllib.loads(text), "s.toml"), tmp_path, progress=None)
    cli.write_report(tmp_path)
    assert "| a\\|b |" in (tmp_path / "table.md").read_text()


@pytest.mark.parametrize("text, message", [
    ('[experiment]\nmethods = "LQG"\n', r"\[experiment\] methods: expected a list of strings, got 'LQG'"),
    ("[planners.ApproxCLF]\nhorizon = true\n", r"\[planners.ApproxCLF\] horizon: expected an integer, got True"),
    ("[planners.ApproxCLF]\ngammas = ['a']\n", r"\[planners.ApproxCLF\] gammas: expected a list of finite numbers"),
    ("[planners.DiscreteCLF]\ninputs = [0.1, 0.2]\n", r"\[planners.DiscreteCLF\] inputs: expected a list of lists"),
    ("[planners.DiscreteCLF]\ninputs = [[nan], [0.1]]\n", r"\[planners.DiscreteCLF\] inputs: expected a list of lists"),
    ("[system]\nwall = 'abc'\n", r"\[system\] wall: expected a finite number, got 'abc'"),
    ('[experiment]\ndevice = "tpu"\n', r"\[experiment\] device: 'tpu' is not a torch device"),
    ("[experiment]\nseed = true\n", r"\[experiment\] seed: expected an integer, got True"),
])
def test_config_messages_name_the_key(text, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(tomllib.loads(text), "c.toml")


def test_command_line_values_are_config_errors(tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text(SMALL)
    assert cli.main(["run", str(config), "--seed", str(2**70), "--out", str(tmp_path / "r")]) == 2
    assert "seed must be an integer in [0, 2**63)" in capsys.readouterr().err
    assert cli.main(["run", str(config), "--device", "tpu", "--out", str(tmp_path / "r")]) == 2
    assert "'tpu' is not a torch device" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert cli.main(["run", str(config), "--device", "cuda", "--out", str(tmp_path / "r")]) == 2


def test_a_tree_beyond_memory_is_refused_before_anything_runs_with_the_numbers(tmp_path):
    with pytest.raises(ValueError, match=r"belief tree too large: .* nodes .*horizon 12, 5 branches.* GiB"):
        check_tree_size(12, 5, 50, 2, torch.float64)
    text = SMALL + '[planners.Big]\ntype = "ApproxCLF"\nhorizon = 12\nmeasurement_rule = "gauss-hermite-5"\n'
    config = config_from_dict(tomllib.loads(text.replace('"LQG", "OLF"', '"LQG", "Big"')), "big.toml")
    calls = []
    with pytest.raises(ConfigError, match=r"big.toml: \[planners.Big\] belief tree too large"):
        run_experiment(config, tmp_path, progress=lambda label: calls.append(label))
    assert calls == []  # refused before the first simulation, not after LQG
    assert check_tree_size(3, 3, 50, 2, torch.float64, budget=10**9) < 10**9


def test_seeds_out_of_range_and_resume_of_broken_or_foreign_folders_are_config_errors(tmp_path, capsys):
    config = tmp_path / "c.toml"
    config.write_text(SMALL)
    assert cli.main(["run", str(config), "--seeds", "0", str(2**70), "--out", str(tmp_path / "a")]) == 2
    assert cli.main(["run", str(config), "--seeds", "0", "-3", "--out", str(tmp_path / "a")]) == 2
    assert "seeds must be a non-empty list of distinct integers in [0, 2**63)" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()  # nothing written before the refusal
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "results.json").write_text('{"config": {}}')
    assert cli.main(["run", str(config), "--resume", str(broken)]) == 2
    assert "schema version None" in capsys.readouterr().err
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert cli.main(["run", str(config), "--resume", str(foreign)]) == 2
    assert "not an interrupted torchclf run" in capsys.readouterr().err
    assert cli.main(["run", str(config), "--out", str(config)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err


def test_planner_and_dtype_errors_found_at_build_are_config_errors(tmp_path):
    text = SMALL.replace('"LQG", "OLF"', '"DiscreteCLF"') + "[planners.DiscreteCLF]\ninputs = [[5.0], [0.1]]\n"
    with pytest.raises(ConfigError, match=r"\[planners.DiscreteCLF\] DiscreteCLFSettings.inputs: .* outside the input bounds"):
        run_experiment(config_from_dict(tomllib.loads(text), "s.toml"), tmp_path, progress=None)
    with pytest.raises(ValueError, match="dtype torch.float16 is not supported"):
        tc.systems.tunnel(dtype=torch.float16)


def test_labels_that_would_share_or_escape_a_result_folder(tmp_path):
    text = SMALL.replace('"LQG", "OLF"', '"a|b", "a b"') + '[planners."a|b"]\ntype = "LQG"\n[planners."a b"]\ntype = "LQG"\n'
    with pytest.raises(ConfigError, match="would share the result folder 'a_b'"):
        run_experiment(config_from_dict(tomllib.loads(text), "s.toml"), tmp_path, progress=None)
    text = SMALL.replace('"LQG", "OLF"', '".."') + '[planners.".."]\ntype = "LQG"\n'
    run_experiment(config_from_dict(tomllib.loads(text), "s.toml"), tmp_path / "r", progress=None)
    assert [p.name for p in (tmp_path / "r" / "methods").iterdir()][0].startswith("method-")


def test_carriage_returns_and_failures_are_marked_in_every_table(tmp_path):
    from torchclf.report.tables import table_markdown

    text = SMALL.replace('methods = ["LQG", "OLF"]', 'methods = ["a\\rb"]') + '[planners."a\\rb"]\ntype = "LQG"\n'
    results = run_experiment(config_from_dict(tomllib.loads(text), "s.toml"), tmp_path, progress=None)
    assert "| a b |" in table_markdown(results)


# 11. a time-variant constraint that turns bad at a later step
@pytest.mark.parametrize("bad, message", [
    (lambda k: ([[1.0, 0.0], [-1.0, 0.0]], [12.0, float("nan") if k >= 5 else 12.0]), r"state_constraints\(5\) b"),
    (lambda k: ([[1.0, 0.0, 0.0]] if k >= 3 else [[1.0, 0.0]], [12.0]), r"state_constraints\(3\): A must be \[c, n=2\]"),
    (lambda k: ([[1.0, 0.0], [0.0, 0.0]] if k >= 4 else [[1.0, 0.0], [-1.0, 0.0]], [12.0, 12.0]), r"\(4\): a row of A is zero"),
])
def test_a_time_variant_constraint_that_turns_bad_later_is_refused_before_the_run(bad, message):
    system = tc.systems.tunnel(state_constraints=bad)  # fine at k = 0, where the system checks it
    with pytest.raises(ValueError, match=message):
        simulate(system, LQG(system), runs=2, steps=8, seed=0)
    with pytest.raises(ValueError, match=message):  # also where only the planner's look-ahead reaches it
        simulate(system, OLF(system, ApproxCLFSettings(horizon=4)), runs=2, steps=2, seed=0)
    simulate(system, LQG(system), runs=2, steps=2, seed=0)  # the steps before it are fine


# 12. settings that the chosen planner or filter ignores
@pytest.mark.parametrize("table, message", [
    ("[experiment]\nmethods = [\"Oracle\"]\n[planners.Oracle.chance]\nepsilon = 0.05\n",
     r"\[planners.Oracle\] Oracle: a chance constraint \(epsilon = 0.05\) is not honoured"),
    ("[estimator]\nparticles = 500\n", r"\[estimator\] particles: the filter type 'ukf' does not use it"),
    ("[estimator]\ntype = \"particle\"\nsplit_threshold = 0.1\n",
     r"\[estimator\] split_threshold: the filter type 'particle' does not use it \(its keys: particles"),
    ("[planners.LQG.estimator]\ntype = \"gaussian-sum\"\nseed = 3\n",
     r"\[planners.LQG.estimator\] seed: the filter type 'gaussian-sum' does not use it"),
])
def test_a_setting_the_chosen_planner_or_filter_ignores_is_refused(tmp_path, table, message):
    path = tmp_path / "c.toml"
    path.write_text(table)
    with pytest.raises(ConfigError, match=message):
        config = load_config(path)
        run_experiment(config, tmp_path / "out", progress=None)
    assert not (tmp_path / "out").exists()


# 13. invalid beliefs give NaN, never a confident 0
def test_violation_probability_propagates_an_invalid_belief():
    from torchclf.beliefs.chance import violation_probability
    from torchclf.beliefs.mixture import GaussianMixture

    A, b = torch.tensor([[1.0, 0.0]], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64)
    means = torch.tensor([[[0.0, 0.0], [0.5, 0.0]]], dtype=torch.float64)
    covs = torch.eye(2, dtype=torch.float64).expand(1, 2, 2, 2)
    for log_weights in ([[float("nan"), 0.0]], [[-math.inf, -math.inf]]):
        mixture = GaussianMixture(torch.tensor(log_weights, dtype=torch.float64), means, covs)
        assert torch.isnan(violation_probability(mixture, A, b)).all()
    negative = tc.Gaussian(torch.zeros(1, 2, dtype=torch.float64), -torch.eye(2, dtype=torch.float64)[None])
    assert torch.isnan(violation_probability(negative, A, b)).all()
    # a PSD covariance that rounding leaves a hair below zero along a, and an exactly degenerate one, stay valid
    rounded = tc.Gaussian(torch.zeros(1, 2, dtype=torch.float64),
                          torch.tensor([[[-1e-17, 0.0], [0.0, 1.0]]], dtype=torch.float64))
    assert float(violation_probability(rounded, A, b)) == 0.0
    degenerate = tc.Gaussian(torch.tensor([[2.0, 0.0]], dtype=torch.float64), torch.zeros(1, 2, 2, dtype=torch.float64))
    assert float(violation_probability(degenerate, A, b)) == 1.0
    one_zero_weight = GaussianMixture(torch.tensor([[-math.inf, 0.0]], dtype=torch.float64), means, covs)
    single = tc.Gaussian(means[:, 1], covs[:, 1])
    assert float(violation_probability(one_zero_weight, A, b)) == pytest.approx(float(violation_probability(single, A, b)),
                                                                               rel=1e-14)
