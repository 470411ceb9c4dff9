"""scripts/benchmark.py --planners (torchclf.bench.planners) on a tiny configuration: beliefs, rows, files."""

import dataclasses
import json

import pytest

from torchclf.bench import planners as planner_benchmark

from helpers import CONFIGS

CONFIG = """
[experiment]
seeds = [0, 1]
methods = ["ApproxCLF", "LQG", "Big"]
[estimator]
preset = "isas"
[system]
name = "tunnel"
[planners.ApproxCLF]
horizon = 3
continuation_steps = 1
[planners.Big]
type = "ApproxCLF"
horizon = 5
measurement_rule = "gauss-hermite-3"
[planners.LQG]
"""


@pytest.mark.slow
def test_the_planner_job_compares_optimizers_on_closed_loop_beliefs(tmp_path, monkeypatch):
    monkeypatch.setattr(planner_benchmark, "STEPS", (3, 6))
    monkeypatch.setattr(planner_benchmark, "PER_STEP", 4)
    monkeypatch.setattr(planner_benchmark, "BATCH", 6)
    monkeypatch.setattr(planner_benchmark, "SINGLE", 2)
    config = tmp_path / "p.toml"
    config.write_text(CONFIG)
    original = planner_benchmark.variants
    monkeypatch.setattr(planner_benchmark, "variants",  # keep the test quick: skip the 40-iteration variant for Big
                        lambda m, compiled=False: [v for v in original(m, compiled) if m.label != "Big" or "40" not in v[0]])
    result = planner_benchmark.planner_job(config, tmp_path / "out", ["ApproxCLF", "LQG", "Big"])
    rows = {(r["method"], r["optimizer"]): r for r in result["rows"]}
    assert set(rows) == {("ApproxCLF", "reference: auto"), ("ApproxCLF", "gradient, 40 iterations per gamma"),
                         ("ApproxCLF", "gradient"), ("ApproxCLF", "newton"), ("ApproxCLF", "newton-cg"),
                         ("LQG", "as configured"), ("Big", "reference: auto"), ("Big", "gradient"), ("Big", "newton"),
                         ("Big", "newton-cg"), ("ApproxCLF", "reference: auto, keep_tree=True"),
                         ("Big", "reference: auto, keep_tree=True")}
    kept = rows[("ApproxCLF", "reference: auto, keep_tree=True")]  # the same plans, with their trees
    assert kept["worst_change"] == kept["best_change"] == 0.0 and kept["share_not_higher"] == 1.0
    assert kept["latency_ratio_single"] > 0 and kept["latency_ratio_batch"] > 0
    newton = rows[("ApproxCLF", "newton")]
    assert newton["beliefs"] == 2 * 2 * 4  # seeds x steps x per step
    assert 0.0 <= newton["share_not_higher"] <= 1.0 and newton["worst_change"] >= newton["best_change"]
    assert newton["single_robot_ms"] > 0 and newton["latency_ratio_single"] > 0
    assert 0.0 <= newton["share_not_higher_than_gradient_40"] <= 1.0  # the quality goal's yardstick
    assert 0.0 <= rows[("ApproxCLF", "reference: auto")]["share_not_higher_than_gradient_40"] <= 1.0
    assert "share_not_higher_than_gradient_40" not in rows[("Big", "newton-cg")]  # Big has no 40-iteration run here
    assert "not_applicable" in rows[("Big", "newton")] and "121 x 121" in rows[("Big", "newton")]["not_applicable"]
    assert rows[("Big", "newton-cg")]["beliefs"] == 16  # the large tree gets a second-order optimizer
    saved = json.loads((tmp_path / "out" / "planners.json").read_text())
    assert saved["seeds"] == [0, 1] and saved["environment"]["torch"]
    table = (tmp_path / "out" / "planners.md").read_text()
    assert "| ApproxCLF | newton |" in table and "not applicable" in table and "not higher than gradient x 40" in table


def test_compiled_variants_stand_beside_their_eager_twins(tmp_path):
    config = tmp_path / "p.toml"
    config.write_text(CONFIG)
    method = next(m for m in planner_benchmark.methods_of(planner_benchmark.load_config(config))
                  if m.label == "ApproxCLF")
    plain, both = planner_benchmark.variants(method), planner_benchmark.variants(method, compiled=True)
    assert [name for name, _ in both] == [f"{name}, {mode}" for name, _ in plain for mode in ("eager", "compiled")]
    assert [v.settings.compile for _, v in both] == [False, True] * len(plain)
    for (_, eager), (_, compiled) in zip(both[::2], both[1::2]):
        assert dataclasses.replace(compiled.settings, compile=False) == eager.settings


def test_the_sampled_beliefs_are_half_near_the_centre(monkeypatch):
    import torchclf as tc
    from torchclf.runs.config import load_config
    from torchclf.runs.experiment import methods_of

    monkeypatch.setattr(planner_benchmark, "STEPS", (10,))
    monkeypatch.setattr(planner_benchmark, "PER_STEP", 10)
    config = load_config(CONFIGS / "planners.toml")
    truth = config.make_system()
    method = next(m for m in methods_of(config) if m.label == "ApproxCLF-GM")
    (k, belief), = planner_benchmark.sample_beliefs(config, method, truth, truth.model)
    assert k == 10 and isinstance(belief, tc.GaussianMixture) and belief.components == 2
    means = belief.moments().mean[:, 0].abs()
    assert belief.batch_shape[0] == 3 * 10 and int((means < planner_benchmark.NEAR).sum()) >= 3 * 5
    with pytest.raises(ValueError):
        planner_benchmark.quality(__import__("torch").ones(2), __import__("torch").ones(3))


def test_quality_counts_failed_plans_instead_of_averaging_them():
    import torch

    summary = planner_benchmark.quality(torch.tensor([1.0, float("nan"), 2.0]), torch.tensor([1.0, 1.0, 4.0]))
    assert summary["failed_plans"] == 1 and summary["mean_change"] == -0.25 and summary["share_not_higher"] == 1.0


def test_the_timing_jobs_never_overwrite_a_finished_result(tmp_path):
    from torchclf.runs.config import ConfigError

    (tmp_path / "planners.json").write_text("{}")
    with pytest.raises(ConfigError, match=r"holds planners.json of an earlier job; choose a new folder"):
        planner_benchmark.planner_job(CONFIGS / "planners.toml", tmp_path)
    assert (tmp_path / "planners.json").read_text() == "{}"


def test_kernel_rows_are_json_records():
    import json

    from torchclf.bench.kernel import kernel_timing, ops_per_ukf_step

    rows = kernel_timing([1], [1], [1])
    assert rows and json.loads(json.dumps(rows)) == rows
    assert all(isinstance(count, int) for count in ops_per_ukf_step().values())
