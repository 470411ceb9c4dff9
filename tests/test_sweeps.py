"""Sweeps: sweep files, serial against Ray bit for bit, resume after a kill, failing tasks, the report."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchclf.runs.cli import main
from torchclf.runs.config import ConfigError, load_config
from torchclf.runs.experiment import run_experiment
from torchclf.runs.sweeps import load_sweep, run_sweep
from torchclf.runs.sweeps.report import write_sweep_report

from helpers import CONFIGS, TUNNEL

SMALL = f"""
base = "{TUNNEL.as_posix()}"
[experiment]
runs = 3
steps = 6
methods = ["ApproxCLF", "LQG"]
[sweep]
"planners.ApproxCLF.horizon" = [2, 3]
seeds = [0, 1]
"""
"""2 cells x 2 methods x 2 seeds; an ApproxCLF task takes about a second."""


def write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def checksums(folder: Path) -> dict[str, str]:
    """sha256 of every result file (the task files, sweep.json and sweep.md), by relative path."""
    files = sorted(folder.glob("tasks/**/*.json")) + [folder / "sweep.json", folder / "sweep.md"]
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


@pytest.fixture(scope="module")
def serial_sweep(tmp_path_factory):
    """The SMALL sweep run serially: (sweep file, output folder)."""
    folder = tmp_path_factory.mktemp("serial")
    path = write(folder, SMALL)
    run_sweep(load_sweep(path), folder / "out", progress=False)
    return path, folder / "out"


def test_grid_and_zip_expand_the_axes_into_cells_and_tasks(tmp_path):
    grid = load_sweep(write(tmp_path, SMALL.replace('seeds = [0, 1]', '"system.measurement_noise" = [0.5, 1.0]\nseeds = [0, 1]')))
    assert [c.values for c in grid.cells] == [
        {"planners.ApproxCLF.horizon": h, "system.measurement_noise": s} for h in (2, 3) for s in (0.5, 1.0)]
    assert len(grid.tasks()) == 4 * 2 * 2 and grid.reference == "LQG"
    assert grid.cells[3].document["planners"]["ApproxCLF"]["horizon"] == 3
    assert grid.cells[3].document["system"]["measurement_noise"] == 1.0
    zipped = load_sweep(write(tmp_path, SMALL.replace('seeds = [0, 1]', '"system.measurement_noise" = [0.5, 1.0]\n'
                                                      'mode = "zip"\nseeds = [0, 1]'), "zip.toml"))
    assert [c.values for c in zipped.cells] == [{"planners.ApproxCLF.horizon": 2, "system.measurement_noise": 0.5},
                                                {"planners.ApproxCLF.horizon": 3, "system.measurement_noise": 1.0}]
    # the base keeps every other setting, and the cell's experiment is the sweep's
    config = load_config(TUNNEL)
    cell = grid.cells[0].document
    assert cell["planners"]["ApproxCLF"]["measurement_rule"] == "expected"
    assert cell["experiment"]["runs"] == 3 and config.experiment.runs == 50


def test_a_task_record_equals_the_scenario_run_of_the_same_config(serial_sweep, tmp_path):
    path, out = serial_sweep
    record = json.loads((out / "tasks" / "cell-001" / "ApproxCLF" / "seed-1.json").read_text())
    assert record["task"] == {"cell": 1, "values": {"planners.ApproxCLF.horizon": 3}, "method": "ApproxCLF", "seed": 1}
    assert record["environment"]["torch_threads"] == 1 and "torch" in record["environment"]
    assert record["config"]["planners"]["ApproxCLF"]["horizon"] == 3
    assert "wall_time_s" not in record and "median_planning_time_s" not in record["summary"]
    config = load_config(TUNNEL, {"runs": 3, "steps": 6, "seed": 1, "methods": ("ApproxCLF",)})
    config.planners["ApproxCLF"] = ("ApproxCLF", type(config.planners["ApproxCLF"][1])(
        **{**config.planners["ApproxCLF"][1].__dict__, "horizon": 3}))
    direct = run_experiment(config, tmp_path / "direct", progress=None)["methods"]["ApproxCLF"]
    assert record["total_costs"] == direct["total_costs"] and record["stop_steps"] == direct["stop_steps"]


@pytest.mark.xdist_group("processes")  # starts Ray, worker pools or kills processes: one at a time
@pytest.mark.slow
def test_serial_and_ray_give_identical_result_files(serial_sweep, tmp_path):
    path, serial = serial_sweep
    run_sweep(load_sweep(path), tmp_path / "ray", backend="ray", workers=2, progress=False)
    assert checksums(tmp_path / "ray") == checksums(serial)
    assert len(checksums(serial)) == 8 + 2
    timing = json.loads((tmp_path / "ray" / "timing.json").read_text())
    assert timing["runs"][0]["backend"] == "ray" and timing["runs"][0]["startup_s"] > 0
    assert len(timing["tasks"]) == 8


@pytest.mark.xdist_group("processes")  # starts Ray, worker pools or kills processes: one at a time
@pytest.mark.slow
def test_a_killed_sweep_resumes_to_the_same_files(serial_sweep, tmp_path):
    path, serial = serial_sweep
    out = tmp_path / "killed"
    environment = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen([sys.executable, "-m", "torchclf.runs.cli", "sweep", str(path), "--out", str(out)],
                               env=environment, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list(out.glob("tasks/**/seed-*.json")) and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    done = list(out.glob("tasks/**/seed-*.json"))
    assert 1 <= len(done) < 8, "the kill should land mid-sweep"
    assert main(["sweep", str(path), "--resume", str(out)]) == 0
    assert checksums(out) == checksums(serial)


def test_a_failing_task_is_recorded_and_the_others_complete(tmp_path, monkeypatch, capsys):
    import torchclf.runs.experiment

    real = torchclf.runs.experiment.simulate

    def flaky(system, planner, runs, steps, seed, **kwargs):
        if planner.name == "LQG" and seed == 1:
            raise RuntimeError("injected failure")
        return real(system, planner, runs, steps, seed, **kwargs)

    monkeypatch.setattr(torchclf.runs.experiment, "simulate", flaky)
    path = write(tmp_path, SMALL.replace('"ApproxCLF", "LQG"', '"DiscreteCLF", "LQG"').replace(
        "planners.ApproxCLF.horizon", "planners.DiscreteCLF.horizon").replace("[2, 3]", "[1, 2]"))
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out)]) == 1
    assert "2 task(s) failed" in capsys.readouterr().err
    failure = json.loads((out / "tasks" / "cell-000" / "LQG" / "seed-1.failed.json").read_text())
    assert failure["error"] == "RuntimeError: injected failure" and "Traceback" in failure["traceback"]
    summary = json.loads((out / "sweep.json").read_text())
    assert summary["status"] == {"tasks": 8, "done": 6, "failed": 2, "missing": 0, "files_not_pooled": 0}
    assert "## Failed tasks" in (out / "sweep.md").read_text() and "injected failure" in (out / "sweep.md").read_text()
    assert summary["cells"][0]["methods"]["LQG"]["tasks_done"] == 1
    monkeypatch.setattr(torchclf.runs.experiment, "simulate", real)  # fixed: resume runs the failed tasks again
    assert main(["sweep", str(path), "--resume", str(out)]) == 0
    assert not list(out.glob("tasks/**/*.failed.json"))
    assert json.loads((out / "sweep.json").read_text())["status"]["done"] == 8


def test_plot_and_table_redraw_a_sweep_folder(serial_sweep, tmp_path, capsys):
    _, serial = serial_sweep
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(serial), str(copy)], check=True)
    for name in ("sweep.md", "sweep.png"):
        (copy / name).unlink()
    assert main(["plot", str(copy)]) == 0
    assert (copy / "sweep.png").stat().st_size > 10_000 and (copy / "sweep.md").exists()
    assert main(["table", str(copy)]) == 0
    table = capsys.readouterr().out
    assert "## planners.ApproxCLF.horizon" in table and "| 3 | ApproxCLF |" in table
    assert (copy / "sweep.md").read_text() == (serial / "sweep.md").read_text()


def test_the_report_pools_the_seeds_and_pairs_against_the_reference(serial_sweep):
    _, out = serial_sweep
    summary = json.loads((out / "sweep.json").read_text())
    records = {(c, m, s): json.loads((out / "tasks" / f"cell-00{c}" / m / f"seed-{s}.json").read_text())
               for c in (0, 1) for m in ("ApproxCLF", "LQG") for s in (0, 1)}
    totals = records[(1, "ApproxCLF", 0)]["total_costs"] + records[(1, "ApproxCLF", 1)]["total_costs"]
    reference = records[(1, "LQG", 0)]["total_costs"] + records[(1, "LQG", 1)]["total_costs"]
    row = summary["axes"]["planners.ApproxCLF.horizon"][1]["methods"]["ApproxCLF"]
    assert row["runs"] == 6 and row["cost_mean"] == pytest.approx(sum(totals) / 6, rel=1e-12)
    differences = [a - b for a, b in zip(totals, reference)]
    assert row["paired_vs_reference"]["mean"] == pytest.approx(sum(differences) / 6, rel=1e-9)
    assert row["stops"] == sum(records[(1, "ApproxCLF", s)]["summary"]["safety_stops"] for s in (0, 1))
    assert "paired_vs_reference" not in summary["cells"][0]["methods"]["LQG"]


@pytest.mark.parametrize("text, message", [
    ('base = "{tunnel}"\n', r"no \[sweep\] table"),
    ('[sweep]\n"planners.ApproxCLF.horizon" = [2]\n', r"base: expected the path"),
    ('base = "missing.toml"\n[sweep]\n"planners.ApproxCLF.horizon" = [2]\n', r"missing.toml: no such scenario file"),
    ('base = "{tunnel}"\nextra = 1\n[sweep]\n"planners.ApproxCLF.horizon" = [2]\n', r"unknown key or table 'extra'"),
    ('base = "{tunnel}"\n[experiment]\nseeds = [0]\n[sweep]\n"planners.ApproxCLF.horizon" = [2]\n',
     r"\[experiment\]: unknown key 'seeds'.*\[sweep\] seeds"),
    ('base = "{tunnel}"\n[sweep]\n"planners.ApproxCLF.horizon" = 2\n', r"expected a non-empty list"),
    ('base = "{tunnel}"\n[sweep]\nhorizon = [2, 3]\n', r"'horizon': an axis is a dotted config key"),
    ('base = "{tunnel}"\n[sweep]\n"experiment.seeds" = [[0], [1]]\n', r"only runs and steps can be axes"),
    ('base = "{tunnel}"\n[sweep]\n"planners.ApproxCLF.horizon" = [2, 2]\n', r"values repeat"),
    ('base = "{tunnel}"\n[sweep]\n"planners.ApproxCLF.horizon" = [2, 3]\n"system.wall" = [17.0]\nmode = "zip"\n',
     r"zip.*one length.*horizon: 2, system.wall: 1"),
    ('base = "{tunnel}"\n[sweep]\n"planners.ApproxCLF.horizon" = [2]\nmode = "product"\n', r"mode: expected one of"),
    ('base = "{tunnel}"\n[sweep]\n"planners.ApproxCLF.horizon" = [2]\nreference = "MPC"\n', r"reference: 'MPC' is not"),
    ('base = "{tunnel}"\n[sweep]\n"planners.ApproxCLF.horizon" = [2]\nseeds = [1, 1]\n', r"\[sweep\] seeds"),
    # a cell that is not a valid scenario: the cell, the table and the key are named
    ('base = "{tunnel}"\n[sweep]\n"planners.ApproxCLF.horizon" = [2, 0]\n',
     r"cell-001 \(planners.ApproxCLF.horizon = 0\): \[planners.ApproxCLF\] horizon"),
    ('base = "{tunnel}"\n[sweep]\n"planners.ApproxCLF.horizn" = [2]\n', r"cell-000.*unknown key 'horizn'"),
    ('base = "{tunnel}"\n[sweep]\n"system.walls" = [17.0]\n', r"cell-000.*\[system\]: unknown key 'walls'"),
    ('base = "{tunnel}"\n[sweep]\n"estimator.preset" = ["isas", "uhlmann"]\n', r"cell-001.*preset.*uhlmann"),
    ('base = "{tunnel}"\n[sweep]\n"system.name.x" = [1]\n', r"'system.name' is a value in the base, not a table"),
])
def test_bad_sweep_files_are_refused_with_a_clear_error(tmp_path, text, message):
    path = write(tmp_path, text.replace("{tunnel}", TUNNEL.as_posix()))
    with pytest.raises(ConfigError, match=message):
        load_sweep(path)


def test_bad_folders_and_options_are_refused(serial_sweep, tmp_path, capsys):
    path, serial = serial_sweep
    assert main(["sweep", str(path), "--out", str(serial)]) == 2
    assert "not empty; continue it with --resume" in capsys.readouterr().err
    other = write(tmp_path, SMALL.replace("[2, 3]", "[2, 4]"))
    assert main(["sweep", str(other), "--resume", str(serial)]) == 2
    assert "differs from this one in" in capsys.readouterr().err
    (tmp_path / "plain").mkdir()
    assert main(["sweep", str(path), "--resume", str(tmp_path / "plain")]) == 2
    assert "not a torchclf sweep folder" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="--workers"):
        run_sweep(load_sweep(path), tmp_path / "w", workers=0)


def test_the_ray_backend_without_ray_says_how_to_install_it_before_writing_anything(serial_sweep, tmp_path, monkeypatch):
    path, _ = serial_sweep
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(ConfigError, match=r'pip install -e "\.\[ray\]"'):
        run_sweep(load_sweep(path), tmp_path / "r", backend="ray")
    assert not (tmp_path / "r").exists()


def test_the_command_line_overrides_runs_steps_and_seeds(tmp_path):
    sweep = load_sweep(write(tmp_path, SMALL), runs=2, steps=4, seeds=(5,))
    assert sweep.seeds == (5,) and sweep.cells[0].document["experiment"]["runs"] == 2
    assert [t.seed for t in sweep.tasks()] == [5] * 4


def test_the_provided_sweeps_are_valid():
    for name in ("horizon.toml", "ut.toml"):
        sweep = load_sweep(CONFIGS / "sweeps" / name)
        assert len(sweep.cells) >= 3 and len(sweep.seeds) >= 3


def test_a_rewritten_report_is_identical(serial_sweep, tmp_path):
    _, serial = serial_sweep
    before = checksums(serial)
    write_sweep_report(serial)
    assert checksums(serial) == before


def test_an_interrupted_sweep_keeps_the_finished_tasks_and_reports_them(tmp_path, monkeypatch):
    import torchclf.runs.sweeps.run as sweep_run

    real, calls = sweep_run.run_task, []

    def interrupted(task):
        calls.append(task)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(sweep_run, "run_task", interrupted)
    path = write(tmp_path, SMALL.replace('"ApproxCLF", "LQG"', '"DiscreteCLF", "LQG"').replace(
        "planners.ApproxCLF.horizon", "planners.DiscreteCLF.horizon").replace("[2, 3]", "[1, 2]"))
    with pytest.raises(KeyboardInterrupt, match="keeps every finished task"):
        run_sweep(load_sweep(path), tmp_path / "out", progress=False)
    summary = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert summary["status"] == {"tasks": 8, "done": 2, "failed": 0, "missing": 6, "files_not_pooled": 0}
    assert "**2 done, 0 failed, 6 not run**" in (tmp_path / "out" / "sweep.md").read_text()


def test_a_sweep_without_axes_runs_the_base_methods_over_the_seeds(tmp_path):
    path = write(tmp_path, SMALL.replace('"ApproxCLF", "LQG"', '"DiscreteCLF", "LQG"').replace(
        '"planners.ApproxCLF.horizon" = [2, 3]\n', ""))
    sweep = load_sweep(path)
    assert [c.values for c in sweep.cells] == [{}] and len(sweep.tasks()) == 4
    zipped = load_sweep(write(tmp_path, path.read_text().replace("seeds = [0, 1]", 'mode = "zip"\nseeds = [0, 1]'), "z.toml"))
    assert [c.values for c in zipped.cells] == [{}]
    summary = run_sweep(sweep, tmp_path / "out", progress=False)
    assert summary["status"]["done"] == 4 and "## Cells" in (tmp_path / "out" / "sweep.md").read_text()
    assert (tmp_path / "out" / "sweep.png").stat().st_size > 10_000


def test_resume_accepts_the_same_sweep_under_another_path_spelling_and_writes_the_same_files(serial_sweep, tmp_path):
    path, serial = serial_sweep
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(serial), str(copy)], check=True)
    (copy / "tasks" / "cell-001" / "ApproxCLF" / "seed-0.json").unlink()
    respelled = os.path.relpath(path)  # relative to the working directory, where the sweep was given absolute
    assert main(["sweep", str(respelled), "--resume", str(copy)]) == 0
    task_files = lambda folder: {k: v for k, v in checksums(folder).items() if k.startswith("tasks")}  # noqa: E731
    assert task_files(copy) == task_files(serial) and len(task_files(copy)) == 8


def test_a_stale_result_does_not_stand_in_for_a_rerun_that_fails(serial_sweep, tmp_path, monkeypatch):
    import torchclf.runs.experiment

    path, serial = serial_sweep
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(serial), str(copy)], check=True)
    stale = copy / "tasks" / "cell-000" / "LQG" / "seed-0.json"
    record = json.loads(stale.read_text())
    record["provenance"]["torchclf"] = "0.0.0"  # written by another version: resume runs it again
    stale.write_text(json.dumps(record))

    def broken(*args, **kwargs):
        raise RuntimeError("injected failure")

    monkeypatch.setattr(torchclf.runs.experiment, "simulate", broken)
    assert main(["sweep", str(path), "--resume", str(copy)]) == 1
    # the stale file is kept (a finished result is replaced only by its rerun's) but never pooled
    assert stale.exists() and (copy / "tasks" / "cell-000" / "LQG" / "seed-0.failed.json").exists()
    assert json.loads((copy / "sweep.json").read_text())["status"] == {"tasks": 8, "done": 7, "failed": 1, "missing": 0,
                                                                       "files_not_pooled": 1}
    report = (copy / "sweep.md").read_text()
    assert "1 task files not pooled" in report and "`tasks/cell-000/LQG/seed-0.json` | its provenance is not" in report


def test_an_axis_reaches_into_an_optimizer_the_base_names_and_overrides_reach_every_cell(tmp_path):
    # tunnel.toml names its optimizer (optimizer = "gradient"): the axis makes it a table with that type
    sweep = load_sweep(write(tmp_path, SMALL.replace('"planners.ApproxCLF.horizon" = [2, 3]',
                                                     '"planners.ApproxCLF.optimizer.iterations" = [2, 7]')),
                       dtype="float32", system={"measurement_noise": 0.5})
    planners = [load_config_of(cell).planners["ApproxCLF"][1] for cell in sweep.cells]
    assert [type(p.optimizer).__name__ for p in planners] == ["GradientDescent", "GradientDescent"]
    assert [p.optimizer.iterations for p in planners] == [2, 7]
    assert all(cell.document["experiment"]["dtype"] == "float32" and cell.document["system"]["measurement_noise"] == 0.5
               for cell in sweep.cells)
    with pytest.raises(ConfigError, match=r"the \[system\] override measurement_noise and the axis"):
        load_sweep(write(tmp_path, SMALL.replace('seeds = [0, 1]', 'seeds = [0, 1]\n"system.measurement_noise" = [1.0, 2.0]'),
                         "both.toml"), system={"measurement_noise": 0.5})


def load_config_of(cell):
    from torchclf.runs.config import config_from_dict

    return config_from_dict(cell.document, "cell")


def test_the_report_shows_both_costs_marks_holm_and_refuses_an_older_schema(serial_sweep, tmp_path):
    import shutil

    from torchclf.runs.provenance import SEAL_KEY, seal

    _, out = serial_sweep
    summary = json.loads((out / "sweep.json").read_text())
    rows = [e["methods"]["ApproxCLF"] for e in summary["axes"]["planners.ApproxCLF.horizon"]]
    assert all(isinstance(row["paired_vs_reference"]["significant"], bool) for row in rows)
    assert all("p_value" in row["paired_vs_reference"] and "stop_adjusted_mean" in row for row in rows)
    assert all(isinstance(row["seed_spread"]["warn"], bool) for row in rows)  # one cell per value of one axis
    assert all(isinstance(c["methods"]["LQG"]["seed_spread"]["warn"], bool) for c in summary["cells"])
    from torchclf.runs.sweeps.report import _seed_spread
    assert _seed_spread(summary["sweep"], {}, [0, 1], "LQG") is None  # pooled over cells: no spread test
    text = (out / "sweep.md").read_text()
    assert "stop-adjusted cost [95% CI]" in text and "Holm correction" in text and "between-seed SD" in text
    old = tmp_path / "old"
    shutil.copytree(out, old)
    content = json.loads((old / "sweep.json").read_text())
    content.pop(SEAL_KEY)
    (old / "sweep.json").write_text(json.dumps(seal({**content, "schema": 3})))
    before = checksums(old)
    with pytest.raises(ConfigError, match="schema version 3"):
        write_sweep_report(old)
    assert checksums(old) == before
