"""Chance constraints: violation probabilities (scipy, Monte Carlo, gradcheck), the constrained planners
(closed form on a linear-Gaussian system, brute force for DiscreteCLF), constraints on the system, records."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch
from scipy.stats import norm

import torchclf as tc
from torchclf.beliefs.chance import PRUNE_COST, ChancePenalty, violation_log_probability, violation_probability
from torchclf.runs.config import ConfigError, config_from_dict, tomllib
from torchclf.planners import LQG, ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings, LQGSettings
from torchclf.sim.closed_loop import SimulationResult, simulate

import brute_force
from torchclf import ChanceConstraint, GradientDescent, NewtonCG, ProjectedNewton

F64 = dict(dtype=torch.float64)


def gaussian(mean, cov):
    return tc.Gaussian(torch.tensor(mean, **F64), torch.tensor(cov, **F64))


def integrator(lower_limit: float = 2.0, x0: float = 3.0) -> tc.System:
    """x+ = x + u + w, y = x + v, cost x^2 + 0.1 u^2, state constraint x >= lower_limit (-x <= -lower_limit)."""
    return tc.System(dynamics=lambda x, u, k: x + u, measure=lambda x, k: x, process_noise=[[0.1]],
                     measurement_noise=[[0.1]], input_lower=[-10.0], input_upper=[10.0],
                     cost=tc.QuadraticCost([[1.0]], [[0.1]], **F64), initial_mean=torch.tensor([x0], **F64),
                     initial_cov=[[0.5]], state_constraints=([[-1.0]], [-lower_limit]))


# ------------------------------------------------------------------ probabilities
@pytest.mark.parametrize("sigmas", [-9.0, -8.0, -3.0, -0.5, 0.0, 0.7, 2.5, 8.5, 12.0])
def test_the_tail_probability_matches_scipy_far_into_the_tails(sigmas):
    # a'x <= b with a = (1, 2), x ~ N(m, P); the margin b - a'm is `-sigmas` standard deviations of a'x
    P = torch.tensor([[2.0, 0.3], [0.3, 0.5]], **F64)
    a = torch.tensor([1.0, 2.0], **F64)
    std = float((a @ P @ a).sqrt())
    m = torch.tensor([0.5, -0.25], **F64)
    b = float(a @ m) - sigmas * std
    p = violation_probability(tc.Gaussian(m[None], P[None]), a[None], torch.tensor([b], **F64))[0]
    expected = norm.sf((b - float(a @ m)) / std)
    assert float(p) == pytest.approx(expected, rel=1e-12, abs=0.0)
    log_p = violation_log_probability(tc.Gaussian(m[None], P[None]), a[None], torch.tensor([b], **F64))[0]
    assert float(log_p) == pytest.approx(norm.logsf((b - float(a @ m)) / std), rel=1e-12)


def test_several_half_spaces_under_the_union_and_the_max_bound():
    belief = gaussian([[1.0, 0.0]], [[[4.0, 0.0], [0.0, 1.0]]])
    A = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], **F64)
    b = torch.tensor([3.0, 2.0], **F64)
    upper, lower = norm.sf((3.0 - 1.0) / 2.0), norm.cdf((-2.0 - 1.0) / 2.0)
    assert float(violation_probability(belief, A, b, "union")[0]) == pytest.approx(upper + lower, rel=1e-12)
    assert float(violation_probability(belief, A, b, "max")[0]) == pytest.approx(max(upper, lower), rel=1e-12)
    overlapping = torch.tensor([[1.0, 0.0], [0.0, 1.0]], **F64)  # both almost surely violated: Boole's bound caps at 1
    assert float(violation_probability(belief, overlapping, torch.tensor([-9.0, -9.0], **F64), "union")[0]) == 1.0
    with pytest.raises(ValueError, match="violation bound"):
        violation_probability(belief, A, b, "mean")


def test_the_mixture_probability_matches_monte_carlo():
    mixture = tc.GaussianMixture(torch.log(torch.tensor([[0.3, 0.7]], **F64)),
                                 torch.tensor([[[4.0, 0.0], [-4.0, 0.5]]], **F64),
                                 torch.tensor([[[[9.0, 1.0], [1.0, 1.0]], [[4.0, 0.0], [0.0, 2.0]]]], **F64))
    A = torch.tensor([[1.0, 0.5], [-1.0, 0.0]], **F64)
    b = torch.tensor([8.0, 7.0], **F64)
    generator = torch.Generator().manual_seed(0)
    samples = 400_000
    pick = torch.rand(samples, generator=generator, **F64) < 0.3
    z = torch.randn(samples, 2, generator=generator, **F64)
    factors = torch.linalg.cholesky(mixture.covs[0])
    x = torch.where(pick[:, None], mixture.means[0, 0] + z @ factors[0].mT, mixture.means[0, 1] + z @ factors[1].mT)
    for bound in ("union", "max"):
        per_halfspace = (x @ A.mT > b).double().mean(0)
        estimate = per_halfspace.sum() if bound == "union" else per_halfspace.max()
        exact = violation_probability(mixture, A, b, bound)[0]
        se = math.sqrt(float(exact) * (1 - float(exact)) / samples) * 2
        assert abs(float(exact) - float(estimate)) <= 4 * se, bound
    # one half-space: the weighted sum of the components' probabilities, exactly
    assert float(violation_probability(mixture, A[:1], b[:1])[0]) == pytest.approx(
        0.3 * float(violation_probability(tc.Gaussian(mixture.means[:, 0], mixture.covs[:, 0]), A[:1], b[:1])[0])
        + 0.7 * float(violation_probability(tc.Gaussian(mixture.means[:, 1], mixture.covs[:, 1]), A[:1], b[:1])[0]),
        rel=1e-12)


@pytest.mark.parametrize("variance", [0.0, 1e-300, 1e-200])
def test_a_zero_variance_belief_violates_only_outside_and_keeps_finite_gradients(variance):
    mean = torch.tensor([[1.0, 0.0], [3.0, 0.0], [2.0, 0.0]], **F64, requires_grad=True)
    cov = (variance * torch.eye(2, **F64)).expand(3, 2, 2).clone().requires_grad_(True)
    p = violation_probability(tc.Gaussian(mean, cov), torch.tensor([[1.0, 0.0]], **F64), torch.tensor([2.0], **F64))
    assert p.tolist() == [0.0, 1.0, 0.0]  # inside, outside, on the boundary (a variance this small counts as none)
    p.sum().backward()
    assert torch.isfinite(mean.grad).all() and torch.isfinite(cov.grad).all()


def test_the_probability_gradients_match_finite_differences():
    A = torch.tensor([[1.0, 0.5], [-1.0, 0.2]], **F64)
    b = torch.tensor([1.5, 2.0], **F64)
    mean = torch.tensor([[0.3, -0.2], [1.0, 0.4]], **F64, requires_grad=True)
    root = torch.tensor([[[0.8, 0.0], [0.2, 0.5]], [[1.2, 0.0], [-0.3, 0.4]]], **F64, requires_grad=True)

    def probability(mean, root, bound):
        cov = root @ root.mT + 0.1 * torch.eye(2, **F64)
        return violation_probability(tc.Gaussian(mean, cov), A, b, bound)

    for bound in ("union", "max"):
        assert torch.autograd.gradcheck(lambda m, r: probability(m, r, bound), (mean, root))
    weights = torch.tensor([[0.2, 0.8]], **F64, requires_grad=True)

    def mixture(log_w, means):
        return violation_probability(tc.GaussianMixture(log_w, means, torch.eye(2, **F64).expand(1, 2, 2, 2)), A, b)

    assert torch.autograd.gradcheck(mixture, (weights.log().detach().requires_grad_(), mean[None].detach().requires_grad_()))


# ------------------------------------------------------------------ the system's constraints
def test_state_constraints_are_validated_and_drive_the_safety_check():
    system = integrator()
    assert system.is_safe is None and system.has_safety_check
    x = torch.tensor([[2.5], [1.5], [2.0]], **F64)
    assert system.safe(x, 0).tolist() == [True, False, True]
    assert system.violates(x, 0).tolist() == [False, True, False]
    varying = system.replace(state_constraints=lambda k: ([[-1.0]], [-2.0 - k]))
    assert varying.safe(x, 1).tolist() == [False, False, False] and varying.safe(x, 0).tolist() == [True, False, True]
    for bad, message in [(([[1.0, 0.0]], [1.0]), r"A must be \[c, n=1\]"), (([[1.0]], [1.0, 2.0]), "b: expected shape"),
                         (([[float("nan")]], [1.0]), "contains NaN"), (([[0.0]], [1.0]), "a row of A is zero"),
                         ("x <= 1", "expected \\(A \\[c, n\\], b \\[c\\]\\)"),
                         (lambda k: ([[1.0, 1.0]], [1.0]), r"state_constraints\(0\): A must be"),
                         ({"A": [[1.0]]}, "exactly the keys A and b")]:
        with pytest.raises(ValueError, match=message):
            system.replace(state_constraints=bad)
    explicit = system.replace(is_safe=lambda x: x[..., 0] < 100.0)  # an explicit is_safe wins over the constraints
    assert explicit.safe(x, 0).all() and explicit.violates(x, 0).tolist() == [False, True, False]


def test_the_tunnel_declares_its_crash_limit_as_two_half_spaces():
    system = tc.systems.tunnel()
    A, b = system.state_constraints.at(0)
    assert A.tolist() == [[1.0, 0.0], [-1.0, 0.0]] and b.tolist() == [12.0, 12.0] and system.is_safe is None
    urdf = tc.systems.tunnel(robot="urdf")
    assert urdf.is_safe is not None and urdf.state_constraints.at(0)[1].tolist() == [12.0, 12.0]
    narrow = tc.systems.tunnel(state_constraints={"A": [[1.0, 0.0]], "b": [5.0]})  # the planners' set only:
    x = torch.tensor([[6.0, 0.0], [-14.0, 0.0]], **F64)                           # the crash stays |x| > 12
    assert narrow.safe(x, 0).tolist() == [True, False] and narrow.violates(x, 0).tolist() == [True, False]
    assert tc.systems.unknown_gain(state_constraints=([[1.0, 0.0]], [1.0])).safe(x, 0).tolist() == [True, False]


def test_violations_are_recorded_apart_from_the_stops_when_is_safe_is_its_own():
    system = integrator(lower_limit=2.5, x0=3.0).replace(is_safe=lambda x: x[..., 0] > -100.0)  # never stops
    result = simulate(system, LQG(system), 20, 6, seed=0)
    assert (result.stop_step == -1).all()
    assert not torch.isnan(result.violations).any()
    per_run = result.violations.sum(-1)
    assert (per_run > 1).any()  # runs that violate at several steps, which stops could never show
    truth = (result.true_states[..., 0] < 2.5).double()
    assert torch.equal(result.violations, truth)
    assert result.summary()["runs_with_violation"] == int((per_run > 0).sum())


def test_simulations_record_realized_violations_beside_the_stops():
    system = integrator(lower_limit=2.5, x0=3.0)
    result = simulate(system, LQG(system), 20, 6, seed=0)
    v = result.violations
    assert v.shape == (20, 7)
    stopped = result.stop_step >= 0
    assert stopped.any()
    for run in range(20):  # a violation is the stop step's state, then NaN; no violation before it
        k = int(result.stop_step[run])
        if k >= 0:
            assert v[run, k] == 1.0 and torch.isnan(v[run, k + 1:]).all() and (v[run, :k] == 0).all()
        else:
            assert (v[run] == 0).all()
    summary = result.summary()
    assert summary["runs_with_violation"] == int(stopped.sum())
    assert summary["violation_rate_max"] == max(r for r in summary["violation_rate_per_step"] if r == r)
    again = SimulationResult.from_dict(result.to_dict())
    assert torch.equal(again.violations.nan_to_num(-1), v.nan_to_num(-1))
    pooled = SimulationResult.concatenate([result, result])
    assert pooled.violations.shape == (40, 7)


def test_the_planned_violation_takes_the_largest_over_reachable_nodes_per_component():
    """A hand-built tree of one root: depth 0 has two nodes, the second unreachable (path weight 0); depth 1 one node.
    Component 2 is an unused slot (weight 0) at depth 0 and used at depth 1."""
    from types import SimpleNamespace
    from torchclf.models.system import StateConstraints
    # x >= 2 at time 1 (depth 0 from step 0), x >= 2.5 at time 2: the limit of each depth's own time
    varying = StateConstraints.build(lambda k: ([[-1.0]], [-2.0 - 0.5 * (k >= 2)]), 1, torch.float64)
    penalty = ChancePenalty(varying, 0.05, 1.0)
    def mixture(weights, means):  # [1, nodes, 1] beliefs of 2 components, variance 1
        w, m = torch.tensor(weights, **F64), torch.tensor(means, **F64)
        return tc.GaussianMixture(w.log()[None, :, None], m[None, :, None, :, None],
                                  torch.ones(*m.shape, 1, 1, **F64)[None, :, None])
    depth0 = mixture([[1.0, 0.0], [0.5, 0.5]], [[2.5, 0.0], [-5.0, -5.0]])  # the unreachable node violates surely
    depth1 = mixture([[0.7, 0.3]], [[3.0, 1.0]])
    tree = SimpleNamespace(penalized=[depth0, depth1], path_weights=[torch.tensor([1.0, 0.0], **F64),
                                                                     torch.tensor([1.0], **F64)])
    expected = torch.tensor([[max(norm.cdf(2.0 - 2.5), norm.cdf(2.5 - 3.0)), norm.cdf(2.5 - 1.0)]], **F64)
    assert torch.allclose(penalty.planned_violation(tree, 0), expected, rtol=1e-12)
    with pytest.raises(ValueError, match="one control per node"):
        two_controls = tc.GaussianMixture(*(torch.cat([t, t], 2) for t in (depth1.log_weights, depth1.means, depth1.covs)))
        penalty.planned_violation(SimpleNamespace(penalized=[two_controls], path_weights=[torch.ones(1, **F64)]), 0)
    tree.penalized = [depth0]
    tree.path_weights = tree.path_weights[:1]
    only = penalty.planned_violation(tree, 0)
    assert only[0, 0] == pytest.approx(norm.cdf(-0.5), rel=1e-12) and torch.isnan(only[0, 1])  # unused everywhere
    gaussian_tree = SimpleNamespace(penalized=[tc.Gaussian(torch.tensor([[[2.5]]], **F64), torch.ones(1, 1, 1, 1, **F64))],
                                    path_weights=[torch.ones(1, **F64)])
    assert penalty.planned_violation(gaussian_tree, 0).shape == (1, 1)


def test_simulations_record_what_each_plan_predicted_it_risks():
    system = integrator(lower_limit=2.0, x0=3.0)
    settings = ApproxCLFSettings(horizon=3, candidates=1, continuation_steps=0,
                                 optimizer=ProjectedNewton(iterations=20, fallback=None),
                                 chance=ChanceConstraint(0.05, iterations=3))
    result = simulate(system, ApproxCLF(system, settings), 4, 5, seed=0)
    planned = result.planned_violations
    ran = (result.statuses >= 0)[..., None]  # NaN exactly after a stop
    assert planned.shape == (4, 5, 1) and torch.equal(torch.isfinite(planned), ran) and not ran.all()
    assert (planned[ran] <= 0.1).all()
    planner = ApproxCLF(system, settings)  # the first step's plans, again, from the initial belief
    first = planner.plan(tc.Gaussian(system.initial_mean.expand(4, 1), system.initial_cov.expand(4, 1, 1)), 0)
    assert torch.allclose(planned[ran[:, 0, 0], 0], first.violation[ran[:, 0, 0]], rtol=1e-12)
    again = SimulationResult.from_dict(result.to_dict())
    assert torch.equal(again.planned_violations.nan_to_num(-1), planned.nan_to_num(-1))
    assert SimulationResult.concatenate([result, again]).planned_violations.shape == (8, 5, 1)
    unconstrained = simulate(system, ApproxCLF(system, replace(settings, chance=None)), 2, 5, seed=0)
    assert unconstrained.planned_violations is None and unconstrained.to_dict()["planned_violations"] is None
    assert SimulationResult.concatenate([result, unconstrained]).planned_violations is None
    broken = tc.Gaussian(torch.tensor([[3.0], [float("nan")]], **F64), torch.tensor([[[0.5]], [[0.5]]], **F64))
    guarded = planner.plan(broken, 0)  # planned on a stand-in: nothing is reported for it
    assert torch.isfinite(guarded.violation[0]).all() and torch.isnan(guarded.violation[1]).all()


# ------------------------------------------------------------------ the kernel's stage penalty
def test_the_tree_adds_the_penalty_with_each_nodes_path_probability():
    system = tc.systems.tunnel()
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    root = gaussian([[10.5, 0.1], [-11.0, 0.0]], [[[2.0, 0.1], [0.1, 0.03]]] * 2)  # near the walls
    penalty = ChancePenalty(system.state_constraints, 1e-3, 10.0)
    controls = torch.full((2, 1 + 3 + 9, 1), 0.1, **F64)
    plain = tc.expand_tree(ukf, tc.GaussHermite(3), root, 3, controls=controls)
    penalized = tc.expand_tree(ukf, tc.GaussHermite(3), root, 3, controls=controls, stage_penalty=penalty)
    added = sum((w * p.squeeze(-1)).sum(-1) for w, p in zip(plain.path_weights[:-1], penalized.penalties))
    assert torch.allclose(penalized.expected_cost - plain.expected_cost, added, rtol=1e-12, atol=1e-14)
    assert all(p.shape == (2, 3 ** d, 1) for d, p in enumerate(penalized.penalties)) and float(added.min()) > 0
    assert len(plain.predicted) == 3 and plain.penalties is None


# ------------------------------------------------------------------ ApproxCLF
def test_the_constrained_optimum_keeps_the_violation_probability_at_epsilon_when_active():
    system, epsilon = integrator(lower_limit=2.0), 0.05
    belief = gaussian([[3.0]], [[[0.5]]])
    settings = ApproxCLFSettings(horizon=1, candidates=1, continuation_steps=0, optimizer=ProjectedNewton(iterations=20, tolerance=1e-12, fallback=None), chance=ChanceConstraint(epsilon=epsilon, method="augmented-lagrangian", weight=1e3, iterations=40))
    planner = ApproxCLF(system, settings)
    u = planner.plan(belief, 0).input
    # closed form: x1 ~ N(3 + u, 0.5 + 0.1); P(x1 < 2) = epsilon  <=>  3 + u = 2 + z_{1-eps} sqrt(0.6)
    expected = 2.0 + norm.isf(epsilon) * math.sqrt(0.6) - 3.0
    probability = planner.violation_probabilities(belief, u[:, None], 0)[0]
    assert abs(float(probability) - epsilon) <= 1e-6
    assert float(u) == pytest.approx(expected, abs=1e-5)
    # the unconstrained optimum would take x far below 2
    free = ApproxCLF(system, ApproxCLFSettings(horizon=1, candidates=1, continuation_steps=0, optimizer=ProjectedNewton(tolerance=1e-12, fallback=None))).plan(belief, 0).input
    assert float(free) < expected - 0.5


@pytest.mark.slow
def test_newton_and_the_lagrangian_on_a_batch_of_candidates_keep_every_node_and_match_single_plans():
    system, epsilon = integrator(lower_limit=2.0), 0.05
    beliefs = gaussian([[3.0], [4.0]], [[[0.5]], [[0.3]]])
    settings = ApproxCLFSettings(horizon=3, candidates=3, continuation_steps=0, optimizer=ProjectedNewton(iterations=20, tolerance=1e-12, fallback=None), chance=ChanceConstraint(epsilon=epsilon, iterations=40))
    batched = ApproxCLF(system, settings)
    result = batched.plan(beliefs, 0)
    for b in range(2):  # the rows, their multipliers and the stencil copies line up: a batch plans as its parts
        alone = ApproxCLF(system, settings).plan(beliefs[b:b + 1], 0)
        assert torch.allclose(alone.input, result.input[b:b + 1], atol=1e-8)
        applied = alone.input[:, None].expand(1, 3, 1)  # the first depth's probability depends on u_0 alone
        first = batched.violation_probabilities(beliefs[b:b + 1], applied, 0)[0]
        assert float(first) <= epsilon + 1e-6


@pytest.mark.parametrize("method", ["penalty", "augmented-lagrangian", "log-penalty"])
def test_an_inactive_constraint_changes_nothing(method):
    system = integrator(lower_limit=-5.0)
    belief = gaussian([[3.0]], [[[0.5]]])
    common = dict(horizon=3, candidates=2, continuation_steps=1,
                  optimizer=ProjectedNewton(tolerance=1e-10, fallback=NewtonCG(tolerance=1e-10)))
    free = ApproxCLF(system, ApproxCLFSettings(**common)).plan(belief, 0)
    constrained = ApproxCLF(system, ApproxCLFSettings(**common, chance=ChanceConstraint(epsilon=0.01, method=method))
                            ).plan(belief, 0)
    assert torch.allclose(constrained.input, free.input, atol=1e-9)
    assert torch.allclose(constrained.expected_cost, free.expected_cost, rtol=1e-12)


@pytest.mark.slow
def test_the_penalty_method_lowers_the_violation_and_the_gradient_optimizer_agrees():
    system, epsilon = integrator(lower_limit=2.0), 0.05
    belief = gaussian([[3.0]], [[[0.5]]])
    common = dict(horizon=2, candidates=1, continuation_steps=0)
    free = ApproxCLF(system, ApproxCLFSettings(**common, optimizer=ProjectedNewton(tolerance=1e-10, fallback=None)))
    penalty = ApproxCLF(system, ApproxCLFSettings(**common, optimizer=GradientDescent(iterations=200, tolerance=1e-10),
                                                  chance=ChanceConstraint(epsilon, method="penalty")))
    lagrangian = ApproxCLF(system, ApproxCLFSettings(**common, optimizer=ProjectedNewton(
        iterations=20, tolerance=1e-10, fallback=None), chance=ChanceConstraint(epsilon, iterations=40)))
    gradient = ApproxCLF(system, ApproxCLFSettings(**common, optimizer=GradientDescent(iterations=60, tolerance=1e-10),
                                                   chance=ChanceConstraint(epsilon, iterations=40)))
    first_step = lambda planner, u: float(planner.violation_probabilities(belief, u[:, None].expand(1, 2, 1), 0)[0])  # noqa: E731
    assert first_step(penalty, free.plan(belief, 0).input) > 0.3
    inputs = {name: planner.plan(belief, 0).input for name, planner in
              [("penalty", penalty), ("newton", lagrangian), ("gradient", gradient)]}
    assert epsilon < first_step(penalty, inputs["penalty"]) < 0.1  # a penalty leaves some violation (rho = 1e3)
    for name in ("newton", "gradient"):
        assert abs(first_step(lagrangian, inputs[name]) - epsilon) <= 1e-6, name
    assert float((inputs["newton"] - inputs["gradient"]).abs()) <= 1e-6


def test_chance_settings_are_validated():
    for changes, message in [(dict(epsilon=0.0), "ChanceConstraint.epsilon: must be in"),
                             (dict(epsilon=1.5), "ChanceConstraint.epsilon: must be in"),
                             (dict(epsilon=0.1, weight=0.0), "ChanceConstraint.weight"),
                             (dict(epsilon=0.1, method="barrier"), "ChanceConstraint.method"),
                             (dict(epsilon=0.1, bound="mean"), "ChanceConstraint.bound"),
                             (dict(epsilon=0.1, iterations=-1), "ChanceConstraint.iterations")]:
        with pytest.raises(ValueError, match=message):
            ChanceConstraint(**changes)
    with pytest.raises(ValueError, match=r"ApproxCLFSettings.chance.method: expected one of \('augmented-lagrangian'"):
        ApproxCLFSettings(chance=ChanceConstraint(0.1, method="prune"))
    with pytest.raises(ValueError, match=r"LQGSettings.chance.method: expected one of \('back-off',\)"):
        LQGSettings(chance=ChanceConstraint(0.1, method="penalty"))
    # the planner's default method is filled in, so the records name it
    assert ApproxCLFSettings(chance=ChanceConstraint(0.1)).chance.method == "augmented-lagrangian"
    assert DiscreteCLFSettings(chance=ChanceConstraint(0.1)).chance.method == "prune"
    assert LQGSettings(chance=ChanceConstraint(0.1)).chance.method == "back-off"
    # a field the method does not read is refused in Python too, and the records keep only what it reads
    with pytest.raises(ValueError, match=r"LQGSettings.chance.weight: method 'back-off' does not read it"):
        LQGSettings(chance=ChanceConstraint(0.1, weight=5.0))
    with pytest.raises(ValueError, match=r"DiscreteCLFSettings.chance.iterations: method 'prune' does not read it"):
        DiscreteCLFSettings(chance=ChanceConstraint(0.1, iterations=7))
    from torchclf.runs.config import settings_record
    assert settings_record(LQGSettings(chance=ChanceConstraint(0.1)))["chance"] == {"epsilon": 0.1, "method": "back-off"}
    assert set(settings_record(ApproxCLFSettings(chance=ChanceConstraint(0.1)))["chance"]) == {
        "epsilon", "method", "weight", "bound", "iterations", "prediction", "hypothesis_floor"}
    plain = tc.System(dynamics=lambda x, u, k: x + u, measure=lambda x, k: x, process_noise=[[0.1]],
                      measurement_noise=[[0.1]], input_lower=[-1.0], input_upper=[1.0],
                      cost=tc.QuadraticCost([[1.0]], [[0.1]], **F64), initial_mean=torch.tensor([1.0], **F64),
                      initial_cov=[[0.5]])
    for build in (lambda: ApproxCLF(plain, ApproxCLFSettings(chance=ChanceConstraint(epsilon=0.1))),
                  lambda: DiscreteCLF(plain, DiscreteCLFSettings(inputs=((0.0,),), chance=ChanceConstraint(epsilon=0.1))),
                  lambda: LQG(plain, LQGSettings(chance=ChanceConstraint(epsilon=0.1)))):
        with pytest.raises(ValueError, match="needs a system with state_constraints"):
            build()
    with pytest.raises(ValueError, match=r"DiscreteCLFSettings.chance.method: expected one of \('prune', 'penalty', 'log-penalty'\)"):
        DiscreteCLFSettings(chance=ChanceConstraint(epsilon=0.1, method="augmented-lagrangian"))


# ------------------------------------------------------------------ DiscreteCLF
def independent_penalty(belief, method, epsilon=0.02, weight=50.0, limit=12.0):
    """The tunnel's |x| <= 12 penalty from scipy's normal tail, element by element (not chance.py)."""
    mean, var = belief.mean[..., 0].detach().numpy(), belief.cov[..., 0, 0].detach().numpy()
    std = var ** 0.5
    p = norm.sf((limit - mean) / std) + norm.cdf((-limit - mean) / std)
    g = p - epsilon
    if method == "log-penalty":  # on log P(safe), the two walls' probabilities of holding multiplied
        g = math.log1p(-epsilon) - (norm.logcdf((limit - mean) / std) + norm.logcdf((mean + limit) / std))
    value = (g > 0) * PRUNE_COST if method == "prune" else 0.5 * weight * (g.clip(min=0.0) ** 2)
    return torch.as_tensor(value, **F64)


@pytest.mark.parametrize("method", ["prune", "penalty", "log-penalty"])
def test_discrete_clf_with_constraints_matches_brute_force(method):
    system = tc.systems.tunnel()
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    settings = DiscreteCLFSettings(horizon=2, measurement_rule=tc.GaussHermite(2), chance=ChanceConstraint(
        epsilon=0.02, method=method, **({"weight": 50.0} if method != "prune" else {})))
    planner = DiscreteCLF(system, settings, ukf)
    belief = gaussian([[9.5, 0.15], [-10.0, -0.1], [0.5, 0.0]], [[[1.5, 0.05], [0.05, 0.03]]] * 3)
    result = planner.plan(belief, 0)
    q = brute_force.q_values(ukf, tc.GaussHermite(2), planner.inputs, belief, 0, 2,
                             penalty=lambda predicted, d, k: independent_penalty(predicted, method))
    assert torch.allclose(result.expected_cost, q.amin(-1), rtol=1e-10)
    assert torch.equal(result.input, planner.inputs[q.argmin(-1)])
    unconstrained = DiscreteCLF(system, DiscreteCLFSettings(horizon=2, measurement_rule=tc.GaussHermite(2)), ukf)
    free_q = brute_force.q_values(ukf, tc.GaussHermite(2), planner.inputs, belief, 0, 2)
    assert torch.allclose(unconstrained.plan(belief, 0).expected_cost, free_q.amin(-1), rtol=1e-10)
    assert (q >= free_q - 1e-12).all() and (q > free_q).any()  # the constraint binds somewhere near the walls
    if method == "prune":
        assert float(q.max()) >= PRUNE_COST


# ------------------------------------------------------------------ LQG
def test_lqg_tightening_backs_the_predicted_mean_off_the_constraint():
    system, epsilon = integrator(lower_limit=2.0), 0.05
    belief = gaussian([[3.0], [9.0]], [[[0.5]], [[0.5]]])
    plain = LQG(system).plan(belief, 0).input
    tight = LQG(system, LQGSettings(chance=ChanceConstraint(epsilon=epsilon))).plan(belief, 0).input
    predicted = gaussian((belief.mean + tight).tolist(), [[[0.6]], [[0.6]]])  # x+ ~ N(x + u, 0.5 + 0.1)
    p = violation_probability(predicted, torch.tensor([[-1.0]], **F64), torch.tensor([-2.0], **F64))
    assert torch.allclose(p, torch.full_like(p, epsilon), rtol=1e-12)  # LQG's step toward 0 would cross x = 2
    assert (tight > plain).all()
    corridor = integrator(lower_limit=2.0).replace(state_constraints=([[-1.0], [1.0]], [-2.0, 6.0]))  # 2 <= x <= 6
    for start in (3.0, 5.5):
        u = LQG(corridor, LQGSettings(chance=ChanceConstraint(epsilon=epsilon))).plan(gaussian([[start]], [[[0.5]]]), 0).input
        margin = norm.isf(epsilon) * math.sqrt(0.6)
        assert 2.0 + margin - 1e-9 <= start + float(u) <= 6.0 - margin + 1e-9  # both walls, backed off
    narrow = corridor.replace(state_constraints=([[-1.0], [1.0]], [-2.0, 2.5]))  # no common input: finite, in bounds
    u = LQG(narrow, LQGSettings(chance=ChanceConstraint(epsilon=epsilon))).plan(gaussian([[3.0]], [[[0.5]]]), 0).input
    assert torch.isfinite(u).all() and float(u.abs()) <= 10.0
    loose = integrator(lower_limit=-20.0)  # far away: the tightened input is LQG's
    assert torch.equal(LQG(loose, LQGSettings(chance=ChanceConstraint(epsilon=epsilon))).plan(belief, 0).input, LQG(loose).plan(belief, 0).input)


# ------------------------------------------------------------------ scenario files
def test_scenario_files_take_state_constraints_and_chance_epsilon():
    text = """
[experiment]
methods = ["Safe"]
[system]
name = "tunnel"
state_constraints = { A = [[1.0, 0.0], [-1.0, 0.0]], b = [10.0, 10.0] }
[planners.Safe]
type = "ApproxCLF"
horizon = 3
[planners.Safe.chance]
epsilon = 0.05
method = "penalty"
"""
    config = config_from_dict(tomllib.loads(text), "c.toml")
    assert config.make_system().state_constraints.at(0)[1].tolist() == [10.0, 10.0]
    assert config.planners["Safe"][1].chance == ChanceConstraint(0.05, method="penalty")
    with pytest.raises(ConfigError, match=r"c.toml: \[system\] System.state_constraints"):
        config_from_dict(tomllib.loads(text.replace("b = [10.0, 10.0]", "b = [10.0]")), "c.toml").make_system()
    with pytest.raises(ConfigError, match=r"\[planners.Safe.chance\] epsilon: ChanceConstraint.epsilon: must be in"):
        config_from_dict(tomllib.loads(text.replace("epsilon = 0.05", "epsilon = 2.0")), "c.toml")
    with pytest.raises(ConfigError, match=r"\[planners.Safe\] chance: ApproxCLFSettings.chance.iterations: method 'penalty' "
                                          r"does not read it"):
        config_from_dict(tomllib.loads(text + "iterations = 5\n"), "c.toml")
    with pytest.raises(ConfigError, match=r"\[planners.Safe\]: chance_epsilon moved into the chance table"):
        config_from_dict(tomllib.loads(text.replace("[planners.Safe.chance]\nepsilon", "chance_epsilon")), "c.toml")


@pytest.mark.parametrize("violation", [0.999, 1 - 1e-12, "z = 30"])
def test_the_log_penalty_keeps_pulling_where_the_violation_is_deep(violation):
    """x ~ N(m, 0.5) against x >= 2: where P(violation) -> 1 the quadratic penalty's pull on m fades with the
    normal density; the log penalty's grows like the margin z (d/dz -log Phi(-z) -> z)."""
    system, epsilon = integrator(lower_limit=2.0), 0.05
    z = 30.0 if violation == "z = 30" else norm.isf(1 - violation)  # P(x < 2) = Phi(z): m = 2 - z sqrt(0.5)
    violation = norm.cdf(z)
    pulls = {}
    for method in ("penalty", "log-penalty"):
        mean = torch.tensor([[2.0 - z * math.sqrt(0.5)]], **F64, requires_grad=True)
        belief = tc.Gaussian(mean, torch.tensor([[[0.5]]], **F64))
        penalty = ChancePenalty(system.state_constraints, epsilon, 1e3, method)
        assert float(penalty.probability(belief, 1).detach()) == pytest.approx(violation, rel=1e-9)
        penalty(belief, 0, 1).sum().backward()
        pulls[method] = -float(mean.grad)  # the penalty falls as the mean moves back inside
    assert pulls["log-penalty"] > 0
    # -log P(safe) = -log Phi(-z): its slope in m is rho g phi(z) / (Phi(-z) sqrt(0.5)), with g = -log Phi(-z)
    # + log(1 - epsilon); the quadratic's is rho (P - epsilon) phi(z) / sqrt(0.5)
    g = -norm.logcdf(-z) + math.log1p(-epsilon)
    assert pulls["log-penalty"] == pytest.approx(1e3 * g * math.exp(norm.logpdf(z) - norm.logcdf(-z)) / math.sqrt(0.5),
                                                 rel=1e-6)
    assert pulls["log-penalty"] > 1e3 * pulls["penalty"]


def test_the_log_penalty_is_the_quadratic_penalty_near_the_threshold():
    system, epsilon = integrator(lower_limit=2.0), 0.05
    z = norm.isf(epsilon + 1e-4)  # P(violation) just above epsilon
    belief = gaussian([[2.0 + z * math.sqrt(0.5)]], [[[0.5]]])
    quadratic = float(ChancePenalty(system.state_constraints, epsilon, 1e3, "penalty")(belief, 0, 1))
    logarithmic = float(ChancePenalty(system.state_constraints, epsilon, 1e3, "log-penalty")(belief, 0, 1))
    assert quadratic > 0 and logarithmic == pytest.approx(quadratic / (1 - epsilon) ** 2, rel=1e-3)


def _two_hypotheses(light: float = 0.1):
    """x ~ 0.9 N(5, 0.1) + 0.1 N(2.6, 0.1) against x >= 2: the light hypothesis sits near the limit."""
    return tc.GaussianMixture(torch.tensor([[1.0 - light, light]], **F64).log(), torch.tensor([[[5.0], [2.6]]], **F64),
                              torch.tensor([[[[0.1]], [[0.1]]]], **F64))


def test_the_per_hypothesis_constraint_holds_a_light_hypothesis_that_the_weighted_sum_lets_violate():
    system, epsilon = integrator(lower_limit=2.0), 0.05
    belief = _two_hypotheses(0.1)
    common = dict(horizon=1, candidates=1, continuation_steps=0,
                  optimizer=ProjectedNewton(iterations=30, tolerance=1e-12, fallback=None))
    plans = {}
    for name, floor in (("sum", None), ("each", 0.05)):
        planner = ApproxCLF(system, ApproxCLFSettings(**common, chance=ChanceConstraint(
            epsilon, iterations=40, hypothesis_floor=floor)), components=2)
        u = planner.plan(belief, 0).input
        # the light component's own violation after the input: x1 ~ N(2.6 + u, 0.1 + 0.1)
        plans[name] = (float(u), float(norm.cdf((2.0 - 2.6 - float(u)) / math.sqrt(0.2))),
                       float(planner.violation_probabilities(belief, u[:, None], 0)[0]))
    u_sum, light_sum, mixture_sum = plans["sum"]
    u_each, light_each, mixture_each = plans["each"]
    assert mixture_sum == pytest.approx(epsilon, abs=1e-5) and light_sum > 0.3  # the sum dilutes the light one
    assert light_each <= epsilon + 1e-5 and light_each == pytest.approx(epsilon, abs=1e-4)  # held at epsilon
    assert u_each > u_sum
    # with the floor above the light weight only the heavy component is held: its own P(x1 < 2) = epsilon
    heavy = float(ApproxCLF(system, ApproxCLFSettings(**common, chance=ChanceConstraint(
        epsilon, iterations=40, hypothesis_floor=0.2)), components=2).plan(belief, 0).input)
    assert norm.cdf((2.0 - 5.0 - heavy) / math.sqrt(0.2)) == pytest.approx(epsilon, abs=1e-6) and heavy < u_sum


def test_the_per_hypothesis_penalties_add_over_the_held_components():
    system = integrator(lower_limit=2.0)
    # both components violate: 0.7 N(2.2, 0.1) + 0.3 N(1.9, 0.1) against x >= 2
    belief = tc.GaussianMixture(torch.tensor([[0.7, 0.3]], **F64).log(), torch.tensor([[[2.2], [1.9]]], **F64),
                                torch.tensor([[[[0.1]], [[0.1]]]], **F64))
    for method in ("penalty", "log-penalty", "augmented-lagrangian"):
        each = ChancePenalty(system.state_constraints, 0.05, 10.0, method, hypothesis_floor=0.05)
        alone = [ChancePenalty(system.state_constraints, 0.05, 10.0, method)(
            tc.Gaussian(belief.means[:, i], belief.covs[:, i]), 0, 1) for i in range(2)]
        assert float(alone[0]) > 0 and float(alone[1]) > 0
        assert torch.allclose(each(belief, 0, 1), alone[0] + alone[1], rtol=1e-12)
        heavy_only = ChancePenalty(system.state_constraints, 0.05, 10.0, method, hypothesis_floor=0.5)
        assert torch.allclose(heavy_only(belief, 0, 1), alone[0], rtol=1e-12)
        nan = tc.GaussianMixture(torch.tensor([[float("nan"), 0.0]], **F64), belief.means, belief.covs)
        assert torch.isnan(each(nan, 0, 1)).all()  # a NaN weight is never a confident 0
    with pytest.raises(ValueError, match="hypothesis_floor: must be None or in"):
        ChanceConstraint(0.05, hypothesis_floor=1.0)


def test_a_hypothesis_floor_on_a_planner_that_plans_on_a_gaussian_is_refused():
    system = integrator(lower_limit=2.0)
    chance = ChanceConstraint(0.05, hypothesis_floor=0.05)
    for build in (lambda: ApproxCLF(system, ApproxCLFSettings(chance=chance)),
                  lambda: ApproxCLF(system, ApproxCLFSettings(chance=chance, mixture="dominant"), components=2),
                  lambda: DiscreteCLF(system, DiscreteCLFSettings(chance=ChanceConstraint(0.05, hypothesis_floor=0.05))),
                  ):
        with pytest.raises(ValueError, match="hypothesis_floor constrains the components of a mixture"):
            build()


def _anticipated_release_case():
    """0.8 N(5, 0.1) + 0.2 N(3.6, 0.1) against x >= 2, with y = x: the expected measurement speaks for the heavy
    component, so along the anticipated path the light one's weight falls under a floor of 0.1 from depth 1."""
    belief = tc.GaussianMixture(torch.tensor([[0.8, 0.2]], **F64).log(), torch.tensor([[[5.0], [3.6]]], **F64),
                                torch.tensor([[[[0.1]], [[0.1]]]], **F64))
    return integrator(lower_limit=2.0), belief


def _per_node_hypotheses(planner, belief, result):
    """The planned path's component weights and P(violation | component), each [N, 2], and its inputs [N]."""
    from torchclf.beliefs.chance import component_violation_log_probabilities
    controls = torch.cat([result.input[:, None], planner.warm_start[:, :-1]], 1)  # the plan, unshifted
    tree = planner._evaluate(planner.ukf, belief, controls, 0, gradient=False).tree
    A, b = planner.system.state_constraints.at(1)
    weights = torch.stack([p.log_weights.softmax(-1).flatten() for p in tree.predicted])
    violation = torch.stack([component_violation_log_probabilities(p, A, b).exp().flatten() for p in tree.predicted])
    return weights, violation, controls.flatten()


def test_the_root_floor_holds_at_every_node_a_hypothesis_that_the_anticipated_measurements_release():
    system, belief = _anticipated_release_case()
    epsilon, floor = 0.05, 0.1
    found = {}
    for at in ("node", "root"):
        planner = ApproxCLF(system, ApproxCLFSettings(
            horizon=3, candidates=1, continuation_steps=0,
            optimizer=ProjectedNewton(iterations=50, tolerance=1e-12, fallback=None),
            chance=ChanceConstraint(epsilon, iterations=20, hypothesis_floor=floor, floor_at=at)), components=2)
        result = planner.plan(belief, 0)
        found[at] = _per_node_hypotheses(planner, belief, result)
        # the plan reports, per hypothesis, the largest P(violation | component) of its horizon, held or not
        assert torch.allclose(result.violation, found[at][1].amax(0)[None], rtol=1e-9)
    weights, node_violation, node_inputs = found["node"]
    assert weights[0, 1] > floor and (weights[1:, 1] < floor).all()  # released from depth 1 on
    assert float(weights[1, 1]) == pytest.approx(0.034, abs=0.002)
    assert node_violation[0, 1] == pytest.approx(epsilon, abs=1e-6)  # held while it is heavy enough
    assert node_violation[1:, 1].max() > 0.25  # then the plan walks it into the limit (0.31 at depth 1)
    root_weights, root_violation, root_inputs = found["root"]
    assert torch.allclose(root_weights, weights, rtol=1e-9)  # the same anticipated weights: y = x, linear
    assert (root_violation[:, 1] <= epsilon + 1e-6).all()  # held at every depth
    assert node_inputs[1] < root_inputs[1] - 0.2  # the released plan steps harder toward the limit


def test_the_root_floor_plans_a_batch_of_robots_as_each_alone():
    """Robots whose roots hold different hypotheses (the light one at 0.2 and at 0.02 against a floor of 0.1), with
    two candidates each and Newton's stencil copies: every row keeps its own root's held components."""
    system, first = _anticipated_release_case()
    second = tc.GaussianMixture(torch.tensor([[0.98, 0.02]], **F64).log(), first.means, first.covs)
    both = tc.GaussianMixture(torch.cat([first.log_weights, second.log_weights]), first.means.expand(2, -1, -1),
                              first.covs.expand(2, -1, -1, -1))

    def planner():
        return ApproxCLF(system, ApproxCLFSettings(
            horizon=3, candidates=2, continuation_steps=0,
            optimizer=ProjectedNewton(iterations=20, tolerance=1e-12, fallback=None),
            chance=ChanceConstraint(0.05, iterations=5, hypothesis_floor=0.1, floor_at="root")), components=2)
    together = planner().plan(both, 0).input
    alone = torch.cat([planner().plan(first, 0).input, planner().plan(second, 0).input])
    assert torch.allclose(together, alone, rtol=0, atol=1e-9)
    assert float(together[1] - together[0]) < -0.1  # the second robot's light hypothesis is free: it steps harder


def test_a_discrete_tree_search_with_the_root_floor_prunes_the_released_hypothesis_s_violations_too():
    system, belief = _anticipated_release_case()
    inputs = tuple((u,) for u in (-1.5, -1.2, -0.9, -0.6, -0.3, 0.0))
    plans = {}
    for at in ("node", "root"):
        planner = DiscreteCLF(system, DiscreteCLFSettings(horizon=3, inputs=inputs, chance=ChanceConstraint(
            0.05, hypothesis_floor=0.1, floor_at=at)), components=2)
        plans[at] = planner.plan(belief, 0)
    for plan in plans.values():  # at depth 0 both hold the light hypothesis (weight 0.2):
        # one step of u from N(3.6, 0.1) with process noise 0.1: P(x < 2) = Phi((2 - 3.6 - u) / sqrt(0.2))
        assert norm.cdf((2.0 - 3.6 - float(plan.input)) / math.sqrt(0.2)) <= 0.05
    # deeper, "node" lets the light hypothesis (weight < 0.1 there) cross the limit for a cheaper tree; "root" prunes
    # those inputs, so its best tree costs more (without reaching PRUNE_COST: a safe tree exists)
    assert float(plans["node"].expected_cost) + 1.0 < float(plans["root"].expected_cost) < PRUNE_COST


def test_the_root_floor_takes_the_roots_weights_and_follows_the_rows():
    system = integrator(lower_limit=2.0)
    # two roots; per root two nodes whose weights differ from the root's
    node_weights = torch.tensor([[[0.9, 0.1], [0.99, 0.01]], [[0.5, 0.5], [0.97, 0.03]]], **F64)
    means = torch.tensor([[5.0], [1.9]], **F64).expand(2, 2, 2, 1)
    nodes = tc.GaussianMixture(node_weights.log(), means, torch.full((2, 2, 2, 1, 1), 0.1, **F64))
    roots = tc.GaussianMixture(torch.tensor([[0.96, 0.04], [0.6, 0.4]], **F64).log(), means[:, 0],
                               torch.full((2, 2, 1, 1), 0.1, **F64))
    light_alone = ChancePenalty(system.state_constraints, 0.05, 10.0, "penalty")(
        tc.Gaussian(means[0, 0, 1:], torch.full((1, 1, 1), 0.1, **F64)), 0, 1)
    node = ChancePenalty(system.state_constraints, 0.05, 10.0, "penalty", hypothesis_floor=0.05)
    root = replace(node, floor_at="root").held_at(roots)
    assert root.root_held.tolist() == [[True, False], [True, True]]
    # the heavy component (x ~ 5) keeps the limit, so each node's penalty is the light one's (x ~ 1.9), or 0 where
    # that is not held. "node": held where its node weight exceeds 0.05 (0.1 and 0.5; not 0.01 or 0.03)
    held_nodes = torch.tensor([[1.0, 0.0], [1.0, 0.0]], **F64)
    assert torch.allclose(node(nodes, 0, 1), held_nodes * light_alone)
    # "root": also wherever its root weight does (0.4 at the second root), and still where its node weight does
    # (the first root's first node: 0.04 at the root, 0.1 at the node)
    assert torch.allclose(root(nodes, 0, 1), torch.tensor([[1.0, 0.0], [1.0, 1.0]], **F64) * light_alone)
    # rows: the second root twice, then the first
    taken = root.for_rows(torch.tensor([1, 0]), copies=2)
    assert taken.root_held.tolist() == [[True, True], [True, True], [True, False], [True, False]]
    assert root.for_rows() is root
    with_multipliers = replace(root, multipliers=(torch.tensor([[1.0], [2.0]], **F64),))
    assert with_multipliers.for_rows(torch.tensor([1, 0]), copies=2).multipliers[0].flatten().tolist() == [2, 2, 1, 1]
    with pytest.raises(ValueError, match=r"call held_at\(roots\) first"):
        replace(node, floor_at="root")(nodes, 0, 1)
    with pytest.raises(ValueError, match="root_held .* does not match"):
        root(tc.GaussianMixture(nodes.log_weights[:1], nodes.means[:1], nodes.covs[:1]), 0, 1)
    assert node.held_at(roots) is node  # "node" needs no root
    with pytest.raises(ValueError, match=r"held_at: expected roots with batch shape \[R\], got \(2, 2\)"):
        root.held_at(nodes)


def test_floor_at_is_validated_and_recorded_only_with_a_floor():
    from torchclf.runs.config import settings_record
    with pytest.raises(ValueError, match=r"ChanceConstraint.floor_at: expected one of \('node', 'root'\)"):
        ChanceConstraint(0.05, hypothesis_floor=0.05, floor_at="leaf")
    with pytest.raises(ValueError, match=r"ChanceConstraint.floor_at: 'root' says where the hypothesis floor"):
        ChanceConstraint(0.05, floor_at="root")
    with pytest.raises(ValueError, match="floor_at: 'root' says where"):
        ChancePenalty(integrator().state_constraints, 0.05, 10.0, floor_at="root")
    assert "floor_at" not in settings_record(ApproxCLFSettings(chance=ChanceConstraint(0.05)))["chance"]
    assert settings_record(ApproxCLFSettings(chance=ChanceConstraint(0.05, hypothesis_floor=0.1, floor_at="root"))
                           )["chance"]["floor_at"] == "root"
    base = {"experiment": {"runs": 1, "steps": 2, "seeds": [0], "methods": ["P"]}, "system": {"name": "tunnel"},
            "planners": {"P": {"type": "ApproxCLF", "estimator": {"type": "gaussian-sum", "planning_components": 2}}}}
    for chance, problem in (({"epsilon": 0.05, "floor_at": "node"}, "floor_at: it says where the hypothesis floor "
                                                                      "applies, and there is none"),
                            ({"epsilon": 0.05, "floor_at": "root"}, "there is none"),
                            ({"epsilon": 0.05, "hypothesis_floor": 0.05, "floor_at": 1}, "floor_at")):
        data = json.loads(json.dumps(base))
        data["planners"]["P"]["chance"] = chance
        with pytest.raises(ConfigError, match=problem):
            config_from_dict(data)


# ------------------------------------------------------------------ open-loop prediction
def test_the_open_loop_beliefs_of_a_tree_are_the_measurement_free_predictions_along_each_path():
    from torchclf.filters.ukf import UKF
    from torchclf.tree.kernel import expand_tree
    from torchclf.tree.rules import NoMeasurement
    system, belief = _anticipated_release_case()
    ukf = UKF(system)
    penalty = ChancePenalty(system.state_constraints, 0.05, 10.0, "penalty", hypothesis_floor=0.1)
    # per-node controls of a two-branch tree (Hypotheses): depth 0 one node, depth 1 two, depth 2 four
    controls = torch.tensor([[[-0.5], [-0.2], [-0.9], [0.1], [-0.3], [-0.7], [-1.1]]], **F64)
    tree = expand_tree(ukf, tc.Hypotheses(), belief, 3, controls=controls, stage_penalty=penalty,
                       penalty_prediction="open-loop")
    paths = {0: [[0]], 1: [[0, 1], [0, 2]], 2: [[0, 1, 3], [0, 1, 4], [0, 2, 5], [0, 2, 6]]}
    for depth, nodes in paths.items():
        for node, path in enumerate(nodes):
            alone = expand_tree(ukf, NoMeasurement(), belief, depth + 1, controls=controls[:, path])
            reference = alone.predicted[depth]
            assert torch.allclose(tree.penalized[depth].means[0, node, 0], reference.means[0, 0, 0], atol=1e-12)
            assert torch.allclose(tree.penalized[depth].covs[0, node, 0], reference.covs[0, 0, 0], atol=1e-12)
            assert torch.allclose(tree.penalized[depth].log_weights[0, node, 0], belief.log_weights[0])  # the root's
            assert torch.allclose(tree.penalties[depth][0, node], penalty(reference, depth, depth + 1)[0, 0])
    # the open-loop covariance grows by the process noise each step (y = x narrows the tree's own beliefs)
    assert float(tree.penalized[2].covs[0, 0, 0, 0, 0, 0]) == pytest.approx(0.1 + 3 * 0.1, rel=1e-9)
    assert float(tree.predicted[2].covs[0, 0, 0, 0, 0, 0]) < 0.2
    plain = expand_tree(ukf, tc.Hypotheses(), belief, 3, controls=controls, stage_penalty=penalty)
    assert all(p is q for p, q in zip(plain.penalized, plain.predicted))


def test_the_open_loop_beliefs_follow_each_node_s_inputs_over_an_input_set_and_varying_branches():
    """DiscreteCLF's layout: C = 3 inputs per node, with L = 3 sigma-point branches at depth 0 and 1 below
    (``FirstDepths``): node i of depth d has parent i // (C L_{d-1}) and came by input (i // L_{d-1}) % C."""
    from torchclf.filters.ukf import UKF
    from torchclf.tree.kernel import expand_tree, tree_nodes
    from torchclf.tree.rules import FirstDepths, SigmaPoints
    system = integrator(lower_limit=2.0)
    ukf, belief = UKF(system), gaussian([[3.0]], [[[0.5]]])
    inputs = torch.tensor([[-1.0], [0.25], [0.8]], **F64)
    rule = FirstDepths(SigmaPoints(), 1, tc.Expected())
    penalty = ChancePenalty(system.state_constraints, 0.05, 10.0, "penalty")
    tree = expand_tree(ukf, rule, belief, 3, input_set=inputs, stage_penalty=penalty, penalty_prediction="open-loop")
    L = list(rule.depth_branches(1, 1, 3))
    assert L[0] > 1 and L[1:] == [1, 1]
    for depth, nodes in enumerate(tree_nodes(3, L, 3)[:-1]):
        for node in range(nodes):
            path, index = [], node
            for above in range(depth - 1, -1, -1):
                path.append(int(index // L[above]) % 3)
                index //= 3 * L[above]
            for c in range(3):
                reference = belief
                for step, choice in enumerate([*reversed(path), c]):
                    reference = ukf.predict(reference, inputs[choice][None], step)
                got = tree.penalized[depth]
                assert torch.allclose(got.mean[0, node, c], reference.mean[0], atol=1e-12)
                assert torch.allclose(got.cov[0, node, c], reference.cov[0], atol=1e-12)
                assert torch.allclose(tree.penalties[depth][0, node, c], penalty(reference, depth, depth + 1)[0])


def test_the_open_loop_belief_is_the_tree_s_own_until_a_measurement_and_its_validity_counts():
    from torchclf.filters.ukf import UKF
    from torchclf.tree.kernel import expand_tree
    from torchclf.tree.rules import FirstDepths, NoMeasurement
    system = integrator(lower_limit=2.0)
    belief = gaussian([[3.0]], [[[0.5]]])
    penalty = ChancePenalty(system.state_constraints, 0.05, 10.0, "penalty", prediction="open-loop")
    controls = torch.tensor([[[-0.5], [-0.2], [0.1]]], **F64)
    # OLF's rule never updates: its trees are the same objects, so the same numbers, with or without open loop
    tree = expand_tree(UKF(system), NoMeasurement(), belief, 3, controls=controls, stage_penalty=penalty)
    assert all(p is q for p, q in zip(tree.penalized, tree.predicted))
    # no update at depth 0, updates below: depth 1 is still the tree's own belief, depth 2 the open-loop one
    later = expand_tree(UKF(system), FirstDepths(NoMeasurement(), 1, tc.Expected()), belief, 3, controls=controls,
                        stage_penalty=penalty)
    assert later.penalized[1] is later.predicted[1] and later.penalized[2] is not later.predicted[2]
    free = expand_tree(UKF(system), NoMeasurement(), belief, 3, controls=controls).predicted[2]
    assert torch.allclose(later.penalized[2].cov, free.cov, atol=1e-12)  # 0.5 + 3 x 0.1
    assert float(later.predicted[2].cov.flatten()[0]) < 0.25 < float(later.penalized[2].cov.flatten()[0])

    class WideIsInvalid(UKF):
        """Marks a prediction wider than 0.65 invalid: only the open-loop beliefs get there (0.6 + 0.1 d at depth d;
        the tree's own narrow to about 0.19 after the first measurement)."""
        def predict(self, node, u, k):
            out = super().predict(node, u, k)
            return tc.Gaussian(out.mean, out.cov, out.valid & (out.cov[..., 0, 0] < 0.65))

    two = gaussian([[3.0], [3.0]], [[[0.5]], [[0.1]]])  # the second root's open-loop beliefs stay under 0.65
    both = controls.expand(2, -1, -1)
    assert expand_tree(WideIsInvalid(system), tc.Expected(), two, 3, controls=both).valid.tolist() == [True, True]
    assert expand_tree(WideIsInvalid(system), tc.Expected(), two, 3, controls=both,
                       stage_penalty=penalty).valid.tolist() == [False, True]
    with pytest.raises(ValueError, match="penalty_prediction says where stage_penalty is evaluated"):
        expand_tree(UKF(system), tc.Expected(), belief, 3, controls=controls, penalty_prediction="hypothesis")
    with pytest.raises(ValueError, match="penalty_prediction must be one of"):
        expand_tree(UKF(system), tc.Expected(), belief, 3, controls=controls, stage_penalty=penalty,
                    penalty_prediction="open loop")


def test_an_open_loop_belief_that_breaks_at_a_node_that_cannot_be_reached_leaves_its_tree_valid():
    """A mixture with an unused second slot branches (Hypotheses) onto a node of path weight 0. A filter that breaks
    wide predictions under a sentinel input breaks only the open-loop beliefs (the tree's own stay narrow): at the
    unreachable node the tree stays valid, at the reachable one it does not."""
    from torchclf.filters.ukf import UKF
    from torchclf.tree.kernel import expand_tree

    class SentinelBreaksWide(UKF):
        def predict(self, node, u, k):
            out = super().predict(node, u, k)
            broken = (out.cov[..., 0, 0] > 0.65) & (u[..., 0] > 5.0)
            return tc.Gaussian(out.mean, out.cov, out.valid & ~broken)

    system = integrator(lower_limit=2.0)
    root = tc.GaussianMixture(torch.tensor([[1.0, 0.0]], **F64).log(), torch.tensor([[[3.0], [3.0]]], **F64),
                              torch.tensor([[[[0.5]], [[0.5]]]], **F64))
    penalty = ChancePenalty(system.state_constraints, 0.05, 10.0, "penalty", prediction="open-loop")
    def valid(sentinel_at: int | None) -> bool:
        controls = torch.zeros(1, 7, 1, **F64)  # per node: depth 0 one, depth 1 two (the second unreachable), depth 2 four
        if sentinel_at is not None:
            controls[0, sentinel_at, 0] = 9.0
        tree = expand_tree(SentinelBreaksWide(system), tc.Hypotheses(), root, 3, controls=controls,
                           stage_penalty=penalty)
        assert tree.path_weights[1].flatten().tolist() == [1.0, 0.0]
        return bool(tree.valid)
    assert valid(None) and valid(2)  # the sentinel on the unreachable node of depth 1
    assert not valid(1)  # on the reachable one


def test_an_open_loop_chance_constraint_keeps_the_marginal_violation_below_epsilon():
    """A Gaussian x ~ N(3, 0.5) against x >= 2 with y = x, pulled toward 0: along the anticipated (expected)
    measurements the tree's belief narrows, so the "tree" constraint lets the state approach the limit, while the
    open-loop one keeps P(x_d < 2) <= epsilon for x_d ~ N(3 + u_0 + ... + u_{d-1}, 0.5 + d 0.1), the closed form."""
    system, epsilon = integrator(lower_limit=2.0), 0.05
    belief = gaussian([[3.0]], [[[0.5]]])
    worst = {}
    for prediction in ("tree", "open-loop"):
        planner = ApproxCLF(system, ApproxCLFSettings(
            horizon=4, candidates=1, continuation_steps=0,
            optimizer=ProjectedNewton(iterations=50, tolerance=1e-12, fallback=None),
            chance=ChanceConstraint(epsilon, iterations=20, prediction=prediction)))
        result = planner.plan(belief, 0)
        sequence = torch.cat([result.input[:, None], planner.warm_start[:, :-1]], 1).flatten()
        mean, var = 3.0 + sequence.cumsum(0), 0.5 + 0.1 * torch.arange(1, 5, **F64)
        marginal = torch.special.ndtr((2.0 - mean) / var.sqrt())
        worst[prediction] = float(marginal.max())
        if prediction == "open-loop":  # the planner reports the beliefs it constrained: the same closed form
            reported = planner.violation_probabilities(belief, sequence[None, :, None], 0)
            assert torch.allclose(torch.cat([p.flatten() for p in reported]), marginal, rtol=1e-9)
            assert float(result.violation) == pytest.approx(worst[prediction], rel=1e-9)  # what the plan risks
        else:  # the Kalman filter on the expected measurements: the mean stays, the variance narrows
            predicted, variances = 0.5, []
            for _ in range(4):
                predicted += 0.1
                variances.append(predicted)
                predicted = predicted * 0.1 / (predicted + 0.1)
            tree = torch.special.ndtr((2.0 - mean) / torch.tensor(variances, **F64).sqrt())
            assert float(result.violation) == pytest.approx(float(tree.max()), rel=1e-9)
            assert float(tree.max()) == pytest.approx(epsilon, abs=1e-5)  # its own constraint holds, active
    assert worst["open-loop"] <= epsilon + 1e-5 and worst["open-loop"] == pytest.approx(epsilon, abs=1e-3)
    assert worst["tree"] > 2 * epsilon


def test_a_discrete_tree_search_takes_the_open_loop_constraint_too():
    system, epsilon = integrator(lower_limit=2.0), 0.05
    belief = gaussian([[3.0]], [[[0.5]]])
    inputs = tuple((u,) for u in (-1.0, -0.5, -0.25, 0.0))
    values = {}
    for prediction in ("tree", "open-loop"):
        planner = DiscreteCLF(system, DiscreteCLFSettings(horizon=3, inputs=inputs, chance=ChanceConstraint(
            epsilon, prediction=prediction)))
        values[prediction] = float(planner.plan(belief, 0).expected_cost)
    assert values["open-loop"] > values["tree"]  # the wider beliefs prune more inputs


@pytest.mark.parametrize("components", [1, 2])
def test_the_tree_size_estimate_covers_what_autograd_saves_with_every_kind_of_penalty(components):
    """The estimate against the bytes autograd keeps for the backward pass (unique storages of the saved tensors),
    per tree node, on the tunnel with N = 10: without a penalty, with one on the tree's own beliefs, per hypothesis,
    on the open-loop beliefs and on each hypothesis's own course. Without the penalty's factor the two-component
    tree with a penalty saves about 1,650 bytes a node against an estimate of 1,440."""
    from torchclf.tree.kernel import check_tree_size, expand_tree, penalty_beliefs
    system, roots, horizon = tc.systems.tunnel(), 100, 10
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    means = torch.tensor([4.0, 0.0], **F64).expand(roots, 2)
    cov = (0.3 * torch.eye(2, **F64)).expand(roots, 2, 2)
    root = tc.Gaussian(means.clone(), cov.clone()) if components == 1 else tc.GaussianMixture(
        torch.tensor([0.6, 0.4], **F64).log().expand(roots, 2).clone(), torch.stack([means, -means], 1),
        cov.unsqueeze(1).expand(roots, 2, 2, 2).clone())
    floor = None if components == 1 else 0.05
    cases = [(None, None)] + [(ChancePenalty(system.state_constraints, 0.01, 1e3, "augmented-lagrangian",
                                             hypothesis_floor=floor, prediction=prediction), prediction)
                              for prediction in ("tree", "open-loop", "hypothesis")]
    for penalty, prediction in cases:
        controls = (0.05 * torch.randn(roots, horizon, 1, generator=torch.Generator().manual_seed(0), **F64)).requires_grad_(True)
        seen, saved = set(), [0]

        def pack(tensor):
            storage = tensor.untyped_storage()
            if storage.data_ptr() not in seen:
                seen.add(storage.data_ptr())
                saved[0] += storage.nbytes()
            return tensor

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
            expand_tree(ukf, tc.Expected(), root, horizon, controls=controls, stage_penalty=penalty)
        kept = None if penalty is None else penalty_beliefs(prediction, tc.Expected(), horizon)
        estimate = check_tree_size(horizon, 1, roots, 2, torch.float64, components=components, penalty_beliefs=kept)
        assert saved[0] <= estimate <= 1.5 * saved[0], (prediction, saved[0] / (roots * (horizon + 1)))


def test_the_open_loop_memory_estimate_counts_only_where_its_beliefs_are_its_own():
    from torchclf.tree.kernel import check_tree_size, penalty_beliefs, penalty_beliefs_differ
    from torchclf.tree.rules import FirstDepths, NoMeasurement
    plain = check_tree_size(10, 3, 50, 2, torch.float64)
    assert check_tree_size(10, 3, 50, 2, torch.float64, penalty_beliefs="tree") == plain * 5 // 4
    assert check_tree_size(10, 3, 50, 2, torch.float64, penalty_beliefs="open-loop") == plain * 5 // 3
    assert check_tree_size(10, 3, 50, 2, torch.float64, penalty_beliefs="hypothesis") == plain * 21 // 10
    with pytest.raises(ValueError, match="penalty_beliefs must be one of"):
        check_tree_size(10, 3, 50, 2, torch.float64, penalty_beliefs=True)
    assert penalty_beliefs_differ(tc.Expected(), 3)
    assert penalty_beliefs_differ(FirstDepths(tc.Expected(), 1, NoMeasurement()), 3)
    assert not penalty_beliefs_differ(NoMeasurement(), 3)  # OLF: the same beliefs as the tree's
    assert not penalty_beliefs_differ(tc.Expected(), 1)  # one depth: nothing below an update
    assert not penalty_beliefs_differ(FirstDepths(NoMeasurement(), 2, tc.Expected()), 3)  # the update is the last depth
    assert penalty_beliefs("hypothesis", tc.Expected(), 3) == "hypothesis"
    assert penalty_beliefs("hypothesis", NoMeasurement(), 3) == penalty_beliefs("tree", tc.Expected(), 3) == "tree"


def test_prediction_is_validated_and_recorded():
    from torchclf.runs.config import settings_record
    with pytest.raises(ValueError, match=r"ChanceConstraint.prediction: expected one of \('tree', 'open-loop', 'hypothesis'\)"):
        ChanceConstraint(0.05, prediction="closed-loop")
    assert settings_record(ApproxCLFSettings(chance=ChanceConstraint(0.05, prediction="open-loop"))
                           )["chance"]["prediction"] == "open-loop"
    with pytest.raises(ValueError, match=r"LQGSettings.chance.prediction: method 'back-off' does not read it"):
        LQGSettings(chance=ChanceConstraint(0.1, prediction="open-loop"))


# ------------------------------------------------------------------ the constraint on each hypothesis's own course
def _own_course(mean: float, var: float, inputs: torch.Tensor):
    """The integrator's component N(mean, var) along inputs [d], predicted and then updated at its own expected
    measurement (y = x: the mean stays, the variance narrows): the predicted means and variances [d] (closed form)."""
    means, variances = mean + inputs.cumsum(0), []
    for _ in range(inputs.numel()):
        var += 0.1
        variances.append(var)
        var = var * 0.1 / (var + 0.1)
    return means, torch.tensor(variances, **F64)


def test_the_hypothesis_beliefs_of_a_tree_are_each_component_s_own_course_along_each_path():
    """Per-node controls of a two-branch tree (Hypotheses): at every node each component is where its own filter
    would put it along the node's path, measured as it expects (the closed form), with the root's weights, while
    the tree's own beliefs move the light component toward the heavy one's measurement."""
    from torchclf.filters.ukf import UKF
    from torchclf.tree.kernel import expand_tree
    system, belief = _anticipated_release_case()
    penalty = ChancePenalty(system.state_constraints, 0.05, 10.0, "penalty", hypothesis_floor=0.1)
    controls = torch.tensor([[[-0.5], [-0.2], [-0.9], [0.1], [-0.3], [-0.7], [-1.1]]], **F64)
    tree = expand_tree(UKF(system), tc.Hypotheses(), belief, 3, controls=controls, stage_penalty=penalty,
                       penalty_prediction="hypothesis")
    paths = {0: [[0]], 1: [[0, 1], [0, 2]], 2: [[0, 1, 3], [0, 1, 4], [0, 2, 5], [0, 2, 6]]}
    for depth, nodes in paths.items():
        for node, path in enumerate(nodes):
            for component, (mean, var) in enumerate([(5.0, 0.1), (3.6, 0.1)]):
                means, variances = _own_course(mean, var, controls[0, path, 0])
                assert float(tree.penalized[depth].means[0, node, 0, component, 0]) == pytest.approx(float(means[-1]),
                                                                                                     abs=1e-12)
                assert float(tree.penalized[depth].covs[0, node, 0, component, 0, 0]) == pytest.approx(
                    float(variances[-1]), abs=1e-12)
            assert torch.allclose(tree.penalized[depth].log_weights[0, node, 0], belief.log_weights[0])  # the root's
    # the tree's own belief of the light component in the heavy one's branch: pulled up toward its measurement
    assert float(tree.predicted[1].means[0, 0, 0, 1, 0]) > float(tree.penalized[1].means[0, 0, 0, 1, 0]) + 0.3
    gaussian_root = gaussian([[3.0]], [[[0.5]]])
    sequence = torch.full((1, 3, 1), -0.2, **F64)
    own = expand_tree(UKF(system), tc.Expected(), gaussian_root, 3, controls=sequence, stage_penalty=penalty,
                      penalty_prediction="hypothesis")
    for mine, tree_own in zip(own.penalized, own.predicted):  # a Gaussian's own course is the tree's (to rounding)
        assert torch.allclose(mine.mean, tree_own.mean, atol=1e-12) and torch.allclose(mine.cov, tree_own.cov, atol=1e-12)


def test_the_hypothesis_beliefs_on_a_nonlinear_time_varying_sensor_skip_the_depths_that_do_not_update():
    """The tunnel with a sensor gain that grows with k, a mirror pair plus a third component, per-node controls
    of FirstDepths(Hypotheses(), 1, NoMeasurement()) from step 2: each component's beliefs match its own filter,
    predicted and updated at h(its mean, k) (not the sigma points' mean) at the depth that updates, and only
    predicted at the others."""
    from torchclf.filters.ukf import UKF
    from torchclf.tree.kernel import expand_tree
    from torchclf.tree.rules import FirstDepths, NoMeasurement
    base = tc.systems.tunnel()
    system = base.replace(measure=lambda x, k: (17.0 - x[..., :1].abs()) * (1.0 + 0.2 * k))
    ukf = UKF(system, tc.UnscentedSettings.isas())
    means = torch.tensor([[[1.5, 0.3], [-1.5, -0.3], [0.4, 0.1]]], **F64)
    belief = tc.GaussianMixture(torch.tensor([[0.5, 0.3, 0.2]], **F64).log(), means,
                                torch.tensor([[1.0, 0.2], [0.2, 0.1]], **F64).expand(1, 3, 2, 2).clone())
    rule = FirstDepths(tc.Hypotheses(), 1, NoMeasurement())
    controls = torch.tensor([[[0.1], [-0.2], [0.15], [0.05], [-0.1], [0.2], [0.0]]], **F64)  # 1 + 3 + 3 nodes
    penalty = ChancePenalty(system.state_constraints, 0.05, 10.0, "penalty", hypothesis_floor=0.1)
    tree = expand_tree(ukf, rule, belief, 3, controls=controls, stage_penalty=penalty, start_step=2,
                       penalty_prediction="hypothesis")
    paths = {0: [[0]], 1: [[0, 1], [0, 2], [0, 3]], 2: [[0, 1, 4], [0, 2, 5], [0, 3, 6]]}
    for depth, nodes in paths.items():
        for node, path in enumerate(nodes):
            for component in range(3):
                own = tc.Gaussian(means[0, component], belief.covs[0, component])
                for d, index in enumerate(path):
                    predicted = ukf.predict(own, controls[0, index], 2 + d)
                    own = predicted
                    if rule.at_depth(d).updates:
                        y = (17.0 - predicted.mean[:1].abs()) * (1.0 + 0.2 * (2 + d + 1))
                        own = ukf.correct(predicted, ukf.predict_measurement(predicted, 2 + d + 1), y)
                mine = tree.penalized[depth]
                assert torch.allclose(mine.means[0, node, 0, component], predicted.mean, atol=1e-12)
                assert torch.allclose(mine.covs[0, node, 0, component], predicted.cov, atol=1e-12)


def test_a_constraint_on_each_hypothesis_s_own_course_holds_it_where_the_tree_s_beliefs_let_it_violate():
    """0.8 N(5, 0.1) + 0.2 N(3.6, 0.1) against x >= 2 with y = x, both held (floor 0.1 at the root), pulled toward 0:
    the tree updates the light component on the mixture's expected measurement (4.72 at the root), which lifts it
    away from the limit, so the "tree" plan lets the light hypothesis's own course violate; "hypothesis" keeps
    P(x_d < 2 | light) <= epsilon along that course (the closed form), and the plan reports it."""
    system, belief = _anticipated_release_case()
    epsilon, worst = 0.05, {}
    for prediction in ("tree", "hypothesis"):
        planner = ApproxCLF(system, ApproxCLFSettings(
            horizon=3, candidates=1, continuation_steps=0,
            optimizer=ProjectedNewton(iterations=50, tolerance=1e-12, fallback=None),
            chance=ChanceConstraint(epsilon, iterations=20, hypothesis_floor=0.1, floor_at="root",
                                    prediction=prediction)), components=2)
        result = planner.plan(belief, 0)
        sequence = torch.cat([result.input[:, None], planner.warm_start[:, :-1]], 1).flatten()
        means, variances = _own_course(3.6, 0.1, sequence)
        worst[prediction] = float(torch.special.ndtr((2.0 - means) / variances.sqrt()).max())
        if prediction == "hypothesis":
            assert float(result.violation[0, 1]) == pytest.approx(worst[prediction], rel=1e-9)
    assert worst["hypothesis"] == pytest.approx(epsilon, abs=1e-4)
    assert worst["tree"] > 3 * epsilon
