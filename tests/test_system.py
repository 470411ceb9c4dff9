"""System and cost validation, and the closed-form vs sigma-point expected cost."""

import math

import numpy as np
import pytest
import torch

import torchclf as tc


def make(**changes):
    base = dict(dynamics=lambda x, u, k: x + torch.cat([u, u], -1), measure=lambda x, k: x[..., :1],
                process_noise=np.eye(2) * 0.1, measurement_noise=0.5, input_lower=[-1.0], input_upper=[1.0],
                cost=tc.QuadraticCost(np.eye(2), 1.0), initial_mean=[0.0, 0.0], initial_cov=np.eye(2))
    base.update(changes)
    return tc.System(**base)


def test_valid_system_has_dimensions_and_float64():
    system = make()
    assert (system.state_dim, system.input_dim, system.measurement_dim) == (2, 1, 1)
    assert system.dtype == torch.float64 and system.measurement_noise.shape == (1, 1)
    assert system.clip_input(torch.tensor([3.0], dtype=torch.float64)).item() == 1.0


@pytest.mark.parametrize("changes, message", [
    (dict(process_noise=np.eye(3)), r"process_noise: expected shape \(2, 2\)"),
    (dict(process_noise=np.array([[1.0, 0.5], [0.0, 1.0]])), "process_noise: .*not symmetric"),
    (dict(process_noise=np.array([[1.0, 2.0], [2.0, 1.0]])), "process_noise: matrix is not positive definite"),
    (dict(measurement_noise=-1.0), "measurement_noise: matrix is not positive definite"),
    (dict(measurement_noise=float("nan")), "measurement_noise: contains NaN"),
    (dict(initial_cov=np.diag([1.0, 0.0])), "initial_cov: matrix is not positive definite"),
    (dict(initial_mean=[0.0, float("nan")]), "initial_mean: contains NaN"),
    (dict(initial_mean=[[0.0, 0.0]]), r"initial_mean: expected shape \[n\]"),
    (dict(input_lower=[2.0]), "input_lower > System.input_upper"),
    (dict(input_upper=[1.0, 2.0]), r"input_upper: expected shape \(1,\)"),
    (dict(input_lower=[float("nan")]), "input_lower: contains NaN"),
    (dict(dynamics=lambda x, u, k: x[..., :1]), r"dynamics: f\(x, u, k\) must return shape \(2,\)"),
    (dict(dynamics=lambda x, u, k: x.reshape(-1)[:2] + u.reshape(-1)[:1]), r"dynamics \(batched\)"),
    (dict(measure=lambda x, k: x[..., 0]), r"measure: h\(x, k\) must return shape \[p\]"),
    (dict(dynamics=lambda x, u, k: x * float("nan")), "dynamics at the initial mean: contains NaN"),
    (dict(cost=tc.QuadraticCost(np.eye(3), 1.0)), "state_weight: is .* but the system has 2 states"),
    (dict(cost="quadratic"), "System.cost: expected a torchclf.Cost"),
    (dict(process_noise=lambda mean, k: torch.eye(3, dtype=mean.dtype)), r"process_noise\(mean \[3, n\], k\)"),
    (dict(is_safe=lambda x: x[..., 0]), "is_safe: expected bool"),
])
def test_bad_input_names_the_problem(changes, message):
    with pytest.raises(ValueError, match=message):
        make(**changes)


@pytest.mark.parametrize("kwargs, message", [
    (dict(state_weight=-np.eye(2), input_weight=1.0), "state_weight: matrix is not positive semidefinite"),
    (dict(state_weight=np.ones(2), input_weight=1.0), r"state_weight: expected shape \[n, n\]"),
    (dict(state_weight=np.eye(2), input_weight=1.0, target=[0.0]), r"target: expected shape \(2,\)"),
    (dict(state_weight=np.eye(2), input_weight=1.0, terminal_weight=np.eye(3)), "terminal_weight"),
    (dict(state_weight=np.eye(2), input_weight=float("nan")), "input_weight: contains NaN"),
])
def test_bad_cost_names_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message):
        tc.QuadraticCost(**kwargs)


class IntegratedQuadratic(tc.Cost):
    """The same cost through the general interface only: its expectation uses sigma points."""

    def __init__(self, exact):
        self.exact = exact

    def stage(self, x, u, k):
        return self.exact.stage(x, u, k)

    def terminal(self, x):
        return self.exact.terminal(x)


def test_closed_form_expected_cost_equals_sigma_point_integration(rng):
    exact = tc.QuadraticCost(np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 0.5]]), np.diag([1.0, 0.2]),
                             terminal_weight=np.diag([3.0, 1.0, 1.0]), target=[1.0, -1.0, 0.5])
    base = dict(dynamics=lambda x, u, k: x, measure=lambda x, k: x[..., :1], process_noise=np.eye(3),
                measurement_noise=1.0, input_lower=[-1.0, -1.0], input_upper=[1.0, 1.0],
                initial_mean=[0.0, 0.0, 0.0], initial_cov=np.eye(3))
    closed, integrated = (tc.UKF(tc.System(cost=c, **base)) for c in (exact, IntegratedQuadratic(exact)))
    A = torch.as_tensor(rng.normal(size=(4, 3, 3)))
    belief = tc.Gaussian(torch.as_tensor(rng.normal(size=(4, 3))), A @ A.mT + 0.1 * torch.eye(3, dtype=torch.float64))
    u = torch.as_tensor(rng.normal(size=(4, 2)))
    torch.testing.assert_close(closed.expected_stage_cost(belief, u, 0), integrated.expected_stage_cost(belief, u, 0),
                               rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(closed.expected_terminal_cost(belief), integrated.expected_terminal_cost(belief),
                               rtol=1e-12, atol=1e-12)
    # and the closed form is the textbook (m-t)'Q(m-t) + tr(QP) + u'Ru
    d = belief.mean[0] - exact.target
    by_hand = d @ exact.state_weight @ d + torch.trace(exact.state_weight @ belief.cov[0]) + u[0] @ exact.input_weight @ u[0]
    assert math.isclose(closed.expected_stage_cost(belief, u, 0)[0].item(), by_hand.item(), rel_tol=1e-13)


def test_system_to_float32_converts_everything():
    system = tc.systems.tunnel().to(torch.float32)
    assert system.dtype == torch.float32 and system.process_noise.dtype == torch.float32
    assert system.cost.state_weight.dtype == torch.float32 and system.input_upper.dtype == torch.float32


def test_gaussian_checks():
    with pytest.raises(ValueError, match="do not match"):
        tc.Gaussian(torch.zeros(3), torch.eye(2))
    with pytest.raises(ValueError, match="cov: matrix is not positive definite"):
        tc.Gaussian(torch.zeros(2), -torch.eye(2)).check()
    with pytest.raises(ValueError, match="mean: contains NaN"):
        tc.Gaussian(torch.tensor([0.0, float("nan")]), torch.eye(2)).check()
    belief = tc.Gaussian(torch.zeros(4, 2), torch.eye(2))
    assert belief.cov.shape == (4, 2, 2) and belief.valid.shape == (4,)
