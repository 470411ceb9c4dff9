"""Gaussian mixtures, the Gaussian-sum UKF and the particle filter, against independent references."""

import math

import numpy as np
import pytest
import torch

import torchclf as tc
from torchclf.filters.gaussian_sum import GaussianSumSettings, GaussianSumUKF
from torchclf.beliefs.mixture import GaussianMixture, reduce, split
from torchclf.filters.particle import ParticleFilter

F64 = dict(dtype=torch.float64)


def random_mixture(batch, components, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(*batch, components, n, n, generator=g, **F64)
    return GaussianMixture(torch.randn(*batch, components, generator=g, **F64),
                           torch.randn(*batch, components, n, generator=g, **F64),
                           A @ A.mT + 0.1 * torch.eye(n, **F64))


@pytest.mark.parametrize("n", [2, 3])
def test_split_and_reduce_preserve_mean_and_covariance(n):
    mixture = random_mixture((4,), 3, n)
    before = mixture.moments()
    selected = torch.tensor([[True, False, True]] * 4)
    for directions in (None, torch.randn(4, 3, n, generator=torch.Generator().manual_seed(1), **F64)):
        children = split(mixture, selected, directions)
        assert children.components == 9 and bool((torch.linalg.eigvalsh(children.covs) > 0).all())
        after = children.moments()
        torch.testing.assert_close(after.mean, before.mean, atol=1e-10, rtol=0)
        torch.testing.assert_close(after.cov, before.cov, atol=1e-10, rtol=0)
        for keep in (1, 3, 5):
            reduced = reduce(children, keep, prune=0.0)
            assert reduced.components == keep and bool(torch.isfinite(reduced.log_weights).all())
            torch.testing.assert_close(reduced.moments().mean, before.mean, atol=1e-10, rtol=0)
            torch.testing.assert_close(reduced.moments().cov, before.cov, atol=1e-10, rtol=0)


def runnalls_cost_by_hand(w, m, P, i, j):
    wi, wj = w[i] / w.sum(), w[j] / w.sum()
    mean = (wi * m[i] + wj * m[j]) / (wi + wj)
    cov = (wi * (P[i] + np.outer(m[i] - mean, m[i] - mean)) + wj * (P[j] + np.outer(m[j] - mean, m[j] - mean))) / (wi + wj)
    logdet = lambda A: np.linalg.slogdet(A)[1]  # noqa: E731
    return 0.5 * ((wi + wj) * logdet(cov) - wi * logdet(P[i]) - wj * logdet(P[j])), mean, cov


def test_reduce_merges_the_pair_of_least_runnalls_cost_by_brute_force():
    mixture = random_mixture((1,), 4, 2, seed=3)
    w, m, P = (t[0].numpy() for t in (mixture.weights, mixture.means, mixture.covs))
    costs = {(i, j): runnalls_cost_by_hand(w, m, P, i, j) for i in range(4) for j in range(i + 1, 4)}
    (i, j), (_, mean, cov) = min(costs.items(), key=lambda item: item[1][0])
    reduced = reduce(mixture, 3, prune=0.0)
    merged = [k for k in range(3) if np.allclose(reduced.means[0, k].numpy(), mean, atol=1e-12)]
    assert len(merged) == 1 and np.allclose(reduced.covs[0, merged[0]].numpy(), cov, atol=1e-12)
    assert reduced.weights[0, merged[0]].item() == pytest.approx(w[i] + w[j], abs=1e-12)


def greedy_reduction_by_hand(w, m, P, components):
    """Runnalls' greedy reduction in numpy: merge the pair of least cost among the used components until at
    most ``components`` are left; the (weight, mean, cov) that remain, heaviest first."""
    parts = [(w[k], m[k], P[k]) for k in range(len(w)) if w[k] > 0]
    while len(parts) > components:
        ws, ms, Ps = (np.array([part[q] for part in parts]) for q in range(3))
        costs = {(i, j): runnalls_cost_by_hand(ws, ms, Ps, i, j) for i in range(len(parts)) for j in range(i + 1, len(parts))}
        (i, j), (_, mean, cov) = min(costs.items(), key=lambda item: item[1][0])
        parts = [part for k, part in enumerate(parts) if k not in (i, j)] + [(ws[i] + ws[j], mean, cov)]
    return sorted(parts, key=lambda part: -part[0])


def test_reduce_merges_greedily_by_brute_force_whatever_the_other_mixtures_of_its_batch_need():
    """Mixtures that need many merges, few or none, in one batch: each ends as the greedy reduction by hand,
    and its bits do not depend on what the others need (``reduce`` computes only on the mixtures that still
    need a merge, and only on the slots they use)."""
    batch, slots, keep = 24, 9, 3
    mixture = random_mixture((batch,), slots, 2, seed=11)
    used = torch.rand(batch, slots, generator=torch.Generator().manual_seed(12)) < torch.linspace(0.1, 1.0, batch)[:, None]
    mixture = GaussianMixture(torch.where(used, mixture.log_weights, -math.inf), mixture.means, mixture.covs)
    reduced = reduce(mixture, keep, prune=0.0)
    for r in range(batch):
        w, m, P = (t[r].numpy() for t in (mixture.weights, mixture.means, mixture.covs))
        expected = greedy_reduction_by_hand(w, m, P, keep)
        order = reduced.log_weights[r].argsort(descending=True)[:len(expected)]
        assert torch.isinf(reduced.log_weights[r][len(expected):]).all()
        for k, (weight, mean, cov) in zip(order.tolist(), expected):
            assert reduced.weights[r, k].item() == pytest.approx(weight, abs=1e-12)
            assert np.allclose(reduced.means[r, k].numpy(), mean, atol=1e-10)
            assert np.allclose(reduced.covs[r, k].numpy(), cov, atol=1e-10)
    # more of them, beside others that need no merge (one used slot each) or many (all slots used, equal weights)
    batch, slots = 96, 16
    mixture = random_mixture((batch,), slots, 2, seed=13)
    used = torch.rand(batch, slots, generator=torch.Generator().manual_seed(14)) < torch.linspace(0.1, 1.0, batch)[:, None]
    mixture = GaussianMixture(torch.where(used, mixture.log_weights, -math.inf), mixture.means, mixture.covs)
    reduced = reduce(mixture, keep, prune=0.0)
    half = torch.arange(batch) % 2 == 0
    for other_used in (torch.arange(slots) == 0, torch.ones(slots, dtype=torch.bool)):
        others = torch.where(other_used, torch.zeros(()), -math.inf).expand(batch, slots)
        beside = GaussianMixture(torch.where(half[:, None], mixture.log_weights, others), mixture.means, mixture.covs)
        again = reduce(beside, keep, prune=0.0)
        for field in ("log_weights", "means", "covs"):
            assert torch.equal(getattr(again, field)[half], getattr(reduced, field)[half])


def test_reduce_merges_pairs_whose_discrepancy_overflows_instead_of_dropping_a_weight():
    """Means so far apart that every pair's discrepancy is +inf: each merge still joins two used components (the
    weight is kept), and a count below 1 is refused."""
    means = torch.tensor([0.0, 1e200, -1e200, 2e200, -2e200, 3e200, -3e200, 4e200], **F64)[:, None]
    for first in (-math.inf, 0.0):  # slot 0 unused, and used
        log_weights = torch.tensor([first, 0, 0, 0, 0, 0, 0, 0], **F64)
        reduced = reduce(GaussianMixture(log_weights, means, torch.ones(8, 1, 1, **F64)), 6, prune=0.0)
        assert torch.isfinite(reduced.log_weights).sum() == 6
        assert torch.logsumexp(reduced.log_weights, -1).item() == pytest.approx(torch.logsumexp(log_weights, -1).item())
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="components must be an integer"):
            reduce(random_mixture((2,), 4, 2), bad)


def test_reduce_is_exact_for_weights_that_underflow_and_prunes_when_asked():
    mixture = GaussianMixture(torch.tensor([[0.0, -800.0, -801.0, -5.0]], **F64), torch.tensor([[[0.0], [1.0], [2.0], [3.0]]], **F64),
                              torch.ones(1, 4, 1, 1, **F64))
    reduced = reduce(mixture, 3, prune=0.0)
    tiny = reduced.log_weights[0] < -700
    assert int(tiny.sum()) == 1 and reduced.log_weights[0][tiny].item() == pytest.approx(math.log(math.exp(0) + math.exp(-1)) - 800)
    assert reduced.means[0][tiny].item() == pytest.approx(1 / (1 + math.exp(-1)) * 1 + (1 - 1 / (1 + math.exp(-1))) * 2)
    pruned = reduce(mixture, 4, prune=1e-3)
    assert int(torch.isfinite(pruned.log_weights).sum()) == 2  # the two below 1e-3 of the heaviest are dropped


def test_unused_slots_never_leak_into_moments_or_probabilities():
    mixture = GaussianMixture(torch.tensor([[0.0, -math.inf]], **F64), torch.tensor([[[1.0], [math.nan]]], **F64),
                              torch.tensor([[[[2.0]], [[math.nan]]]], **F64))
    assert mixture.moments().mean.item() == 1.0 and mixture.moments().cov.item() == 2.0
    assert mixture.probability(lambda m, c: (m[..., 0] > 0).to(m.dtype)).item() == 1.0


def test_splitting_along_a_direction_the_measurement_does_not_see_falls_back_to_the_principal_axis():
    mixture = GaussianMixture(torch.zeros(1, 1, **F64), torch.zeros(1, 1, 2, **F64), torch.diag(torch.tensor([1.0, 0.1], **F64))[None, None])
    children = split(mixture, torch.tensor([[True]]), directions=torch.zeros(1, 1, 2, **F64))
    assert children.means[0, :, 0].tolist() == pytest.approx([-1.2, 0.0, 1.2])


def test_the_nonlinearity_measure_is_zero_for_a_linear_h_and_no_crash_for_a_singular_covariance():
    system, _ = linear_system()
    for settings in (tc.UnscentedSettings.isas(), tc.UnscentedSettings.merwe(), tc.UnscentedSettings.julier()):
        _, ratio = tc.UKF(system, settings).measurement_nonlinearity(tc.Gaussian(system.initial_mean[None], system.initial_cov[None]), 1)
        assert abs(ratio.item()) < 1e-12
    tunnel = tc.systems.tunnel()
    singular = tc.Gaussian(torch.tensor([[0.0, 0.0]], **F64), torch.diag(torch.tensor([0.1, 0.0], **F64))[None])
    _, ratio = tc.UKF(tunnel).measurement_nonlinearity(singular, 1)
    assert torch.isfinite(ratio).all()
    _, at_kink = tc.UKF(tunnel, tc.UnscentedSettings.isas()).measurement_nonlinearity(
        tc.Gaussian(torch.tensor([[0.0, 0.0]], **F64), tunnel.initial_cov[None]), 1)
    assert at_kink.item() > 0.1


def test_systematic_resampling_keeps_each_particle_in_proportion_to_its_weight():
    from torchclf.filters.particle import ParticleBelief

    system = tc.systems.tunnel()
    pf = ParticleFilter(system, 10, seed=0)
    particles = torch.arange(10, **F64)[:, None].expand(10, 2)[None]
    weights = torch.tensor([[0.1, 0.2, 0.7] + [0.0] * 7], **F64)
    resampled = pf._systematic(ParticleBelief(particles, weights.log()))
    counts = torch.bincount(resampled.particles[0, :, 0].long(), minlength=10)[:3].tolist()
    assert counts == [1, 2, 7]


def test_to_mixture_handles_empty_clusters_in_float32():
    system = tc.systems.tunnel(dtype=torch.float32)
    pf = ParticleFilter(system, 1000, seed=0)
    cloud = torch.cat([torch.full((500, 2), -3.0), torch.full((500, 2), 3.0)])[None] + 1e-3 * torch.randn(1, 1000, 2)
    from torchclf.filters.particle import ParticleBelief
    mixture = pf.to_mixture(ParticleBelief(cloud, torch.full((1, 1000), -math.log(1000))), 4)
    assert torch.isfinite(mixture.moments().mean).all() and torch.isfinite(mixture.moments().cov).all()
    with pytest.raises(ValueError, match="components and iterations must be integers >= 1"):
        pf.to_mixture(ParticleBelief(cloud, torch.full((1, 1000), -math.log(1000))), 2, iterations=0)


def test_particle_filter_settings_are_validated_and_each_simulation_seed_gets_its_own_noise():
    system = tc.systems.tunnel()
    for bad in (dict(particles=1), dict(seed=2**64), dict(planning_components=0)):
        with pytest.raises(ValueError, match="ParticleSettings"):
            tc.ParticleSettings(**bad)
    assert isinstance(tc.make_estimator(system, tc.UnscentedSettings(), tc.ParticleSettings(particles=50)), ParticleFilter)
    pf = ParticleFilter(system, 100, seed=5)
    start = tc.Gaussian(system.initial_mean[None], system.initial_cov[None])
    pf.reset(0)
    first = pf.initial(start).particles
    pf.reset(1)
    other = pf.initial(start).particles
    pf.reset(0)
    assert torch.equal(pf.initial(start).particles, first) and not torch.equal(first, other)


def test_a_gaussian_is_the_one_component_mixture():
    belief = tc.Gaussian(torch.tensor([[1.0, 2.0]], **F64), torch.tensor([[[2.0, 0.3], [0.3, 1.0]]], **F64))
    mixture = GaussianMixture.from_gaussian(belief, components=4)
    assert mixture.components == 4 and mixture.weights[0].tolist() == [1.0, 0.0, 0.0, 0.0]
    for view in (mixture.moments(), mixture.dominant()):
        torch.testing.assert_close(view.mean, belief.mean)
        torch.testing.assert_close(view.cov, belief.cov)
    with pytest.raises(ValueError, match="do not match"):
        GaussianMixture(torch.zeros(2, 3, **F64), torch.zeros(2, 2, 2, **F64), torch.zeros(2, 2, 2, 2, **F64))


def run_filters(system, settings, inputs, measurements, belief):
    ukf, gsf = tc.UKF(system, settings.unscented), GaussianSumUKF(system, settings.unscented, settings.gaussian_sum)
    single, mixture = belief, gsf.initial(belief)
    for k in range(inputs.shape[1]):
        single = ukf.update(ukf.predict(single, inputs[:, k], k), measurements[:, k], k + 1)
        mixture = gsf.update(gsf.predict(mixture, inputs[:, k], k), measurements[:, k], k + 1)
        yield single, mixture


class Settings:
    def __init__(self, unscented, gaussian_sum):
        self.unscented, self.gaussian_sum = unscented, gaussian_sum


def test_one_component_without_splitting_is_the_ukf():
    system = tc.systems.tunnel()
    g = torch.Generator().manual_seed(0)
    inputs = 0.2 * torch.rand(3, 15, 1, generator=g, **F64) - 0.1
    measurements = 12 + 4 * torch.rand(3, 15, 1, generator=g, **F64)
    belief = tc.Gaussian(torch.tensor([[5.0, 0.0], [0.5, 0.1], [-2.0, 0.0]], **F64), system.initial_cov.expand(3, 2, 2))
    settings = Settings(tc.UnscentedSettings.isas(), GaussianSumSettings(max_components=1, split_threshold=None))
    for single, mixture in run_filters(system, settings, inputs, measurements, belief):
        torch.testing.assert_close(mixture.means[:, 0], single.mean, atol=1e-12, rtol=0)
        torch.testing.assert_close(mixture.covs[:, 0], single.cov, atol=1e-12, rtol=0)


def linear_system():
    A = np.array([[1.0, 0.3], [0.0, 0.9]])
    return tc.System(dynamics=lambda x, u, k: x @ torch.tensor(A.T, **F64) + u * torch.tensor([0.0, 0.2], **F64),
                     measure=lambda x, k: x[..., :1] + 0.5 * x[..., 1:], process_noise=[[0.05, 0.0], [0.0, 0.02]],
                     measurement_noise=0.3, input_lower=[-1.0], input_upper=[1.0],
                     cost=tc.QuadraticCost(torch.eye(2), 1.0), initial_mean=torch.tensor([1.0, -0.5], **F64),
                     initial_cov=[[0.4, 0.1], [0.1, 0.3]]), A


def kalman_bank(A, means, covs, weights, inputs, measurements):
    """The exact posterior of a Gaussian-mixture prior through a linear-Gaussian model (numpy)."""
    B, H = np.array([0.0, 0.2]), np.array([[1.0, 0.5]])
    Q, R = np.diag([0.05, 0.02]), np.array([[0.3]])
    for u, y in zip(inputs, measurements):
        means = [A @ m + B * u for m in means]
        covs = [A @ P @ A.T + Q for P in covs]
        new_means, new_covs, new_weights = [], [], []
        for m, P, w in zip(means, covs, weights):
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            r = y - H @ m
            new_weights.append(w * math.exp(-0.5 * float(r @ np.linalg.solve(S, r))) / math.sqrt(2 * math.pi * float(S[0, 0])))
            new_means.append(m + K @ r)
            new_covs.append(P - K @ S @ K.T)
        total = sum(new_weights)
        means, covs, weights = new_means, new_covs, [w / total for w in new_weights]
        yield means, covs, weights


def test_three_components_on_a_linear_system_equal_a_bank_of_kalman_filters():
    system, A = linear_system()
    prior = split(GaussianMixture.from_gaussian(tc.Gaussian(system.initial_mean[None], system.initial_cov[None])),
                  torch.tensor([[True]]))  # three components, exactly the moments of the Gaussian
    settings = GaussianSumSettings(max_components=3, split_threshold=None, prune=0.0)
    gsf = GaussianSumUKF(system, tc.UnscentedSettings.isas(), settings)
    g = torch.Generator().manual_seed(5)
    inputs = (2 * torch.rand(10, generator=g, **F64) - 1).tolist()
    measurements = (torch.randn(10, generator=g, **F64) + 1.0).tolist()
    bank = kalman_bank(A, list(prior.means[0].numpy()), list(prior.covs[0].numpy()), list(prior.weights[0].numpy()),
                       inputs, [np.array([y]) for y in measurements])
    mixture = prior
    for k, (means, covs, weights) in enumerate(bank):
        mixture = gsf.update(gsf.predict(mixture, torch.tensor([[inputs[k]]], **F64), k),
                             torch.tensor([[measurements[k]]], **F64), k + 1)
        order = np.argsort([m[0] for m in means])
        mine = mixture.means[0, :, 0].argsort()
        np.testing.assert_allclose(mixture.means[0][mine].numpy(), np.array(means)[order], atol=1e-10)
        np.testing.assert_allclose(mixture.covs[0][mine].numpy(), np.array(covs)[order], atol=1e-10)
        np.testing.assert_allclose(mixture.weights[0][mine].numpy(), np.array(weights)[order], atol=1e-10)


def test_particle_filter_matches_the_kalman_filter_within_monte_carlo_error():
    system, A = linear_system()
    pf, kf = ParticleFilter(system, 100000, seed=2), tc.UKF(system, tc.UnscentedSettings.isas())  # a UKF is exact here
    belief = tc.Gaussian(system.initial_mean[None], system.initial_cov[None])
    particles, gaussian = pf.initial(belief), belief
    for k, (u, y) in enumerate([(0.5, 1.2), (-0.3, 0.4), (0.0, -0.2), (1.0, 0.9), (0.2, 0.5)]):
        u, y = torch.tensor([[u]], **F64), torch.tensor([[y]], **F64)
        particles = pf.update(pf.predict(particles, u, k), y, k + 1)
        gaussian = kf.update(kf.predict(gaussian, u, k), y, k + 1)
        moments, ess = particles.moments(), float(particles.effective_size()[0])
        sd = gaussian.cov[0].diagonal().sqrt()
        # mean: within 5 standard errors sigma / sqrt(ESS); covariance: within 5 standard errors of a variance
        assert ((moments.mean[0] - gaussian.mean[0]).abs() <= 5 * sd / math.sqrt(ess)).all()
        assert ((moments.cov[0] - gaussian.cov[0]).abs() <= 5 * math.sqrt(2 / ess) * torch.outer(sd, sd) + 1e-12).all()


def test_to_mixture_keeps_the_particles_moments():
    system = tc.systems.tunnel()
    pf = ParticleFilter(system, 20000, seed=1)
    particles = pf.initial(tc.Gaussian(torch.tensor([[0.0, 0.0], [3.0, 0.1]], **F64), system.initial_cov.expand(2, 2, 2)))
    particles = pf.update(particles, torch.tensor([[16.8], [14.0]], **F64), 0)
    mixture = pf.to_mixture(particles, 3)
    torch.testing.assert_close(mixture.moments().mean, particles.moments().mean, atol=1e-8, rtol=0)
    torch.testing.assert_close(mixture.moments().cov, particles.moments().cov, atol=1e-8, rtol=0)


def normal_cdf(z):
    return 0.5 * (1 + torch.erf(z / math.sqrt(2)))


@pytest.mark.parametrize("seed", [10, 11, 12])
def test_the_mixture_follows_the_particle_posterior_at_the_tunnel_centre_and_the_ukf_does_not(seed):
    """P(x > 0 | y_1..k) against a 1e5-particle filter, the true state started near the centre, 30 steps,
    inputs 0 then +-0.1. Measured on seeds 10-15 with these inputs: the default mixture stays within 0.019-0.044 of
    the particle filter (the earlier defaults, split threshold 0.01, prior check, three-way: 0.010-0.045); this
    asserts 0.1. The UKF is off by up to 0.99."""
    system = tc.systems.tunnel(initial_mean=(0.3, 0.0))
    settings = tc.UnscentedSettings.isas()
    g = torch.Generator().manual_seed(seed)
    x = system.initial_mean + torch.randn(2, generator=g, **F64) * system.initial_cov.diagonal().sqrt()
    pf, gsf, ukf = ParticleFilter(system, 100000, seed=seed + 100), GaussianSumUKF(system, settings), tc.UKF(system, settings)
    start = tc.Gaussian(system.initial_mean[None], system.initial_cov[None])
    particles, mixture, single = pf.initial(start), gsf.initial(start), start
    worst_mixture = worst_ukf = 0.0
    for k, u in enumerate([0.0] * 10 + [0.1] * 10 + [-0.1] * 10):
        u = torch.tensor([[u]], **F64)
        x = system.dynamics(x, u[0], k) + torch.randn(2, generator=g, **F64) * system.process_noise.diagonal().sqrt()
        y = (system.measure(x, k + 1) + math.sqrt(0.5) * torch.randn(1, generator=g, **F64))[None]
        particles = pf.update(pf.predict(particles, u, k), y, k + 1)
        mixture = gsf.update(gsf.predict(mixture, u, k), y, k + 1)
        single = ukf.update(ukf.predict(single, u, k), y, k + 1)
        reference = float(particles.probability(lambda p: p[..., 0] > 0))
        worst_mixture = max(worst_mixture, abs(float(mixture.probability(
            lambda m, c: normal_cdf(m[..., 0] / c[..., 0, 0].sqrt()))) - reference))
        worst_ukf = max(worst_ukf, abs(float(normal_cdf(single.mean[..., 0] / single.cov[..., 0, 0].sqrt())) - reference))
    assert worst_mixture < 0.1
    assert worst_ukf > 0.2 and worst_ukf > 3 * worst_mixture


def test_lqg_plans_on_the_most_probable_component_and_tree_planners_on_the_whole_mixture():
    from torchclf.planners import LQG, ApproxCLF

    system = tc.systems.tunnel()
    heavy = tc.Gaussian(torch.tensor([[-3.0, 0.1]], **F64), system.initial_cov[None])
    light = tc.Gaussian(torch.tensor([[3.0, -0.1]], **F64), system.initial_cov[None])
    mixture = GaussianMixture(torch.tensor([[0.7, 0.3]], **F64).log(), torch.stack([heavy.mean, light.mean], 1),
                              torch.stack([heavy.cov, light.cov], 1))
    torch.testing.assert_close(LQG(system).plan(mixture, 0).input, LQG(system).plan(heavy, 0).input)
    settings = tc.planners.ApproxCLFSettings(horizon=2)
    whole = ApproxCLF(system, settings).plan(mixture, 0)
    assert whole.status.item() != 2 and torch.isfinite(whole.expected_cost).all()
    # the light hypothesis enters the plan: its expected cost differs from the heavy component's alone
    assert not torch.allclose(whole.expected_cost, ApproxCLF(system, settings).plan(heavy, 0).expected_cost)


def test_a_one_component_gaussian_sum_estimator_gives_the_ukf_simulation():
    from torchclf.planners import LQG
    from torchclf.sim.closed_loop import simulate

    system, settings = tc.systems.tunnel(), tc.UnscentedSettings.isas()
    bank = GaussianSumUKF(system, settings, GaussianSumSettings(max_components=1, split_threshold=None))
    plain = simulate(system, LQG(system), 5, 12, seed=4, estimator=tc.UKF(system, settings))
    mixed = simulate(system, LQG(system), 5, 12, seed=4, estimator=bank)
    for name in ("true_states", "means", "covs", "inputs", "stage_costs"):
        torch.testing.assert_close(getattr(mixed, name), getattr(plain, name), atol=1e-12, rtol=0, equal_nan=True)


def test_estimator_types_from_a_scenario_file_run_end_to_end(tmp_path):
    from torchclf.runs.config import ConfigError, config_from_dict, tomllib
    from torchclf.runs.experiment import run_experiment

    text = ('[experiment]\nruns = 3\nsteps = 5\nmethods = ["LQG", "LQG-GM", "LQG-PF"]\n[estimator]\npreset = "isas"\n'
            '[planners.LQG-GM]\ntype = "LQG"\n[planners.LQG-GM.estimator]\ntype = "gaussian-sum"\nmax_components = 3\n'
            '[planners.LQG-PF]\ntype = "LQG"\n[planners.LQG-PF.estimator]\ntype = "particle"\nparticles = 500\n')
    config = config_from_dict(tomllib.loads(text), "b.toml")
    assert config.filter_of("LQG").type == "ukf" and config.filter_of("LQG-GM").max_components == 3
    assert config.estimator_of("LQG-PF") == tc.UnscentedSettings.isas()
    results = run_experiment(config, tmp_path, progress=None)
    assert [results["methods"][m]["filter"]["type"] for m in ("LQG", "LQG-GM", "LQG-PF")] == ["ukf", "gaussian-sum", "particle"]
    assert all(r["complete"] and r["summary"]["failed_runs"] == 0 for r in results["methods"].values())
    record = (tmp_path / "methods" / "LQG-PF" / "seed-0.json").read_text()
    assert '"filter": {"type": "particle"' in record
    again = run_experiment(config, tmp_path / "again", progress=None)  # the particle filter is seeded
    assert again["methods"]["LQG-PF"]["total_costs"] == results["methods"]["LQG-PF"]["total_costs"]
    bad = text.replace("max_components = 3\n", "max_components = 3\nplanning_components = 4\n")
    with pytest.raises(ConfigError, match=r"planning_components: must be an integer in 1..max_components \(3\)"):
        config_from_dict(tomllib.loads(bad), "b.toml")


def test_a_tree_planner_can_be_told_to_plan_on_the_most_probable_component():
    from torchclf.planners import ApproxCLF, ApproxCLFSettings, DiscreteCLF, DiscreteCLFSettings

    system = tc.systems.tunnel()
    heavy = tc.Gaussian(torch.tensor([[-3.0, 0.1]], **F64), system.initial_cov[None])
    mixture = GaussianMixture(torch.tensor([[0.7, 0.3]], **F64).log(), torch.stack([heavy.mean, -heavy.mean], 1),
                              torch.stack([heavy.cov, heavy.cov], 1))
    for make in (lambda m: ApproxCLF(system, ApproxCLFSettings(horizon=2, mixture=m)),
                 lambda m: DiscreteCLF(system, DiscreteCLFSettings(horizon=2, mixture=m))):
        torch.testing.assert_close(make("dominant").plan(mixture, 0).input, make("whole").plan(heavy, 0).input)
    with pytest.raises(ValueError, match=r"ApproxCLFSettings.mixture: expected one of \('whole', 'dominant'\)"):
        ApproxCLFSettings(mixture="all")


def _normal_moment(order):
    return 0.0 if order % 2 else float(np.prod(np.arange(order - 1, 0, -2))) if order else 1.0


@pytest.mark.parametrize("children,variance", [(3, 0.28), (5, 0.1), (7, 0.1), (7, 0.5)])
def test_a_hermite_split_matches_the_parents_moments_up_to_order_2j_minus_1(children, variance):
    from math import comb

    from torchclf.beliefs.mixture import THREE_WAY, SplitLibrary

    library = SplitLibrary.hermite(children, variance)
    # E[x^q] of sum_i w_i N(o_i, variance), against the standard normal's moments
    def moment(lib, q):
        return sum(w * sum(comb(q, j) * o**j * lib.variance ** ((q - j) / 2) * _normal_moment(q - j)
                           for j in range(q + 1)) for o, w in zip(lib.offsets, lib.weights))
    for q in range(2 * children):
        assert moment(library, q) == pytest.approx(_normal_moment(q), abs=1e-9), q
    assert moment(THREE_WAY, 4) == pytest.approx(2.4816)  # the default's tails are lighter than the parent's (3)
    mixture = random_mixture((2,), 3, 3)
    mixture = GaussianMixture(mixture.log_weights.index_fill(-1, torch.tensor([2]), -math.inf), mixture.means,
                              mixture.covs)  # the third slot is unused
    selected = torch.tensor([[True, False, True], [False, True, False]])
    children_mixture = split(mixture, selected, library=library)
    assert children_mixture.components == 3 * children
    torch.testing.assert_close(children_mixture.moments().mean, mixture.moments().mean, atol=1e-10, rtol=0)
    torch.testing.assert_close(children_mixture.moments().cov, mixture.moments().cov, atol=1e-10, rtol=0)
    used = torch.isfinite(children_mixture.log_weights).view(2, 3, children)
    middle = torch.zeros(children, dtype=torch.bool)
    middle[children // 2] = True
    assert torch.equal(used[0, 0], torch.ones(children, dtype=torch.bool)) and torch.equal(used[0, 1], middle)
    assert not used[:, 2].any() and torch.equal(used[1, 0], middle) and used[1, 1].all()
    kept = children_mixture.means.view(2, 3, children, 3)[1, 0, children // 2]  # an unselected parent, unchanged
    assert torch.equal(kept, mixture.means[1, 0])


def test_split_libraries_are_validated_by_name():
    from torchclf.beliefs.mixture import SplitLibrary

    assert GaussianSumSettings(split_library="hermite-7-0.1").library == SplitLibrary.hermite(7, 0.1)
    assert GaussianSumSettings(split_library="hermite-99-0.5").library.offsets[0] < 0  # the largest J is finite
    for bad in ("hermite-4-0.1", "hermite-7-1.5", "hermite-7", "gauss-7-0.1", 7, [7], "hermite-101-0.1",
                "hermite-7-nan", "hermite-7-0.10", "hermite-07-0.1", "hermite-7-.1", "hermite-7-1e-300", None, True):
        with pytest.raises(ValueError, match="split_library"):
            GaussianSumSettings(split_library=bad)
    with pytest.raises(ValueError, match="split_check"):
        GaussianSumSettings(split_check="both")
    with pytest.raises(ValueError, match="split_threshold"):
        GaussianSumSettings(split_threshold=True)
    for key, value in (("split_check", "prior"), ("split_library", "three-way"), ("split_along", "measurement")):
        with pytest.raises(ValueError, match=f"{key} = .* never splits"):
            GaussianSumSettings(split_threshold=None, **{key: value})
    with pytest.raises(ValueError, match="moments"):
        SplitLibrary((-1.0, 0.0, 1.0), (0.25, 0.5, 0.25), 0.28)
    with pytest.raises(ValueError, match="finite"):
        SplitLibrary((math.nan, 0.0, math.nan), (0.25, 0.5, 0.25), 0.28)
    with pytest.raises(ValueError, match="symmetric"):
        SplitLibrary((1.2, 0.0, -1.2), (0.25, 0.5, 0.25), 0.28)
    assert SplitLibrary.hermite(np.int64(7), np.float64(0.1)) == SplitLibrary.hermite(7, 0.1)
    with pytest.raises(TypeError, match="SplitLibrary"):
        SplitLibrary((-1.2, 0.0, 1.2), (0.25, 0.5, 0.25), "0.28")
    for children, variance in ((7.0, 0.1), (8, 0.1), (7, 1.5), (True, 0.1), (7, 1e-300)):
        with pytest.raises(ValueError, match="hermite"):
            SplitLibrary.hermite(children, variance)
    with pytest.raises(TypeError, match="SplitLibrary"):
        split(random_mixture((1,), 1, 2), torch.ones(1, 1, dtype=torch.bool), library="hermite-7-0.1")


def _exact_probability_right(prior_mean, prior_cov, y, system, u=0.0):
    """P(x > 0 | y) after one predict and update from N(prior_mean, prior_cov): 4e6 samples of the prior pushed
    through the dynamics and the process noise, weighted by the exact likelihood of y (Monte Carlo error ~0.001)."""
    g = torch.Generator().manual_seed(5)
    x = prior_mean + torch.randn(4_000_000, 2, generator=g, **F64) @ torch.linalg.cholesky(prior_cov).T
    x = system.dynamics(x, torch.full((x.shape[0], 1), u, **F64), 0)
    x = x + torch.randn(x.shape[0], 2, generator=g, **F64) @ torch.linalg.cholesky(system.process_noise).T
    likelihood = torch.exp(-0.5 * (y - system.measure(x, 1)[:, 0]) ** 2 / float(system.measurement_noise))
    return float((likelihood * (x[:, 0] > 0)).sum() / likelihood.sum())


def test_checking_the_nonlinearity_at_the_posterior_splits_where_the_measurement_points_at_the_kink():
    """Prior N([2, -0.78], diag(0.2, 0.01)) predicts x ~ 1.30 +- 0.71 (ISAS UKF): every sigma point stays right of
    the kink at 0, so a prior-only check does not split; y = 17.9 says |x| ~ 0.1, where the posterior lies across
    the kink. Modelled on a closed-loop case of Table I (seed 0, run 20, step 8: x ~ 1.46 +- 0.79, y = 17.89). Measured: exact 0.817;
    prior check 0.651 (any library); posterior check 0.764 with the three-way split, 0.851 with hermite-7-0.1."""
    system = tc.systems.tunnel()
    mean, cov = torch.tensor([2.0, -0.78], **F64), torch.diag(torch.tensor([0.2, 0.01], **F64))
    y = 17.9
    exact = _exact_probability_right(mean, cov, y, system)
    errors = {}
    for check in ("prior", "posterior"):
        for library in ("three-way", "hermite-7-0.1"):
            gsf = GaussianSumUKF(system, tc.UnscentedSettings.isas(),
                                 GaussianSumSettings(split_threshold=1e-4, split_check=check, split_library=library))
            prior = gsf.initial(tc.Gaussian(mean[None], cov[None]))
            belief = gsf.update(gsf.predict(prior, torch.zeros(1, 1, **F64), 0), torch.tensor([[y]], **F64), 1)
            right = belief.probability(lambda m, c: normal_cdf(m[..., 0] / c[..., 0, 0].sqrt()))
            errors[check, library] = abs(float(right) - exact)
    assert min(errors["prior", lib] for lib in ("three-way", "hermite-7-0.1")) > 0.1, (exact, errors)
    assert errors["posterior", "three-way"] < 0.6 * errors["prior", "three-way"], (exact, errors)
    assert errors["posterior", "hermite-7-0.1"] < 0.05, (exact, errors)
