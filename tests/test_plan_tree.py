"""A plan's tree (``plan(keep_tree=True)``, ``PlanTree``) against independent node-by-node recursions."""

import copy
import math

import numpy as np
import pytest
import torch
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter, unscented_transform

import torchclf as tc
from torchclf.beliefs.mixture import GaussianMixture
from torchclf.planners import LQG, ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings

F64 = dict(dtype=torch.float64)
GH3_NODES = np.array([-np.sqrt(3.0), 0.0, np.sqrt(3.0)])
GH3_WEIGHTS = np.array([1.0, 4.0, 1.0]) / 6.0


def breadth_first(root: dict, horizon: int, start: int, control_of, expand, terminal) -> list[dict]:
    """A tree by recursion, breadth first: ``root`` (a dict of the root's fields), then per node of depth d < N
    ``expand(node, u, k) -> (stage cost, [(branch weight, measurement, fields of the child)])`` with u =
    ``control_of(index)`` at step k = start + d, and ``terminal(node)`` the leaves' cost. Each node gets depth,
    parent, w, path, y and stage."""
    nodes = [dict(depth=0, parent=-1, y=math.nan, w=1.0, path=1.0, **root)]
    frontier = [0]
    for depth in range(horizon):
        next_frontier = []
        for index in frontier:
            node = nodes[index]
            node["stage"], children = expand(node, control_of(index), start + depth)
            for weight, y, fields in children:
                next_frontier.append(len(nodes))
                nodes.append(dict(depth=depth + 1, parent=index, y=y, w=weight, path=node["path"] * weight, **fields))
        frontier = next_frontier
    for index in frontier:
        nodes[index]["stage"] = terminal(nodes[index])
    return nodes


def filterpy_nodes(system, mean, cov, horizon, start, points, control_of):
    """The tree by recursion, one filterpy UKF per node (tc.UKF's default sigma points): a list, breadth first, of
    dicts with the node's depth, parent, measurement, branch weight, path probability, mean, cov and stage cost;
    ``points``: (offsets in innovation standard deviations, weights) of the branches, or None for Expected()'s one
    branch at h(predicted mean); ``control_of(node)`` [m]."""
    n = system.state_dim
    Q, R, QN = (system.cost.state_weight.numpy(), system.cost.input_weight.numpy(),
                system.cost.terminal_weight.numpy())
    f = lambda x, u, k: system.dynamics(torch.as_tensor(x, **F64), torch.as_tensor(u, **F64), k).numpy()  # noqa: E731
    h = lambda x, k: system.measure(torch.as_tensor(x, **F64), k).numpy()  # noqa: E731

    def expand(node, u, k):
        ukf = UnscentedKalmanFilter(dim_x=n, dim_z=1, dt=1.0, points=MerweScaledSigmaPoints(n, 0.5, 2.0, 3.0 - n),
                                    fx=lambda x, dt, u, k: f(x, u, k), hx=lambda x, k: h(x, k))
        ukf.x, ukf.P = node["mean"].copy(), node["cov"].copy()
        ukf.Q, ukf.R = system.process_noise.numpy(), system.measurement_noise.numpy()
        stage = node["mean"] @ Q @ node["mean"] + np.trace(Q @ node["cov"]) + u @ R @ u
        ukf.predict(u=u, k=k)
        y_mean, S = unscented_transform(np.array([h(s, k + 1) for s in ukf.sigmas_f]), ukf.Wm, ukf.Wc, ukf.R)
        branches = [(h(ukf.x, k + 1)[0], 1.0)] if points is None else \
            [(y_mean[0] + np.sqrt(S[0, 0]) * offset, weight) for offset, weight in zip(*points)]
        children = []
        for y, weight in branches:
            branch = copy.deepcopy(ukf)
            branch.update(np.array([y]), k=k + 1)
            children.append((weight, y, dict(mean=branch.x.copy(), cov=branch.P.copy())))
        return stage, children

    return breadth_first(dict(mean=mean, cov=cov), horizon, start, control_of, expand,
                         lambda node: node["mean"] @ QN @ node["mean"] + np.trace(QN @ node["cov"]))


def values_by_recursion(tree):
    """V of every node from the PlanTree's own stage costs, weights and structure (mean aggregation)."""
    value = tree.stage_cost.clone()
    for depth in range(tree.horizon - 1, -1, -1):
        for node in tree.at_depth(depth).tolist():
            children = tree.children(node)
            value[node] = tree.stage_cost[node] + (tree.branch_weight[children] * value[children]).sum()
    return value


@pytest.mark.parametrize("rule, horizon, points", [(tc.Expected(), 3, None),
                                                   (tc.GaussHermite(3), 2, (GH3_NODES, GH3_WEIGHTS))])
def test_the_plans_tree_equals_a_filterpy_recursion_node_by_node(rule, horizon, points):
    system = tc.systems.tunnel()
    belief = tc.Gaussian(torch.tensor([[0.8, 0.05], [-2.0, 0.1]], **F64), system.initial_cov.expand(2, 2, 2))
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=horizon, measurement_rule=rule))
    result = planner.plan(belief, 2, keep_tree=True)
    for b, tree in enumerate(result.trees):
        reference = filterpy_nodes(system, belief.mean[b].numpy(), belief.cov[b].numpy(), horizon, 2, points,
                                   lambda i: tree.control[i].numpy())
        assert tree.nodes == len(reference) == sum((1 if points is None else 3) ** d for d in range(horizon + 1))
        assert tree.step == 2 and tree.horizon == horizon
        assert tree.depth.tolist() == [r["depth"] for r in reference]
        assert tree.parent.tolist() == [r["parent"] for r in reference]
        close = lambda a, b: np.abs(np.asarray(a) - np.asarray(b)).max() <= 1e-9 * max(1.0, np.abs(b).max())  # noqa
        assert close(tree.mean.numpy(), np.array([r["mean"] for r in reference]))
        assert close(tree.cov.numpy(), np.array([r["cov"] for r in reference]))
        assert close(tree.means[:, 0].numpy(), tree.mean.numpy()) and (tree.weights == 1).all()
        assert close(tree.branch_weight.numpy(), np.array([r["w"] for r in reference]))
        assert close(tree.path_probability.numpy(), np.array([r["path"] for r in reference]))
        assert close(tree.stage_cost.numpy(), np.array([r["stage"] for r in reference]))
        assert close(tree.measurement[1:, 0].numpy(), np.array([r["y"] for r in reference[1:]]))
        assert math.isnan(tree.measurement[0, 0])
        leaves = tree.depth == horizon
        assert torch.isnan(tree.control[leaves]).all() and torch.isfinite(tree.control[~leaves]).all()
        assert torch.allclose(values_by_recursion(tree), tree.value, rtol=1e-12, atol=0)
        assert tree.expected_cost == float(result.expected_cost[b])
        assert float(tree.control[0, 0]) == float(result.input[b, 0])
        assert tree.candidate_names == ("lqg", "warm", "mirrored", "probe+", "probe-")
        assert tree.candidate_costs[tree.chosen] == tree.candidate_costs.min()
        inner = tree.violation[~leaves]  # of the prediction each control leads to; none below a leaf
        assert tree.violation.shape == (tree.nodes, 1) and bool(((inner >= 0) & (inner <= 1)).all())
        assert torch.isnan(tree.violation[leaves]).all() and torch.equal(inner[:, 0], tree.violation_mixture[~leaves])
        assert tree.valid.all() and tree.penalty is None and tree.held is None and not tree.failed


def hypotheses_nodes(ukf, weights, components, horizon, start, control_of):
    """Hypotheses() on a mixture by recursion: per node (weights, components), one UKF call per component and
    branch; branch j is measured at h(mean of predicted component j) with weight w_j."""

    def expand(node, u, k):
        stage = sum(w * float(ukf.expected_stage_cost(c, u, k)) for w, c in zip(node["weights"], node["components"]))
        predicted = [ukf.predict(c, u, k) for c in node["components"]]
        children = []
        for w_branch, hypothesis in zip(node["weights"], predicted):
            y = ukf.system.measure(hypothesis.mean, k + 1)
            posts, logs = [], []
            for w, c in zip(node["weights"], predicted):
                prediction = ukf.predict_measurement(c, k + 1)
                posts.append(ukf.correct(c, prediction, y))
                mvn = torch.distributions.MultivariateNormal(prediction.mean, prediction.cov)
                logs.append(math.log(w) + float(mvn.log_prob(y)))
            top = max(logs)
            new = [math.exp(v - top) for v in logs]
            children.append((w_branch, y, dict(weights=[v / sum(new) for v in new], components=posts)))
        return stage, children

    return breadth_first(dict(weights=weights, components=components), horizon, start, control_of, expand,
                         lambda node: sum(w * float(ukf.expected_terminal_cost(c))
                                          for w, c in zip(node["weights"], node["components"])))


def test_a_mixtures_plan_tree_with_hypotheses_equals_a_per_component_recursion():
    system = tc.systems.tunnel()
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    mixture = GaussianMixture(torch.tensor([[0.7, 0.3]], **F64).log(), torch.tensor([[[3.0, 0.1], [-3.0, -0.1]]], **F64),
                              system.initial_cov.expand(1, 2, 2, 2).clone())
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=3, measurement_rule=tc.Hypotheses()), estimator=ukf,
                        components=2)
    result = planner.plan(mixture, 1, keep_tree=True)
    tree = result.trees[0]
    components = [tc.Gaussian(mixture.means[0, i], mixture.covs[0, i]) for i in range(2)]
    reference = hypotheses_nodes(ukf, [0.7, 0.3], components, 3, 1, lambda i: tree.control[i])
    assert tree.nodes == len(reference) == 1 + 2 + 4 + 8
    assert tree.parent.tolist() == [r["parent"] for r in reference]
    for i, r in enumerate(reference):
        assert torch.allclose(tree.weights[i], torch.tensor(r["weights"], **F64), rtol=0, atol=1e-12), i
        for j, c in enumerate(r["components"]):
            assert torch.allclose(tree.means[i, j], c.mean, rtol=1e-10, atol=1e-12), (i, j)
            assert torch.allclose(tree.covs[i, j], c.cov, rtol=1e-10, atol=1e-14), (i, j)
        assert abs(float(tree.branch_weight[i]) - r["w"]) <= 1e-12 and abs(float(tree.path_probability[i]) - r["path"]) <= 1e-12
        assert abs(float(tree.stage_cost[i]) - r["stage"]) <= 1e-10 * abs(r["stage"]), i
        if i:
            assert torch.allclose(tree.measurement[i], r["y"], rtol=1e-12, atol=0), i
    assert torch.allclose(values_by_recursion(tree), tree.value, rtol=1e-12, atol=0)
    # the plan evaluated its 5 candidates in one batch, the tree its choice alone: equal up to rounding
    assert abs(tree.expected_cost - float(result.expected_cost[0])) <= 1e-13 * tree.expected_cost
    assert tree.violation.shape == (15, 2)


def test_the_tree_search_keeps_the_branch_of_the_inputs_it_chose():
    system = tc.systems.tunnel()
    planner = DiscreteCLF(system, DiscreteCLFSettings(horizon=2, measurement_rule=tc.GaussHermite(3)))
    belief = tc.Gaussian(torch.tensor([[0.8, 0.05]], **F64), system.initial_cov.expand(1, 2, 2))
    result = planner.plan(belief, 0, keep_tree=True)
    tree = result.trees[0]
    assert tree.nodes == 1 + 3 + 9 and float(tree.control[0, 0]) == float(result.input[0, 0])
    assert torch.allclose(values_by_recursion(tree), tree.value, rtol=1e-12, atol=0)
    assert tree.expected_cost == float(result.expected_cost[0])
    assert len(tree.candidate_costs) == planner.inputs.shape[0] == len(tree.candidate_names)
    assert float(tree.candidate_costs[tree.chosen]) == float(tree.candidate_costs.min()) == tree.expected_cost
    # every inner node's control is the input with the least cost-to-go below it: rebuild one node's alternatives
    inputs = planner.inputs
    node = int(tree.at_depth(1)[0])
    child = tc.Gaussian(tree.mean[node:node + 1], tree.cov[node:node + 1])
    alternatives = [float(tc.expand_tree(planner.ukf, tc.GaussHermite(3), child, 1, controls=u.view(1, 1, 1),
                                          start_step=1).expected_cost) for u in inputs]
    assert abs(min(alternatives) - float(tree.value[node])) <= 1e-12 * abs(float(tree.value[node]))
    assert inputs[int(np.argmin(alternatives)), 0] == tree.control[node, 0]


def test_keeping_the_tree_changes_nothing_else_and_planners_without_one_say_so():
    system = tc.systems.tunnel()
    belief = tc.Gaussian(system.initial_mean.expand(2, 2).clone(), system.initial_cov.expand(2, 2, 2).clone())
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=4))
    plain = planner.plan(belief, 0)
    planner.reset()
    kept = planner.plan(belief, 0, keep_tree=True)
    assert plain.trees is None and len(kept.trees) == 2
    for field in ("input", "status", "iterations", "expected_cost"):
        assert torch.equal(getattr(plain, field), getattr(kept, field)), field
    assert not any(t.requires_grad for t in (kept.trees[0].mean, kept.trees[0].value, kept.trees[0].control))
    with pytest.raises(ValueError, match="LQG builds no belief tree"):
        LQG(system).plan(belief, 0, keep_tree=True)
    with pytest.raises(ValueError, match="keep_tree must be true or false"):
        planner.plan(belief, 0, keep_tree="yes")


def mirror_pair(system):
    return GaussianMixture(torch.tensor([[0.8, 0.2]], **F64).log(), torch.tensor([[[3.0, 0.1], [-3.0, -0.1]]], **F64),
                           4 * system.initial_cov.expand(1, 2, 2, 2).clone())


@pytest.mark.parametrize("prediction", ["tree", "open-loop", "hypothesis"])
def test_the_trees_violation_is_what_the_chance_constraint_saw(prediction):
    """The largest P(violation | component) over the tree's reachable nodes is the plan's own planned violation, on
    the beliefs its chance constraint was evaluated on; the held hypotheses are those above the floor."""
    system = tc.systems.tunnel(crash_limit=5.0)
    chance = tc.ChanceConstraint(epsilon=0.05, method="penalty", prediction=prediction, hypothesis_floor=0.1)
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=3, measurement_rule=tc.GaussHermite(3), chance=chance),
                        components=2)
    result = planner.plan(mirror_pair(system), 0, keep_tree=True)
    tree = result.trees[0]
    reach = (tree.path_probability > 0)[:, None] & torch.isfinite(tree.violation)
    largest = torch.where(reach, tree.violation, torch.full_like(tree.violation, -1.0)).amax(0)
    assert torch.allclose(largest, result.violation[0], rtol=1e-12, atol=1e-15)
    assert tree.penalty is not None and bool((tree.penalty[tree.depth < 3] >= 0).all())
    assert tree.held.shape == (tree.nodes, 2)
    inner = tree.depth < 3
    if prediction == "tree":  # the prediction keeps the node's weights
        assert torch.equal(tree.held[inner], tree.weights[inner] > 0.1)
    else:  # open-loop and per-hypothesis beliefs keep the root's weights (0.8, 0.2)
        assert bool(tree.held[inner].all())
    assert not tree.held[~inner].any()
    assert torch.allclose(tree.violation_mixture[inner], (tree.violation[inner] * (
        tree.weights[inner] if prediction == "tree" else tree.weights[:1])).sum(-1), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("floor_at", ["node", "root"])
def test_a_hypothesis_below_the_floor_is_released_and_the_root_holds_it_with_floor_at_root(floor_at):
    system = tc.systems.tunnel(crash_limit=5.0)
    chance = tc.ChanceConstraint(epsilon=0.05, method="penalty", hypothesis_floor=0.1, floor_at=floor_at)
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=3, chance=chance), components=2)
    light = GaussianMixture(torch.tensor([[0.95, 0.05]], **F64).log(), mirror_pair(system).means,
                            mirror_pair(system).covs)
    tree = planner.plan(light, 0, keep_tree=True).trees[0]
    inner = tree.depth < 3
    assert tree.held[0].tolist() == [True, False]  # the 5% hypothesis is below the floor at the root
    assert torch.equal(tree.held[inner, 1], tree.weights[inner, 1] > 0.1) if floor_at == "node" else \
        bool(tree.held[inner, 0].all())


@pytest.mark.parametrize("planner, belief", [
    ("firstdepths", "gaussian"), ("olf", "gaussian"), ("discrete-hypotheses", "mixture"),
    ("firstdepths-hypotheses", "mixture")])
def test_plan_trees_add_up_for_every_tree_layout(planner, belief):
    """Varying branches per depth, no anticipated measurement, an input set over per-node branch weights: each
    node's value is its stage cost plus its children's, weighted, and the path probabilities sum to 1 per depth."""
    system = tc.systems.tunnel()
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    root = mirror_pair(system) if belief == "mixture" else \
        tc.Gaussian(torch.tensor([[0.8, 0.05]], **F64), system.initial_cov.expand(1, 2, 2))
    components = 2 if belief == "mixture" else 1
    built = {"firstdepths": lambda: ApproxCLF(system, ApproxCLFSettings(
                 horizon=3, measurement_rule=tc.FirstDepths(tc.GaussHermite(3), 1, tc.Expected())), estimator=ukf),
             "olf": lambda: tc.planners.OLF(system, ApproxCLFSettings(horizon=3), estimator=ukf),
             "discrete-hypotheses": lambda: DiscreteCLF(system, DiscreteCLFSettings(
                 horizon=2, measurement_rule=tc.Hypotheses()), estimator=ukf, components=2),
             "firstdepths-hypotheses": lambda: ApproxCLF(system, ApproxCLFSettings(
                 horizon=3, measurement_rule=tc.FirstDepths(tc.Hypotheses(), 1, tc.Expected())), estimator=ukf,
                 components=components)}[planner]()
    result = built.plan(root, 1, keep_tree=True)
    tree = result.trees[0]
    assert torch.allclose(values_by_recursion(tree), tree.value, rtol=1e-12, atol=0)
    assert abs(tree.expected_cost - float(result.expected_cost[0])) <= 1e-12 * tree.expected_cost
    for depth in range(tree.horizon + 1):
        assert abs(float(tree.path_probability[tree.at_depth(depth)].sum()) - 1.0) <= 1e-12
    assert float(tree.control[0, 0]) == float(result.input[0, 0])
    if planner == "olf":
        assert torch.isnan(tree.measurement).all() and tree.nodes == 4


def test_keep_tree_and_keep_trees_refuse_what_they_cannot_take():
    system = tc.systems.tunnel()
    planner = ApproxCLF(system, ApproxCLFSettings(horizon=2))
    controller = tc.Controller(system, planner)
    controller.reset()
    with pytest.raises(ValueError, match="keep_tree must be true or false"):
        controller.plan(controller.estimate, 0, keep_tree="no")
    with pytest.raises(ValueError, match="keep_trees must be a collection of steps"):
        tc.simulate(system, planner, 1, 2, 0, keep_trees=5)
    with pytest.raises(ValueError, match=r"keep_trees must be steps in 0..1"):
        tc.simulate(system, planner, 1, 2, 0, keep_trees=[2])
    with pytest.raises(ValueError, match="LQG builds no belief tree"):
        tc.simulate(system, LQG(system), 1, 2, 0, keep_trees=[0])
    result = tc.simulate(system, planner, 2, 3, 0, keep_trees=[1], stop_after=2)
    assert set(result.trees) == {1} and len(result.trees[1]) == 2 and result.steps == 2 and not result.complete
    full = tc.simulate(system, planner, 2, 3, 0)
    assert torch.equal(full.inputs[:, :2], result.inputs)  # the first steps of the full simulation, bit for bit
