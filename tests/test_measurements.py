"""Representative-measurement rules: counts, weights and the moments they reproduce."""

import pytest
import torch

import torchclf as tc
from reference_systems import ALL


def prediction_for(name):
    system = ALL[name]().system
    ukf = tc.UKF(system)
    prior = tc.Gaussian(system.initial_mean.expand(3, -1), system.initial_cov.expand(3, -1, -1))
    return ukf, prior, ukf.predict_measurement(prior, 0)


@pytest.mark.parametrize("name", ["tunnel", "unicycle"])
@pytest.mark.parametrize("rule", [tc.SigmaPoints(), tc.GaussHermite(2), tc.GaussHermite(3), tc.GaussHermite(5)])
def test_rules_reproduce_mean_and_covariance(name, rule):
    ukf, prior, prediction = prediction_for(name)
    points, weights = rule.points(ukf, prior, prediction, 0)
    p = prediction.mean.shape[-1]
    assert points.shape == (3, rule.branches(p), p) and weights.shape == (rule.branches(p),)
    assert (weights >= 0).all()
    torch.testing.assert_close(weights.sum(), torch.tensor(1.0, dtype=torch.float64))
    mean = (weights[:, None] * points).sum(-2)
    deviation = points - mean.unsqueeze(-2)
    cov = deviation.mT @ (weights[:, None] * deviation)
    torch.testing.assert_close(mean, prediction.mean)
    torch.testing.assert_close(cov, prediction.cov)


def test_gauss_hermite_counts_and_sigma_points_equal_gh3_in_one_dimension():
    ukf, prior, prediction = prediction_for("tunnel")
    assert tc.GaussHermite(4).branches(2) == 16 and tc.SigmaPoints().branches(2) == 5
    sigma, sigma_w = tc.SigmaPoints().points(ukf, prior, prediction, 0)
    gh, gh_w = tc.GaussHermite(3).points(ukf, prior, prediction, 0)
    order = torch.tensor([2, 0, 1])  # GH nodes ascend; sigma points are (centre, +, -)
    torch.testing.assert_close(sigma[:, order], gh)
    torch.testing.assert_close(sigma_w[order], gh_w)


def test_gauss_hermite_integrates_a_quartic_exactly():
    ukf, prior, prediction = prediction_for("tunnel")
    points, weights = tc.GaussHermite(3).points(ukf, prior, prediction, 0)
    centred = (points[..., 0] - prediction.mean) / prediction.cov[..., 0, 0].sqrt()
    torch.testing.assert_close(centred**4 @ weights, torch.full((3,), 3.0, dtype=torch.float64))  # E z^4 = 3


def test_expected_is_the_measurement_at_the_predicted_mean():
    ukf, prior, prediction = prediction_for("tunnel")
    points, weights = tc.Expected().points(ukf, prior, prediction, 0)
    torch.testing.assert_close(points[..., 0, :], ukf.system.measure(prior.mean, 0))
    assert weights.tolist() == [1.0]


def test_no_measurement_does_not_update_and_has_no_points():
    rule = tc.NoMeasurement()
    assert not rule.updates and rule.branches(3) == 1
    ukf, prior, prediction = prediction_for("tunnel")
    with pytest.raises(RuntimeError, match="no measurement points"):
        rule.points(ukf, prior, prediction, 0)


def test_aggregate_mean_and_worst_case():
    values = torch.tensor([[1.0, 5.0, 2.0]])
    weights = torch.tensor([0.25, 0.25, 0.5])
    assert tc.aggregate(values, weights).item() == pytest.approx(2.5)
    assert tc.aggregate(values, weights, "worst").item() == 5.0
    with pytest.raises(ValueError, match="aggregation"):
        tc.aggregate(values, weights, "median")


def test_bad_rule_parameters_are_rejected():
    with pytest.raises(ValueError, match="points_per_dim"):
        tc.GaussHermite(0)
    with pytest.raises(ValueError, match="kappa"):
        tc.SigmaPoints(kappa=-1.0)
