"""ApproxCLF's Newton optimizer: closed-form optimum, KKT conditions, the tangent predictor, reproducibility."""

from dataclasses import replace as dataclasses_replace

import numpy as np
import pytest
import torch

import torchclf as tc
from torchclf.planners import LQG, OLF, ApproxCLF, ApproxCLFSettings, LQGSettings
from torchclf.planners.approx_clf.candidates import sequence_to_tree, successive_lqg
from torchclf.planners.approx_clf.homotopy import linearize_along, nominal_rollout
from torchclf.optimizers.newton import (hessian_from_stencil, newton_continuation, newton_direction, truncated_cg,
                                      projected_gradient_norm, stencil)

from helpers import beliefs, linear_system
from torchclf import ChanceConstraint, GradientDescent, NewtonCG, ProjectedNewton

F64 = dict(dtype=torch.float64)
STEP = 1e-5
"""The default finite-difference step in float64."""


def second_order(planner, belief, terms=None, differences="forward"):
    """Newton's evaluations of ``planner``'s problem with one candidate per root (no Hessian: differences None)."""
    return planner.problem(belief, 0, terms, candidates=1).second_order(STEP, differences)


def products(planner, belief, terms=None):
    return planner.problem(belief, 0, terms, candidates=1).hessian_product(STEP)


@pytest.mark.slow
@pytest.mark.parametrize("rule", [tc.Expected(), tc.GaussHermite(3)])
def test_newton_and_gradient_reach_the_closed_form_optimum_of_a_linear_quadratic_problem(rule):
    system = linear_system()
    belief = beliefs(system, [[1.0, -0.5], [-2.0, 1.0]])
    lqg = LQG(system, LQGSettings(horizon=4)).plan(belief, 0).input  # the closed-form optimum's first input
    common = dict(horizon=4, measurement_rule=rule, continuation_steps=0, candidates=1)
    newton = ApproxCLF(system, ApproxCLFSettings(**common, optimizer=ProjectedNewton(
        iterations=3, tolerance=1e-10, fallback=None))).plan(belief, 0)
    # 300 iterations reach the optimum to 1e-15 here (measured); one of the rows never meets the tolerance and
    # spends any budget to its end (2000 of 2000 measured), at about 10 ms an iteration
    gradient = ApproxCLF(system, ApproxCLFSettings(**common, optimizer=GradientDescent(
        iterations=300, tolerance=1e-10))).plan(belief, 0)
    assert (newton.input - lqg).abs().max() <= 1e-6
    assert (newton.input - gradient.input).abs().max() <= 1e-6
    assert (newton.expected_cost - gradient.expected_cost).abs().max() <= 1e-9 * gradient.expected_cost.abs().max()


def test_the_finite_difference_hessian_matches_double_backward():
    system = tc.systems.tunnel()
    belief = beliefs(system, [[2.0, 0.1]])
    controls = torch.tensor([[[0.05], [0.1], [-0.1], [0.02], [0.0], [0.1], [-0.05]]], **F64)  # T = 1 + 2 + 4
    for differences, tolerance in (("central", 1e-6), ("forward", 1e-4)):
        settings = ApproxCLFSettings(horizon=3, measurement_rule=tc.GaussHermite(2), optimizer=ProjectedNewton(differences=differences))
        planner = ApproxCLF(system, settings)
        evaluate, _ = second_order(planner, belief, differences=differences)
        second = evaluate(controls, 1.0, False, torch.arange(1))

        def cost(u):
            return tc.expand_tree(planner.ukf, settings.measurement_rule, belief, 3, controls=u).expected_cost.sum()

        exact = torch.autograd.functional.hessian(cost, controls).reshape(7, 7)
        torch.testing.assert_close(second.hess[0], exact, rtol=tolerance, atol=tolerance / 10)
        torch.testing.assert_close(second.grad, torch.autograd.functional.jacobian(cost, controls), rtol=1e-12, atol=1e-14)


def test_the_newton_solution_meets_the_kkt_conditions_with_active_bounds():
    system = tc.systems.tunnel(input_bound=0.05)  # tight bounds: several controls end on them
    belief = beliefs(system, [[6.0, 0.0], [-3.0, 0.1], [0.5, -0.02]])
    settings = ApproxCLFSettings(horizon=5, measurement_rule=tc.GaussHermite(2), continuation_steps=0, candidates=1, optimizer=ProjectedNewton(iterations=30, tolerance=1e-9, fallback=None))
    planner = ApproxCLF(system, settings)
    zeros = torch.zeros(3, 5, 1, **F64)
    start = sequence_to_tree(successive_lqg(system, belief.mean, zeros, 0, 2), 2)
    evaluate, evaluate_cost = second_order(planner, belief)
    lower, upper = system.input_lower, system.input_upper
    result = newton_continuation(evaluate, evaluate_cost, start, [1.0], lower, upper, iterations=30, tolerance=1e-9,
                                 armijo=1e-4)
    controls = result.controls
    assert bool(result.ok.all()) and bool(result.converged.all())
    grad = evaluate(controls, 1.0, False, torch.arange(3)).grad
    at_lower, at_upper = controls <= lower, controls >= upper
    assert int((at_lower | at_upper).sum()) >= 3  # the bounds are active
    interior = ~(at_lower | at_upper)
    assert grad[interior].abs().max() <= 1e-7
    assert (grad[at_lower] >= -1e-9).all() and (grad[at_upper] <= 1e-9).all()  # multipliers of the right sign
    assert projected_gradient_norm(controls, grad, lower, upper).max() <= 1e-9


def test_the_tangent_predictor_matches_finite_differences_in_gamma():
    system = tc.systems.tunnel(input_bound=1.0)  # wide bounds: the optimum is interior
    belief = beliefs(system, [[1.5, 0.05]])
    settings = ApproxCLFSettings(horizon=4, candidates=1, optimizer=ProjectedNewton(tolerance=1e-12, fallback=None))
    planner = ApproxCLF(system, settings)
    sequence = successive_lqg(system, belief.mean, torch.zeros(1, 4, 1, **F64), 0, 2)
    terms = linearize_along(system, nominal_rollout(system, belief.mean, sequence, 0), sequence, 0)
    evaluate, evaluate_cost = second_order(planner, belief, terms)
    lower, upper = system.input_lower, system.input_upper

    def solve(gamma):
        return newton_continuation(evaluate, evaluate_cost, sequence, [gamma], lower, upper, iterations=25,
                                   tolerance=1e-12, armijo=1e-4).controls

    gamma, delta = 0.5, 1e-3
    optimum = solve(gamma)
    assert (optimum.abs() < 1.0 - 1e-3).all()  # interior, so the tangent is the implicit-function derivative
    second = evaluate(optimum, gamma, True, torch.arange(1))
    tangent = newton_direction(second.grad_gamma, second.hess, torch.ones_like(optimum, dtype=torch.bool))
    finite = (solve(gamma + delta) - solve(gamma - delta)) / (2 * delta)
    assert finite.abs().max() > 1e-3  # the solution does move with gamma
    torch.testing.assert_close(tangent, finite, rtol=1e-4, atol=1e-6)


def test_stencil_and_hessian_shapes_and_symmetry():
    controls = torch.zeros(2, 3, 1, **F64)
    quadratic = torch.tensor([[2.0, 0.5, 0.0], [0.5, 1.0, 0.2], [0.0, 0.2, 3.0]], **F64)
    for differences, copies in (("central", 7), ("forward", 4)):
        points = stencil(controls, 0.1, differences)
        assert points.shape == (2, copies, 3, 1)
        grads = (points.reshape(2, copies, 3) @ quadratic).reshape(2, copies, 3, 1)
        torch.testing.assert_close(hessian_from_stencil(grads, 0.1, differences), quadratic.expand(2, 3, 3))


def test_newton_direction_descends_on_an_indefinite_hessian_and_holds_fixed_variables():
    grad = torch.tensor([[[1.0], [-2.0], [0.5]]], **F64)
    hess = torch.tensor([[[1.0, 0.0, 0.0], [0.0, -4.0, 0.0], [0.0, 0.0, 2.0]]], **F64)
    free = torch.tensor([[[True], [True], [False]]])
    direction = newton_direction(grad, hess, free)
    assert float((direction * grad).sum()) < 0 and float(direction[0, 2, 0]) == 0.0
    torch.testing.assert_close(direction[0, :2, 0], torch.tensor([-1.0, 0.5], **F64))


def test_newton_plans_are_bit_identical_on_a_rerun_and_not_worse_than_their_start():
    system = tc.systems.tunnel()
    belief = beliefs(system, [[5.0, 0.0], [0.3, -0.05], [0.0, 0.0], [-4.0, 0.2]])
    settings = ApproxCLFSettings(horizon=6, optimizer=ProjectedNewton(fallback=None))
    assert settings.schedule() == [1.0] and ApproxCLFSettings(optimizer=GradientDescent()).schedule() == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert ApproxCLFSettings().schedule() == [1.0]  # "auto" plans with Newton where it applies
    assert settings.schedule(mixture=True) == [0.0, 1.0]  # on mixtures Newton starts from the linearized problem
    first, second = ApproxCLF(system, settings).plan(belief, 0), ApproxCLF(system, settings).plan(belief, 0)
    for name in ("input", "expected_cost", "iterations", "status", "history"):
        assert torch.equal(getattr(first, name).nan_to_num(-1.0), getattr(second, name).nan_to_num(-1.0)), name
    gradient = ApproxCLF(system, ApproxCLFSettings(horizon=6, optimizer=GradientDescent())).plan(belief, 0)
    assert (first.expected_cost <= gradient.expected_cost * (1 + 1e-3)).all()
    assert first.history_gamma.tolist() == sorted(first.history_gamma.tolist())


def test_optimizer_settings_are_validated():
    with pytest.raises(ValueError, match=r"ApproxCLFSettings.optimizer: expected GradientDescent\(...\)"):
        ApproxCLFSettings(optimizer="newton")  # a name is the scenario file's business: here an object
    with pytest.raises(ValueError, match="ProjectedNewton.hessian_step: must be > 0"):
        ProjectedNewton(hessian_step=0.0)
    with pytest.raises(ValueError, match="NewtonCG.hessian_step: must be > 0"):
        NewtonCG(hessian_step=0.0)
    with pytest.raises(ValueError, match="ProjectedNewton.differences: expected one of"):
        ProjectedNewton(differences="backward")
    with pytest.raises(ValueError, match="ProjectedNewton.iterations: must be an integer >= 0"):
        ProjectedNewton(iterations=-1)
    with pytest.raises(ValueError, match="NewtonCG.cg_iterations: must be an integer >= 1"):
        NewtonCG(cg_iterations=0)
    with pytest.raises(ValueError, match=r"ProjectedNewton.fallback: expected NewtonCG\(...\) or None"):
        ProjectedNewton(fallback=GradientDescent())
    with pytest.raises(ValueError, match="GradientDescent.step_size: must be > 0"):
        GradientDescent(step_size=0.0)
    # the default fallback takes the Newton settings a NewtonCG has too; an explicit one is kept
    shared = ProjectedNewton(iterations=10, tolerance=1e-10, armijo=1e-3, hessian_step=1e-4, predictor=False,
                             dominance_margin=0.5, continuation_steps=2)
    assert shared.fallback == NewtonCG(iterations=10, tolerance=1e-10, armijo=1e-3, hessian_step=1e-4, predictor=False,
                                       dominance_margin=0.5, continuation_steps=2)
    assert ProjectedNewton(iterations=10, fallback=NewtonCG(cg_iterations=3)).fallback == NewtonCG(cg_iterations=3)
    assert ProjectedNewton() == ProjectedNewton(fallback=NewtonCG()) and ProjectedNewton(fallback=None).fallback is None
    ApproxCLF(tc.systems.tunnel(), ApproxCLFSettings(gammas=(1.0, 1.0), optimizer=ProjectedNewton(fallback=None))).plan(
        beliefs(tc.systems.tunnel(), [[1.0, 0.0]]), 0)  # a repeated gamma needs no tangent (and no linearization)


def test_the_box_step_stays_inside_and_is_never_worse_on_the_model_than_projecting():
    generator = torch.Generator().manual_seed(0)
    for D in (4, 8, 16):
        factor = torch.randn(200, D, D, generator=generator, **F64)
        H = factor @ factor.mT + 0.1 * torch.eye(D, **F64)
        g = torch.randn(200, D, 1, generator=generator, **F64) * 3
        u = torch.rand(200, D, 1, generator=generator, **F64) * 0.4 - 0.2
        lower, upper = torch.tensor([-0.2], **F64), torch.tensor([0.2], **F64)
        free = torch.ones_like(u, dtype=torch.bool)
        d = newton_direction(g, H, free, u, lower, upper)
        assert ((u + d) >= lower - 1e-12).all() and ((u + d) <= upper + 1e-12).all()
        plain = (u + newton_direction(g, H, free)).clamp(-0.2, 0.2) - u
        model = lambda x: (g * x).sum((-2, -1)) + 0.5 * (x.mT @ H @ x).squeeze(-1).squeeze(-1)  # noqa: E731
        assert (model(d) <= model(plain) + 1e-12).all()


def test_a_per_root_gamma_tensor_is_the_float_gamma():
    system = tc.systems.tunnel()
    belief = beliefs(system, [[1.5, 0.05], [-2.0, 0.1]])
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=3, optimizer=ProjectedNewton(fallback=None)))
    sequence = successive_lqg(system, belief.mean, torch.zeros(2, 3, 1, **F64), 0, 2)
    terms = linearize_along(system, nominal_rollout(system, belief.mean, sequence, 0), sequence, 0)
    for gamma in (0.0, 0.3, 1.0):
        as_float = planner._model_ukf(terms, 0, gamma, 1)
        as_tensor = planner._model_ukf(terms, 0, torch.full((2,), gamma, **F64), 1)
        a = tc.expand_tree(as_float, tc.Expected(), belief, 3, controls=sequence).expected_cost
        b = tc.expand_tree(as_tensor, tc.Expected(), belief, 3, controls=sequence).expected_cost
        torch.testing.assert_close(a, b, rtol=1e-14, atol=0)


def test_newton_plans_mixtures_in_float32_and_counts_its_stencil_in_the_size_check():
    from torchclf.beliefs.mixture import GaussianMixture

    system = tc.systems.tunnel()
    means = torch.tensor([[[3.0, 0.1], [-3.0, -0.1]]], **F64)
    mixture = GaussianMixture(torch.tensor([[0.7, 0.3]], **F64).log(), means, system.initial_cov.expand(1, 2, 2, 2))
    settings = ApproxCLFSettings(horizon=4)
    newton = ApproxCLF(system, dataclasses_replace(settings, optimizer=ProjectedNewton(fallback=None))).plan(mixture, 0)
    gradient = ApproxCLF(system, dataclasses_replace(settings, optimizer=GradientDescent())).plan(mixture, 0)
    assert float(newton.expected_cost) <= float(gradient.expected_cost) * (1 + 1e-6)
    small = tc.systems.tunnel(dtype=torch.float32)
    single = tc.Gaussian(torch.tensor([[2.0, 0.1]]), small.initial_cov[None])
    result = ApproxCLF(small, ApproxCLFSettings(horizon=4, optimizer=ProjectedNewton(fallback=None))).plan(single, 0)
    reference = ApproxCLF(system, ApproxCLFSettings(horizon=4, optimizer=ProjectedNewton(fallback=None))).plan(beliefs(system, [[2.0, 0.1]]), 0)
    assert result.input.dtype == torch.float32 and abs(float(result.input) - float(reference.input)) < 1e-3
    captured = {}
    import torchclf.planners.approx_clf.planner as module
    original = module.check_tree_size
    module.check_tree_size = lambda *a, **k: captured.setdefault("roots", a[2])
    try:
        ApproxCLF(system, ApproxCLFSettings(horizon=4, optimizer=ProjectedNewton(fallback=None))).check_size(10)
        ApproxCLF(system, ApproxCLFSettings(horizon=4)).check_size(1)
    finally:
        module.check_tree_size = original
    assert captured["roots"] == 10 * 5 * (4 + 1 + 2)  # robots x candidates x (forward stencil + 2 gamma copies)


def box_qp_by_enumeration(g, H, u, lower, upper):
    """min g'd + d'Hd/2 subject to lower <= u + d <= upper, by trying every active set (D small, H > 0)."""
    import itertools

    D = len(g)
    best, best_value = None, np.inf
    for pattern in itertools.product((None, "lower", "upper"), repeat=D):
        d = np.zeros(D)
        fixed = [i for i, p in enumerate(pattern) if p is not None]
        for i in fixed:
            d[i] = (lower if pattern[i] == "lower" else upper) - u[i]
        free = [i for i in range(D) if pattern[i] is None]
        if free:
            rhs = -(g[free] + H[np.ix_(free, fixed)] @ d[fixed]) if fixed else -g[free]
            d[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
        if np.all(u + d >= lower - 1e-12) and np.all(u + d <= upper + 1e-12):
            value = g @ d + 0.5 * d @ H @ d
            if value < best_value:
                best, best_value = d, value
    return best


def test_a_step_that_crosses_a_bound_is_resolved_on_its_face():
    """On a convex quadratic with coupled variables, the face step equals the exact box-constrained minimizer."""
    H = np.array([[4.0, 1.5, 0.5], [1.5, 3.0, 1.0], [0.5, 1.0, 2.0]])
    g = np.array([-3.0, 0.5, 0.2])
    u = np.zeros(3)
    lower, upper = -0.5, 0.5
    exact = box_qp_by_enumeration(g, H, u, lower, upper)
    direction = newton_direction(torch.tensor(g).view(1, 3, 1), torch.tensor(H)[None], torch.ones(1, 3, 1, dtype=torch.bool),
                                 torch.zeros(1, 3, 1, **F64), torch.tensor([lower], **F64), torch.tensor([upper], **F64))
    plain = newton_direction(torch.tensor(g).view(1, 3, 1), torch.tensor(H)[None], torch.ones(1, 3, 1, dtype=torch.bool))
    assert np.abs(np.clip(plain.flatten().numpy(), lower, upper) - exact).max() > 1e-3  # projecting is not enough
    np.testing.assert_allclose(direction.flatten().numpy(), exact, atol=1e-12)


def test_dominated_and_duplicate_candidates_stop_iterating():
    # two candidates of one robot on f(u) = (u - 1)^2 summed: the second starts far worse
    target = torch.ones(1, 1, 1, **F64)

    def evaluate(controls, gamma, tangent, rows):
        from torchclf.optimizers.newton import SecondOrder
        diff = controls - target
        R = controls.shape[0]
        return SecondOrder(cost=(diff**2).flatten(1).sum(-1), grad=2 * diff, hess=2 * torch.eye(1, **F64).expand(R, 1, 1),
                           ok=torch.ones(R, dtype=torch.bool))

    def evaluate_cost(controls, gamma, rows):
        return ((controls - target)**2).flatten(2).sum(-1), torch.ones(controls.shape[:2], dtype=torch.bool)

    start = torch.tensor([[[0.9]], [[-5.0]], [[0.9]]], **F64)
    bounds = torch.tensor([-10.0], **F64), torch.tensor([0.95], **F64)
    result = newton_continuation(evaluate, evaluate_cost, start, [1.0], *bounds, iterations=5, tolerance=1e-12,
                                 armijo=1e-4, groups=torch.zeros(3, dtype=torch.int64), margin=0.5,
                                 skip=torch.tensor([False, False, True]))
    assert result.iterations.tolist() == [1, 1, 0]  # row 1 is dominated after one step (its cost 35 > 1.5 x 0.0025)
    torch.testing.assert_close(result.cost[0], torch.tensor(0.0025, **F64))


def test_newton_refuses_a_tree_whose_hessian_is_too_large_with_the_numbers():
    system = tc.systems.tunnel()
    with pytest.raises(ValueError, match=r"needs a 121 x 121 Hessian per candidate.*max_variables = 64"):
        ApproxCLF(system, ApproxCLFSettings(horizon=5, measurement_rule=tc.GaussHermite(3), optimizer=ProjectedNewton(fallback=None)))
    ApproxCLF(system, ApproxCLFSettings(horizon=5, measurement_rule=tc.GaussHermite(3), optimizer=ProjectedNewton(max_variables=121, fallback=None)))  # the limit is a setting


def test_truncated_cg_solves_a_positive_definite_system_and_falls_back_on_negative_curvature():
    generator = torch.Generator().manual_seed(1)
    D = 6
    factor = torch.randn(3, D, D, generator=generator, **F64)
    H = factor @ factor.mT + 0.5 * torch.eye(D, **F64)
    g = torch.randn(3, D, 1, generator=generator, **F64)
    free = torch.ones(3, D, 1, dtype=torch.bool)
    free[2, :2] = False  # row 2 holds its first two variables
    scale = torch.rand(3, D, 1, generator=generator, **F64) + 0.5
    product = lambda p: H @ p  # noqa: E731
    exact = newton_direction(g, H, free)  # |H| = H here
    for preconditioner in (None, scale):  # D products solve exactly; a preconditioner leaves the solution alone
        # the inexact-Newton stop is relative to sqrt(|g| / reference): a tiny |g| / reference asks for the exact solve
        step = truncated_cg(g, product, free, D, preconditioner, reference=torch.full((3,), 1e30, **F64))
        torch.testing.assert_close(step, exact, rtol=1e-8, atol=1e-10)
    assert torch.equal(step[2, :2], torch.zeros(2, 1, **F64))
    # the truncation: one product gives the Cauchy step along the (preconditioned) gradient
    one = truncated_cg(g, product, free, 1)
    alpha = (g * g).sum((-2, -1)) / (g.mT @ H @ g).flatten()
    masked = torch.where(free, g, torch.zeros_like(g))
    assert torch.allclose(one[:2], -(alpha[:2, None, None] * g[:2]))
    assert float((one[2] * masked[2]).sum()) < 0
    # negative curvature along the first direction: the preconditioned steepest descent step
    flat = truncated_cg(g, lambda p: -p, free, 5, scale)
    torch.testing.assert_close(flat, -torch.where(free, g, torch.zeros_like(g)) / scale)
    # negative curvature along the second direction: the first CG step is kept
    H2 = torch.diag(torch.tensor([2.0, -1.0], **F64))
    g2 = torch.tensor([[[1.0], [0.1]]], **F64)
    p0 = -g2[0, :, 0]
    alpha = (p0 @ p0) / (p0 @ H2 @ p0)
    r1 = p0 - alpha * (H2 @ p0)
    p1 = r1 + (r1 @ r1) / (p0 @ p0) * p0
    assert float(p1 @ H2 @ p1) < 0  # the case this checks
    kept = truncated_cg(g2, lambda p: H2 @ p, torch.ones_like(g2, dtype=torch.bool), 5,
                        reference=torch.full((1,), 1e30, **F64))
    torch.testing.assert_close(kept[0, :, 0], alpha * p0, rtol=1e-14, atol=0)
    with pytest.raises(ValueError, match="iterations must be >= 1"):
        truncated_cg(g2, lambda p: H2 @ p, torch.ones_like(g2, dtype=torch.bool), 0)


def _newton_cg(planner, belief, start, iterations, tolerance):
    evaluate, evaluate_cost = second_order(planner, belief, differences=None)
    lower, upper = planner.system.input_lower, planner.system.input_upper
    return newton_continuation(evaluate, evaluate_cost, start, [1.0], lower, upper, iterations=iterations,
                               tolerance=tolerance, armijo=1e-4, product=products(planner, belief),
                               cg_iterations=NewtonCG().cg_iterations)


def test_newton_cg_reaches_the_exact_hessian_newton_optimum():
    system = tc.systems.tunnel(input_bound=1.0)
    belief = beliefs(system, [[1.5, 0.05], [-2.5, 0.1], [4.0, -0.1]])
    # a projected gradient of 1e-8: well above what the Armijo test can still resolve on a cost of about 3 (a
    # step of 1e-10 changes it by 1e-20, below its rounding), and the controls to well within 1e-6
    settings = ApproxCLFSettings(horizon=4, measurement_rule=tc.GaussHermite(2), candidates=1, continuation_steps=0)
    exact = ApproxCLF(system, dataclasses_replace(settings, optimizer=ProjectedNewton(
        iterations=30, tolerance=1e-8, fallback=None)))
    cg = ApproxCLF(system, dataclasses_replace(settings, optimizer=NewtonCG(iterations=30, tolerance=1e-8)))
    start = sequence_to_tree(successive_lqg(system, belief.mean, torch.zeros(3, 4, 1, **F64), 0, 2), 2)
    evaluate, evaluate_cost = second_order(exact, belief)
    reference = newton_continuation(evaluate, evaluate_cost, start, [1.0], system.input_lower, system.input_upper,
                                    iterations=30, tolerance=1e-8, armijo=1e-4)
    result = _newton_cg(cg, belief, start, 30, 1e-8)
    assert bool(result.converged.all()) and bool(reference.converged.all())
    assert (result.controls - reference.controls).abs().max() <= 1e-6
    torch.testing.assert_close(result.cost, reference.cost, rtol=1e-12, atol=0)
    # and through the planner
    plans = [planner.plan(belief, 0) for planner in (exact, cg)]
    torch.testing.assert_close(plans[1].input, plans[0].input, rtol=0, atol=1e-6)


def test_auto_takes_newton_up_to_its_limit_and_newton_cg_above_it_with_their_schedules_and_sizes(monkeypatch):
    import torchclf.planners.approx_clf.planner as approx_clf

    system = tc.systems.tunnel()
    settings = ApproxCLFSettings(horizon=4, measurement_rule=tc.GaussHermite(2))  # T m = 15
    fits = ProjectedNewton(max_variables=15)
    assert ApproxCLF(system, dataclasses_replace(settings, optimizer=fits)).optimizer() is fits
    small = ProjectedNewton(max_variables=14)
    assert ApproxCLF(system, dataclasses_replace(settings, optimizer=small)).optimizer() is small.fallback
    cg = dataclasses_replace(settings, optimizer=NewtonCG())
    assert cg.schedule() == [1.0] and cg.schedule(mixture=True) == [0.0, 1.0]  # Newton's, not the gradient's
    roots = []
    monkeypatch.setattr(approx_clf, "check_tree_size", lambda horizon, branches, count, *a, **k: roots.append(count))
    for optimizer in (GradientDescent(), ProjectedNewton(fallback=None), NewtonCG()):
        ApproxCLF(system, dataclasses_replace(settings, optimizer=optimizer)).check_size(10)
    assert roots == [10 * 5, 10 * 5 * (15 + 1 + 2), 10 * 5 * 3]  # the copies of each candidate's tree


def test_hessian_products_equal_double_backward_on_the_blended_model_with_multipliers():
    system = tc.systems.tunnel()
    belief = beliefs(system, [[11.0, 0.3], [-11.5, -0.2]])  # near the crash limits: the chance constraint acts
    settings = ApproxCLFSettings(horizon=3, measurement_rule=tc.GaussHermite(2), optimizer=NewtonCG(), chance=ChanceConstraint(epsilon=1e-3, weight=1e3))
    planner = ApproxCLF(system, settings)
    sequence = successive_lqg(system, belief.mean, torch.zeros(2, 3, 1, **F64), 0, 2)
    terms = linearize_along(system, nominal_rollout(system, belief.mean, sequence, 0), sequence, 0)
    generator = torch.Generator().manual_seed(2)
    controls = sequence_to_tree(sequence, 2) + 0.05 * torch.randn(2, 7, 1, generator=generator, **F64)
    problem = planner.problem(belief, 0, terms, candidates=1)
    penalty = problem.penalty
    tree = problem.evaluate(controls).tree
    penalty = dataclasses_replace(penalty, multipliers=penalty.updated_multipliers(
        [penalty.excess(b, d + 1) for d, b in enumerate(tree.predicted)]))
    problem = problem.with_penalty(penalty)
    assert sum(float(m.abs().sum()) for m in penalty.multipliers) > 0  # the multipliers take part
    vectors = torch.randn(2, 7, 1, generator=generator, **F64)
    rows = torch.arange(2)
    for gamma in (0.5, 1.0):
        evaluate, _ = problem.second_order(STEP, None)
        grad = evaluate(controls, gamma, False, rows).grad
        hp = problem.hessian_product(NewtonCG().step(torch.float64))(controls, grad, vectors, gamma, rows)
        ukf = planner._model_ukf(terms, 0, gamma, 1)

        def total(u):
            return tc.expand_tree(ukf, settings.measurement_rule, belief, 3, controls=u,
                                  stage_penalty=penalty).expected_cost.sum()

        exact = torch.autograd.functional.hvp(total, controls, vectors)[1]  # the rows' Hessians are blocks
        assert float((hp - exact).abs().max()) <= 1e-4 * float(exact.abs().max()), gamma


@pytest.mark.parametrize("case", ["mixture, hypotheses, gammas 0 and 1", "chance constraint", "OLF"])
def test_newton_cg_plans_as_exact_newton_on_every_kind_of_problem(case):
    from torchclf.beliefs.mixture import GaussianMixture

    system = tc.systems.tunnel()
    common = dict(horizon=3, candidates=2)
    newton = ProjectedNewton(iterations=20, tolerance=1e-8, fallback=None)
    optimizers = (newton, NewtonCG(iterations=20, tolerance=1e-8))
    if case.startswith("mixture"):
        means = torch.tensor([[[1.0, 0.05], [-1.0, -0.05]], [[3.0, 0.0], [-3.0, 0.0]]], **F64)
        belief = GaussianMixture(torch.tensor([[0.7, 0.3], [0.4, 0.6]], **F64).log(), means,
                                 system.initial_cov.expand(2, 2, 2, 2))
        settings = ApproxCLFSettings(**common, measurement_rule=tc.Hypotheses())
        components = 2
    else:
        if case == "chance constraint":  # x <= 1.5 binds on both beliefs; the second plan stays inside the bounds
            system = tc.systems.tunnel(input_bound=1.0, state_constraints=([[1.0, 0.0]], [1.5]))
        belief = beliefs(system, [[1.0, 0.1], [-1.0, 0.05]])
        settings = ApproxCLFSettings(**common, measurement_rule=tc.GaussHermite(2),
                                     chance=ChanceConstraint(1e-2) if case == "chance constraint" else None)
        components = 1
    kind = OLF if case == "OLF" else ApproxCLF
    plans = [kind(system, dataclasses_replace(settings, optimizer=o), components=components).plan(belief, 0)
             for o in optimizers]
    assert plans[0].status.tolist() == plans[1].status.tolist() == [0, 0]
    if case == "chance constraint":  # the constraint changed the plan: the multipliers were at work
        free = kind(system, dataclasses_replace(settings, chance=None, optimizer=optimizers[1])).plan(belief, 0)
        assert float((free.input - plans[1].input).abs().max()) > 0.05
    torch.testing.assert_close(plans[1].input, plans[0].input, rtol=0, atol=1e-6)
    torch.testing.assert_close(plans[1].expected_cost, plans[0].expected_cost, rtol=1e-9, atol=0)


def test_the_newton_cg_solution_meets_the_kkt_conditions_with_active_bounds_on_a_gauss_hermite_3_tree():
    system = tc.systems.tunnel(input_bound=0.05)  # tight bounds: several controls end on them
    belief = beliefs(system, [[6.0, 0.0], [-3.0, 0.1], [0.5, -0.02]])
    settings = ApproxCLFSettings(horizon=5, measurement_rule=tc.GaussHermite(3), candidates=1, continuation_steps=0)
    planner = ApproxCLF(system, settings)
    assert tc.tree_control_count(5, 3) == 121 and isinstance(planner.optimizer(), NewtonCG)  # too large for a Hessian
    start = sequence_to_tree(successive_lqg(system, belief.mean, torch.zeros(3, 5, 1, **F64), 0, 2), 3)
    result = _newton_cg(planner, belief, start, 40, 1e-9)
    controls = result.controls
    assert bool(result.ok.all()) and bool(result.converged.all())
    leaf = controls.detach().requires_grad_(True)  # the gradient afresh, by autograd on the tree itself
    grad, = torch.autograd.grad(tc.expand_tree(planner.ukf, settings.measurement_rule, belief, 5,
                                               controls=leaf).expected_cost.sum(), leaf)
    lower, upper = system.input_lower, system.input_upper
    at_lower, at_upper = controls <= lower, controls >= upper
    assert int((at_lower | at_upper).sum()) >= 3  # the bounds are active
    interior = ~(at_lower | at_upper)
    assert grad[interior].abs().max() <= 1e-9
    assert (grad[at_lower] >= -1e-9).all() and (grad[at_upper] <= 1e-9).all()  # multipliers of the right sign
    assert projected_gradient_norm(controls, grad, lower, upper).max() <= 1e-9
