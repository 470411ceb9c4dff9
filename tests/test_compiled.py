"""The compiled belief-tree depth step (``tree.CompiledDepthStep``) and whole chain (``tree.CompiledChain``) against
the eager kernel.

Each filter, rule and belief kind compiles once (about half a minute on a cold cache), so the tests share two
compiled steps: a linear-Gaussian system with Gauss-Hermite 3 branches (trees, a planner and a closed loop) and
the tunnel's mixture tree with Hypotheses branching; and one compiled chain block of two depths, the tunnel's with
Expected() (trees over four steps, planners, and ``torchclf compile``). ``fullgraph=True`` makes
any graph break (a host synchronisation such as ``bool(tensor)`` in the kernel) an error here.
"""

from dataclasses import replace

import pytest
import torch
import torch._dynamo

import torchclf as tc
from torchclf.planners import ApproxCLF, ApproxCLFSettings
from torchclf.sim.closed_loop import simulate
from torchclf.tree.kernel import CompiledChain, CompiledDepthStep

from helpers import linear_system
from torchclf import ProjectedNewton

RTOL = 1e-12

# each belief kind compiles for a minute or more on a cold cache; one xdist worker runs them all, so that they share
# the compiled steps (a process compiles each once) instead of compiling them again on every worker
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("compiled")]


@pytest.fixture(scope="module")
def tunnel():
    return tc.systems.tunnel()


def objective(ukf, rule, root, controls, horizon, step):
    leaf = controls.detach().requires_grad_(True)
    tree = tc.expand_tree(ukf, rule, root, horizon, controls=leaf, step=step)
    grad, = torch.autograd.grad(tree.expected_cost.sum(), leaf)
    return tree.expected_cost.detach(), grad, tree.valid


def assert_relatively_close(actual, expected, rtol=RTOL):
    scale = expected.abs().max().clamp_min(1.0)
    assert float((actual - expected).abs().max()) <= rtol * float(scale)


def random_controls(batch, count, seed=0):
    return 0.15 * torch.randn(batch, count, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module")
def linear():
    return linear_system()


GH3 = tc.GaussHermite(3)


def test_compiled_tree_equals_eager_on_gauss_hermite_branches_for_any_batch(linear):
    """The linear system's model is written with matrix products (``u @ B.T`` with one input, which inductor turns
    into a broadcast below 32 elements): after the first tree, every batch, depth (1 to 63 rows) and evaluation
    without a gradient still runs on the one graph, so a recompile is an error here."""
    ukf, rule, horizon = tc.UKF(linear), GH3, 3
    step = CompiledDepthStep.shared(ukf, rule)
    assert CompiledDepthStep.shared(tc.UKF(linear), rule) is step  # the same system: one shared step
    T = tc.tree_control_count(horizon, 3)
    for batch in (4, 1, 7):
        means = linear.initial_mean + torch.randn(batch, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(batch))
        root = tc.Gaussian(means, linear.initial_cov.expand(batch, 2, 2))
        controls = random_controls(batch, T, batch)
        with torch._dynamo.config.patch(error_on_recompile=batch != 4):
            compiled = objective(ukf, rule, root, controls, horizon, step)
            with torch.no_grad():
                value = tc.expand_tree(ukf, rule, root, horizon, controls=controls, step=step).expected_cost
        eager = objective(ukf, rule, root, controls, horizon, None)
        assert_relatively_close(compiled[0], eager[0])
        assert_relatively_close(compiled[1], eager[1])
        assert_relatively_close(value, eager[0])
        assert not value.requires_grad
        assert torch.equal(compiled[2], eager[2])
    assert step.compiled_cases == ["gaussian torch.float64 cpu"] and step.compile_seconds > 0
    with pytest.raises(ValueError, match="another filter or measurement rule"):
        tc.expand_tree(ukf, tc.Expected(), root, horizon, controls=controls[:, :horizon], step=step)


def test_compiled_tree_equals_eager_on_a_mixture_with_hypotheses_branching_without_recompiling(tunnel):
    """After its first tree, the library's own kernel (the tunnel: no user matrix products) runs every depth, batch
    size and time step on the same graphs: a recompile is an error here."""
    ukf, rule, horizon = tc.UKF(tunnel, tc.UnscentedSettings.isas()), tc.Hypotheses(), 2
    step = CompiledDepthStep.shared(ukf, rule)
    for batch, start in ((2, 0), (5, 3), (1, 7)):
        generator = torch.Generator().manual_seed(batch)
        means = torch.tensor([3.0, 0.1], dtype=torch.float64) + torch.randn(batch, 2, dtype=torch.float64,
                                                                            generator=generator)
        weights = torch.rand(batch, 1, dtype=torch.float64, generator=generator).clamp(0.1, 0.9)
        root = tc.GaussianMixture(torch.cat([weights, 1 - weights], -1).log(), torch.stack([means, -means], 1),
                                  tunnel.initial_cov.expand(batch, 2, 2, 2))
        controls = random_controls(batch, tc.tree_control_count(horizon, 2), batch)
        with torch._dynamo.config.patch(error_on_recompile=batch != 2):
            leaf = controls.detach().requires_grad_(True)
            tree = tc.expand_tree(ukf, rule, root, horizon, controls=leaf, start_step=start, step=step)
            compiled = tree.expected_cost.detach(), torch.autograd.grad(tree.expected_cost.sum(), leaf)[0], tree.valid
        leaf = controls.detach().requires_grad_(True)
        tree = tc.expand_tree(ukf, rule, root, horizon, controls=leaf, start_step=start)
        eager = tree.expected_cost.detach(), torch.autograd.grad(tree.expected_cost.sum(), leaf)[0], tree.valid
        for a, b in zip(compiled[:2], eager[:2]):
            assert_relatively_close(a, b)
        assert torch.equal(compiled[2], eager[2])


def test_compiled_planner_equals_eager_on_a_linear_gaussian_system(linear):
    belief = tc.Gaussian(torch.tensor([[1.0, -0.5], [2.0, 1.0], [-1.0, 0.3]], dtype=torch.float64),
                         linear.initial_cov.expand(3, 2, 2))
    settings = ApproxCLFSettings(horizon=2, measurement_rule=GH3, optimizer=ProjectedNewton(fallback=None))
    compiled_planner = ApproxCLF(linear, replace(settings, compile=True))
    calls = CompiledDepthStep.shared(compiled_planner.ukf, GH3).calls  # the step is shared with the tests above
    evaluations = []  # the exact model's tree evaluations: each makes one compiled call per depth, no more
    evaluate = compiled_planner._evaluate
    compiled_planner._evaluate = lambda ukf, *args, **kwargs: (
        evaluations.append(ukf is compiled_planner.ukf), evaluate(ukf, *args, **kwargs))[1]
    compiled, eager = compiled_planner.plan(belief, 0), ApproxCLF(linear, settings).plan(belief, 0)
    assert compiled_planner.compiled_step is not None and compiled_planner.compiles
    assert compiled_planner.compiled_step.calls - calls == settings.horizon * sum(evaluations) > 0
    assert_relatively_close(compiled.expected_cost, eager.expected_cost, 1e-10)
    torch.testing.assert_close(compiled.input, eager.input, rtol=0, atol=1e-8)


def test_simulate_with_compile_gives_the_eager_records(linear):
    records = {}
    for compile in (True, False):
        planner = ApproxCLF(linear, ApproxCLFSettings(horizon=2, measurement_rule=GH3, compile=compile, optimizer=ProjectedNewton(fallback=None)))
        records[compile] = simulate(linear, planner, runs=5, steps=10, seed=3)
        assert planner.compiles is compile
    for name in ("true_states", "means", "covs", "inputs", "stage_costs", "expected_costs"):
        torch.testing.assert_close(getattr(records[True], name), getattr(records[False], name), rtol=1e-10,
                                   atol=1e-10, equal_nan=True, msg=name)
    assert torch.equal(records[True].stop_step, records[False].stop_step)


def test_compile_auto_compiles_only_for_enough_announced_calls(linear):
    from torchclf.planners.approx_clf import AUTO_COMPILE_CALLS

    planner = ApproxCLF(linear, ApproxCLFSettings(horizon=3))
    assert not planner.compiles
    planner.prepare(AUTO_COMPILE_CALLS - 1)
    assert not planner.compiles
    planner.prepare(AUTO_COMPILE_CALLS)
    assert planner.compiles
    off = ApproxCLF(linear, ApproxCLFSettings(horizon=3, compile=False))
    off.prepare(10 * AUTO_COMPILE_CALLS)
    assert not off.compiles
    for bad in ("yes", 1, None):
        with pytest.raises(ValueError, match="ApproxCLFSettings.compile"):
            ApproxCLFSettings(compile=bad)


@pytest.mark.parametrize("case", ["input set", "no measurement", "hypotheses", "sequence"])
def test_the_flattened_step_equals_the_tree_layout_for_every_kind_of_tree(tunnel, case, monkeypatch):
    """``CompiledDepthStep``'s flattening of nodes x controls and its reshapes back, with the eager function in
    place of the compiled one (no compile; padded to the compiled graph's fewest rows, its inputs marked as the graph's
    are): the tree must be the eager tree to rounding."""
    ukf = tc.UKF(tunnel, tc.UnscentedSettings.isas())
    rule = {"hypotheses": tc.Hypotheses(), "no measurement": tc.NoMeasurement()}.get(case, tc.GaussHermite(3))
    step = CompiledDepthStep(ukf, rule)
    monkeypatch.setattr(step, "_step", step._eager)
    root = tc.Gaussian(tunnel.initial_mean + torch.tensor([[0.0, 0.0], [1.0, 0.1], [-2.0, 0.0]], dtype=torch.float64),
                       tunnel.initial_cov.expand(3, 2, 2))
    if case == "hypotheses":
        root = tc.GaussianMixture(torch.tensor([0.6, 0.4], dtype=torch.float64).log().expand(3, 2),
                                  torch.stack([root.mean, -root.mean], 1), tunnel.initial_cov.expand(3, 2, 2, 2))
    branches = rule.branches(tunnel.measurement_dim, 2 if case == "hypotheses" else 1)
    kwargs = {"input_set": torch.tensor([[-0.2], [0.0], [0.1]], dtype=torch.float64)} if case == "input set" else \
        {"controls": random_controls(3, 2 if case == "sequence" else tc.tree_control_count(2, branches))}
    flat, eager = (tc.expand_tree(ukf, rule, root, 2, step=s, **kwargs) for s in (step, None))
    for name in ("expected_cost", "root_values", "terminal_costs"):
        assert_relatively_close(getattr(flat, name), getattr(eager, name))
    for a, b in zip(flat.path_weights, eager.path_weights):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
    assert torch.equal(flat.valid, eager.valid)


def test_simulate_announces_its_plan_calls():
    calls = []

    class Announced(tc.planners.LQG):
        def prepare(self, count):
            calls.append(count)

    system = linear_system()
    simulate(system, Announced(system), runs=2, steps=7, seed=0)
    assert calls == [7]


CHAIN_HORIZON = 4  # blocks of 2 depths (the default block): two compiled calls per evaluation


def test_compiled_chain_equals_eager_for_any_batch_and_start_step_without_recompiling(tunnel):
    """One graph for the whole chain (value, validity and path weights, and the backward pass of the value) serves
    every number of rows and start step after its first call; evaluations without a gradient run it too."""
    ukf, rule = tc.UKF(tunnel, tc.UnscentedSettings.isas()), tc.Expected()
    chain = CompiledChain.shared(ukf, rule, CHAIN_HORIZON)
    assert CompiledChain.shared(tc.UKF(tunnel, tc.UnscentedSettings.isas()), rule, CHAIN_HORIZON) is chain
    assert CompiledChain.applies(rule, CHAIN_HORIZON, 1, 1) and CompiledChain.applies(tc.NoMeasurement(), 4, 2, 1)
    assert not CompiledChain.applies(tc.SigmaPoints(), 2, 1, 1) and not CompiledChain.applies(tc.Hypotheses(), 2, 2, 1)
    calls = chain.calls
    for batch, start in ((4, 0), (1, 5), (7, 2)):
        generator = torch.Generator().manual_seed(batch)
        means = tunnel.initial_mean + torch.randn(batch, 2, dtype=torch.float64, generator=generator)
        root = tc.Gaussian(means, tunnel.initial_cov.expand(batch, 2, 2))
        controls = random_controls(batch, CHAIN_HORIZON, batch)
        with torch._dynamo.config.patch(error_on_recompile=batch != 4):
            leaf = controls.detach().requires_grad_(True)
            summary = chain(root, leaf, start)
            grad, = torch.autograd.grad(summary.expected_cost.sum(), leaf)
            with torch.no_grad():
                forward = chain(root, controls, start)
        leaf = controls.detach().requires_grad_(True)
        tree = tc.expand_tree(ukf, rule, root, CHAIN_HORIZON, controls=leaf, start_step=start)
        eager_grad, = torch.autograd.grad(tree.expected_cost.sum(), leaf)
        assert_relatively_close(summary.expected_cost.detach(), tree.expected_cost.detach())
        assert_relatively_close(grad, eager_grad)
        assert torch.equal(forward.expected_cost, summary.expected_cost.detach()) and not forward.expected_cost.requires_grad
        assert torch.equal(summary.valid, tree.valid)
        assert len(summary.path_weights) == CHAIN_HORIZON + 1
        for ours, theirs in zip(summary.path_weights, tree.path_weights):
            assert torch.equal(ours, theirs.expand(batch, 1))
    assert chain.calls - calls == 3 * 2 * CHAIN_HORIZON // chain.block  # a call per block, evaluation and batch
    assert chain.compiled_cases == ["gaussian torch.float64 cpu"] and chain.compile_seconds > 0
    with pytest.raises(ValueError, match="controls"):
        chain(root, controls[:, :2], 0)


def test_a_compiled_chain_planner_makes_one_compiled_call_per_block_and_plans_as_eager(tunnel):
    """The "320 calls per plan" regression: a plan's exact-model evaluations each make one compiled call per block
    of depths, no more."""
    ukf = tc.UKF(tunnel, tc.UnscentedSettings.isas())
    means = torch.tensor([[3.0, 0.1], [-2.0, 0.0], [0.5, -0.1]], dtype=torch.float64)
    belief = tc.Gaussian(means, tunnel.initial_cov.expand(3, 2, 2))
    settings = ApproxCLFSettings(horizon=CHAIN_HORIZON)
    compiled_planner = ApproxCLF(tunnel, replace(settings, compile=True), estimator=ukf)
    chain = CompiledChain.shared(ukf, tc.Expected(), CHAIN_HORIZON)  # shared with the test above
    calls = chain.calls
    evaluations = []
    evaluate = compiled_planner._evaluate
    compiled_planner._evaluate = lambda ukf, *args, **kwargs: (
        evaluations.append(ukf is compiled_planner.ukf), evaluate(ukf, *args, **kwargs))[1]
    compiled, eager = compiled_planner.plan(belief, 0), ApproxCLF(tunnel, settings, estimator=ukf).plan(belief, 0)
    assert compiled_planner.compiled_step is None  # every tree of this planner is a chain
    assert compiled_planner.compiled_parts == (chain,) and compiled_planner.compiled_calls == chain.calls
    assert chain.calls - calls == CHAIN_HORIZON // chain.block * sum(evaluations) > 0
    assert_relatively_close(compiled.expected_cost, eager.expected_cost, 1e-10)
    torch.testing.assert_close(compiled.input, eager.input, rtol=0, atol=1e-8)
    # a FirstDepths rule whose every depth is Expected() is the same chain, on the same compiled block
    first = replace(settings, measurement_rule=tc.FirstDepths(tc.Hypotheses(), 0, tc.Expected()))
    compiled = ApproxCLF(tunnel, replace(first, compile=True), estimator=ukf).plan(belief, 0)
    assert_relatively_close(compiled.expected_cost, eager.expected_cost, 1e-10)


def test_torchclf_compile_compiles_each_methods_trees_and_says_what_it_compiled(tmp_path, capsys):
    import re

    from torchclf.runs import cli

    config = tmp_path / "small.toml"
    config.write_text(f"""
[experiment]
runs = 2
steps = 6
methods = ["LQG", "ApproxCLF"]
[estimator]
preset = "isas"
[planners.ApproxCLF]
horizon = {CHAIN_HORIZON}
""")
    assert cli.main(["compile", str(config)]) == 0
    out = capsys.readouterr().out
    assert "LQG: runs eagerly (nothing to compile)" in out
    assert re.search(rf"ApproxCLF: chain block of 2 depths \(horizon {CHAIN_HORIZON}, Expected\): gaussian "
                     r"torch.float64 cpu in [\d.]+ s \(\d+ graphs loaded from the cache, \d+ compiled; ", out), out
    from torchclf.tree.kernel import use_cache_folder

    if use_cache_folder() is not None:  # not where the user chose inductor's folder
        assert re.search(r"^cache: .*inductor$", out, re.M), out
    assert cli.main(["compile", str(tmp_path / "missing.toml")]) == 2
    bad = tmp_path / "bad.toml"  # a planner that cannot be built: the config's error, as torchclf run says it
    bad.write_text(config.read_text() + "chance = {epsilon = 0.05, hypothesis_floor = 0.1}\n")
    capsys.readouterr()
    assert cli.main(["compile", str(bad)]) == 2
    assert "[planners.ApproxCLF]" in capsys.readouterr().err
