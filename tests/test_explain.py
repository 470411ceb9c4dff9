"""``torchclf explain``: a recorded run replanned bit for bit, its plan figures, notes and animation."""

import pytest
import torch
from PIL import Image

from torchclf.runs import cli

SMALL = """
[experiment]
runs = 3
steps = 5
seed = 2
methods = ["ApproxCLF", "ApproxCLF-GM", "DiscreteCLF", "LQG"]

[estimator]
preset = "isas"

[system]
name = "tunnel"

[planners.ApproxCLF]
horizon = 3

[planners.ApproxCLF-GM]
type = "ApproxCLF"
horizon = 3
[planners.ApproxCLF-GM.estimator]
type = "gaussian-sum"
planning_components = 2

[planners.DiscreteCLF]
horizon = 2

[planners.LQG]
"""


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    folder = tmp_path_factory.mktemp("explain")
    (folder / "small.toml").write_text(SMALL)
    assert cli.main(["run", str(folder / "small.toml"), "--out", str(folder / "a"), "--workers", "1"]) == 0
    return folder / "a"


@pytest.mark.parametrize("method", ["ApproxCLF", "ApproxCLF-GM", "DiscreteCLF"])
def test_explain_replans_a_recorded_run_bit_for_bit_and_writes_its_figures(results, tmp_path, method):
    from torchclf.runs.explain import explain_run
    from torchclf.sim.closed_loop import SimulationResult
    import json

    before = {p: p.read_bytes() for p in results.rglob("*") if p.is_file()}
    out = tmp_path / "out"
    explained = explain_run(results, method, 2, 1, out, steps=(1, 4))
    assert {p: p.read_bytes() for p in results.rglob("*") if p.is_file()} == before  # only read
    recorded = SimulationResult.from_dict(json.loads((results / "methods" / method / "seed-2.json").read_text())["result"])
    assert explained.steps == [1, 2, 3]
    for k in explained.steps:  # the tree's root control is the input the run applied, bit for bit
        trees = explained.result.trees[k]
        assert len(trees) == 3
        for run in range(3):
            if torch.isfinite(recorded.inputs[run, k]).all():
                assert torch.equal(trees[run].control[0], recorded.inputs[run, k].to(torch.float64))
    assert torch.equal(explained.result.inputs, recorded.inputs[:, :4])
    assert [p.name for p in explained.figures] == ["step-001.png", "step-002.png", "step-003.png"]
    for path in explained.figures:
        with Image.open(path) as image:
            assert image.size[0] > 1000
    with Image.open(explained.animation) as gif:
        assert gif.n_frames == 3
    note = (out / "step-002.md").read_text()
    assert "winning candidate" in note and "P(violation)" in note and "step-002.png" in note
    assert "hypothesis" in note


def test_explain_refuses_bad_requests_before_writing_anything(results, tmp_path, capsys):
    def refused(*extra):
        assert cli.main(["explain", str(results), *extra, "--out", str(tmp_path / "x")]) == 2
        assert not (tmp_path / "x").exists()
        return capsys.readouterr().err

    assert "no simulation files of method 'Nope'" in refused("--method", "Nope", "--seed", "2", "--run", "0")
    assert "no simulation file of seed 7" in refused("--method", "ApproxCLF", "--seed", "7", "--run", "0")
    assert "--run: expected a run in 0..2" in refused("--method", "ApproxCLF", "--seed", "2", "--run", "3")
    assert "planned steps 0..4" in refused("--method", "ApproxCLF", "--seed", "2", "--run", "0", "--steps", "3:9")
    assert "--steps: expected a:b" in refused("--method", "ApproxCLF", "--seed", "2", "--run", "0", "--steps", "x")
    assert "builds no belief tree" in refused("--method", "LQG", "--seed", "2", "--run", "0")
    (tmp_path / "nowhere").symlink_to(tmp_path / "missing")
    assert cli.main(["explain", str(results), "--method", "ApproxCLF", "--seed", "2", "--run", "0",
                     "--out", str(tmp_path / "nowhere")]) == 2
    assert "a link" in capsys.readouterr().err and not (tmp_path / "missing").exists()
    (tmp_path / "afile").write_text("mine")
    for out in (tmp_path / "afile", tmp_path / "afile" / "below"):
        assert cli.main(["explain", str(results), "--method", "ApproxCLF", "--seed", "2", "--run", "0",
                         "--out", str(out)]) == 2
        assert capsys.readouterr().err and (tmp_path / "afile").read_text() == "mine"
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    assert cli.main(["explain", str(results), "--method", "ApproxCLF", "--seed", "2", "--run", "0",
                     "--out", str(tmp_path / "full")]) == 2
    assert "not an empty folder" in capsys.readouterr().err and (tmp_path / "full" / "keep.txt").read_text() == "mine"


def test_explain_finds_a_replan_that_differs_from_the_records_and_says_so(results, tmp_path, monkeypatch):
    from dataclasses import replace

    from torchclf.runs import explain
    from torchclf.runs.store import ResultsError

    def changed(*args, **kwargs):
        result = simulate(*args, **kwargs)
        return replace(result, inputs=result.inputs + 1e-15 * (result.inputs == 0).logical_not())

    simulate = explain.simulate
    monkeypatch.setattr(explain, "simulate", changed)
    with pytest.raises(ResultsError, match="inputs of the first 3 steps differ from the recorded ones"):
        explain.explain_run(results, "ApproxCLF", 2, 0, tmp_path / "out", steps=(0, 3))
    assert not (tmp_path / "out").exists()


STOPPING = """
[experiment]
runs = 12
steps = 40
seeds = [5]
methods = ["DiscreteCLF"]
[estimator]
preset = "isas"
[system]
name = "tunnel"
crash_limit = 5.0
[planners.DiscreteCLF]
horizon = 2
"""


def test_audit_explains_each_stop_by_default_and_links_it(tmp_path, capsys):
    import shutil

    (tmp_path / "s.toml").write_text(STOPPING)
    assert cli.main(["run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "a"), "--workers", "1"]) == 0
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    assert cli.main(["explain", str(tmp_path / "a"), "--method", "DiscreteCLF", "--seed", "5", "--run", "7"]) == 0
    first = tmp_path / "a" / "explain" / "DiscreteCLF-seed-5-run-7"
    stop = 15  # run 7 of seed 5 stops at step 15: the default window is its 10 steps before
    assert sorted(p.name for p in first.glob("*.png")) == [f"step-{k:03d}.png" for k in range(stop - 10, stop)]
    kept = {p: p.read_bytes() for p in (tmp_path / "a").rglob("*") if p.is_file()}
    capsys.readouterr()
    assert cli.main(["audit", str(tmp_path / "a"), "--method", "DiscreteCLF", "--particles", "2000"]) == 0
    report = capsys.readouterr().out
    assert all(p.read_bytes() == data for p, data in kept.items())  # nothing written before is changed
    assert "### What the planner anticipated before each stop" in report
    for run, stop in ((1, 36), (6, 23), (7, 15)):  # the seed's stopped runs, each explained once
        folder = tmp_path / "a" / "explain" / f"DiscreteCLF-seed-5-run-{run}"
        assert f"({folder}/step-{stop - 1:03d}.md) (written)" in report
        assert (folder / "run.gif").exists() and (folder / f"step-{stop - 1:03d}.md").exists()
        assert f"--seed 5 --run {run}`" in report
    assert "P(true side), the particle-filter reference" in (tmp_path / "a" / "explain" / "DiscreteCLF-seed-5-run-6"
                                                              / "step-022.md").read_text()
    before = {p: p.read_bytes() for p in (tmp_path / "b").rglob("*") if p.is_file()}
    assert cli.main(["audit", str(tmp_path / "b"), "--method", "DiscreteCLF", "--particles", "2000",
                     "--no-explain"]) == 0
    assert "(not written (audit --no-explain))" in capsys.readouterr().out
    assert {p: p.read_bytes() for p in (tmp_path / "b").rglob("*") if p.is_file()} == before  # only read


def test_audit_keeps_its_report_when_an_explanation_fails_and_leaves_other_windows_alone(tmp_path, capsys,
                                                                                      monkeypatch):
    from torchclf.runs import explain

    (tmp_path / "s.toml").write_text(STOPPING)
    assert cli.main(["run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "a"), "--workers", "1"]) == 0
    assert cli.main(["explain", str(tmp_path / "a"), "--method", "DiscreteCLF", "--seed", "5", "--run", "7",
                     "--steps", "0:2"]) == 0
    other = tmp_path / "a" / "explain" / "DiscreteCLF-seed-5-run-7"
    kept = {p: p.read_bytes() for p in other.iterdir()}

    def broken(*args, **kwargs):  # a figure that cannot be drawn, after the others were
        raise RuntimeError("no figure today")

    monkeypatch.setattr(explain, "plan_figure", broken)
    capsys.readouterr()
    assert cli.main(["audit", str(tmp_path / "a"), "--method", "DiscreteCLF", "--particles", "500"]) == 0
    report = capsys.readouterr().out
    assert "not written: RuntimeError: no figure today" in report and "## Safety stops" in report
    assert "holds another window of steps" in report
    assert {p: p.read_bytes() for p in other.iterdir()} == kept
    assert sorted(p.name for p in (tmp_path / "a" / "explain").iterdir()) == [other.name]  # nothing half-written
