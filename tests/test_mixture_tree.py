"""The belief tree over Gaussian mixtures against a naive per-component, per-branch recursion."""

import math

import pytest
import torch

import torchclf as tc
from torchclf.filters.gaussian_sum import GaussianSumSettings, GaussianSumUKF
from torchclf.tree.rules import Expected, GaussHermite, Hypotheses, SigmaPoints, aggregate
from torchclf.beliefs.mixture import GaussianMixture
from torchclf.tree.kernel import check_tree_size, expand_tree

F64 = dict(dtype=torch.float64)


def two_hypotheses(system, batch=1, x=3.0, phi=0.1, weight=0.7):
    """The tunnel's mirror pair (x, phi) and (-x, -phi) with weights weight and 1 - weight, batch [B]."""
    means = torch.tensor([[x, phi], [-x, -phi]], **F64).expand(batch, 2, 2)
    covs = system.initial_cov.expand(batch, 2, 2, 2)
    log_weights = torch.tensor([weight, 1 - weight], **F64).log().expand(batch, 2)
    return GaussianMixture(log_weights.clone(), means.clone(), covs.clone())


def log_normal(y, mean, cov):
    return float(torch.distributions.MultivariateNormal(mean, cov).log_prob(y))


def naive_value(ukf, weights, components, depth, horizon, start, controls=None, inputs=None):
    """Hypotheses() by recursion: a list of (weight, Gaussian) per node, one UKF call per component and branch.
    ``controls [N, m]``: one input per depth; ``inputs [M, m]``: the min over them at every node."""
    if depth == horizon:
        return sum(w * float(ukf.expected_terminal_cost(c)) for w, c in zip(weights, components))
    k = start + depth
    choices = [controls[depth]] if inputs is None else list(inputs)
    values = []
    for u in choices:
        stage = sum(w * float(ukf.expected_stage_cost(c, u, k)) for w, c in zip(weights, components))
        predicted = [ukf.predict(c, u, k) for c in components]
        future = 0.0
        for w_branch, hypothesis in zip(weights, predicted):
            y = ukf.system.measure(hypothesis.mean, k + 1)
            posts, logs = [], []
            for w, c in zip(weights, predicted):
                prediction = ukf.predict_measurement(c, k + 1)
                posts.append(ukf.correct(c, prediction, y))
                logs.append(math.log(w) + log_normal(y, prediction.mean, prediction.cov))
            top = max(logs)
            new = [math.exp(v - top) for v in logs]
            new = [v / sum(new) for v in new]
            future += w_branch * naive_value(ukf, new, posts, depth + 1, horizon, start, controls, inputs)
        values.append(stage + future)
    return min(values)


def test_hypotheses_on_two_components_builds_the_tree_that_brute_force_builds():
    system = tc.systems.tunnel()
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    mixture = two_hypotheses(system)
    controls = torch.tensor([[[0.3], [-0.2], [0.1]]], **F64)
    tree = expand_tree(ukf, Hypotheses(), mixture, 3, controls=controls, start_step=2)
    components = [tc.Gaussian(mixture.means[0, i], mixture.covs[0, i]) for i in range(2)]
    reference = naive_value(ukf, [0.7, 0.3], components, 0, 3, 2, controls=controls[0])
    assert tree.path_weights[2].shape == (1, 4) and tree.beliefs[3].batch_shape == (1, 8)
    assert abs(float(tree.expected_cost) - reference) < 1e-10 * abs(reference)
    # the discrete search over the same tree: min over inputs at every node
    inputs = torch.tensor([[-0.5], [0.0], [0.5]], **F64)
    search = expand_tree(ukf, Hypotheses(), mixture, 2, input_set=inputs, start_step=2)
    reference = naive_value(ukf, [0.7, 0.3], components, 0, 2, 2, inputs=inputs)
    assert abs(float(search.expected_cost) - reference) < 1e-10 * abs(reference)


@pytest.mark.parametrize("rule", [Expected(), Hypotheses(), SigmaPoints(), GaussHermite(3)])
def test_a_one_component_mixture_tree_is_the_gaussian_tree(rule):
    system = tc.systems.tunnel()
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    gaussian = tc.Gaussian(torch.tensor([[2.0, 0.1], [-1.0, 0.0]], **F64), system.initial_cov.expand(2, 2, 2))
    controls = torch.tensor([[[0.2], [0.1], [0.0]], [[-0.3], [0.0], [0.4]]], **F64)
    for kwargs in (dict(controls=controls), dict(input_set=torch.tensor([[-0.4], [0.4]], **F64))):
        plain = expand_tree(ukf, rule, gaussian, 3, **kwargs)
        mixed = expand_tree(ukf, rule, GaussianMixture.from_gaussian(gaussian), 3, **kwargs)
        torch.testing.assert_close(mixed.expected_cost, plain.expected_cost, rtol=1e-12, atol=0)
        for a, b in zip(mixed.beliefs, plain.beliefs):
            torch.testing.assert_close(a.means[..., 0, :], b.mean, rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(a.covs[..., 0, :, :], b.cov, rtol=1e-12, atol=1e-12)


def test_a_quadratic_costs_expectation_over_a_mixture_is_that_of_its_moments():
    system = tc.systems.tunnel()
    bank = GaussianSumUKF.bank(tc.UKF(system))
    mixture = two_hypotheses(system, batch=3)
    u = torch.tensor([[0.3], [0.0], [-0.2]], **F64)
    moments = mixture.moments()
    torch.testing.assert_close(bank.expected_stage_cost(mixture, u, 0), bank.ukf.expected_stage_cost(moments, u, 0))
    torch.testing.assert_close(bank.expected_terminal_cost(mixture), bank.ukf.expected_terminal_cost(moments))


@pytest.mark.parametrize("rule", [Hypotheses(), SigmaPoints(), GaussHermite(2)])
def test_per_component_rules_weigh_each_point_by_its_component(rule):
    system = tc.systems.tunnel()
    ukf = tc.UKF(system)
    mixture = two_hypotheses(system, batch=2, weight=0.8)
    bank = GaussianSumUKF.bank(ukf)
    prediction = bank.predict_measurement(mixture, 1)
    points, weights = rule.points(ukf, mixture, prediction, 1)
    L = rule.branches(1, 2)
    assert points.shape == (2, L, 1) and weights.shape == (2, L)
    torch.testing.assert_close(weights.sum(-1), torch.ones(2, **F64))
    per_component = weights.view(2, 2, -1).sum(-1)
    torch.testing.assert_close(per_component, torch.tensor([[0.8, 0.2]] * 2, **F64))


def test_gradients_through_the_mixture_tree_pass_gradcheck():
    system = tc.systems.tunnel()
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    mixture = two_hypotheses(system, x=2.0, phi=0.2)
    controls = torch.tensor([[[0.2], [-0.1], [0.3]]], **F64, requires_grad=True)  # T = 1 + 2 for N = 2, L = 2

    def cost(u):
        return expand_tree(ukf, Hypotheses(), mixture, 2, controls=u).expected_cost

    assert torch.autograd.gradcheck(cost, (controls,), eps=1e-6, atol=1e-7)


def test_worst_case_aggregation_ignores_hypotheses_of_weight_zero():
    values = torch.tensor([[1.0, 5.0, 3.0]], **F64)
    weights = torch.tensor([[0.5, 0.0, 0.5]], **F64)
    assert float(aggregate(values, weights, "worst")) == 3.0
    assert float(aggregate(values, weights, "mean")) == 2.0


def test_the_tree_size_estimate_counts_every_component():
    one = check_tree_size(4, 2, 10, 2, torch.float64)
    assert check_tree_size(4, 2, 10, 2, torch.float64, components=3) == 3 * one
    with pytest.raises(ValueError, match="belief tree too large"):
        check_tree_size(4, 2, 10, 2, torch.float64, budget=2 * one, components=3)


def test_the_planning_belief_is_reduced_to_planning_components_with_the_moments_kept():
    system = tc.systems.tunnel()
    means = torch.tensor([[[3.0, 0.1], [2.5, 0.0], [-3.0, -0.1], [-2.0, 0.1]]], **F64)
    mixture = GaussianMixture(torch.tensor([[0.3, 0.2, 0.4, 0.1]], **F64).log(), means,
                              system.initial_cov.expand(1, 4, 2, 2).clone())
    bank = GaussianSumUKF(system, gaussian_sum=GaussianSumSettings(max_components=4, planning_components=2))
    seen = bank.planning_belief(mixture)
    assert seen.components == 2
    torch.testing.assert_close(seen.moments().mean, mixture.moments().mean, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(seen.moments().cov, mixture.moments().cov, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="planning_components: must be an integer in 1..max_components"):
        GaussianSumSettings(max_components=2, planning_components=3)


def test_tree_planners_plan_over_the_whole_mixture_and_size_their_tree_for_it():
    from torchclf.planners import ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings

    system = tc.systems.tunnel()
    mixture = two_hypotheses(system, batch=2)
    approx = ApproxCLF(system, ApproxCLFSettings(horizon=3, measurement_rule=Hypotheses()), components=2)
    assert approx.branches() == 2 and approx.tree_nodes() == 1 + 2 + 4 + 8
    result = approx.plan(mixture, 0)
    assert (result.status != 2).all() and torch.isfinite(result.expected_cost).all()
    discrete = DiscreteCLF(system, DiscreteCLFSettings(horizon=2, measurement_rule=Hypotheses()), components=2)
    assert discrete.tree_nodes() == sum((5 * 2) ** d for d in range(3))
    searched = discrete.plan(mixture, 0)
    tree = expand_tree(discrete.ukf, Hypotheses(), mixture, 2, input_set=discrete.inputs)
    torch.testing.assert_close(searched.input, discrete.inputs[tree.root_values.argmin(-1)])
    with pytest.raises(ValueError, match="components must be an integer >= 1"):
        ApproxCLF(system, components=0)


def test_simulation_records_keep_the_mixture_and_the_figures_draw_its_components(tmp_path):
    from torchclf.planners import LQG
    from torchclf.sim.closed_loop import SimulationResult, simulate

    system = tc.systems.tunnel()
    bank = GaussianSumUKF(system, tc.UnscentedSettings.isas(), GaussianSumSettings(max_components=3))
    result = simulate(system, LQG(system), 4, 6, seed=1, estimator=bank)
    assert result.mixture_weights.shape == (4, 6, 3) and result.mixture_covs.shape == (4, 6, 3, 2, 2)
    active = ~torch.isnan(result.mixture_weights[..., 0])
    torch.testing.assert_close(result.mixture_weights.sum(-1)[active], torch.ones(int(active.sum()), **F64))
    # the recorded moments are those of the recorded mixture
    mixture = GaussianMixture(result.mixture_weights[:, 2].log(), result.mixture_means[:, 2], result.mixture_covs[:, 2])
    torch.testing.assert_close(mixture.moments().mean, result.means[:, 2])
    again = SimulationResult.from_dict(result.to_dict())
    torch.testing.assert_close(again.mixture_means, result.mixture_means, equal_nan=True, rtol=0, atol=0)
    pooled = SimulationResult.concatenate([result, result])
    assert pooled.mixture_weights.shape == (8, 6, 3)
    assert simulate(system, LQG(system), 2, 3, seed=1).mixture_weights is None  # a Gaussian estimator has none


def test_an_experiment_on_a_mixture_estimator_plots_its_components(tmp_path):
    from torchclf.runs.config import config_from_dict, tomllib
    from torchclf.runs.experiment import run_experiment
    from torchclf.report.figures import fig4_trajectories

    text = ('[experiment]\nruns = 2\nsteps = 4\nmethods = ["ApproxCLF-GM", "LQG"]\n[estimator]\npreset = "isas"\n'
            'type = "gaussian-sum"\nmax_components = 3\nplanning_components = 2\n'
            '[planners.ApproxCLF-GM]\ntype = "ApproxCLF"\nhorizon = 2\nmeasurement_rule = "hypotheses"\n'
            '[planners.LQG.estimator]\ntype = "ukf"\n')
    results = run_experiment(config_from_dict(tomllib.loads(text), "m.toml"), tmp_path, progress=None)
    record = results["methods"]["ApproxCLF-GM"]
    assert record["branches"] == 2 and record["tree_nodes_per_root"] == 1 + 2 + 4
    mixture = record["trajectories"]["mixture"]
    assert len(mixture["weights"][0][0]) == 3 and "mixture" not in results["methods"]["LQG"]["trajectories"]
    assert fig4_trajectories(results, tmp_path / "fig4.png").stat().st_size > 0


def test_whatever_an_unused_slot_holds_never_reaches_the_plan():
    from torchclf.planners import ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings

    system = tc.systems.tunnel()
    gaussian = tc.Gaussian(torch.tensor([[2.0, 0.1]], **F64), system.initial_cov[None])
    padded = GaussianMixture.from_gaussian(gaussian, 3)
    poisoned = GaussianMixture(padded.log_weights, padded.means.clone(), padded.covs.clone())
    poisoned.means[0, 1:] = float("nan")
    poisoned.covs[0, 2] = float("nan")
    for rule in (Expected(), Hypotheses(), SigmaPoints()):
        controls = torch.full((1, tc.tree_control_count(2, rule.branches(1, 3)), 1), 0.1, **F64)
        clean = expand_tree(tc.UKF(system), rule, padded, 2, controls=controls)
        dirty = expand_tree(tc.UKF(system), rule, poisoned, 2, controls=controls)
        assert bool(dirty.valid.all())
        torch.testing.assert_close(dirty.expected_cost, clean.expected_cost, rtol=0, atol=0)
    for planner in (ApproxCLF(system, ApproxCLFSettings(horizon=2), components=3),
                    DiscreteCLF(system, DiscreteCLFSettings(horizon=2), components=3)):
        torch.testing.assert_close(planner.plan(poisoned, 0).input, planner.plan(gaussian, 0).input)
        assert int(planner.plan(poisoned, 0).status) != 2


@pytest.mark.parametrize("rule", [Hypotheses(), SigmaPoints()])
def test_per_root_path_weights_sum_to_one_and_weigh_the_costs_to_the_expected_cost(rule):
    system = tc.systems.tunnel()
    mixture = two_hypotheses(system, batch=2, x=2.0, phi=0.3)
    L = rule.branches(1, 2)
    controls = torch.randn(2, tc.tree_control_count(3, L), 1, generator=torch.Generator().manual_seed(0), **F64) * 0.2
    tree = expand_tree(tc.UKF(system), rule, mixture, 3, controls=controls)
    assert all(w.shape == (2, L**d) for d, w in enumerate(tree.path_weights))
    for w in tree.path_weights:
        torch.testing.assert_close(w.sum(-1), torch.ones(2, **F64))
    total = sum((cost[..., 0] * w).sum(-1) for cost, w in zip(tree.stage_costs, tree.path_weights))
    total = total + (tree.terminal_costs * tree.path_weights[-1]).sum(-1)
    torch.testing.assert_close(total, tree.expected_cost)


def test_planning_over_a_mixture_with_a_negligible_second_component_is_planning_on_the_first():
    from torchclf.planners import OLF, ApproxCLF, ApproxCLFSettings

    system = tc.systems.tunnel()
    gaussian = tc.Gaussian(torch.tensor([[3.0, 0.1], [-2.0, 0.0]], **F64), system.initial_cov.expand(2, 2, 2))
    mixture = GaussianMixture(torch.tensor([[0.0, -40.0]] * 2, **F64), torch.stack([gaussian.mean, -gaussian.mean], 1),
                              torch.stack([gaussian.cov, gaussian.cov], 1))
    for planner in (ApproxCLF(system, ApproxCLFSettings(horizon=3)),
                    ApproxCLF(system, ApproxCLFSettings(horizon=3, policy="sequence")),
                    ApproxCLF(system, ApproxCLFSettings(horizon=3, measurement_rule=Hypotheses()),
                              components=2),
                    OLF(system, ApproxCLFSettings(horizon=3))):
        on_mixture = planner.plan(mixture, 0)
        planner.reset()
        on_gaussian = planner.plan(gaussian, 0)
        torch.testing.assert_close(on_mixture.input, on_gaussian.input, rtol=0, atol=1e-6)
        torch.testing.assert_close(on_mixture.expected_cost, on_gaussian.expected_cost, rtol=1e-6, atol=0)


def _first_depth_setup():
    system = tc.systems.tunnel()
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    means = torch.tensor([[[2.0, 0.1], [-2.0, -0.1]], [[4.0, 0.0], [-3.5, 0.05]]], **F64)
    covs = torch.tensor([[[0.5, 0.02], [0.02, 0.03]]], **F64).expand(2, 2, 2, 2)
    root = GaussianMixture(torch.tensor([[0.7, 0.3], [0.4, 0.6]], **F64).log(), means, covs)
    return system, ukf, root


@pytest.mark.parametrize("depths, same_as", [(3, "hypotheses"), (5, "hypotheses"), (0, "expected")])
def test_first_depth_hypotheses_equals_the_full_trees_at_the_ends(depths, same_as):
    from torchclf import FirstDepths

    system, ukf, root = _first_depth_setup()
    horizon = 3
    reference = Hypotheses() if same_as == "hypotheses" else tc.Expected()
    L = reference.branches(1, 2)
    generator = torch.Generator().manual_seed(3)
    controls = 0.2 * torch.rand(2, tc.tree_control_count(horizon, L), 1, generator=generator, **F64) - 0.1
    switched = FirstDepths(Hypotheses(), depths, tc.Expected())
    assert switched.depth_branches(1, 2, horizon) == (L,) * horizon
    full = tc.expand_tree(ukf, reference, root, horizon, controls=controls)
    mixed = tc.expand_tree(ukf, switched, root, horizon, controls=controls)
    assert torch.equal(mixed.expected_cost, full.expected_cost)


def test_first_depth_hypotheses_branch_only_where_told_and_plan():
    from torchclf import FirstDepths
    from torchclf.planners import ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings
    from torchclf.runs.config import parse_rule, rule_name

    system, ukf, root = _first_depth_setup()
    rule = FirstDepths(Hypotheses(), 2, tc.Expected())
    assert rule.depth_branches(1, 2, 4) == (2, 2, 1, 1)
    assert tc.tree_nodes(4, rule.depth_branches(1, 2, 4)) == [1, 2, 4, 4, 4]
    assert tc.tree_control_count(4, (2, 2, 1, 1)) == 1 + 2 + 4 + 4
    sequence = torch.full((2, 4, 1), 0.05, **F64)
    tree = tc.expand_tree(ukf, rule, root, 4, controls=sequence)
    assert [w.shape[-1] for w in tree.branch_weights] == [2, 2, 1, 1]
    per_node = tc.expand_tree(ukf, rule, root, 4, controls=torch.full((2, 11, 1), 0.05, **F64))
    assert torch.allclose(per_node.expected_cost, tree.expected_cost, rtol=1e-13)
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=4, measurement_rule=rule), components=2)
    result = planner.plan(root, 0)
    assert result.input.shape == (2, 1) and torch.isfinite(result.expected_cost).all()
    assert planner.branches() == [2, 2, 1, 1] and planner.tree_nodes() == 1 + 2 + 4 + 4 + 4
    discrete = DiscreteCLF(system, DiscreteCLFSettings(horizon=3, measurement_rule=FirstDepths(Hypotheses(), 1)),
                           ukf, components=2)
    assert discrete.branches() == [2, 1, 1] and torch.isfinite(discrete.plan(root, 0).expected_cost).all()
    assert parse_rule("hypotheses-2") == rule and rule_name(rule) == "hypotheses-2"
    with pytest.raises(ValueError, match="FirstDepths.depths"):
        FirstDepths(Hypotheses(), -1)
