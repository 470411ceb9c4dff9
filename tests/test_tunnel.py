"""The paper's tunnel walker: constants, model equations and safety."""

import math

import torch

import torchclf as tc


def test_constants_are_the_papers():
    system = tc.systems.tunnel()
    torch.testing.assert_close(system.process_noise, torch.diag(torch.tensor([0.3, 0.001], dtype=torch.float64)))
    assert system.measurement_noise.item() == 0.5
    assert system.initial_mean.tolist() == [5.0, 0.0]
    torch.testing.assert_close(system.initial_cov, torch.diag(torch.tensor([0.1, 0.03], dtype=torch.float64)))
    assert system.input_lower.tolist() == [-0.2] and system.input_upper.tolist() == [0.2]
    torch.testing.assert_close(system.cost.state_weight, torch.diag(torch.tensor([0.1, 1.0], dtype=torch.float64)))
    assert system.cost.input_weight.item() == 1.0


def test_model_equations():
    system = tc.systems.tunnel()
    x = torch.tensor([[3.0, 0.1], [-4.0, -0.05]], dtype=torch.float64)
    u = torch.tensor([[0.2], [-0.1]], dtype=torch.float64)
    nxt = system.dynamics(x, u, 0)
    assert math.isclose(nxt[0, 0].item(), 3.0 + math.sin(0.3)) and math.isclose(nxt[1, 1].item(), -0.15)
    assert system.measure(x, 0)[:, 0].tolist() == [14.0, 13.0]
    assert system.safe(torch.tensor([[11.9, 0.0], [-12.1, 0.0], [12.0, 1.0]], dtype=torch.float64), 0).tolist() == [True, False, True]


def test_overrides():
    system = tc.systems.tunnel(wall=20.0, input_bound=0.3, measurement_noise=1.0)
    assert system.measure(torch.zeros(2, dtype=torch.float64), 0).item() == 20.0
    assert system.input_upper.item() == 0.3 and system.measurement_noise.item() == 1.0
