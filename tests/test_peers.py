"""The peers (MPPI through pytorch_mppi, NMPC through do-mpc) against the LQR optimum of a linear-quadratic problem,
and what a scenario naming them says without the peers extra."""

import builtins

import pytest
import torch

import torchclf as tc
from torchclf.runs.config import ConfigError, config_from_dict, tomllib
from torchclf.runs.experiment import run_experiment

from helpers import A, B, beliefs, linear_system

HORIZON = 6


def symbolic_linear_system():
    """The linear-Gaussian system of the tests with its dynamics as a CasADi expression."""
    def symbolic(x, u, k, ca):
        return ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)
    return linear_system().replace(symbolic_dynamics=symbolic)


def lqr_input(system, belief):
    return tc.LQG(system, tc.LQGSettings(horizon=HORIZON)).plan(belief, 0).input  # the finite-horizon optimum


def test_nmpc_is_the_lqr_input_on_a_linear_quadratic_problem():
    pytest.importorskip("do_mpc", reason="the peers extra is not installed")
    from torchclf.planners.peers import NMPC, NMPCSettings

    system = symbolic_linear_system()
    belief = beliefs(system, [[1.0, -0.5], [-2.0, 1.0], [0.3, 0.2]])
    plan = NMPC(system, NMPCSettings(horizon=HORIZON, tolerance=1e-12)).plan(belief, 0)
    assert (plan.input - lqr_input(system, belief)).abs().max() <= 1e-6
    assert plan.status.tolist() == [0, 0, 0]


def test_mppi_comes_within_its_sampling_error_of_the_lqr_input():
    pytest.importorskip("pytorch_mppi", reason="the peers extra is not installed")
    from torchclf.planners.peers import MPPI, MPPISettings

    system = symbolic_linear_system()
    belief = beliefs(system, [[1.0, -0.5], [-2.0, 1.0]])
    settings = MPPISettings(horizon=HORIZON, samples=4000, temperature=0.001, noise=0.3, seed=3)
    planner = MPPI(system, settings)
    lqr = lqr_input(system, belief)
    for _ in range(30):  # replans at one step refine MPPI's nominal sequence (a new step would shift it)
        plan = planner.plan(belief, 0)
    # its sampling error: the cost is flat near the optimum, so the sampled sequence comes close in cost long before
    # its input does; 30 refinements of K = 4000 samples at sigma = 0.3 (measured: cost 0.1-0.3 % above the
    # optimum, input within 0.07 and 0.12); the input bound is 50, so nothing binds
    from torchclf.planners.approx_clf.candidates import successive_lqg
    from torchclf.planners.peers import _trajectory_cost
    optimum = _trajectory_cost(system, belief.mean, successive_lqg(system, belief.mean, torch.zeros(2, HORIZON, 1,
                                                                   dtype=torch.float64), 0, 1), 0)
    assert ((plan.expected_cost - optimum) / optimum).max() <= 0.01 and (plan.expected_cost >= optimum - 1e-9).all()
    assert (plan.input - lqr).abs().max() <= 0.15, (plan.input, lqr)
    again = MPPI(system, settings)
    for _ in range(30):
        repeat = again.plan(belief, 0)
    assert torch.equal(repeat.input, plan.input)  # seeded: reruns are identical
    before = torch.random.get_rng_state()
    planner.plan(belief, 0)
    assert torch.equal(torch.random.get_rng_state(), before)  # nobody else's random numbers moved


def test_nmpc_refuses_a_system_without_its_casadi_form():
    pytest.importorskip("do_mpc", reason="the peers extra is not installed")
    from torchclf.planners.peers import NMPC

    with pytest.raises(ValueError, match="has no symbolic_dynamics"):
        NMPC(linear_system())


def test_a_scenario_naming_a_peer_says_how_to_install_it_when_the_extra_is_missing(tmp_path, monkeypatch):
    real_import = builtins.__import__

    def without_peers(name, *args, **kwargs):
        if name.split(".")[0] in ("pytorch_mppi", "do_mpc", "casadi"):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", without_peers)
    import importlib
    monkeypatch.setattr(importlib, "import_module", lambda name, *a: without_peers(name))
    for kind, package in (("MPPI", "pytorch-mppi"), ("NMPC", "casadi")):
        config = config_from_dict(tomllib.loads(f'[experiment]\nruns = 2\nsteps = 2\nmethods = ["{kind}"]\n'), "p.toml")
        with pytest.raises(ConfigError, match=rf'\[planners.{kind}\] {kind} needs the optional package {package}: '
                                               r'install the peers extra, pip install -e "\.\[peers\]"'):
            run_experiment(config, tmp_path / kind, progress=None)
        assert not (tmp_path / kind).exists()  # refused before anything is written


def flipping_system(flip_at=3, after=-1.0):
    """The tunnel's walker whose input acts with the gain ``after`` (the opposite sign by default) from step
    ``flip_at`` on (torch and CasADi)."""
    tunnel = tc.systems.tunnel()

    def dynamics(x, u, k):
        sign = 1.0 if k < flip_at else after
        heading = x[..., 1] + sign * u[..., 0]
        return torch.stack([x[..., 0] + torch.sin(heading), heading], -1)

    def symbolic(x, u, k, ca):
        sign = ca.if_else(k < flip_at, 1.0, after)
        return ca.vertcat(x[0] + ca.sin(x[1] + sign * u[0]), x[1] + sign * u[0])

    return tunnel.replace(dynamics=dynamics, symbolic_dynamics=symbolic, name="flipping")


def test_nmpc_plans_each_stage_on_its_own_steps_model_of_a_time_variant_system():
    """Before the flip the walker steers toward the centre with +u, after it with -u: NMPC's input at k = 5 has the
    sign of the model of k >= 3, and equals its input on the same system shifted to a flip at step 0."""
    pytest.importorskip("do_mpc", reason="the peers extra is not installed")
    from torchclf.planners.peers import NMPC, NMPCSettings

    belief = beliefs(tc.systems.tunnel(), [[3.0, 0.0]])
    settings = NMPCSettings(horizon=4)
    early, late = NMPC(flipping_system(), settings).plan(belief, 0), NMPC(flipping_system(), settings).plan(belief, 5)
    flipped = NMPC(flipping_system(flip_at=-100), settings).plan(belief, 5)
    assert float(early.input) < 0 < float(late.input)
    torch.testing.assert_close(late.input, flipped.input, rtol=0, atol=1e-6)
    assert early.status.tolist() == [0] and late.status.tolist() == [0]
    # a weaker input inside the horizon (a sign flip alone leaves the optimal cost unchanged: u -> -u): stage d of
    # a plan at step k is modelled at k + d, so the plan at k = 1 with the change at 3 is the plan at k = 0 with it
    # at 2, which is not the plan without a change
    near = beliefs(tc.systems.tunnel(), [[1.0, 0.05]])
    shifted = NMPC(flipping_system(3, after=0.3), settings).plan(near, 1)
    inside = NMPC(flipping_system(2, after=0.3), settings).plan(near, 0)
    never = NMPC(flipping_system(100, after=0.3), settings).plan(near, 0)
    sooner = NMPC(flipping_system(1, after=0.3), settings).plan(near, 0)
    torch.testing.assert_close(shifted.input, inside.input, rtol=0, atol=1e-6)
    assert float((inside.input - never.input).abs()) > 1e-3 and float((inside.input - sooner.input).abs()) > 1e-3


def test_nmpc_refuses_dynamics_that_branch_on_the_step_in_python():
    pytest.importorskip("do_mpc", reason="the peers extra is not installed")
    from torchclf.planners.peers import NMPC

    system = flipping_system().replace(
        symbolic_dynamics=lambda x, u, k, ca: ca.vertcat(x[0] + ca.sin(x[1] + (u[0] if k < 3 else -u[0])),
                                                         x[1] + (u[0] if k < 3 else -u[0])))
    with pytest.raises(ValueError, match="cannot take the time step as a CasADi symbol"):
        NMPC(system)
    with pytest.raises(ValueError, match=r"next state of shape \(3, 1\), expected \(2, 1\)"):
        NMPC(system.replace(symbolic_dynamics=lambda x, u, k, ca: ca.vertcat(x[0], x[1], u[0])))
    with pytest.raises(ValueError, match="must be a function"):
        NMPC(system.replace(symbolic_dynamics=5))


def test_nmpc_refuses_symbolic_dynamics_that_are_not_the_systems_own():
    """A system changed with ``replace(dynamics=...)`` loses its old CasADi form (it described the old f), and a CasADi
    form that disagrees with f (here at k >= 3 only) is refused, naming where."""
    pytest.importorskip("do_mpc", reason="the peers extra is not installed")
    from torchclf.planners.peers import NMPC

    tunnel = flipping_system()
    changed = tunnel.replace(dynamics=tunnel.dynamics, name="changed")
    assert changed.symbolic_dynamics is None and tunnel.replace(name="renamed").symbolic_dynamics is not None
    with pytest.raises(ValueError, match="has no symbolic_dynamics"):
        NMPC(changed)
    stale = tunnel.replace(symbolic_dynamics=lambda x, u, k, ca: ca.vertcat(x[0] + ca.sin(x[1] + u[0]), x[1] + u[0]))
    with pytest.raises(ValueError, match=r"are not its dynamics: at the initial mean, u = \[-0.2\], k = 3"):
        NMPC(stale)
    NMPC(tunnel)  # the matching pair is accepted, in float32 too (compared to float32's rounding)
    NMPC(tc.systems.tunnel(dtype=torch.float32))


def test_mppi_plans_a_time_variant_system_on_each_steps_model():
    pytest.importorskip("pytorch_mppi", reason="the peers extra is not installed")
    from torchclf.planners.peers import MPPI, MPPISettings

    belief = beliefs(tc.systems.tunnel(), [[3.0, 0.0]])
    settings = MPPISettings(horizon=4, samples=500, seed=1)
    early, late = MPPI(flipping_system(), settings).plan(belief, 0), MPPI(flipping_system(), settings).plan(belief, 5)
    assert float(early.input) < 0 < float(late.input)
