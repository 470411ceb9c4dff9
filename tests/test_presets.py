"""The one-line presets build the same planner and filter as the scenario files the evidence was measured with."""

import dataclasses

import pytest
import torch

import torchclf as tc
from torchclf.runs.config import load_config
from torchclf.runs.experiment import methods_of

from helpers import CONFIGS


def _study_method(label):
    config = load_config(CONFIGS / "confirmatory.toml")
    config = dataclasses.replace(config, experiment=dataclasses.replace(config.experiment, methods=[label]))
    return config.make_system().model, methods_of(config)[0]


@pytest.mark.parametrize("label, horizon", [("ApproxCLF-GM", None), ("ApproxCLF-GM N=15", 15)])
def test_mixture_dual_is_the_studys_method_bit_for_bit(label, horizon):
    model, method = _study_method(label)
    setup = tc.mixture_dual(model) if horizon is None else tc.mixture_dual(model, horizon=horizon)
    reference = method.build(model)
    assert setup.planner.settings == reference.settings and setup.planner.components == reference.components == 2
    assert setup.planner.ukf.settings == reference.ukf.settings == tc.UnscentedSettings.isas()
    assert setup.estimator.gaussian_sum == method.filter
    assert setup.planner.name == label
    ours = tc.simulate(model, setup.planner, runs=2, steps=3, seed=7, estimator=setup.estimator)
    theirs = tc.simulate(model, reference, runs=2, steps=3, seed=7, estimator=method.build_estimator(model))
    assert torch.equal(ours.inputs, theirs.inputs) and torch.equal(ours.means, theirs.means)
    assert torch.equal(ours.true_states, theirs.true_states)


def test_mixture_dual_refuses_bad_input():
    system = tc.systems.tunnel()
    with pytest.raises(ValueError, match="expected a tc.System"):
        tc.mixture_dual("tunnel")
    with pytest.raises(ValueError, match="unscented must be UnscentedSettings"):
        tc.mixture_dual(system, unscented="isas")
    with pytest.raises(ValueError, match="horizon"):
        tc.mixture_dual(system, horizon=0)


def test_mixture_dual_plans_on_the_scenarios_planning_model():
    system = tc.systems.tunnel()
    wrong_noise = tc.systems.tunnel(measurement_noise=2.0)  # a deliberately wrong model of the sensor
    studied = system.replace(scenario=dataclasses.replace(system.scenario, planning_model=wrong_noise))
    setup = tc.mixture_dual(studied)
    assert setup.planner.system is wrong_noise and setup.estimator.system is wrong_noise
    tc.Controller(studied, *setup)  # the controller accepts a planner and filter of the planning model
