"""UnscentedSettings: the presets against hand-computed sigma points, and the [estimator] tables."""

import math

import pytest
import torch

import torchclf as tc
from torchclf.runs.config import ConfigError, config_from_dict, load_config, tomllib
from torchclf.runs.experiment import methods_of
from helpers import CONFIGS


def linear_system(n):
    return tc.System(dynamics=lambda x, u, k: x + u.sum(-1, keepdim=True) * 0, measure=lambda x, k: x[..., :1],
                     process_noise=torch.eye(n), measurement_noise=1.0, input_lower=[-1.0], input_upper=[1.0],
                     cost=tc.QuadraticCost(torch.eye(n), 1.0), initial_mean=torch.zeros(n, dtype=torch.float64),
                     initial_cov=torch.eye(n))


@pytest.mark.parametrize("n", [2, 3])
def test_isas_points_are_at_sqrt_n_plus_half_sigma_with_equal_weights(n):
    """Nonlinear Estimation Toolbox, GaussianSamplingUKF with sample scaling 0.5: 2n+1 points at 0 and
    +-sqrt(n + 0.5) times the lower Cholesky columns, every weight 1/(2n+1)."""
    settings = tc.UnscentedSettings.isas()
    wm, wc, spread = settings.parameters(n)
    assert spread == pytest.approx(math.sqrt(n + 0.5), abs=1e-15)
    assert wm == pytest.approx([1 / (2 * n + 1)] * (2 * n + 1), abs=1e-15)
    assert wc == pytest.approx([1 / (2 * n + 1)] * (2 * n + 1), abs=1e-15)

    factor = torch.tensor([[2.0, 0.0, 0.0], [0.5, 1.0, 0.0], [-0.3, 0.2, 0.7]], dtype=torch.float64)[:n, :n]
    mean = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)[:n]
    belief = tc.Gaussian(mean, factor @ factor.T)
    sigmas, _, ok = tc.UKF(linear_system(n), settings).points(belief)
    by_hand = [mean.tolist()]
    by_hand += [(mean + math.sqrt(n + 0.5) * factor[:, i]).tolist() for i in range(n)]
    by_hand += [(mean - math.sqrt(n + 0.5) * factor[:, i]).tolist() for i in range(n)]
    assert bool(ok) and torch.allclose(sigmas, torch.tensor(by_hand, dtype=torch.float64), atol=1e-12)


def test_presets_and_validation():
    assert tc.UnscentedSettings.julier().parameters(2)[2] == pytest.approx(math.sqrt(3.0))
    assert tc.UnscentedSettings.merwe() == tc.UnscentedSettings()
    assert tc.UnscentedSettings.preset("isas") == tc.UnscentedSettings(1.0, 0.0, 0.5)
    with pytest.raises(ValueError, match="unknown unscented preset 'isa'"):
        tc.UnscentedSettings.preset("isa")
    for bad in [dict(alpha=0.0), dict(alpha=float("inf")), dict(beta=float("nan")), dict(kappa=float("nan"))]:
        with pytest.raises(ValueError, match="UnscentedSettings"):
            tc.UnscentedSettings(**bad)
    with pytest.raises(ValueError, match="UKF: settings must be an UnscentedSettings"):
        tc.UKF(linear_system(2), 0.5)


BASE = '[experiment]\nmethods = ["LQG", "ApproxCLF", "Wide"]\n[system]\nname = "tunnel"\n'


def test_estimator_table_sets_every_method_and_a_planner_table_overrides_it():
    text = BASE + ('[estimator]\npreset = "isas"\n[planners.ApproxCLF]\nhorizon = 2\n'
                   '[planners.Wide]\ntype = "ApproxCLF"\n[planners.Wide.estimator]\nalpha = 1.0\nbeta = 0.0\nkappa = "3-n"\n')
    config = config_from_dict(tomllib.loads(text), "e.toml")
    assert config.estimator == tc.UnscentedSettings.isas()
    assert config.estimator_of("LQG") == config.estimator_of("ApproxCLF") == tc.UnscentedSettings.isas()
    assert config.estimator_of("Wide") == tc.UnscentedSettings.julier()
    methods = {m.label: m for m in methods_of(config)}
    assert methods["Wide"].estimator == tc.UnscentedSettings.julier()
    planner = methods["ApproxCLF"].build(config.make_system())
    assert planner.ukf.settings == tc.UnscentedSettings.isas()
    assert config.to_dict()["estimator"] == {"alpha": 1.0, "beta": 0.0, "kappa": 0.5}
    assert config.to_dict()["planners"]["Wide"]["estimator"]["kappa"] is None


def test_a_partial_override_keeps_the_other_keys_of_the_file_estimator():
    text = BASE.replace('"Wide"', '"ApproxCLF"').replace(', "ApproxCLF"]', "]") + (
        '[estimator]\npreset = "isas"\n[planners.ApproxCLF.estimator]\nkappa = 2.0\n')
    config = config_from_dict(tomllib.loads(text), "e.toml")
    assert config.estimator_of("ApproxCLF") == tc.UnscentedSettings(1.0, 0.0, 2.0)
    assert config_from_dict(tomllib.loads(BASE.replace(', "Wide"', "")), "e.toml").estimator == tc.UnscentedSettings()


@pytest.mark.parametrize("table, message", [
    ("[estimator]\nalpha = 0.0\n", r"e.toml: \[estimator\] alpha: UnscentedSettings.alpha: must be > 0"),
    ("[estimator]\nalpah = 1.0\n", r"e.toml: \[estimator\]: unknown key 'alpah' \(allowed: alpha, beta, kappa, .*preset"),
    ("[estimator]\ntype = \"kalman\"\n", r"e.toml: \[estimator\] type: expected one of \('ukf', 'gaussian-sum'"),
    ("[estimator]\ntype = \"gaussian-sum\"\nmax_components = 0\n",
     r"\[estimator\] max_components: GaussianSumSettings.max_components"),
    ("[estimator]\nmax_components = 3\n", r"\[estimator\] max_components: the filter type 'ukf' does not use it"),
    ("[estimator]\npreset = \"best\"\n", r"e.toml: \[estimator\] preset: unknown unscented preset 'best'"),
    ("[estimator]\nbeta = \"two\"\n", r"e.toml: \[estimator\] beta: expected a finite number, got 'two'"),
    ("[planners.LQG.estimator]\nkappa = nan\n", r"\[planners.LQG.estimator\] kappa"),
    ("estimator = 3\n", r"\[estimator\]: expected a table"),
    ("[estimator_sweep]\npresets = [\"isas\"]\n", r"\[estimator_sweep\] is gone.*configs/sweeps/ut.toml"),
])
def test_estimator_errors_name_file_table_and_key(table, message):
    text = BASE.replace(', "ApproxCLF", "Wide"', "")
    with pytest.raises(ConfigError, match=message):
        config_from_dict(tomllib.loads(table + text if table.startswith("estimator =") else text + table), "e.toml")


@pytest.mark.parametrize("name", ["tunnel.toml", "tunnel_quick.toml", "branching.toml",
                                  "tunnel_beliefs.toml"])
def test_tunnel_configs_use_the_paper_groups_ukf(name):
    assert load_config(CONFIGS / name).estimator == tc.UnscentedSettings.isas()
