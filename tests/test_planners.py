"""Planners against closed-form LQR/LQG and brute force."""

import numpy as np
import pytest
import scipy.linalg
import torch

import torchclf as tc
from torchclf.planners import (LQG, OLF, ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings,
                               LQGSettings, PlanStatus)
from torchclf.planners.approx_clf.candidates import successive_lqg
from torchclf.planners.approx_clf.homotopy import linearize_along, nominal_rollout
from torchclf.planners.linearize import riccati_gains

from brute_force import q_values
from helpers import A, B, H, Q, QN, R, beliefs, linear_system  # noqa: F401
from torchclf import GradientDescent, NewtonCG, ProjectedNewton

def test_lqg_gain_equals_dare():
    system = linear_system()
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    planner = LQG(system)
    gain, _, ok = planner.gain(torch.tensor([[1.0, -0.5], [3.0, 2.0]], dtype=torch.float64), 0)
    assert ok.all()
    assert np.abs(gain.numpy() - K).max() <= 1e-8
    result = planner.plan(beliefs(system, [[1.0, -0.5], [3.0, 2.0]]), 0)
    expected_u = -np.array([[1.0, -0.5], [3.0, 2.0]]) @ K.T
    assert np.abs(result.input.numpy() - expected_u).max() <= 1e-8
    assert (result.status == PlanStatus.CONVERGED).all()


def test_finite_horizon_riccati_matches_a_numpy_recursion():
    P, gains = QN, []
    for _ in range(4):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
        gains.append(K)
    At, Bt = torch.as_tensor(A).expand(1, 4, 2, 2), torch.as_tensor(B).expand(1, 4, 2, 1)
    torch_gains, _ = riccati_gains(At, Bt, torch.as_tensor(Q), torch.as_tensor(R), torch.as_tensor(QN))
    assert np.abs(torch_gains[0].numpy() - np.stack(gains[::-1])).max() <= 1e-12


@pytest.mark.parametrize("rule", [tc.Expected(), tc.GaussHermite(3)])
def test_approx_clf_returns_the_lqg_input_on_a_linear_gaussian_system(rule):
    system = linear_system()
    horizon = 4
    settings = ApproxCLFSettings(horizon=horizon, measurement_rule=rule, continuation_steps=0, candidates=1, optimizer=ProjectedNewton(tolerance=1e-10, fallback=NewtonCG(tolerance=1e-10)))
    belief = beliefs(system, [[1.0, -0.5], [-2.0, 1.0]])
    approx = ApproxCLF(system, settings).plan(belief, 0)
    lqg = LQG(system, LQGSettings(horizon=horizon)).plan(belief, 0)
    assert np.abs(approx.input.numpy() - lqg.input.numpy()).max() <= 1e-5


def tunnel_plan_pieces(means, horizon):
    system = tc.systems.tunnel()
    belief = beliefs(system, means)
    zeros = torch.zeros(belief.batch_shape[0], horizon, 1, dtype=torch.float64)
    return system, belief, successive_lqg(system, belief.mean, zeros, 0, 2)


def test_final_cost_is_never_above_the_initial_solution():
    means = [[5.0, 0.0], [1.0, 0.1], [0.3, -0.05], [-4.0, 0.2], [0.0, 0.0]]
    for rule in (tc.Expected(), tc.GaussHermite(3)):
        settings = ApproxCLFSettings(horizon=4, measurement_rule=rule, candidates=1)
        system, belief, lqg = tunnel_plan_pieces(means, 4)
        result = ApproxCLF(system, settings).plan(belief, 0)
        controls = lqg if rule.branches(1) == 1 else torch.cat([lqg[:, d:d + 1].expand(-1, 3**d, -1) for d in range(4)], 1)
        start = tc.expand_tree(tc.UKF(system), rule, belief, 4, controls=controls).expected_cost
        assert (result.expected_cost <= start + 1e-12).all()


def test_linearize_along_equals_the_step_by_step_jacobians():
    """One autograd graph over the horizon gives what linearizing each step alone gives, bit for bit, on a
    time-varying model (the step index reaches f and h), and the closed form on a linear system."""
    from torchclf.planners.linearize import linearize_dynamics, linearize_measurement
    tunnel = tc.systems.tunnel()
    varying = tunnel.replace(dynamics=lambda x, u, k: tunnel.dynamics(x, (1.0 + 0.1 * k) * u, k) + 0.01 * k * x,
                             measure=lambda x, k: tunnel.measure(x, k) * (1.0 + 0.05 * k))
    g = torch.Generator().manual_seed(1)
    mean = varying.initial_mean + torch.randn(6, 2, generator=g, dtype=torch.float64)
    controls = torch.randn(6, 5, 1, generator=g, dtype=torch.float64)
    states = nominal_rollout(varying, mean, controls, 3)
    terms = linearize_along(varying, states, controls, 3)
    assert set(terms) == {"x", "u", "f0", "A", "B", "h0", "H"}
    for d in range(5):
        f0, A_d, B_d = linearize_dynamics(varying, states[:, d], controls[:, d], 3 + d)
        h0, H_d = linearize_measurement(varying, states[:, d + 1], 4 + d)
        for name, value in zip(("f0", "A", "B", "h0", "H"), (f0, A_d, B_d, h0, H_d)):
            assert torch.equal(terms[name][:, d], value), (name, d)
    assert not any(value.requires_grad for value in terms.values())
    assert set(linearize_along(varying, states, controls, 3, measurement=False)) == {"x", "u", "f0", "A", "B"}
    linear = linear_system()
    terms = linearize_along(linear, nominal_rollout(linear, mean, controls, 0), controls, 0)
    for name, exact in (("A", A), ("B", B), ("H", H)):
        assert np.abs(terms[name].numpy() - np.asarray(exact)).max() <= 1e-14, name


def test_gamma_zero_reproduces_the_linearized_problems_lq_solution():
    """At gamma = 0 the model is the affine linearization along the LQG nominal: a convex QP, solved here directly."""
    horizon = 4
    system, belief, lqg = tunnel_plan_pieces([[0.8, 0.02]], horizon)
    terms = linearize_along(system, nominal_rollout(system, belief.mean, lqg, 0), lqg, 0)
    # x_{d+1} = c_d + A_d x_d + B_d u_d with c_d = f0_d - A_d xn_d - B_d un_d; stack x = F u + g.
    n, m = 2, 1
    As, Bs = terms["A"][0].numpy(), terms["B"][0].numpy()
    c = (terms["f0"][0] - (terms["A"][0] @ terms["x"][0, :-1, :, None])[..., 0]
         - (terms["B"][0] @ terms["u"][0, :, :, None])[..., 0]).numpy()
    F, g = np.zeros((horizon * n, horizon * m)), np.zeros(horizon * n)
    x_g = belief.mean[0].numpy()
    Phi = [np.zeros((n, horizon * m))]
    for d in range(horizon):
        next_Phi = As[d] @ Phi[-1]
        next_Phi[:, d * m:(d + 1) * m] += Bs[d]
        x_g = As[d] @ x_g + c[d]
        Phi.append(next_Phi)
        F[d * n:(d + 1) * n], g[d * n:(d + 1) * n] = next_Phi, x_g
    Qs, Rs = system.cost.state_weight.numpy(), system.cost.input_weight.numpy()
    Qbar = scipy.linalg.block_diag(*([Qs] * (horizon - 1) + [system.cost.terminal_weight.numpy()]))
    Rbar = scipy.linalg.block_diag(*([Rs] * horizon))
    u_star = np.linalg.solve(F.T @ Qbar @ F + Rbar, -F.T @ Qbar @ g)
    assert np.all(np.abs(u_star) < 0.2)  # unconstrained optimum inside the bounds
    settings = ApproxCLFSettings(horizon=horizon, gammas=(0.0,), candidates=1, optimizer=ProjectedNewton(tolerance=1e-12, fallback=NewtonCG(tolerance=1e-12)))
    result = ApproxCLF(system, settings).plan(belief, 0)
    assert abs(result.input[0, 0].item() - u_star[0]) <= 1e-5


def test_multi_start_escapes_the_symmetric_centre():
    system = tc.systems.tunnel()
    belief = beliefs(system, [[1.0, 0.0]], scale=30.0)  # uncertain, slightly off-centre
    single = ApproxCLF(system, ApproxCLFSettings(horizon=5, candidates=1, optimizer=GradientDescent())).plan(belief, 0)
    multi = ApproxCLF(system, ApproxCLFSettings(horizon=5, optimizer=GradientDescent())).plan(belief, 0)
    assert multi.expected_cost.item() < single.expected_cost.item()


def test_warm_start_is_the_shifted_solution_and_reset_clears_it():
    system = tc.systems.tunnel()
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=4, continuation_steps=1))
    assert planner.warm_start is None
    planner.plan(beliefs(system, [[5.0, 0.0], [2.0, 0.1]]), 0)
    assert planner.warm_start.shape == (2, 4, 1)
    torch.testing.assert_close(planner.warm_start[:, -1], planner.warm_start[:, -2])
    planner.reset()
    assert planner.warm_start is None


def test_olf_anticipates_no_measurement():
    system = tc.systems.tunnel()
    planner = OLF(system, ApproxCLFSettings(horizon=4))
    assert isinstance(planner.settings.measurement_rule, tc.NoMeasurement) and planner.name == "OLF"
    result = planner.plan(beliefs(system, [[1.0, 0.0]], scale=30.0), 0)
    clf = ApproxCLF(system, ApproxCLFSettings(horizon=4)).plan(beliefs(system, [[1.0, 0.0]], scale=30.0), 0)
    assert result.expected_cost.item() > clf.expected_cost.item()  # it cannot book any information gain


def test_discrete_clf_equals_brute_force():
    system = tc.systems.tunnel()
    ukf, rule = tc.UKF(system), tc.GaussHermite(3)
    settings = DiscreteCLFSettings(horizon=2, measurement_rule=rule)
    belief = beliefs(system, [[5.0, 0.0], [0.5, 0.1], [-2.0, -0.1]])
    result = DiscreteCLF(system, settings).plan(belief, 0)
    inputs = [torch.tensor([u], dtype=torch.float64) for u in (-0.2, -0.1, 0.0, 0.1, 0.2)]

    root_q = q_values(ukf, rule, inputs, belief, 0, 2)
    torch.testing.assert_close(result.expected_cost, root_q.amin(-1), rtol=0, atol=1e-12)
    torch.testing.assert_close(result.input[:, 0], torch.stack(inputs)[root_q.argmin(-1), 0])


@pytest.mark.parametrize("make", [lambda s: LQG(s), lambda s: DiscreteCLF(s),
                                  lambda s: ApproxCLF(s, ApproxCLFSettings(horizon=3)),
                                  lambda s: OLF(s, ApproxCLFSettings(horizon=3))])
def test_inputs_stay_within_bounds_and_records_have_shapes(make, rng):
    system = tc.systems.tunnel()
    belief = beliefs(system, rng.normal(0, 6, size=(6, 2)) * [1.0, 0.1], scale=5.0)
    result = make(system).plan(belief, 3)
    assert result.input.shape == (6, 1)
    assert (result.input >= -0.2).all() and (result.input <= 0.2).all()
    assert result.status.shape == result.iterations.shape == result.expected_cost.shape == (6,)
    info = result.info(0)
    assert isinstance(info.status, PlanStatus) and info.iterations >= 0


def test_numerical_failure_is_reported_per_element():
    system = tc.systems.tunnel()
    cov = torch.stack([system.initial_cov, torch.tensor([[1.0, 3.0], [3.0, 1.0]], dtype=torch.float64)])
    belief = tc.Gaussian(torch.tensor([[2.0, 0.0], [2.0, 0.0]], dtype=torch.float64), cov)
    result = ApproxCLF(system, ApproxCLFSettings(horizon=3)).plan(belief, 0)
    assert result.status.tolist()[1] == PlanStatus.NUMERICAL_FAILURE and result.status.tolist()[0] != PlanStatus.NUMERICAL_FAILURE
    assert torch.isfinite(result.input).all()


@pytest.mark.parametrize("kwargs, message", [
    (dict(horizon=0), "horizon"), (dict(candidates=9), "candidates"), (dict(policy="bush"), "policy"),
    (dict(aggregation="median"), "aggregation"), (dict(gammas=(1.0, 0.0)), "gammas"),
    (dict(optimizer="gradient"), "optimizer"), (dict(measurement_rule="expected"), "measurement_rule"),
    (dict(chance=0.05), "chance"),
])
def test_approx_clf_settings_are_validated(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ApproxCLFSettings(**kwargs)


def test_other_settings_are_validated():
    with pytest.raises(ValueError, match="LQGSettings.horizon"):
        LQGSettings(horizon=0)
    with pytest.raises(ValueError, match="outside the input bounds"):
        DiscreteCLF(tc.systems.tunnel(), DiscreteCLFSettings(inputs=((0.5,),)))
    with pytest.raises(ValueError, match="batch shape"):
        LQG(tc.systems.tunnel()).plan(tc.Gaussian(torch.zeros(2, dtype=torch.float64), torch.eye(2, dtype=torch.float64)), 0)
