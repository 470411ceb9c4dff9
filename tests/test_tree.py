"""The belief-tree kernel against deliberately naive per-node references."""

import copy

import numpy as np
import pytest
import torch
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter, unscented_transform

import torchclf as tc
from brute_force import value
from reference_systems import ALL

GH3_NODES = np.array([-np.sqrt(3.0), 0.0, np.sqrt(3.0)])
GH3_WEIGHTS = np.array([1.0, 4.0, 1.0]) / 6.0


def roots(system, means):
    means = torch.as_tensor(means, dtype=system.dtype)
    n = system.state_dim
    return tc.Gaussian(means, system.initial_cov.expand(means.shape[0], n, n))


# ----------------------------------------------------------------- naive reference
class NaiveTree:
    """One filterpy UKF per node, recursing over the tree (tunnel, 3-point Gauss-Hermite)."""

    def __init__(self, ref, horizon, aggregation="mean"):
        self.ref, self.horizon, self.aggregation = ref, horizon, aggregation
        s = ref.system
        self.Q, self.R = s.cost.state_weight.numpy(), s.cost.input_weight.numpy()
        self.QN = s.cost.terminal_weight.numpy()

    def filter(self, mean, cov):
        s = self.ref.system
        n = s.state_dim
        ukf = UnscentedKalmanFilter(dim_x=n, dim_z=1, dt=1.0, points=MerweScaledSigmaPoints(n, 0.5, 2.0, 3.0 - n),
                                    fx=lambda x, dt, u, k: self.ref.f_np(x, u, k), hx=lambda x, k: self.ref.h_np(x, k))
        ukf.x, ukf.P = mean.copy(), cov.copy()
        ukf.Q, ukf.R = s.process_noise.numpy(), s.measurement_noise.numpy()
        return ukf

    def value(self, mean, cov, depth, index, control_of):
        if depth == self.horizon:
            return mean @ self.QN @ mean + np.trace(self.QN @ cov)
        u = control_of(depth, index)
        stage = mean @ self.Q @ mean + np.trace(self.Q @ cov) + u @ self.R @ u
        ukf = self.filter(mean, cov)
        ukf.predict(u=u, k=depth)
        sigmas_h = np.array([self.ref.h_np(s, depth + 1) for s in ukf.sigmas_f])
        y_mean, S = unscented_transform(sigmas_h, ukf.Wm, ukf.Wc, ukf.R)
        children = []
        for j, node in enumerate(GH3_NODES):
            branch = copy.deepcopy(ukf)
            branch.update(y_mean + np.sqrt(S[0, 0]) * node, k=depth + 1)
            children.append(self.value(branch.x, branch.P, depth + 1, index * 3 + j, control_of))
        children = np.array(children)
        if self.aggregation.startswith("cvar-"):
            return stage + rockafellar_uryasev(children, GH3_WEIGHTS, float(self.aggregation[5:]))
        return stage + (children @ GH3_WEIGHTS if self.aggregation == "mean" else children.max())


def rockafellar_uryasev(values, weights, alpha):
    """CVaR_alpha of a discrete cost = min over t of t + E[(V - t)+] / alpha (Rockafellar & Uryasev 2000); the
    objective is piecewise linear in t with its minimum at one of the values."""
    return min(t + weights @ np.maximum(values - t, 0.0) / alpha for t in values)


def per_node_controls(rng, batch, horizon, branches):
    return torch.as_tensor(rng.uniform(-0.2, 0.2, (batch, tc.tree_control_count(horizon, branches), 1)))


# ----------------------------------------------------------------------- tests
@pytest.mark.parametrize("aggregation", ["mean", "worst", "cvar-0.3", "cvar-0.9"])
def test_expected_cost_equals_naive_recursion(aggregation, rng):
    ref = ALL["tunnel"]()
    horizon, means = 3, [[2.0, 0.05], [-4.0, 0.1]]
    controls = per_node_controls(rng, 2, horizon, 3)
    tree = tc.expand_tree(tc.UKF(ref.system), tc.GaussHermite(3), roots(ref.system, means), horizon,
                          controls=controls, aggregation=aggregation)
    naive = NaiveTree(ref, horizon, aggregation)
    offsets = np.cumsum([0] + [3**d for d in range(horizon)])
    for b, mean in enumerate(means):
        value = naive.value(np.array(mean), ref.system.initial_cov.numpy(), 0, 0,
                            lambda depth, i: controls[b, offsets[depth] + i].numpy())
        assert abs(tree.expected_cost[b].item() - value) <= 1e-10


def test_mean_aggregation_is_the_path_weighted_sum(rng):
    system = ALL["tunnel"]().system
    tree = tc.expand_tree(tc.UKF(system), tc.SigmaPoints(), roots(system, [[1.0, 0.0]]), 3,
                          controls=per_node_controls(rng, 1, 3, 3))
    total = sum((cost[..., 0] * w).sum(-1) for cost, w in zip(tree.stage_costs, tree.path_weights))
    total = total + (tree.terminal_costs * tree.path_weights[-1]).sum(-1)
    torch.testing.assert_close(total, tree.expected_cost, rtol=1e-13, atol=0)


@pytest.mark.parametrize("rule", [tc.Expected(), tc.SigmaPoints(), tc.GaussHermite(2), tc.NoMeasurement()])
def test_path_weights_sum_to_one_and_shapes(rule, rng):
    system = ALL["unicycle"]().system
    branches = rule.branches(system.measurement_dim)
    horizon = 2
    controls = torch.full((3, tc.tree_control_count(horizon, branches), 2), 0.1, dtype=torch.float64)
    tree = tc.expand_tree(tc.UKF(system), rule, roots(system, system.initial_mean.expand(3, 3)), horizon,
                          controls=controls)
    for depth, (belief, weights) in enumerate(zip(tree.beliefs, tree.path_weights)):
        assert belief.batch_shape == (3, branches**depth) and weights.shape == (branches**depth,)
        torch.testing.assert_close(weights.sum(), torch.tensor(1.0, dtype=torch.float64))
    assert tree.expected_cost.shape == (3,) and tree.valid.all()


def test_expected_rule_equals_sequential_ukf_rollout(rng):
    system = ALL["pendulum"]().system
    ukf, horizon = tc.UKF(system), 6
    controls = torch.as_tensor(rng.uniform(-1, 1, (2, horizon, 1)))
    root = roots(system, [[0.8, 0.0], [-0.3, 0.5]])
    tree = tc.expand_tree(ukf, tc.Expected(), root, horizon, controls=controls)
    belief, total = root, 0.0
    for k in range(horizon):
        total = total + ukf.expected_stage_cost(belief, controls[:, k], k)
        belief = ukf.predict(belief, controls[:, k], k)
        belief = ukf.update(belief, system.measure(belief.mean, k + 1), k + 1)
        torch.testing.assert_close(tree.beliefs[k + 1].mean[:, 0], belief.mean, rtol=0, atol=1e-12)
        torch.testing.assert_close(tree.beliefs[k + 1].cov[:, 0], belief.cov, rtol=0, atol=1e-12)
    total = total + ukf.expected_terminal_cost(belief)
    torch.testing.assert_close(tree.expected_cost, total, rtol=0, atol=1e-12)


def test_sequence_controls_equal_per_node_controls_repeated(rng):
    system = ALL["tunnel"]().system
    horizon = 3
    sequence = torch.as_tensor(rng.uniform(-0.2, 0.2, (2, horizon, 1)))
    per_node = torch.cat([sequence[:, d:d + 1].expand(-1, 3**d, -1) for d in range(horizon)], dim=1)
    ukf, root = tc.UKF(system), roots(system, [[1.0, 0.0], [3.0, 0.1]])
    a = tc.expand_tree(ukf, tc.GaussHermite(3), root, horizon, controls=sequence)
    b = tc.expand_tree(ukf, tc.GaussHermite(3), root, horizon, controls=per_node)
    torch.testing.assert_close(a.expected_cost, b.expected_cost, rtol=1e-14, atol=0)


def test_input_set_tree_equals_brute_force_min():
    """(M*L)**d nodes per depth, and V = min_u [g + sum_j w_j V(child)] by explicit enumeration."""
    system = ALL["tunnel"]().system
    ukf, rule, horizon = tc.UKF(system), tc.GaussHermite(3), 2
    input_set = torch.tensor([[-0.2], [0.0], [0.2]], dtype=torch.float64)
    root = roots(system, [[2.0, 0.0]])
    tree = tc.expand_tree(ukf, rule, root, horizon, input_set=input_set)
    assert [b.batch_shape[1] for b in tree.beliefs] == [1, 9, 81]

    torch.testing.assert_close(tree.expected_cost, value(ukf, rule, input_set, root, 0, horizon), rtol=0, atol=1e-12)
    assert tree.root_values.shape == (1, 3)
    torch.testing.assert_close(tree.root_values.amin(-1), tree.expected_cost)


def test_gradcheck_small_tree(rng):
    system = ALL["tunnel"]().system
    ukf, root = tc.UKF(system), roots(system, [[2.0, 0.05], [-3.0, 0.0]])
    controls = per_node_controls(rng, 2, 2, 3).requires_grad_(True)
    cost = lambda u: tc.expand_tree(ukf, tc.GaussHermite(3), root, 2, controls=u).expected_cost  # noqa: E731
    assert torch.autograd.gradcheck(cost, (controls,), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradients_of_batched_roots_equal_single_root_gradients(rng):
    system = ALL["tunnel"]().system
    ukf, horizon = tc.UKF(system), 3
    means = [[2.0, 0.05], [-3.0, 0.0], [0.5, -0.1], [6.0, 0.2]]
    controls = per_node_controls(rng, 4, horizon, 3).requires_grad_(True)
    tc.expand_tree(ukf, tc.GaussHermite(3), roots(system, means), horizon, controls=controls).expected_cost.sum().backward()
    for b, mean in enumerate(means):
        single = controls[b:b + 1].detach().clone().requires_grad_(True)
        tc.expand_tree(ukf, tc.GaussHermite(3), roots(system, [mean]), horizon, controls=single).expected_cost.sum().backward()
        torch.testing.assert_close(controls.grad[b], single.grad[0], rtol=1e-12, atol=1e-14)


def test_float32_stays_close_to_float64(rng):
    horizon = 5
    controls = per_node_controls(rng, 3, horizon, 3)
    costs = {}
    for dtype in (torch.float64, torch.float32):
        system = tc.systems.tunnel(dtype=dtype)
        root = roots(system, [[5.0, 0.0], [1.0, 0.1], [-2.0, -0.05]])
        tree = tc.expand_tree(tc.UKF(system), tc.GaussHermite(3), root, horizon, controls=controls.to(dtype))
        assert tree.expected_cost.dtype == dtype and tree.beliefs[-1].cov.dtype == dtype
        costs[dtype] = tree.expected_cost.double()
    torch.testing.assert_close(costs[torch.float32], costs[torch.float64], rtol=1e-4, atol=0)


def test_bad_controls_are_rejected_with_the_expected_shapes():
    system = tc.systems.tunnel()
    ukf, root = tc.UKF(system), roots(system, [[1.0, 0.0]])
    with pytest.raises(ValueError, match=r"T=13"):
        tc.expand_tree(ukf, tc.GaussHermite(3), root, 3, controls=torch.zeros(1, 5, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="exactly one"):
        tc.expand_tree(ukf, tc.Expected(), root, 3)
    with pytest.raises(ValueError, match="horizon"):
        tc.expand_tree(ukf, tc.Expected(), root, 0, controls=torch.zeros(1, 0, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="batch shape"):
        tc.expand_tree(ukf, tc.Expected(), root[0], 1, controls=torch.zeros(1, 1, 1, dtype=torch.float64))


def test_cvar_is_the_mean_at_one_and_the_worst_branch_near_zero_on_a_tree(rng):
    ref = ALL["tunnel"]()
    horizon, means = 3, [[2.0, 0.05], [-4.0, 0.1]]
    controls = per_node_controls(rng, 2, horizon, 3)
    ukf, rule, root = tc.UKF(ref.system), tc.GaussHermite(3), roots(ref.system, means)
    tree = {a: tc.expand_tree(ukf, rule, root, horizon, controls=controls, aggregation=a)
            for a in ("mean", "worst", "cvar-1", "cvar-1e-9", "cvar-0.5")}
    assert torch.allclose(tree["cvar-1"].expected_cost, tree["mean"].expected_cost, rtol=1e-12, atol=0)
    assert torch.allclose(tree["cvar-1e-9"].expected_cost, tree["worst"].expected_cost, rtol=1e-12, atol=0)
    assert (tree["mean"].expected_cost < tree["cvar-0.5"].expected_cost).all()
    assert (tree["cvar-0.5"].expected_cost < tree["worst"].expected_cost).all()


def test_cvar_by_hand_with_weights_per_node_and_zero_weight_branches():
    from torchclf.tree.rules import aggregate

    values = torch.tensor([[1.0, 2.0, 3.0], [5.0, 9.0, 4.0]], dtype=torch.float64)
    weights = torch.tensor([[0.5, 0.3, 0.2], [0.5, 0.0, 0.5]], dtype=torch.float64)
    # row 0, alpha 0.4: all of 3 (0.2) and 0.2 of 2: (0.6 + 0.4) / 0.4 = 2.5; row 1: 9 has no weight, so 0.4 of 5
    assert aggregate(values, weights, "cvar-0.4").tolist() == pytest.approx([2.5, 5.0])
    assert aggregate(values, weights, "cvar-1").tolist() == pytest.approx([1.7, 4.5])
    controls = values.clone().requires_grad_()
    aggregate(controls, weights, "cvar-0.4").sum().backward()
    assert controls.grad.flatten().tolist() == pytest.approx([0.0, 0.5, 0.5, 1.0, 0.0, 0.0])
    for bad in ("cvar-0", "cvar-1.5", "cvar-x", "cvar", "median", "cvar- 0.5", "cvar-+1", "cvar-0.2_5"):
        with pytest.raises(ValueError, match="cvar-ALPHA"):
            aggregate(values, weights, bad)
    with pytest.raises(ValueError, match="ApproxCLFSettings.aggregation"):
        tc.planners.ApproxCLFSettings(aggregation="cvar-2")
    # over one branch per node, any aggregation is the mean: refused rather than silently the mean
    from torchclf.tree.rules import Expected, FirstDepths, Hypotheses, NoMeasurement
    for rule in (Expected(), NoMeasurement(), FirstDepths(Expected(), 2, Expected())):
        for settings in (tc.planners.ApproxCLFSettings, tc.planners.DiscreteCLFSettings):
            with pytest.raises(ValueError, match="one branch per node, is the mean"):
                settings(aggregation="cvar-0.2", measurement_rule=rule)
            with pytest.raises(ValueError, match="one branch per node"):
                settings(aggregation="worst", measurement_rule=rule)
            settings(aggregation="mean", measurement_rule=rule)
    tc.planners.ApproxCLFSettings(aggregation="cvar-0.2", measurement_rule=FirstDepths(Hypotheses(), 2, Expected()))


def test_tree_sizes_take_one_branch_count_of_any_integer_type_or_one_per_depth():
    assert tc.tree_control_count(3, np.int64(2)) == 7 == tc.tree_control_count(3, (2, 2, 2))
    assert tc.tree_nodes(3, np.int64(2), 2) == [1, 4, 16, 64]
    assert tc.tree_nodes(3, (3, 1, 2)) == [1, 3, 3, 6]
    with pytest.raises(ValueError, match="one L per depth"):
        tc.tree_control_count(3, (2, 2))


@pytest.mark.parametrize("rule, components, aggregation", [(tc.Expected(), 1, "mean"), (tc.NoMeasurement(), 1, "worst"),
                                                           (tc.Expected(), 2, "cvar-0.5")])
def test_a_chain_rolls_out_flat_with_the_numbers_and_layout_of_the_general_tree(rule, components, aggregation,
                                                                                monkeypatch):
    """A tree of one branch per node (``kernel._expand_chain``) keeps its nodes one flat batch; its tree, cost and
    gradient are bit for bit those of the general layout (``_is_chain`` patched off)."""
    from torchclf.tree import kernel

    system, horizon, batch = tc.systems.tunnel(), 4, 3
    ukf = tc.UKF(system, tc.UnscentedSettings.isas())
    generator = torch.Generator().manual_seed(7)
    means = system.initial_mean + torch.randn(batch, 2, dtype=torch.float64, generator=generator)
    if components == 1:
        root = tc.Gaussian(means, system.initial_cov.expand(batch, 2, 2))
    else:
        root = tc.GaussianMixture(torch.tensor([0.7, 0.3], dtype=torch.float64).log().expand(batch, 2),
                                  torch.stack([means, -means], 1), system.initial_cov.expand(batch, 2, 2, 2))
    controls = 0.1 * torch.randn(batch, horizon, 1, dtype=torch.float64, generator=generator)

    def rolled(chain):
        monkeypatch.setattr(kernel, "_is_chain", kernel._is_chain if chain else (lambda *args: False))
        leaf = controls.detach().requires_grad_(True)
        tree = tc.expand_tree(ukf, rule, root, horizon, controls=leaf, aggregation=aggregation)
        return tree, torch.autograd.grad(tree.expected_cost.sum(), leaf)[0]

    assert kernel._is_chain(controls, None, horizon, 1) and not kernel._is_chain(controls, None, horizon, 3)
    (chain, chain_grad), (general, general_grad) = rolled(True), rolled(False)
    assert torch.equal(chain.expected_cost, general.expected_cost) and torch.equal(chain_grad, general_grad)
    assert torch.equal(chain.valid, general.valid) and torch.equal(chain.root_values, general.root_values)
    for name in ("path_weights", "stage_costs", "node_values"):
        for ours, theirs in zip(getattr(chain, name), getattr(general, name), strict=True):
            assert ours.shape == theirs.shape and torch.equal(ours, theirs), name
    for name in ("beliefs", "predicted"):
        for ours, theirs in zip(getattr(chain, name), getattr(general, name), strict=True):
            assert ours.batch_shape == theirs.batch_shape, name
            for a, b in zip(kernel._parts(ours), kernel._parts(theirs)):
                assert torch.equal(a, b), name
    for ours, theirs in zip(chain.branch_weights, general.branch_weights, strict=True):
        assert torch.equal(ours.expand_as(theirs), theirs)


def test_chain_blocks_divide_the_horizon():
    from torchclf.tree.kernel import CompiledChain, chain_block

    assert [chain_block(n) for n in (1, 2, 3, 4, 10, 7)] == [1, 2, 1, 2, 2, 1]
    assert chain_block(10, 5) == 5 and chain_block(8, 5) == 4 and chain_block(9, 5) == 3
    system = tc.systems.tunnel()
    with pytest.raises(ValueError, match="block must divide the horizon 10"):
        CompiledChain(tc.UKF(system), tc.Expected(), 10, block=3)


def test_compiled_trees_keep_inductor_artifacts_in_torchclfs_cache_folder_unless_the_user_chose_one(tmp_path):
    """One fresh process (its first choice is the real one, as a user's process makes it) tries four settings in
    turn, the process's choice forgotten between them: torchclf's folder, a user's TORCHINDUCTOR_CACHE_DIR, a
    relative TORCHCLF_CACHE, and a folder that cannot be made (inductor's own, with a warning)."""
    import json as json_
    import os
    import subprocess
    import sys

    (tmp_path / "a-file").write_text("")
    cases = [{"TORCHCLF_CACHE": str(tmp_path / "cache")},
             {"TORCHCLF_CACHE": str(tmp_path / "cache"), "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "mine")},
             {"TORCHCLF_CACHE": "cache"}, {"TORCHCLF_CACHE": str(tmp_path / "a-file")}]
    probe = ("import json, os, sys, torchclf as tc\n"
             "from torchclf.tree import kernel\n"
             "default = os.environ.pop('TORCHINDUCTOR_CACHE_DIR', None)\n"
             "for case in json.loads(sys.argv[1]):\n"
             "    kernel._CACHE_SET.clear()\n"
             "    os.environ.pop('TORCHINDUCTOR_CACHE_DIR', None)\n"
             "    os.environ.update(case)\n"
             "    kernel.CompiledChain(tc.UKF(tc.systems.tunnel()), tc.Expected(), 2)\n"
             "    print(os.environ.get('TORCHINDUCTOR_CACHE_DIR', default), flush=True)\n")
    env = {k: v for k, v in os.environ.items() if k not in ("TORCHINDUCTOR_CACHE_DIR", "TORCHCLF_CACHE")}
    done = subprocess.run([sys.executable, "-c", probe, json_.dumps(cases)], env=env, cwd=tmp_path,
                          capture_output=True, text=True, check=True)
    ours, theirs, relative, fallback = done.stdout.split()
    assert ours == str(tmp_path / "cache" / "inductor") and (tmp_path / "cache" / "inductor").is_dir()
    assert theirs == str(tmp_path / "mine")
    assert relative == str(tmp_path / "cache" / "inductor")
    assert "torchinductor" in fallback and "cannot create the compile cache folder" in done.stderr
