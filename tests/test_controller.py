"""The online Controller: the same filter and planner code as simulate (bit for bit), skipped measurements, strict
mode, and plan deadlines."""

import dataclasses
import math

import pytest
import torch

import torchclf as tc
from torchclf.sim.closed_loop import _scaled, standard_normal_draws

F64 = dict(dtype=torch.float64)
STEPS = 8


def planner_and_filter(system, kind):
    """A tree planner (its warm start carries from step to step) and the filter of ``kind``."""
    if kind == "ukf":
        estimator = tc.UKF(system, tc.UnscentedSettings.isas())
        components = 1
    else:
        settings = tc.GaussianSumSettings(max_components=4, planning_components=2)
        estimator = tc.GaussianSumUKF(system, tc.UnscentedSettings.isas(), settings)
        components = settings.planner_components
    planner = tc.ApproxCLF(system, tc.ApproxCLFSettings(horizon=2, optimizer=tc.GradientDescent(iterations=3),
                                                        continuation_steps=1),
                           tc.UKF(system, tc.UnscentedSettings.isas()), components=components)
    return planner, estimator


@pytest.mark.parametrize("kind", ["ukf", "gaussian-sum"])
@pytest.mark.parametrize("batch", [1, 7])
def test_a_controller_fed_the_measurements_by_hand_is_the_simulation_bit_for_bit(kind, batch):
    system = tc.systems.tunnel()
    planner, estimator = planner_and_filter(system, kind)
    seed = 3
    result = tc.simulate(system, planner, batch, STEPS, seed, estimator=estimator)
    assert (result.stop_step == -1).all()  # every run goes the whole way: the records compare step by step

    planner, estimator = planner_and_filter(system, kind)  # fresh objects: nothing shared with the simulation
    controller = tc.Controller(system, planner, estimator)
    n, p = system.state_dim, system.measurement_dim
    z0, zw, zv = (t.to(**F64) for t in standard_normal_draws(batch, STEPS, n, p, seed))
    x = system.initial_mean + _scaled(system.initial_cov, z0)[0]
    if batch == 1:
        controller.reset(seed=seed)  # one robot, unbatched: y [p] -> u [m]
    else:
        controller.reset(tc.Gaussian(system.initial_mean.expand(batch, n), system.initial_cov.expand(batch, n, n)),
                         seed=seed)
    u = controller.step()
    for k in range(STEPS):
        applied = u[None] if batch == 1 else u
        assert applied.shape == (batch, 1) and torch.equal(applied, result.inputs[:, k]), k
        assert torch.equal(controller.estimate.mean, result.means[:, k]) and torch.equal(controller.estimate.cov,
                                                                                       result.covs[:, k]), k
        if kind == "gaussian-sum":
            assert torch.equal(controller.belief.weights, result.mixture_weights[:, k])
        with torch.no_grad():
            predicted = system.dynamics(x, applied, k)
            x = predicted + _scaled(system.process_cov(predicted, k), zw[:, k])[0]
            y = system.measure(x, k + 1) + _scaled(system.measurement_cov(x, k + 1), zv[:, k])[0]
        u = controller.step(y[0] if batch == 1 else y)
        assert controller.k == k + 1 and bool(controller.last_step.measured.all())
    assert torch.equal(controller.estimate.mean, result.means[:, STEPS])
    assert int(controller.skipped.sum()) == 0


def test_a_bad_measurement_is_skipped_and_counted_and_strict_mode_raises_with_the_step():
    system = tc.systems.tunnel()
    controller = tc.Controller(system, tc.LQG(system))
    n = system.state_dim
    controller.reset(tc.Gaussian(system.initial_mean.expand(3, n), system.initial_cov.expand(3, n, n)))
    first = controller.step()
    before = controller.belief
    u = controller.step(torch.tensor([[10.0], [math.nan], [math.inf]], **F64))
    ukf = controller.estimator
    prior = ukf.predict(before, first, 0)
    updated = ukf.update(prior, torch.tensor([[10.0], [0.0], [0.0]], **F64), 1)
    assert torch.equal(controller.belief.mean[0], updated.mean[0])  # the good one is folded in as usual
    assert torch.equal(controller.belief.mean[1:], prior.mean[1:]) and torch.equal(controller.belief.cov[1:], prior.cov[1:])
    assert controller.skipped.tolist() == [0, 1, 1] and controller.last_step.skipped.tolist() == [False, True, True]
    assert torch.isfinite(u).all() and u.shape == (3, 1)
    controller.step()  # no measurement at all: predicted only, and counted
    assert controller.skipped.tolist() == [1, 2, 2] and controller.k == 2
    # a finite outlier that breaks the filter is rejected the same way (only predicted), never kept
    wild = controller.step(torch.tensor([[11.0], [1e200], [12.0]], **F64))
    assert torch.isfinite(controller.estimate.mean).all() and torch.isfinite(wild).all()
    assert controller.last_step.skipped.tolist() == [False, True, False] and controller.skipped.tolist() == [1, 3, 2]
    ungated = tc.Controller(system, tc.LQG(system), gate=None)  # without the gate the outlier is folded in
    ungated.reset()
    ungated.step()
    ungated.step(torch.tensor([1e200], **F64))
    assert ungated.skipped.tolist() == [0] and ungated.estimate.mean.abs().max() > 1e100
    strict = tc.Controller(system, tc.LQG(system), strict=True)
    strict.reset()
    strict.step()
    strict.step(torch.tensor([12.0], **F64))
    with pytest.raises(ValueError, match=r"the measurement of step 2 is not finite for robot\(s\) \[0\] \(strict mode\)"):
        strict.step(torch.tensor([math.nan], **F64))
    with pytest.raises(ValueError, match=r"the measurement of step 2 is an outlier \(beyond the gate of 6.0 standard"):
        strict.step(torch.tensor([1e200], **F64))


def test_shapes_and_order_are_checked():
    system = tc.systems.tunnel()
    controller = tc.Controller(system, tc.LQG(system))
    with pytest.raises(ValueError, match="call reset"):
        controller.step()
    controller.reset()
    assert controller.step().shape == (1,)
    with pytest.raises(ValueError, match=r"expected a measurement of shape \(1,\), got \(2,\)"):
        controller.step(torch.zeros(2, **F64))
    with pytest.raises(ValueError, match=r"k must be the step after the last planned one \(1\), got 0"):
        controller.step(torch.zeros(1, **F64), k=0)
    with pytest.raises(ValueError, match=r"k must be the step after the last planned one \(1\), got 3"):
        controller.step(torch.zeros(1, **F64), k=3)  # a jump would skip predictions
    belief, k = controller.belief, controller.k
    with pytest.raises(ValueError, match="deadline must be a number of seconds >= 0"):
        controller.step(torch.tensor([3.0], **F64), deadline=-1.0)
    assert controller.belief is belief and controller.k == k  # a refused step changes nothing
    import numpy as np
    u = controller.step(np.array([3.0]), k=np.int64(1), deadline=np.float32(1.0))  # numpy, as a ROS node passes
    u += 100.0  # the caller's copy: the next prediction uses the input that was returned, unchanged
    assert torch.equal(controller._input, controller.system.clip_input(controller.last_plan.input))
    with pytest.raises(ValueError, match="the belief has 3 states, the system 2"):
        controller.reset(tc.Gaussian(torch.zeros(3, **F64), torch.eye(3, **F64)))
    mixture = tc.GaussianMixture(torch.zeros(1, 2, **F64), torch.zeros(1, 2, 2, **F64), torch.eye(2, **F64).expand(1, 2, 2, 2))
    with pytest.raises(ValueError, match="a 2-component mixture, but the filter UKF holds no mixture"):
        controller.reset(mixture)
    bank = tc.Controller(system, tc.LQG(system), tc.GaussianSumUKF(system, tc.UnscentedSettings(),
                                                                   tc.GaussianSumSettings(max_components=4)))
    with pytest.raises(ValueError, match="a 2-component mixture, but the filter GaussianSumUKF holds 4 components"):
        bank.reset(mixture)
    oracle = tc.Controller(system, tc.Oracle(system))
    oracle.reset()
    with pytest.raises(ValueError, match="plans on the true state"):
        oracle.step()


@pytest.mark.parametrize("optimizer", [tc.GradientDescent(), tc.ProjectedNewton(), tc.NewtonCG()])
def test_a_deadline_stops_the_optimizer_with_a_feasible_input_and_a_long_one_changes_nothing(optimizer):
    system = tc.systems.tunnel()
    belief = tc.Gaussian(torch.tensor([[2.0, 0.1], [-1.0, 0.0]], **F64), system.initial_cov.expand(2, 2, 2))
    settings = tc.ApproxCLFSettings(horizon=4, optimizer=optimizer, measurement_rule=tc.GaussHermite(2))
    free = tc.ApproxCLF(system, settings).plan(belief, 0)
    tight = tc.ApproxCLF(system, settings).plan(belief, 0, deadline=0.0)
    assert tight.status.tolist() == [int(tc.PlanStatus.DEADLINE)] * 2
    assert torch.isfinite(tight.input).all() and (tight.input.abs() <= system.input_upper).all()
    assert torch.isfinite(tight.expected_cost).all()
    long = tc.ApproxCLF(system, settings).plan(belief, 0, deadline=1e4)
    for name in ("input", "expected_cost", "status", "iterations"):
        assert torch.equal(getattr(long, name), getattr(free, name)), name
    controller = tc.Controller(system, tc.ApproxCLF(system, settings))
    controller.reset()
    controller.step(deadline=0.0)
    assert controller.last_plan.status.tolist() == [int(tc.PlanStatus.DEADLINE)]
    with pytest.raises(ValueError, match="deadline must be a number of seconds >= 0"):
        tc.LQG(system).plan(belief, 0, deadline=-1.0)


def test_a_deadline_on_the_augmented_lagrangian_keeps_the_constraint_penalty_in_the_ranking():
    system = tc.systems.tunnel()
    belief = tc.Gaussian(torch.tensor([[11.0, 0.2]], **F64), system.initial_cov[None])
    settings = tc.ApproxCLFSettings(horizon=3, chance=tc.ChanceConstraint(0.05))
    tight = tc.ApproxCLF(system, settings).plan(belief, 0, deadline=0.0)
    assert tight.status.tolist() == [int(tc.PlanStatus.DEADLINE)] and torch.isfinite(tight.input).all()


def test_a_deadline_before_the_last_gamma_converges_nothing(monkeypatch):
    from torchclf.planners.approx_clf.planner import TreeProblem

    system = tc.systems.tunnel()
    belief = tc.Gaussian(torch.tensor([[2.0, 0.1], [-1.0, 0.0]], **F64), system.initial_cov.expand(2, 2, 2))
    checks = {"n": 0}

    def expires_after_25_checks(self):
        checks["n"] += 1
        return checks["n"] > 25

    monkeypatch.setattr(TreeProblem, "expired", expires_after_25_checks)
    plan = tc.ApproxCLF(system, tc.ApproxCLFSettings(horizon=4, optimizer=tc.GradientDescent(),
                                                     continuation_steps=3)).plan(belief, 0)
    assert float(plan.history_gamma[-1]) < 1.0  # stopped inside the continuation
    assert plan.status.tolist() == [int(tc.PlanStatus.DEADLINE)] * 2  # not CONVERGED on a gamma < 1 model


@pytest.mark.parametrize("filter_kind", ["gaussian-sum", "particle"])
def test_a_bad_measurement_in_a_mixture_or_particle_filter_is_skipped_too(filter_kind):
    system = tc.systems.tunnel()
    estimator = tc.GaussianSumUKF(system, tc.UnscentedSettings.isas(), tc.GaussianSumSettings(max_components=4)) \
        if filter_kind == "gaussian-sum" else tc.ParticleFilter(system, 200, seed=1)
    controller = tc.Controller(system, tc.LQG(system), estimator)
    n = system.state_dim
    controller.reset(tc.Gaussian(system.initial_mean.expand(3, n), system.initial_cov.expand(3, n, n)))
    controller.step()
    u = controller.step(torch.tensor([[12.0], [math.nan], [12.5]], **F64))
    assert torch.isfinite(u).all() and controller.skipped.tolist() == [0, 1, 0]
    assert torch.isfinite(controller.estimate.mean).all()


class Scripted(tc.LQG):
    """LQG, except once at each step in ``nan_at`` (a NaN input for the robots in ``rows``) and ``raise_at``
    (raises); a step planned again plans as LQG."""

    def __init__(self, system, nan_at=(), raise_at=(), rows=(0,)):
        super().__init__(system)
        self.nan_at, self.raise_at, self.rows = set(nan_at), set(raise_at), list(rows)

    def plan(self, belief, k, deadline=None):
        if k in self.raise_at:
            self.raise_at.discard(k)
            raise RuntimeError(f"planner broke at step {k}")
        result = super().plan(belief, k, deadline)
        if k in self.nan_at:
            self.nan_at.discard(k)
            u = result.input.clone()
            u[self.rows] = float("nan")
            result = tc.PlanResult(input=u, status=result.status, iterations=result.iterations,
                                   expected_cost=result.expected_cost)
        return result


def particle_controller(planner, strict=False):
    system = planner.system
    controller = tc.Controller(system, planner, tc.ParticleFilter(system, 300, seed=1), strict=strict)
    controller.reset(seed=5)
    return controller


REFUSALS = {
    "a step that is not the next": lambda c: c.step(torch.tensor([12.0]), k=c.k + 2),
    "a negative deadline": lambda c: c.step(torch.tensor([12.0]), deadline=-1.0),
    "a measurement of the wrong shape": lambda c: c.step(torch.tensor([12.0, 1.0])),
    "a complex measurement": lambda c: c.step(torch.tensor([12.0 + 1.0j])),
    "a NaN measurement in strict mode": lambda c: c.step(torch.tensor([float("nan")])),
    "an outlier in strict mode": lambda c: c.step(torch.tensor([1e6])),
    "a planner that raises": lambda c: c.step(torch.tensor([12.0])),
    "a non-finite plan in strict mode": lambda c: c.step(torch.tensor([12.0])),
}


@pytest.mark.parametrize("refusal", list(REFUSALS))
def test_a_refused_step_changes_nothing_not_even_the_particle_filters_random_numbers(refusal):
    """Each kind of refused call, on a particle-filter controller in strict mode: the next 5 inputs and beliefs
    equal, bit for bit, those of a controller that never saw the call."""
    system = tc.systems.tunnel()
    measurements = [torch.tensor([value]) for value in (12.1, 11.7, 12.6, 13.0, 12.2, 11.9, 12.4)]

    def controller(refused_step=None):
        nan_at = {2} if refusal == "a non-finite plan in strict mode" and refused_step is not None else set()
        raise_at = {2} if refusal == "a planner that raises" and refused_step is not None else set()
        c = particle_controller(Scripted(system, nan_at=nan_at, raise_at=raise_at), strict=True)
        c.step()
        c.step(measurements[0])
        return c

    clean, probed = controller(), controller(refused_step=2)
    before = (probed.k, probed.skipped.clone(), probed.belief.particles.clone(), probed.last_step)
    with pytest.raises((ValueError, RuntimeError)):
        REFUSALS[refusal](probed)
    assert (probed.k, probed.last_step) == (before[0], before[3]) and torch.equal(probed.skipped, before[1])
    assert torch.equal(probed.belief.particles, before[2])
    for y in measurements[1:6]:
        assert torch.equal(clean.step(y), probed.step(y))
        assert torch.equal(clean.belief.particles, probed.belief.particles)
        assert torch.equal(clean.belief.log_weights, probed.belief.log_weights)


def test_a_refused_reset_keeps_the_mode_and_the_belief():
    system = tc.systems.tunnel()
    controller = tc.Controller(system, tc.LQG(system))
    controller.reset()  # one robot: y [p] -> u [m]
    controller.step()
    belief, k = controller.belief, controller.k
    wrong = [tc.Gaussian(torch.zeros(3, 3, **F64), torch.eye(3, **F64).expand(3, 3, 3)),  # 3 robots of 3 states
             tc.Gaussian(system.initial_mean.float()[None].expand(2, 2), system.initial_cov.float().expand(2, 2, 2))]
    for bad in wrong:
        with pytest.raises(ValueError, match="states|float32"):
            controller.reset(bad)
        assert controller.belief is belief and controller.k == k
        assert controller.step(torch.tensor([12.0])).shape == (1,)  # still one robot
        belief, k = controller.belief, controller.k


def test_a_belief_of_another_dtype_is_refused_at_the_door_naming_both():
    system = tc.systems.tunnel()
    single = tc.Gaussian(system.initial_mean.float()[None], system.initial_cov.float()[None])
    with pytest.raises(ValueError, match="torch.float32 and the system torch.float64"):
        tc.Controller(system, tc.LQG(system)).reset(single)
    for planner in (tc.LQG(system), tc.ApproxCLF(system, tc.ApproxCLFSettings(horizon=2)), tc.DiscreteCLF(system)):
        with pytest.raises(ValueError, match="torch.float32 and the system torch.float64"):
            planner.plan(single, 0)


def test_a_non_finite_plan_never_reaches_the_robot():
    """The robots whose plan is NaN get the last input applied to them, counted in last_step.fallback; the belief is
    then predicted with that input: the same beliefs as a planner that returned it. strict=True raises, naming the
    step and the robots."""
    system = tc.systems.tunnel()
    batch = 3
    root = tc.Gaussian(system.initial_mean.expand(batch, 2), system.initial_cov.expand(batch, 2, 2))
    measurements = [torch.full((batch, 1), value, **F64) for value in (12.1, 11.7, 12.6, 13.0)]

    class Repeating(tc.LQG):  # returns, at step 2, the input of step 1 for robot 1
        def plan(self, belief, k, deadline=None):
            result = super().plan(belief, k, deadline)
            if k == 1:
                self.previous = result.input.clone()
            if k == 2:
                u = result.input.clone()
                u[1] = self.previous[1]
                result = tc.PlanResult(input=u, status=result.status, iterations=result.iterations,
                                       expected_cost=result.expected_cost)
            return result

    guarded = tc.Controller(system, Scripted(system, nan_at={2}, rows=[1]))
    reference = tc.Controller(system, Repeating(system))
    for c in (guarded, reference):
        c.reset(root)
        c.step()
    for index, y in enumerate(measurements):
        u, v = guarded.step(y), reference.step(y)
        assert torch.isfinite(u).all() and torch.equal(u, v)
        assert guarded.last_step.fallback.tolist() == ([False, True, False] if guarded.k == 2 else [False] * batch)
        assert torch.equal(guarded.belief.mean, reference.belief.mean)
    strict = tc.Controller(system, Scripted(system, nan_at={0}, rows=[0, 2]), strict=True)
    strict.reset(root)
    with pytest.raises(ValueError, match=r"plan of step 0 failed .* robot\(s\) \[0, 2\]"):
        strict.step()
    assert strict.k == -1 and strict.last_step is None
    first = tc.Controller(system, Scripted(system, nan_at={0}, rows=[0]))
    first.reset(root)
    assert torch.equal(first.step()[0], system.clip_input(torch.zeros(1, **F64)))  # before any input: zero, clipped


@pytest.mark.parametrize("seed", [1.5, "x", None, -1, True, 2**63])
def test_a_reset_refused_on_its_seed_keeps_the_mode(seed):
    system = tc.systems.tunnel()
    controller = tc.Controller(system, tc.LQG(system), tc.ParticleFilter(system, 100, seed=1))
    controller.reset(seed=3)  # one robot
    batch = tc.Gaussian(system.initial_mean.expand(2, 2), system.initial_cov.expand(2, 2, 2))
    with pytest.raises(ValueError, match="seed must be an integer"):
        controller.reset(batch, seed=seed)
    assert controller.step(torch.tensor([12.0])).shape == (1,)  # still one robot


def test_a_planners_numerical_failure_gets_the_last_applied_input_too():
    """A planner whose solve fails (its ``_plan`` returns NaN: ``Planner.plan`` marks NUMERICAL_FAILURE and stands
    in the bounds' midpoint) is a failed plan for the Controller: the last applied input, flagged; strict raises."""
    system = tc.systems.tunnel()

    class Failing(tc.LQG):
        def _plan(self, belief, k, until=None):
            result = super()._plan(belief, k, until)
            if k == 1:
                result = tc.PlanResult(input=torch.full_like(result.input, float("nan")), status=result.status,
                                       iterations=result.iterations, expected_cost=result.expected_cost)
            return result

    controller = tc.Controller(system, Failing(system))
    controller.reset(tc.Gaussian(torch.tensor([3.0, 0.1], **F64), system.initial_cov))
    first = controller.step()
    assert controller.last_step.fallback.tolist() == [False] and float(first) != 0.0
    second = controller.step(torch.tensor([14.0], **F64))
    assert torch.equal(second, first) and controller.last_step.fallback.tolist() == [True]
    assert controller.last_plan.status.tolist() == [int(tc.PlanStatus.NUMERICAL_FAILURE)]
    assert torch.equal(controller.last_plan.input[0], second)  # the record says what the robot got
    strict = tc.Controller(system, Failing(system), strict=True)
    strict.reset(tc.Gaussian(torch.tensor([3.0, 0.1], **F64), system.initial_cov))
    strict.step()
    with pytest.raises(ValueError, match=r"plan of step 1 failed .* robot\(s\) \[0\]"):
        strict.step(torch.tensor([14.0], **F64))
    assert strict.k == 0


def test_a_step_undone_after_mppi_planned_leaves_its_samplers_as_they_were():
    """MPPI moves its samplers' nominal sequences in place: a step that raises after it planned (an interrupt)
    restores them, so the next inputs equal those of a controller that never saw the call."""
    pytest.importorskip("pytorch_mppi", reason="the peers extra is not installed")
    from torchclf.planners.peers import MPPI, MPPISettings

    system = tc.systems.tunnel()

    armed = []  # outside the planner: what the controller restores cannot re-arm it

    class Interrupted(MPPI):
        def _plan(self, belief, k, until=None):
            result = super()._plan(belief, k, until)
            if armed:
                armed.pop()
                raise KeyboardInterrupt
            return result

    settings = MPPISettings(horizon=3, samples=64, seed=2)
    clean, probed = (tc.Controller(system, Interrupted(system, settings)) for _ in range(2))
    for c in (clean, probed):
        c.reset()
        c.step()
        c.step(torch.tensor([12.0], **F64))
    armed.append(True)
    with pytest.raises(KeyboardInterrupt):
        probed.step(torch.tensor([12.5], **F64))
    for y in (12.5, 12.9, 12.2):
        assert torch.equal(clean.step(torch.tensor([y], **F64)), probed.step(torch.tensor([y], **F64)))


def test_what_a_planner_returns_is_checked_before_it_reaches_the_robot():
    """An infinite input (which the bounds would clip to a finite one) is a failed plan; an input of the wrong shape
    or kind is refused, naming the planner and the shape, and leaves the controller as it was."""
    system = tc.systems.tunnel()

    class Returns(tc.LQG):
        def __init__(self, system, make):
            super().__init__(system)
            self.make = make

        def plan(self, belief, k, deadline=None):
            result = super().plan(belief, k, deadline)
            return tc.PlanResult(input=self.make(result.input), status=result.status, iterations=result.iterations,
                                 expected_cost=result.expected_cost)

    root = tc.Gaussian(system.initial_mean.expand(2, 2), system.initial_cov.expand(2, 2, 2))
    infinite = tc.Controller(system, Returns(system, lambda u: torch.full_like(u, float("inf"))))
    infinite.reset(root)
    assert torch.equal(infinite.step(), system.clip_input(torch.zeros(2, 1, **F64)))
    assert infinite.last_step.fallback.tolist() == [True, True] and torch.isinf(infinite.raw_input).all()
    for make, says in ((lambda u: u[0], r"shape \(1,\)"), (lambda u: u[:1], r"shape \(1, 1\)"),
                       (lambda u: torch.cat([u, u], -1), r"shape \(2, 2\)"), (lambda u: u.numpy(), "ndarray"),
                       (lambda u: u.long(), "torch.int64")):
        controller = tc.Controller(system, Returns(system, make))
        controller.reset(root)
        with pytest.raises(ValueError, match=says + r".*expected a floating tensor of shape \(2, 1\)"):
            controller.step()
        assert controller.k == -1 and controller.last_plan is None and controller.skipped.shape == (2,)


def test_reset_refuses_a_belief_that_no_filter_can_start_from_and_step_a_measurement_that_is_not_numbers():
    system = tc.systems.tunnel()
    controller = tc.Controller(system, tc.LQG(system), tc.ParticleFilter(system, 50, seed=1))
    for bad, says in ((tc.Gaussian(system.initial_mean, -system.initial_cov), "positive definite|not positive"),
                      (tc.Gaussian(torch.tensor([float("nan"), 0.0], **F64), system.initial_cov), "NaN"),
                      (tc.Gaussian(system.initial_mean.to("meta"), system.initial_cov.to("meta")), "meta")):
        with pytest.raises(ValueError, match=says):
            controller.reset(bad)
    with pytest.raises(ValueError, match="expected a tc.Gaussian or tc.GaussianMixture belief"):
        controller.reset(system.initial_mean)
    controller.reset()
    for y, says in ((torch.tensor([True]), "boolean"), ("twelve", "not numbers"), (torch.tensor([1.0 + 1j]), "complex")):
        with pytest.raises(ValueError, match=says):
            controller.step(y)
    with pytest.raises(ValueError, match="k must be an integer, got True"):
        controller.step(None, k=True)


def test_a_status_of_the_wrong_shape_another_batch_and_broken_mixture_weights_are_refused():
    system = tc.systems.tunnel()

    class Status(tc.LQG):
        def plan(self, belief, k, deadline=None):
            result = super().plan(belief, k, deadline)
            return tc.PlanResult(input=result.input, status=result.status[:, None], iterations=result.iterations,
                                 expected_cost=result.expected_cost)

    def batch(size):
        return tc.Gaussian(system.initial_mean.expand(size, 2), system.initial_cov.expand(size, 2, 2))

    controller = tc.Controller(system, Status(system))
    controller.reset(batch(3))
    with pytest.raises(ValueError, match=r"status of shape \(3, 1\) of torch.int64, expected integer PlanStatus codes of shape \(3,\)"):
        controller.step()

    class Cost(tc.LQG):  # an expected cost per robot and input, where simulate records one per robot
        def plan(self, belief, k, deadline=None):
            result = super().plan(belief, k, deadline)
            return tc.PlanResult(input=result.input, status=result.status, iterations=result.iterations,
                                 expected_cost=result.expected_cost[:, None])

    costly = tc.Controller(system, Cost(system))
    costly.reset(batch(3))
    with pytest.raises(ValueError, match=r"returned expected_cost of shape \(3, 1\) of torch.float64, expected a real tensor of shape \(3,\)"):
        costly.step()
    assert costly.last_plan is None and costly.k == -1  # refused: nothing changed
    plain = tc.Controller(system, tc.LQG(system))
    plain.reset(batch(3))
    plain.step()
    with pytest.raises(ValueError, match="a belief of 5 robots, but the controller was reset for 3"):
        plain.plan(batch(5), 1)
    assert plain.step(torch.full((3, 1), 12.0, **F64)).shape == (3, 1)
    with pytest.raises(ValueError, match=r"B >= 1"):
        plain.reset(batch(0))
    mixtures = tc.Controller(system, tc.LQG(system), tc.GaussianSumUKF(
        system, tc.UnscentedSettings.isas(), tc.GaussianSumSettings(max_components=4, planning_components=2)))
    means, covs = system.initial_mean.expand(1, 4, 2), system.initial_cov.expand(1, 4, 2, 2)
    for weights in ([float("inf"), 0.0, 0.0, 0.0], [-float("inf")] * 4, [float("nan"), 0.0, 0.0, 0.0]):
        with pytest.raises(ValueError, match="log weights must be finite or -inf"):
            mixtures.reset(tc.GaussianMixture(torch.tensor([weights], **F64), means, covs))
    mixtures.reset(tc.GaussianMixture(torch.tensor([[0.0, -float("inf"), 0.0, -float("inf")]], **F64), means, covs))
    assert torch.isfinite(mixtures.step()).all()


def test_a_controller_refuses_a_planner_or_filter_of_another_system_and_any_plan_that_is_not_one():
    """The unknown-gain integrator has the tunnel's dimensions: a planner or filter built for it would silently plan
    or filter the walker with the wrong model. Another call of tc.systems.tunnel() is the same model, and so is the
    scenario's planning model. A planner's result with a float, unknown or missing field is named."""
    system, gain = tc.systems.tunnel(), tc.systems.unknown_gain()
    for planner, estimator, role in ((tc.LQG(gain), None, "planner LQG"), (tc.LQG(system), tc.UKF(gain), "estimator UKF")):
        with pytest.raises(ValueError, match=rf"the {role} was built for a system \('unknown_gain'\) whose f or h "
                                             r"differs from those of the controller's system \('tunnel'\)"):
            tc.Controller(system, planner, estimator)
    with pytest.raises(ValueError, match=r"expected a planner \(with plan\(\) and reset\(\)"):
        tc.Controller(system, None)
    twin = tc.Controller(system, tc.LQG(tc.systems.tunnel()), tc.UKF(tc.systems.tunnel()))
    twin.reset()
    torch.testing.assert_close(twin.step(), tc.Controller(system, tc.LQG(system)).plan(
        tc.Gaussian(system.initial_mean[None], system.initial_cov[None]), 0)[0], rtol=0, atol=0)
    # planning on another model is what the scenario's planning model is for
    mismatched = system.replace(scenario=dataclasses.replace(system.scenario, planning_model=gain))
    tc.Controller(mismatched, tc.LQG(gain), tc.UKF(gain))

    class Broken(tc.LQG):
        def __init__(self, system, field, value):
            super().__init__(system)
            self.field, self.value = field, value

        def plan(self, belief, k, deadline=None):
            result = super().plan(belief, k, deadline)
            return dataclasses.replace(result, **{self.field: self.value(result)})

    for field, value, says in (
            ("status", lambda r: r.status.double(), r"status of shape \(1,\) of torch.float64, expected integer PlanStatus"),
            ("status", lambda r: torch.full_like(r.status, 99), r"status codes \[99\], which are not PlanStatus codes"),
            ("status", lambda r: r.status.bool(), r"status of shape \(1,\) of torch.bool"),
            ("input", lambda r: None, r"returned an input of NoneType, expected a floating tensor of shape \(1, 1\)")):
        controller = tc.Controller(system, Broken(system, field, value))
        controller.reset()
        with pytest.raises(ValueError, match=says):
            controller.step()
        assert controller.last_plan is None and controller.k == -1


@pytest.mark.parametrize("k, says", [(1.5, "must be an integer, got 1.5"), (-5, "must be >= 0, got -5"),
                                     (True, "must be an integer, got True")])
def test_a_planner_refuses_a_step_that_is_not_a_time_step(k, says):
    system = tc.systems.tunnel()
    belief = tc.Gaussian(system.initial_mean[None], system.initial_cov[None])
    with pytest.raises(ValueError, match=f"LQG.plan: the time step k {says}"):
        tc.LQG(system).plan(belief, k)
    assert tc.LQG(system).plan(belief, torch.tensor(2)).input.shape == (1, 1)  # a 0-d integer tensor is a step
    controller = tc.Controller(system, tc.LQG(system))
    controller.reset(tc.Gaussian(system.initial_mean[None], system.initial_cov[None]))
    with pytest.raises(ValueError, match=f"Controller.plan: the time step k {says}"):
        controller.plan(belief, k)
    controller.plan(belief, torch.tensor(2))
    assert type(controller.k) is int and controller.k == 2
