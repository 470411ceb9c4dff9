"""Scenario files: keys map onto the settings dataclasses; bad keys and values name the file and key."""


import dataclasses

import pytest

import torchclf as tc
from torchclf import Expected, FirstDepths, SigmaPoints
from torchclf.runs.config import ConfigError, config_from_dict, load_config, parse_rule, rule_name
from torchclf import GradientDescent
from torchclf.planners import ApproxCLFSettings

from helpers import CONFIGS


@pytest.mark.parametrize("name", ["tunnel.toml", "tunnel_quick.toml", "branching.toml"])
def test_shipped_configs_load(name):
    config = load_config(CONFIGS / name)
    assert config.experiment.runs >= 1 and config.experiment.methods
    assert config.make_system().name == "tunnel"


def test_paper_config_is_the_papers_setup():
    config = load_config(CONFIGS / "tunnel.toml")
    assert (config.experiment.runs, config.experiment.steps) == (50, 50)
    kind, settings = config.planner_spec("DiscreteCLF")
    assert settings.horizon == 3 and [u[0] for u in settings.inputs] == [-0.2, -0.1, 0.0, 0.1, 0.2]
    kind, settings = config.planner_spec("ApproxCLF")
    assert isinstance(settings, ApproxCLFSettings) and settings.measurement_rule == tc.Expected()


@pytest.mark.parametrize("row", ["ApproxCLF", "OLF", "ApproxCLF-GM"])
def test_paper_config_newton_rows_differ_from_the_gradient_rows_only_in_the_optimizer(row):
    config = load_config(CONFIGS / "tunnel.toml")
    (kind, paper), (kind_newton, newton) = config.planner_spec(row), config.planner_spec(f"{row}-newton")
    assert kind == kind_newton and isinstance(paper.optimizer, GradientDescent)
    assert newton.optimizer == ApproxCLFSettings().optimizer  # the default, projected Newton
    assert dataclasses.replace(newton, optimizer=paper.optimizer) == paper
    assert config.filter_of(f"{row}-newton") == config.filter_of(row)
    assert config.estimator_of(f"{row}-newton") == config.estimator_of(row)
    assert f"{row}-newton" not in config.experiment.methods  # --paper runs the paper's rows only


def test_keys_map_onto_settings_and_overrides_apply(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[experiment]\nruns = 3\nmethods = ["Fast"]\n[planners.Fast]\ntype = "ApproxCLF"\n'
                    'horizon = 2\nmeasurement_rule = "gauss-hermite-3"\ngammas = [0.0, 1.0]\n'
                    '[system]\nname = "tunnel"\nmeasurement_noise = 1.0\n')
    config = load_config(path, overrides={"steps": 7, "seed": 5})
    assert (config.experiment.runs, config.experiment.steps, config.experiment.seed) == (3, 7, 5)
    kind, settings = config.planner_spec("Fast")
    assert kind == "ApproxCLF" and settings.gammas == (0.0, 1.0) and settings.measurement_rule == tc.GaussHermite(3)
    assert config.make_system().measurement_noise.item() == 1.0


@pytest.mark.parametrize("text, message", [
    ("[experiment]\nrunz = 3\n", r"s.toml: \[experiment\]: unknown key 'runz'"),
    ("[experiment]\nruns = 0\n", r"s.toml: \[experiment\] runs: runs must be an integer >= 1"),
    ("[experiment]\ndtype = 'float16'\n", r"\[experiment\] dtype"),
    ("[planners.ApproxCLF]\nhorizn = 3\n", r"\[planners.ApproxCLF\]: unknown key 'horizn'"),
    ("[planners.ApproxCLF]\nhorizon = -1\n", r"\[planners.ApproxCLF\] horizon"),
    ("[planners.ApproxCLF]\nmeasurement_rule = 'magic'\n", r"\[planners.ApproxCLF\] measurement_rule: unknown measurement rule"),
    ("[planners.X]\ntype = 'iLQR'\n", r"\[planners.X\] type: unknown planner 'iLQR'"),
    ("[experiment]\nmethods = ['Nope']\n", r"unknown method 'Nope'"),
    ("[sistem]\nname = 'tunnel'\n", r"unknown table \[sistem\]"),
    ("[system]\nname = 'cartpole'\n", r"\[system\] name: unknown system 'cartpole'"),
    ("[system]\nwal = 3\n", r"\[system\]: unknown key 'wal'"),
    ("[system]\ncrash_limit = 20.0\n", r"\[system\] tunnel: crash_limit"),
    ("[branching]\nhorizon = 4\n", r"\[branching\] is gone: .*torchclf sweep configs/sweeps/branching.toml"),
    ("[experiment\n", r"not valid TOML"),
])
def test_bad_config_names_file_and_key(tmp_path, text, message):
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(path).make_system()


def test_missing_file_and_rule_names_round_trip(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.toml")
    for text in ("expected", "sigma-points", "gauss-hermite-4", "none", "hypotheses-2", "sigma-points-1"):
        assert rule_name(parse_rule(text)) == text
    assert parse_rule("sigma-points-1") == FirstDepths(SigmaPoints(), 1, Expected())
    with pytest.raises(ValueError, match="spells only"):
        rule_name(FirstDepths(SigmaPoints(kappa=1.0), 1, Expected()))
    with pytest.raises(ValueError, match="unknown measurement rule 'sigma-points-x'"):
        parse_rule("sigma-points-x")


def test_config_record_is_json_ready():
    import json
    config = config_from_dict({"planners": {"ApproxCLF": {"measurement_rule": "gauss-hermite-2"}}}, "x.toml")
    record = json.loads(json.dumps(config.to_dict()))
    assert record["planners"]["ApproxCLF"]["measurement_rule"] == "gauss-hermite-2"


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_builds_all_its_planners_and_filters(path):
    from torchclf.runs.experiment import methods_of

    config = load_config(path)
    system = config.make_system()
    methods = methods_of(config)
    assert methods
    for method in methods:
        planner = method.build(system.model)
        method.build_estimator(system.model)
        planner.check_size(config.experiment.runs)
