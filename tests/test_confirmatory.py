"""scripts/confirmatory.py, the registered analysis of the confirmatory study, on synthetic records."""

import math
import sys
from pathlib import Path

import pytest
import torch
from scipy.stats import beta

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import confirmatory as study  # noqa: E402


def records(shift=None, stops=None, nan=None):
    """The registered methods, 1,000 runs each on seeds 1000-1019: cost = noise + the method's shift."""
    g = torch.Generator().manual_seed(0)
    base = 40 + 10 * torch.randn(1000, generator=g, dtype=torch.float64)
    shift = {"ApproxCLF-GM N=15": -5.0, "ApproxCLF-GM": -0.2, "LQG-GM": 0.0, "MPPI-GM": 0.0, "NMPC-GM": 0.0,
             "ApproxCLF": 0.0, "LQG": 30.0, **(shift or {})}
    out = {}
    for name, offset in shift.items():
        costs = (base + offset + 2 * torch.randn(1000, generator=g, dtype=torch.float64)).tolist()
        for run in (nan or {}).get(name, []):
            costs[run] = None
        stop_steps = [-1] * 1000
        for run in range((stops or {}).get(name, 0)):
            stop_steps[run] = 30
        out[name] = {"label": name, "complete": True, "seeds": list(range(1000, 1020)),
                     "stop_adjusted_costs": costs, "stop_steps": stop_steps}
    return {"methods": out}


def test_the_registered_tests_give_holm_verdicts_with_the_predicted_sign():
    analysis = study.analyse(records(shift={"LQG": -30.0}, stops={"ApproxCLF-GM N=15": 3}))
    tests = analysis["tests"]
    assert list(tests) == ["H1a", "H1b", "H2", "H4a", "H4b"]
    assert tests["H1a"]["verdict"] == "confirmed" and tests["H1a"]["mean"] == pytest.approx(-5.0, abs=0.3)
    assert tests["H4a"]["verdict"] == tests["H4b"]["verdict"] == "confirmed"
    assert tests["H2"]["holm_rejected"] and tests["H2"]["verdict"] == "not confirmed"  # significant, the wrong sign
    assert tests["H1b"]["pairs"] == 1000 and tests["H1b"]["dropped_pairs"] == 0
    assert len(tests["H1a"]["per_seed"]) == 20
    rate = analysis["stop_rates"]["ApproxCLF-GM N=15"]
    assert (rate["stops"], rate["runs"]) == (3, 1000)
    assert rate["ci95"][1] == pytest.approx(beta.ppf(0.975, 4, 997), rel=1e-9)
    assert rate["ci95"][0] == pytest.approx(beta.ppf(0.025, 3, 998), rel=1e-9)
    table = study.markdown(analysis)
    assert "| H1a | ApproxCLF-GM N=15 - LQG-GM |" in table and "| 1019 |" in table


def test_a_test_that_lost_more_than_ten_pairs_is_not_done_and_still_counts_in_holms_family():
    analysis = study.analyse(records(nan={"MPPI-GM": list(range(11))}))
    assert analysis["tests"]["H4a"]["dropped_pairs"] == 11 and math.isnan(analysis["tests"]["H4a"]["p_value"])
    assert analysis["tests"]["H4a"]["verdict"] == "not confirmed"
    kept = study.analyse(records(nan={"MPPI-GM": list(range(10))}))["tests"]["H4a"]
    assert kept["dropped_pairs"] == 10 and kept["pairs"] == 990 and kept["verdict"] == "confirmed"


def test_the_exact_interval_matches_the_beta_quantiles_at_the_ends():
    for stops in (0, 1, 7, 1000):
        low, high = study.clopper_pearson(stops, 1000)
        assert low == (0.0 if stops == 0 else pytest.approx(beta.ppf(0.025, stops, 1001 - stops), rel=1e-9))
        assert high == (1.0 if stops == 1000 else pytest.approx(beta.ppf(0.975, stops + 1, 1000 - stops), rel=1e-9))


def test_only_the_registered_study_is_analysed(tmp_path, capsys):
    data = records()
    del data["methods"]["NMPC-GM"]
    with pytest.raises(ValueError, match="no record of NMPC-GM"):
        study.analyse(data)
    data = records()
    data["methods"]["LQG"]["seeds"] = list(range(20))
    with pytest.raises(ValueError, match="not the registered 1000-1019"):
        study.analyse(data)
    data = records()
    data["methods"]["ApproxCLF"]["complete"] = False
    with pytest.raises(ValueError, match="incomplete"):
        study.analyse(data)
    assert study.main([str(tmp_path)]) == 2 and "results.json" in capsys.readouterr().err
