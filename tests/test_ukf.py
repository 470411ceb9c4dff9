"""The batched UKF against filterpy and against the closed-form Kalman filter."""

import numpy as np
import pytest
import torch
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

import torchclf as tc
from reference_systems import ALL

STEPS, BATCH = 25, 4


def simulate_measurements(ref, rng, inputs):
    """True trajectories with noise -> measurements [batch, steps, p] (numpy)."""
    system = ref.system
    Q, R = system.process_noise.numpy(), system.measurement_noise.numpy()
    x0 = system.initial_mean.numpy()
    ys = np.zeros((BATCH, STEPS, system.measurement_dim))
    for b in range(BATCH):
        x = rng.multivariate_normal(x0, system.initial_cov.numpy())
        for k in range(STEPS):
            x = ref.f_np(x, inputs[b, k], k) + rng.multivariate_normal(np.zeros(len(x)), Q)
            ys[b, k] = ref.h_np(x, k + 1) + rng.multivariate_normal(np.zeros(R.shape[0]), R)
    return ys


def filterpy_run(ref, inputs, ys):
    system = ref.system
    n, p = system.state_dim, system.measurement_dim
    means, covs = np.zeros((BATCH, STEPS, n)), np.zeros((BATCH, STEPS, n, n))
    for b in range(BATCH):
        points = MerweScaledSigmaPoints(n, alpha=0.5, beta=2.0, kappa=3.0 - n)
        ukf = UnscentedKalmanFilter(dim_x=n, dim_z=p, dt=1.0, points=points,
                                    fx=lambda x, dt, u, k: ref.f_np(x, u, k), hx=lambda x, k: ref.h_np(x, k))
        ukf.x, ukf.P = system.initial_mean.numpy().copy(), system.initial_cov.numpy().copy()
        ukf.Q, ukf.R = system.process_noise.numpy(), system.measurement_noise.numpy()
        for k in range(STEPS):
            ukf.predict(u=inputs[b, k], k=k)
            ukf.update(ys[b, k], k=k + 1)
            means[b, k], covs[b, k] = ukf.x, ukf.P
    return means, covs


@pytest.mark.parametrize("name", sorted(ALL))
def test_ukf_matches_filterpy_batched(name, rng):
    ref = ALL[name]()
    system = ref.system
    inputs = ref.inputs(rng, STEPS, BATCH)
    ys = simulate_measurements(ref, rng, inputs)
    expected_means, expected_covs = filterpy_run(ref, inputs, ys)

    ukf = tc.UKF(system, tc.UnscentedSettings(alpha=0.5, beta=2.0))
    n = system.state_dim
    belief = tc.Gaussian(system.initial_mean.expand(BATCH, n), system.initial_cov.expand(BATCH, n, n))
    u, y = torch.as_tensor(inputs), torch.as_tensor(ys)
    for k in range(STEPS):
        belief = ukf.update(ukf.predict(belief, u[:, k], k), y[:, k], k + 1)
        assert np.abs(belief.mean.numpy() - expected_means[:, k]).max() <= 1e-10
        assert np.abs(belief.cov.numpy() - expected_covs[:, k]).max() <= 1e-10
    assert belief.valid.all()


def test_ukf_equals_kalman_filter_on_linear_system(rng):
    A = np.array([[1.0, 0.1, 0.0], [0.0, 0.95, 0.1], [0.0, -0.1, 0.9]])
    B = np.array([[0.0], [0.0], [0.1]])
    H = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    Q, R = np.diag([0.01, 0.02, 0.03]), np.array([[0.1, 0.02], [0.02, 0.2]])
    At, Bt, Ht = (torch.as_tensor(M) for M in (A, B, H))
    system = tc.System(dynamics=lambda x, u, k: x @ At.T + u @ Bt.T, measure=lambda x, k: x @ Ht.T,
                       process_noise=Q, measurement_noise=R, input_lower=[-1.0], input_upper=[1.0],
                       cost=tc.QuadraticCost(np.eye(3), 1.0), initial_mean=torch.zeros(3, dtype=torch.float64),
                       initial_cov=np.eye(3))
    ukf = tc.UKF(system)
    mean, cov = np.zeros(3), np.eye(3)
    belief = tc.Gaussian(torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64))
    for k in range(30):
        u, y = rng.uniform(-1, 1, 1), rng.normal(size=2)
        mean, cov = A @ mean + B @ u, A @ cov @ A.T + Q
        S = H @ cov @ H.T + R
        K = cov @ H.T @ np.linalg.inv(S)
        mean, cov = mean + K @ (y - H @ mean), cov - K @ S @ K.T
        belief = ukf.update(ukf.predict(belief, torch.as_tensor(u), k), torch.as_tensor(y), k + 1)
        assert np.abs(belief.mean.numpy() - mean).max() <= 1e-10
        assert np.abs(belief.cov.numpy() - cov).max() <= 1e-10


def test_callable_noise_is_time_variant_and_state_dependent():
    base = tc.systems.tunnel()
    # Q grows with time and with the predicted |x|; R grows with the prior |x|.
    Q = lambda mean, k: base.process_noise * (1 + 0.1 * k) * (1 + mean[..., 0, None, None].abs())  # noqa: E731
    R = lambda mean, k: base.measurement_noise * (1 + mean[..., 0, None, None] ** 2)  # noqa: E731
    system = base.replace(process_noise=Q, measurement_noise=R)
    ukf, plain = tc.UKF(system), tc.UKF(base)
    belief = tc.Gaussian(torch.tensor([[1.0, 0.1], [3.0, -0.1]], dtype=torch.float64),
                         base.initial_cov.expand(2, 2, 2))
    u = torch.tensor([[0.1], [-0.2]], dtype=torch.float64)
    predicted = ukf.predict(belief, u, 3)
    unscaled = plain.predict(belief, u, 3)
    scale = 1.3 * (1 + unscaled.mean[:, 0].abs())
    torch.testing.assert_close(predicted.cov, unscaled.cov - base.process_noise + base.process_noise * scale[:, None, None])
    measured = ukf.predict_measurement(predicted, 4)
    reference = plain.predict_measurement(predicted, 4)
    extra = base.measurement_noise * predicted.mean[:, 0, None, None] ** 2
    torch.testing.assert_close(measured.cov, reference.cov + extra)


def test_predict_measurement_shapes_and_update_consistency():
    system = ALL["unicycle"]().system
    ukf = tc.UKF(system)
    belief = tc.Gaussian(system.initial_mean.expand(5, 7, 3), system.initial_cov.expand(5, 7, 3, 3))
    prediction = ukf.predict_measurement(belief, 0)
    assert prediction.mean.shape == (5, 7, 2) and prediction.cov.shape == (5, 7, 2, 2)
    assert prediction.cross.shape == (5, 7, 3, 2)
    y = prediction.mean + 0.1
    torch.testing.assert_close(ukf.update(belief, y, 0).mean, ukf.correct(belief, prediction, y).mean)


def test_robust_cholesky_jitters_and_masks_without_nan():
    good = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=torch.float64)
    singular = torch.tensor([[1.0, 1.0], [1.0, 1.0]], dtype=torch.float64)  # PSD, not PD: jitter fixes it
    indefinite = torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=torch.float64)  # beyond bounded jitter
    covs = torch.stack([good, singular, indefinite]).requires_grad_(True)
    factor, ok = tc.robust_cholesky(covs)
    assert ok.tolist() == [True, True, False]
    assert torch.isfinite(factor).all()
    torch.testing.assert_close(factor[0], torch.linalg.cholesky(good))
    torch.testing.assert_close(factor[1] @ factor[1].T, singular, atol=1e-5, rtol=0)
    factor.sum().backward()
    assert torch.isfinite(covs.grad).all()


def _reference_cholesky(cov):
    """Per matrix, one at a time with Python branches: the factor of cov, else of sym(cov) plus the smallest working
    jitter, else of its clamped diagonal; and whether one of the first two worked. (The factorisation is the
    library's ``cholesky_ex``, whose pass or fail on a singular matrix is a matter of rounding; it is checked
    against LAPACK below.)"""
    factors, oks = [], []
    chol = tc.beliefs.gaussian.cholesky_ex
    for matrix in cov.reshape(-1, *cov.shape[-2:]):
        factor, ok = chol(matrix)
        if not ok:
            sym = 0.5 * (matrix + matrix.T)
            scale = sym.diagonal().abs().mean().clamp_min(torch.finfo(cov.dtype).tiny)
            eye = torch.eye(matrix.shape[-1], dtype=cov.dtype)
            for eps in tc.beliefs.gaussian.JITTER:
                factor, ok = chol(sym + eps * scale * eye)
                if ok:
                    break
            else:
                factor = chol(torch.diag(sym.diagonal().clamp_min(torch.finfo(cov.dtype).tiny)))[0]
        factors.append(factor)
        oks.append(bool(ok))
    return torch.stack(factors).reshape(cov.shape), torch.tensor(oks).reshape(cov.shape[:-2])


@pytest.mark.parametrize("n", [1, 2, 3, 6])
def test_robust_cholesky_branch_free_repair_matches_reference(n, rng, monkeypatch):
    """PD, near-singular (needs each jitter in turn) and indefinite matrices in one batch: the eager path and the
    branch-free repair (what compiled code and GPUs run) give the same factors and flags as a per-matrix loop."""
    A = torch.as_tensor(rng.normal(size=(4, n, n)))
    pd = A @ A.mT + 0.5 * torch.eye(n, dtype=torch.float64)
    v = torch.as_tensor(rng.normal(size=(n, 1)))
    batch = [*pd, v @ v.T]  # rank one: positive semidefinite
    for shift in (-1e-12, -1e-9, -1e-7, -1e-3):  # increasingly indefinite: the jitters fix the first ones only
        batch.append(pd[0] + shift * pd[0].diagonal().mean() * torch.eye(n, dtype=torch.float64) - pd[0]
                     + v @ v.T)
    batch.append(-pd[1])
    cov = torch.stack(batch)
    expected_factor, expected_ok = _reference_cholesky(cov)
    assert not expected_ok.all() and expected_ok[:4].all()
    leaf = cov.clone().requires_grad_(True)
    factor, ok = tc.robust_cholesky(leaf)  # a batch with failures: the branch-free repair
    assert isinstance(ok, torch.Tensor) and ok.dtype == torch.bool
    assert ok.tolist() == expected_ok.tolist()
    torch.testing.assert_close(factor, expected_factor, rtol=1e-10, atol=1e-12)
    factor.sum().backward()  # no gradient flows through the garbage of a failed first factorisation
    assert torch.isfinite(leaf.grad).all()
    # the form compiled code runs (it selects the first factor where that succeeded) gives the same values
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    selected, selected_ok = tc.beliefs.gaussian._repaired_cholesky(cov, *tc.beliefs.gaussian.cholesky_ex(cov))
    assert selected_ok.tolist() == expected_ok.tolist()
    torch.testing.assert_close(selected, expected_factor, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("n", [1, 3, 6])
def test_unrolled_cholesky_matches_lapack(n, rng):
    A = torch.as_tensor(rng.normal(size=(10, n, n)))
    spd = A @ A.mT + 0.1 * torch.eye(n, dtype=torch.float64)
    factor, ok = tc.beliefs.gaussian.cholesky_ex(spd)
    assert ok.all()
    torch.testing.assert_close(factor, torch.linalg.cholesky(spd), rtol=1e-12, atol=1e-12)


def test_ukf_marks_invalid_branch_and_keeps_others():
    system = tc.systems.tunnel()
    ukf = tc.UKF(system)
    cov = torch.stack([system.initial_cov, torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=torch.float64)])
    belief = tc.Gaussian(system.initial_mean.expand(2, 2), cov)
    predicted = ukf.predict(belief, torch.zeros(2, 1, dtype=torch.float64), 0)
    assert predicted.valid.tolist() == [True, False]
    assert torch.isfinite(predicted.mean).all() and torch.isfinite(predicted.cov).all()
    single = ukf.predict(belief[0], torch.zeros(1, dtype=torch.float64), 0)
    torch.testing.assert_close(predicted.mean[0], single.mean)


def test_correct_branches_equals_one_update_per_branch():
    system = ALL["unicycle"]().system
    ukf = tc.UKF(system)
    prior = tc.Gaussian(system.initial_mean.expand(3, 3), system.initial_cov.expand(3, 3, 3))
    prediction = ukf.predict_measurement(prior, 0)
    ys = prediction.mean.unsqueeze(-2) + torch.linspace(-1, 1, 8, dtype=torch.float64).view(8, 1) * 0.3
    branches = ukf.correct_branches(prior, prediction, ys)
    assert branches.batch_shape == (3, 8)
    for j in range(8):
        single = ukf.correct(prior, prediction, ys[:, j])
        torch.testing.assert_close(branches.mean[:, j], single.mean, rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(branches.cov[:, j], single.cov, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("n", [1, 2, 4, 5])
def test_the_unrolled_triangular_solve_equals_lapacks_and_broadcasts(n):
    """``solve_lower`` (forward substitution in elementwise ops up to UNROLLED_MAX_DIM, LAPACK above) against
    ``torch.linalg.solve_triangular``, with one factor shared by a batch of vectors as in a particle filter."""
    generator = torch.Generator().manual_seed(n)
    a = torch.randn(3, 1, n, n, dtype=torch.float64, generator=generator)
    factor = torch.linalg.cholesky(a @ a.mT + n * torch.eye(n, dtype=torch.float64))
    vectors = torch.randn(3, 7, n, dtype=torch.float64, generator=generator)
    solved = tc.beliefs.gaussian.solve_lower(factor, vectors)
    expected = torch.linalg.solve_triangular(factor, vectors.unsqueeze(-1), upper=False).squeeze(-1)
    assert solved.shape == (3, 7, n)
    torch.testing.assert_close(solved, expected, rtol=1e-13, atol=1e-13)
