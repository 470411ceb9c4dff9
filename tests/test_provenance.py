"""Provenance over the resolved settings and sealed records: no result file is pooled, resumed or reported unless it
was produced by exactly what the numbers claim, and no finished result is deleted or overwritten by a report."""

import dataclasses
import functools
import hashlib
import json
import re
import shutil
from pathlib import Path

import pytest

import torchclf
import torchclf.runs.config
import torchclf.models.systems
from torchclf import ApproxCLFSettings, GradientDescent, NewtonCG, ProjectedNewton
from torchclf.runs.cli import main
from torchclf.runs.config import ConfigError, config_from_dict, tomllib
from torchclf.runs.experiment import run_experiment
from torchclf.planners import LQG, LQGSettings
from torchclf.runs.provenance import SEAL_KEY, check_seal, seal, system_record
from torchclf.runs.sweeps import load_sweep, run_sweep
from torchclf.runs.sweeps import run as sweep_run
from torchclf.runs.sweeps import spec as sweep_spec

from helpers import TUNNEL

SWEEP = f"""
base = "{TUNNEL.as_posix()}"
[experiment]
runs = 3
steps = 5
methods = ["DiscreteCLF", "LQG"]
[sweep]
"planners.DiscreteCLF.horizon" = [1, 2]
seeds = [0, 1]
"""

RUN = '[experiment]\nruns = 3\nsteps = 6\nseeds = [0, 1]\nmethods = ["LQG", "DiscreteCLF"]\n[planners.DiscreteCLF]\nhorizon = 1\n'


def files(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def fresh_resolution(monkeypatch):
    """A code change takes effect in a new process; here, forget the resolutions cached before it."""
    monkeypatch.setattr(sweep_spec, "_RESOLVED", {})


@pytest.fixture(scope="module")
def sweep_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep")
    path = folder / "sweep.toml"
    path.write_text(SWEEP)
    run_sweep(load_sweep(path), folder / "out", progress=False)
    return path, folder / "out"


def copy_of(folder: Path, tmp_path: Path) -> Path:
    target = tmp_path / "copy"
    shutil.copytree(folder, target)
    return target


def changed_tunnel(**defaults):
    """The tunnel factory with other defaults, as if they had been changed in the code."""
    return functools.partial(torchclf.models.systems.tunnel, **defaults)


def test_the_resolved_system_holds_the_defaults_and_the_behaviour():
    config = config_from_dict({"system": {"name": "tunnel"}})
    record = system_record(config)
    assert record["arguments"]["measurement_noise"] == "0.5" and record["arguments"]["wall"] == "17"
    noisier = config_from_dict({"system": {"name": "tunnel", "measurement_noise": 0.7}})
    assert system_record(noisier)["behaviour"] != record["behaviour"]
    assert system_record(config_from_dict({"system": {"name": "tunnel", "measurement_noise": 0.5}})) == record


def test_a_sealed_record_refuses_any_edit():
    record = seal({"total_costs": [9.92, 10.5], "summary": {"total_cost_mean": 10.21}})
    check_seal(json.loads(json.dumps(record)), "r.json")  # it survives the round trip through JSON
    edited = {**record, "total_costs": [176.59, 10.5]}
    with pytest.raises(ValueError, match=r"r.json: its content does not match its seal"):
        check_seal(edited, "r.json")
    with pytest.raises(ValueError, match="carries no seal"):
        check_seal({k: v for k, v in record.items() if k != SEAL_KEY}, "r.json")


# 1., 3. a sweep resumed after a default or the version changed: refused, every finished file kept
def test_sweep_resume_after_a_planner_default_changed_is_refused_and_keeps_every_file(sweep_folder, tmp_path,
                                                                                      monkeypatch, fresh_resolution):
    path, out = sweep_folder
    copy = copy_of(out, tmp_path)
    before = files(copy)
    changed = dataclasses.make_dataclass("LQGSettings", [("horizon", int, 7)], bases=(LQGSettings,), frozen=True)
    monkeypatch.setitem(torchclf.runs.config.PLANNER_TYPES, "LQG", (LQG, changed))
    with pytest.raises(ConfigError, match=r"4 of 8 tasks resolve differently now \(differing: "
                                          r"method_settings.settings.*LQG.*new --out folder"):
        run_sweep(load_sweep(path), copy, resume=True, progress=False)
    assert files(copy) == before


def test_sweep_resume_under_another_version_is_refused_and_deletes_nothing(sweep_folder, tmp_path, monkeypatch,
                                                                          fresh_resolution):
    path, out = sweep_folder
    copy = copy_of(out, tmp_path)
    before = files(copy)
    monkeypatch.setattr(torchclf, "__version__", "99.0")
    assert main(["sweep", str(path), "--resume", str(copy)]) == 2
    assert files(copy) == before


def test_sweep_resume_after_a_system_default_changed_is_refused(sweep_folder, tmp_path, monkeypatch, fresh_resolution):
    path, out = sweep_folder
    copy = copy_of(out, tmp_path)
    monkeypatch.setitem(torchclf.models.systems.SYSTEMS, "tunnel", changed_tunnel(measurement_noise=0.7))
    with pytest.raises(ConfigError, match=r"8 of 8 tasks resolve differently now \(differing: (system.factory, )?system.arguments, "
                                          r"system.behaviour"):
        run_sweep(load_sweep(path), copy, resume=True, progress=False)


# 2. a run resumed after a system default changed
def test_run_resume_after_a_system_default_changed_is_refused(tmp_path, monkeypatch):
    config = config_from_dict(tomllib.loads(RUN), "run.toml")
    run_experiment(config, tmp_path / "out", progress=None)
    before = files(tmp_path / "out")
    monkeypatch.setitem(torchclf.models.systems.SYSTEMS, "tunnel", changed_tunnel(measurement_noise=0.7))
    changed = config_from_dict(tomllib.loads(RUN), "run.toml")
    with pytest.raises(ConfigError, match=r"resolves to another system now \(arguments, behaviour(, factory)? differ"):
        run_experiment(changed, tmp_path / "out", resume=True, progress=None)
    assert files(tmp_path / "out") == before


def test_run_resume_without_results_json_never_overwrites_the_files_of_another_system(tmp_path, monkeypatch):
    """An interrupted run (its seed files, no results.json) resumed after a system default changed: its finished
    files are neither pooled with new ones nor overwritten."""
    run_experiment(config_from_dict(tomllib.loads(RUN), "run.toml"), tmp_path / "out", progress=None)
    (tmp_path / "out" / "results.json").unlink()
    before = files(tmp_path / "out")
    monkeypatch.setitem(torchclf.models.systems.SYSTEMS, "tunnel", changed_tunnel(measurement_noise=0.7))
    changed = config_from_dict(tomllib.loads(RUN), "run.toml")
    with pytest.raises(ConfigError, match=r"seed-0.json is the finished result of another system; resuming would "
                                          r"overwrite it. Nothing was changed"):
        run_experiment(changed, tmp_path / "out", resume=True, progress=None)
    assert files(tmp_path / "out") == before


def test_run_resume_with_a_damaged_results_json_and_another_config_overwrites_nothing(tmp_path, monkeypatch):
    config = config_from_dict(tomllib.loads(RUN), "run.toml")
    run_experiment(config, tmp_path / "out", progress=None)
    (tmp_path / "out" / "results.json").write_text("{")
    before = files(tmp_path / "out")
    longer = config_from_dict(tomllib.loads(RUN), "run.toml", overrides={"steps": 5})
    with pytest.raises(ConfigError, match="is the finished result of another config_hash"):
        run_experiment(longer, tmp_path / "out", resume=True, progress=None)
    monkeypatch.setattr(torchclf, "__version__", "99.0")
    with pytest.raises(ConfigError, match="is the finished result of another torchclf"):
        run_experiment(config, tmp_path / "out", resume=True, progress=None)
    assert files(tmp_path / "out") == before


def test_an_interrupted_resume_keeps_the_finished_methods_in_results_json(tmp_path):
    config = config_from_dict(tomllib.loads(RUN), "run.toml")
    finished = run_experiment(config, tmp_path / "out", progress=None)
    (tmp_path / "out" / "methods" / "DiscreteCLF" / "seed-1.json").unlink()

    def interrupt(label):
        def progress(done, steps, stops):
            raise KeyboardInterrupt
        return progress
    with pytest.raises(KeyboardInterrupt):
        run_experiment(config, tmp_path / "out", resume=True, progress=interrupt)
    kept = json.loads((tmp_path / "out" / "results.json").read_text())["methods"]
    assert kept["LQG"]["total_costs"] == finished["methods"]["LQG"]["total_costs"] and kept["LQG"]["complete"]
    assert kept["DiscreteCLF"]["complete"] is False and kept["DiscreteCLF"]["seeds"] == [0]


# A. an interrupt inside a serial sweep's task
def test_an_interrupt_in_a_serial_sweep_task_stops_the_sweep_and_pools_nothing_of_it(tmp_path, monkeypatch):
    import torchclf.runs.experiment

    real = torchclf.runs.experiment.simulate
    calls = []

    def interrupted(*args, **kwargs):  # the second task is cut by Ctrl-C, which simulate turns into complete=False
        calls.append(1)
        result = real(*args, **kwargs)
        if len(calls) == 2:
            result = dataclasses.replace(result, complete=False)
        return result

    monkeypatch.setattr(torchclf.runs.experiment, "simulate", interrupted)
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP)
    with pytest.raises(KeyboardInterrupt, match="keeps every finished task"):
        run_sweep(load_sweep(path), tmp_path / "out", progress=False)
    summary = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert summary["status"]["done"] == 1 and len(calls) == 2
    assert not (tmp_path / "out" / "tasks" / "cell-000" / "DiscreteCLF" / "seed-1.json").exists()


# B. a damaged or missing sweep.json and another sweep file
@pytest.mark.parametrize("damage", ["remove", "truncate", "edit"])
def test_resume_with_another_sweep_into_a_folder_whose_sweep_json_is_damaged_overwrites_nothing(
        sweep_folder, tmp_path, damage):
    _, out = sweep_folder
    copy = copy_of(out, tmp_path)
    if damage == "remove":
        (copy / "sweep.json").unlink()
    elif damage == "truncate":
        (copy / "sweep.json").write_text((copy / "sweep.json").read_text()[:40])
    else:
        summary = json.loads((copy / "sweep.json").read_text())
        summary["status"]["done"] = 7
        (copy / "sweep.json").write_text(json.dumps(summary))
    before = files(copy / "tasks")
    other = tmp_path / "other.toml"
    other.write_text(SWEEP.replace("seeds = [0, 1]", '"system.measurement_noise" = [0.6]\nseeds = [0, 1]'))
    with pytest.raises(ConfigError, match=r"is the finished result of another task, sweep or code .*resuming would "
                                          r"overwrite it"):
        run_sweep(load_sweep(other), copy, resume=True, progress=False)
    assert files(copy / "tasks") == before


# 4. a report never destroys results
def test_table_on_a_copy_of_a_sweep_report_without_its_tasks_refuses_and_keeps_it(sweep_folder, tmp_path, capsys):
    _, out = sweep_folder
    copy = tmp_path / "report"
    copy.mkdir()
    for name in ("sweep.json", "sweep.md", "sweep.png"):
        shutil.copy(out / name, copy / name)
    before = files(copy)
    assert main(["table", str(copy)]) == 2
    assert "its task files give 0 finished tasks, but its sweep.json reports 8 (no tasks/ folder)" in \
        capsys.readouterr().err
    assert files(copy) == before


# 5. a task file copied in from another sweep
def test_a_task_file_from_another_sweep_is_not_pooled(sweep_folder, tmp_path, capsys):
    path, out = sweep_folder
    other = tmp_path / "other.toml"
    base = tmp_path / "noisy.toml"
    base.write_text(TUNNEL.read_text().replace('name = "tunnel"', 'name = "tunnel"\nmeasurement_noise = 1.0', 1))
    other.write_text(SWEEP.replace(TUNNEL.as_posix(), base.as_posix()))
    run_sweep(load_sweep(other), tmp_path / "noisy", progress=False)
    copy = copy_of(out, tmp_path)
    pooled = json.loads((copy / "sweep.json").read_text())["cells"][0]["methods"]["LQG"]
    shutil.copy(tmp_path / "noisy" / "tasks" / "cell-000" / "LQG" / "seed-0.json",
                copy / "tasks" / "cell-000" / "LQG" / "seed-0.json")
    assert main(["table", str(copy)]) == 0
    summary = json.loads((copy / "sweep.json").read_text())
    assert summary["status"]["done"] == 7 and summary["status"]["files_not_pooled"] == 1
    assert summary["not_pooled"] == [{"file": "tasks/cell-000/LQG/seed-0.json", "reason":
                                      "its provenance is not this sweep's for that task (another sweep, version or "
                                      "setting)"}]
    assert summary["cells"][0]["methods"]["LQG"]["tasks_done"] == pooled["tasks_done"] - 1
    assert "1 task files not pooled" in capsys.readouterr().out


def test_a_task_file_moved_to_another_tasks_path_is_not_pooled(sweep_folder, tmp_path):
    _, out = sweep_folder
    copy = copy_of(out, tmp_path)
    shutil.copy(copy / "tasks" / "cell-000" / "LQG" / "seed-1.json", copy / "tasks" / "cell-000" / "LQG" / "seed-0.json")
    assert main(["table", str(copy)]) == 0
    refused = json.loads((copy / "sweep.json").read_text())["not_pooled"]
    assert refused == [{"file": "tasks/cell-000/LQG/seed-0.json",
                        "reason": "it is the record of another task (cell 0, LQG, seed 1)"}]


# 6. an edited total cost in a task file
def test_an_edited_total_cost_in_a_task_file_is_neither_pooled_nor_resumed(sweep_folder, tmp_path):
    path, out = sweep_folder
    copy = copy_of(out, tmp_path)
    task_file = copy / "tasks" / "cell-001" / "DiscreteCLF" / "seed-1.json"
    record = json.loads(task_file.read_text())
    record["total_costs"][0] = 176.59
    task_file.write_text(json.dumps(record))
    assert main(["table", str(copy)]) == 0
    refused = json.loads((copy / "sweep.json").read_text())["not_pooled"]
    assert refused[0]["file"] == "tasks/cell-001/DiscreteCLF/seed-1.json" and "seal" in refused[0]["reason"]
    with pytest.raises(ConfigError, match=r"cell-001/DiscreteCLF/seed-1.json: its content does not match its seal"):
        run_sweep(load_sweep(path), copy, resume=True, progress=False)


# 7. an edited stage cost in a run's seed file, and an edited results.json
def test_an_edited_seed_file_or_results_json_is_refused(tmp_path, capsys):
    config = config_from_dict(tomllib.loads(RUN), "run.toml")
    out = tmp_path / "out"
    run_experiment(config, out, progress=None)
    seed_file = out / "methods" / "LQG" / "seed-1.json"
    record = json.loads(seed_file.read_text())
    record["result"]["stage_costs"][0][2] += 1.0
    seed_file.write_text(json.dumps(record))
    before = files(out)
    with pytest.raises(ConfigError, match=r"methods/LQG/seed-1.json: its content does not match its seal"):
        run_experiment(config, out, resume=True, progress=None)
    assert files(out) == before
    results = json.loads((out / "results.json").read_text())
    results["methods"]["LQG"]["summary"]["total_cost_mean"] = 1.0
    (out / "results.json").write_text(json.dumps(results))
    assert main(["table", str(out)]) == 2
    assert "results.json: its content does not match its seal" in capsys.readouterr().err


# 8. failed runs in a sweep cell are reported beside its cost
def test_a_sweep_cell_with_failed_runs_says_how_many(tmp_path, monkeypatch):
    real = sweep_run.run_task

    def one_run_fails(task):
        outcome = real(task)
        if task.method == "LQG" and task.cell == 0:
            record = outcome["record"]
            record["total_costs"][0] = None
            finite = record["total_costs"][1:]
            mean = sum(finite) / len(finite)
            std = (sum((v - mean) ** 2 for v in finite) / (len(finite) - 1)) ** 0.5
            half = 1.96 * std / len(finite) ** 0.5
            record["summary"].update(runs_in_cost=len(finite), failed_runs=1, total_cost_mean=mean, total_cost_std=std,
                                     total_cost_ci95=[mean - half, mean + half])
        return outcome

    monkeypatch.setattr(sweep_run, "run_task", one_run_fails)
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP)
    summary = run_sweep(load_sweep(path), tmp_path / "out", progress=False)
    row = summary["cells"][0]["methods"]["LQG"]
    assert row["failed_runs"] == 2 and row["runs"] == 6  # one per seed
    assert summary["cells"][1]["methods"]["LQG"]["failed_runs"] == 0
    report = (tmp_path / "out" / "sweep.md").read_text()
    assert "| 1 | LQG |" in report and "| **2 of 6** |" in report and "failed runs" in report


# 9. an axis that changes nothing any method runs
@pytest.mark.parametrize("axis, values, named", [
    ("planners.OLF.horizon", "[2, 3]", "'planners.OLF.horizon' (2 vs 3)"),  # OLF is not among the methods
    ("system.measurement_noise", "[0.5, 0.50]", None),  # the same number twice: refused as a repeat
    ("planners.LQG.horizon", "[5, 5.0]", None),
    ("system.measurement_noise", "[1, 1.0]", "'system.measurement_noise' (1 vs 1.0)"),  # the same number
])
def test_an_axis_that_changes_nothing_is_refused_before_anything_runs(tmp_path, axis, values, named):
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP.replace('"planners.DiscreteCLF.horizon" = [1, 2]', f'"{axis}" = {values}'))
    with pytest.raises(ConfigError) as error:
        load_sweep(path)
    assert axis in str(error.value)
    if named:
        assert f"cells 0 and 1 run exactly the same: the axis {named} changes nothing" in str(error.value)
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ unclear inputs: clear messages or kept data
def closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("address, message", [
    (None, r"nothing answers at 127.0.0.1:\d+"),
    ("auto", r"--address auto: cannot connect to a Ray cluster \(ConnectionError"),
])
@pytest.mark.xdist_group("processes")  # starts Ray, worker pools or kills processes: one at a time
def test_a_ray_address_without_a_cluster_is_refused_before_anything_is_written(tmp_path, capsys, address, message):
    pytest.importorskip("ray")
    import re
    import time

    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP)
    started = time.perf_counter()
    code = main(["sweep", str(path), "--address", address or f"127.0.0.1:{closed_port()}", "--out", str(tmp_path / "o")])
    assert code == 2 and re.search(message, capsys.readouterr().err)
    assert time.perf_counter() - started < 30 and not (tmp_path / "o").exists()
    assert main(["sweep", str(path), "--out", str(tmp_path / "o")]) == 0  # the same command then works serially


def test_unwritable_or_unreadable_folders_and_a_damaged_timing_file(sweep_folder, tmp_path, capsys, monkeypatch, caplog):
    path, out = sweep_folder
    copy = copy_of(out, tmp_path)
    (copy / "timing.json").write_text("")  # empty: wall times only, so the resume goes on without them
    (copy / "tasks" / "cell-000" / "LQG" / "seed-0.json").unlink()
    with caplog.at_level("WARNING"):
        assert main(["sweep", str(path), "--resume", str(copy)]) == 0
    assert "timing.json is not readable" in caplog.text
    assert json.loads((copy / "timing.json").read_text())["runs"][0]["tasks"] == 1
    real = Path.write_text

    def read_only(self, *args, **kwargs):
        if self.name in (".write-probe", "sweep.md", "table.md"):
            raise PermissionError(13, "Permission denied")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", read_only)
    (tmp_path / "existing").mkdir()
    assert main(["sweep", str(path), "--out", str(tmp_path / "existing")]) == 2
    assert "cannot write there (Permission denied)" in capsys.readouterr().err
    assert main(["table", str(copy)]) == 2
    assert "cannot write the report there (Permission denied); its results are unchanged" in capsys.readouterr().err


def test_a_dangling_symlink_as_out_is_named(tmp_path, capsys):
    link = tmp_path / "results-link"
    link.symlink_to(tmp_path / "gone")
    path = tmp_path / "run.toml"
    path.write_text(RUN)
    assert main(["run", str(path), "--out", str(link)]) == 2
    assert f"--out {link}: is a symbolic link to {tmp_path / 'gone'}, which does not exist" in capsys.readouterr().err


def test_contradictory_options_are_refused(tmp_path, capsys):
    path = tmp_path / "run.toml"
    path.write_text(RUN)
    assert main(["run", str(path), "--seed", "5", "--seeds", "1", "2"]) == 2
    assert "--seed 5 and --seeds 1 2: give one of them" in capsys.readouterr().err
    assert main(["run", str(path), "--resume", str(tmp_path / "a"), "--out", str(tmp_path / "b")]) == 2
    assert "a resumed run writes into its own folder" in capsys.readouterr().err
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(SWEEP.replace('"planners.DiscreteCLF.horizon" = [1, 2]', '"experiment.runs" = [2, 3]'))
    assert main(["sweep", str(sweep), "--runs", "3"]) == 2
    assert '--runs 3 and the axis "experiment.runs" contradict each other' in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_two_default_output_folders_in_the_same_second_do_not_collide(tmp_path, monkeypatch):
    from torchclf.runs.cli import default_out

    monkeypatch.chdir(tmp_path)
    first = default_out()
    first.mkdir(parents=True)
    second = default_out()
    assert second != first and second.name.startswith(first.name) and not second.exists()


def test_a_damaged_results_json_or_sweep_json_is_rebuilt_on_resume(sweep_folder, tmp_path, capsys, caplog):
    config = config_from_dict(tomllib.loads(RUN), "run.toml")
    out = tmp_path / "run"
    finished = run_experiment(config, out, progress=None)
    (out / "results.json").write_text((out / "results.json").read_text()[:100])  # cut mid-write by a full disk
    assert main(["table", str(out)]) == 2
    assert "rebuild it from its simulation files with `torchclf run CONFIG --resume" in capsys.readouterr().err
    with caplog.at_level("WARNING"):
        rebuilt = run_experiment(config, out, resume=True, progress=None)
    assert "rebuilding it from the simulation files" in caplog.text
    assert rebuilt["methods"]["LQG"]["total_costs"] == finished["methods"]["LQG"]["total_costs"]
    path, sweep_out = sweep_folder
    copy = copy_of(sweep_out, tmp_path)
    (copy / "sweep.json").write_text("{")
    assert main(["table", str(copy)]) == 2
    assert "rebuild it from its task files with `torchclf sweep SWEEP.toml --resume" in capsys.readouterr().err
    assert main(["sweep", str(path), "--resume", str(copy)]) == 0
    assert json.loads((copy / "sweep.json").read_text())["status"]["done"] == 8


def test_resume_accepts_the_same_config_under_another_path_spelling(tmp_path, monkeypatch):
    import os

    (tmp_path / "sub").mkdir()
    path = tmp_path / "sub" / "run.toml"
    path.write_text(RUN)
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 0
    before = files(tmp_path / "out" / "methods")
    assert main(["run", os.path.join("sub", "..", "sub", "run.toml"), "--resume", str(tmp_path / "out")]) == 0
    assert files(tmp_path / "out" / "methods") == before  # nothing was run again


def test_an_axis_on_a_method_whose_name_holds_a_dot(tmp_path):
    base = tmp_path / "base.toml"
    base.write_text(TUNNEL.read_text() + '\n[planners."DiscreteCLF h=0.5"]\ntype = "DiscreteCLF"\nhorizon = 1\n')
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP.replace(TUNNEL.as_posix(), base.as_posix())
                    .replace('methods = ["DiscreteCLF", "LQG"]', 'methods = ["DiscreteCLF h=0.5", "LQG"]')
                    .replace('"planners.DiscreteCLF.horizon"', '"planners.DiscreteCLF h=0.5.horizon"'))
    sweep = load_sweep(path)
    assert [c.document["planners"]["DiscreteCLF h=0.5"]["horizon"] for c in sweep.cells] == [1, 2]
    assert "DiscreteCLF h=0" not in sweep.cells[0].document["planners"]


def test_one_run_all_failed_runs_few_steps_and_a_start_outside_the_limits_are_explained(tmp_path):
    from torchclf.report.tables import table_markdown
    from torchclf.runs.store import load_results

    one = tmp_path / "one.toml"
    one.write_text(RUN.replace("runs = 3", "runs = 1").replace("steps = 6", "steps = 4").replace("seeds = [0, 1]", "seed = 0") +
                   "[system]\ncrash_limit = 4.0\n")  # the tunnel robot starts at x = 5: beyond the limit
    assert main(["run", str(one), "--out", str(tmp_path / "one")]) == 0
    text = (tmp_path / "one" / "results.json").read_text()
    json.loads(text, parse_constant=lambda token: pytest.fail(f"{token} is not JSON"))  # valid JSON: no NaN token
    table = table_markdown(load_results(tmp_path / "one" / "results.json"))
    assert "(one run: no interval)" in table and not re.search(r"\| *nan|nan \[|\[nan", table.lower())
    assert "k >= 2 |" in table  # the late steps of a 4-step run
    assert "**Runs stopped at step 0**" in table and "LQG 1 of 1" in table


def test_an_infeasible_constraint_set_is_refused_when_the_system_is_built():
    with pytest.raises(ValueError, match=r"no state satisfies A x <= b"):
        torchclf.models.systems.tunnel(state_constraints=([[1.0, 0.0], [-1.0, 0.0]], [-1.0, -1.0]))  # x <= -1 and x >= 1
    with pytest.raises(ValueError, match=r"state_constraints\(3\): no state satisfies"):
        torchclf.models.systems.tunnel(state_constraints=lambda k: ([[1.0, 0.0], [-1.0, 0.0]], [1.0, 1.0 if k < 3 else -2.0])
                                ).check_constraints(5)
    torchclf.models.systems.tunnel(state_constraints=([[1.0, 0.0], [-1.0, 0.0]], [0.0, 0.0]))  # the line x = 0: feasible


def test_a_particle_filter_beyond_memory_is_refused_before_anything_is_written(tmp_path, capsys):
    path = tmp_path / "pf.toml"
    path.write_text(RUN + '[planners.LQG.estimator]\ntype = "particle"\nparticles = 2000000000\n')
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "particle filter too large: 3 runs x 2,000,000,000 particles" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_method_whose_every_run_failed_shows_no_cost_instead_of_nan():
    from torchclf.report.tables import _ci
    from torchclf.runs.sweeps.report import _cost

    assert _ci({"total_cost_mean": None, "total_cost_ci95": [None, None], "runs": 3, "runs_in_cost": 0}) == \
        "no run in the cost"
    assert _cost({"tasks_done": 2, "cost_mean": None, "cost_ci95": [None, None]}) == \
        "no run in the cost (every run failed)"


def test_an_edited_sweep_json_is_refused_by_table_and_rebuilt_by_resume(sweep_folder, tmp_path, capsys):
    path, out = sweep_folder
    copy = copy_of(out, tmp_path)
    summary = json.loads((copy / "sweep.json").read_text())
    summary["cells"][0]["methods"]["LQG"]["cost_mean"] = 1.0
    (copy / "sweep.json").write_text(json.dumps(summary))
    assert main(["table", str(copy)]) == 2
    assert "sweep.json: its content does not match its seal" in capsys.readouterr().err
    assert main(["sweep", str(path), "--resume", str(copy)]) == 0
    assert json.loads((copy / "sweep.json").read_text()) == json.loads((out / "sweep.json").read_text())


def test_settings_that_the_chosen_optimizer_or_chance_method_leave_unread_are_refused(tmp_path):
    for table, message in [
        ("[planners.DiscreteCLF]\nhorizon = 1\n[planners.DiscreteCLF.chance]\nepsilon = 0.1\nweight = 5.0\n",
         r"\[planners.DiscreteCLF\] chance: DiscreteCLFSettings.chance.weight: method 'prune' does not read it"),
        ("[planners.LQG.chance]\nepsilon = 0.1\nbound = \"max\"\n",
         r"\[planners.LQG\] chance: LQGSettings.chance.bound: method 'back-off' does not read it"),
        ("[planners.DiscreteCLF.chance]\nweight = 5.0\n", r"\[planners.DiscreteCLF.chance\]: epsilon is missing"),
        ("[planners.ApproxCLF.optimizer]\ntype = \"gradient\"\niterations = 3\ncg_iterations = 3\n",
         r"\[planners.ApproxCLF.optimizer\]: unknown key 'cg_iterations' \(allowed: armijo, continuation_steps, "),
        ("[planners.ApproxCLF.optimizer]\ntype = \"newton\"\nstep_size = 0.1\n",
         r"\[planners.ApproxCLF.optimizer\]: unknown key 'step_size'"),
        ("[planners.ApproxCLF.optimizer]\ntype = \"newton-cg\"\ndifferences = \"central\"\n",
         r"\[planners.ApproxCLF.optimizer\]: unknown key 'differences'"),
        ("[planners.ApproxCLF.optimizer]\ntype = \"bfgs\"\n",
         r"\[planners.ApproxCLF.optimizer\] type: expected one of \('auto', 'gradient', 'newton', 'newton-cg'\)"),
        ("[planners.ApproxCLF]\noptimizer = \"newton\"\ncg_iterations = 5\n",
         r"\[planners.ApproxCLF\]: cg_iterations moved into the optimizer table"),
    ]:
        with pytest.raises(ConfigError, match=message):
            config_from_dict(tomllib.loads(table), "c.toml")
    auto = config_from_dict(tomllib.loads("[planners.ApproxCLF.optimizer]\ntype = \"auto\"\niterations = 3\n"
                                          "cg_iterations = 4\nmax_variables = 10\n"), "c.toml").planners["ApproxCLF"][1]
    assert auto.optimizer == ProjectedNewton(iterations=3, max_variables=10, fallback=NewtonCG(iterations=3, cg_iterations=4))
    strict = config_from_dict(tomllib.loads("[planners.ApproxCLF]\noptimizer = \"newton\"\n"), "c.toml")
    assert strict.planners["ApproxCLF"][1].optimizer == ProjectedNewton(fallback=None)
    with_fallback = config_from_dict(tomllib.loads("[planners.ApproxCLF.optimizer]\ntype = \"newton\"\n"
                                                   "[planners.ApproxCLF.optimizer.fallback]\ncg_iterations = 7\n"),
                                     "c.toml").planners["ApproxCLF"][1]
    assert with_fallback.optimizer.fallback == NewtonCG(cg_iterations=7)
    untyped = config_from_dict(tomllib.loads("[planners.ApproxCLF.optimizer]\niterations = 3\n"), "c.toml")
    assert untyped.planners["ApproxCLF"][1].optimizer == ProjectedNewton(iterations=3)  # no type: the default's
    # the hint for an old flat key names the optimizer it belonged to
    with pytest.raises(ConfigError, match=r'iterations moved into the optimizer table: write optimizer = '
                                          r'\{ type = "gradient", iterations = ... \}'):
        config_from_dict(tomllib.loads("[planners.ApproxCLF]\noptimizer = \"gradient\"\niterations = 3\n"), "c.toml")
    with pytest.raises(ConfigError, match=r'newton_iterations moved .* write optimizer = \{ type = "auto", iterations'):
        config_from_dict(tomllib.loads("[planners.ApproxCLF]\nnewton_iterations = 3\n"), "c.toml")


@pytest.mark.parametrize("optimizer", [GradientDescent(iterations=3, step_size=0.1), ProjectedNewton(iterations=4),
                                       ProjectedNewton(differences="central", fallback=None),
                                       ProjectedNewton(fallback=NewtonCG(cg_iterations=5)), NewtonCG(iterations=2)])
def test_a_recorded_optimizer_reads_back_as_the_same_optimizer(optimizer):
    from torchclf.runs.config import optimizer_of, settings_record

    record = settings_record(ApproxCLFSettings(optimizer=optimizer))["optimizer"]
    assert optimizer_of(json.loads(json.dumps(record))) == optimizer


def test_more_contradictory_or_dropped_options_are_refused(tmp_path, capsys):
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP)
    run = tmp_path / "run.toml"
    run.write_text(RUN)
    for argv, message in [
        (["sweep", str(path), "--workers", "2"], "--workers 2: applies to --backend ray"),
        (["sweep", str(path), "--backend", "serial", "--address", "auto"], "--backend serial and --address auto"),
        (["run", str(run), "--system", "measurement_noise=0.6", "measurement_noise=0.9"],
         "--system measurement_noise: given more than once"),
        (["run", str(run), "--robot", "closed-form", "--system", "robot=urdf"], "--robot closed-form and --system"),
        (["table", str(tmp_path / "nothing")], "nothing: no such folder"),
    ]:
        assert main(argv) == 2
        assert message in capsys.readouterr().err
    sweep = tmp_path / "dtype.toml"
    sweep.write_text(SWEEP.replace('"planners.DiscreteCLF.horizon" = [1, 2]', '"experiment.dtype" = ["float64", "float32"]'))
    with pytest.raises(ConfigError, match="only runs and steps can be axes"):
        load_sweep(sweep)


def test_a_run_interrupted_in_its_first_method_says_so_in_table(tmp_path, capsys):
    config = config_from_dict(tomllib.loads(RUN), "run.toml")

    def interrupt(label):
        def progress(done, steps, stops):
            raise KeyboardInterrupt
        return progress
    with pytest.raises(KeyboardInterrupt):
        run_experiment(config, tmp_path / "out", progress=interrupt)
    assert main(["table", str(tmp_path / "out")]) == 2
    assert "no method has finished yet" in capsys.readouterr().err


def test_result_files_are_readable_by_others_as_ordinary_files_are(tmp_path):
    import os
    import stat

    run_experiment(config_from_dict(tomllib.loads(RUN), "run.toml"), tmp_path / "out", progress=None)
    mask = os.umask(0)
    os.umask(mask)
    for path in (tmp_path / "out" / "results.json", tmp_path / "out" / "methods" / "LQG" / "seed-0.json"):
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask


def test_a_full_disk_during_a_sweep_is_a_clear_error_and_keeps_the_finished_tasks(tmp_path, monkeypatch, capsys):
    real = sweep_run.write_json_atomic
    written = []

    def full_after_two(path, data, indent=2):
        if Path(path).parent.name in ("DiscreteCLF", "LQG") and len(written) >= 2:
            raise OSError(28, "No space left on device")
        written.append(path) if Path(path).parent.name in ("DiscreteCLF", "LQG") else None
        return real(path, data, indent)

    monkeypatch.setattr(sweep_run, "write_json_atomic", full_after_two)
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "cannot write there any more (No space left on device); every task finished before is kept" in \
        capsys.readouterr().err
    assert len(list((tmp_path / "out" / "tasks").rglob("seed-*.json"))) == 2


def test_a_paired_difference_over_fewer_tasks_than_asked_says_so(tmp_path, monkeypatch):
    real = sweep_run.run_task

    def reference_fails_once(task):
        if (task.cell, task.method, task.seed) == (0, "LQG", 0):
            try:
                raise RuntimeError("injected")
            except RuntimeError as error:
                return sweep_run.failure(task, error)
        return real(task)

    monkeypatch.setattr(sweep_run, "run_task", reference_fails_once)
    path = tmp_path / "sweep.toml"
    path.write_text(SWEEP)
    summary = run_sweep(load_sweep(path), tmp_path / "out", progress=False)
    assert summary["cells"][0]["methods"]["DiscreteCLF"]["paired_tasks"] == [1, 2]
    assert summary["cells"][1]["methods"]["DiscreteCLF"]["paired_tasks"] == [2, 2]
    report = (tmp_path / "out" / "sweep.md").read_text()
    assert report.count(", over 1 of 2 tasks") == 1 and report.count(", over 3 of 4 tasks") == 0


def test_a_resealed_summary_that_disagrees_with_its_per_run_records_is_refused(sweep_folder, tmp_path, capsys):
    _, out = sweep_folder
    copy = copy_of(out, tmp_path)
    task_file = copy / "tasks" / "cell-000" / "DiscreteCLF" / "seed-0.json"
    record = json.loads(task_file.read_text())
    record["summary"]["safety_stops"] += 1  # and sealed again, as a careless edit with the library's own tool would
    task_file.write_text(json.dumps(seal(record)))
    assert main(["table", str(copy)]) == 0
    refused = json.loads((copy / "sweep.json").read_text())["not_pooled"]
    assert refused[0]["reason"].startswith("its summary's safety_stops is")
    run = tmp_path / "run"
    run_experiment(config_from_dict(tomllib.loads(RUN), "run.toml"), run, progress=None)
    results = json.loads((run / "results.json").read_text())
    results["methods"]["LQG"]["summary"]["total_cost_mean"] += 5.0
    (run / "results.json").write_text(json.dumps(seal(results)))
    assert main(["table", str(run)]) == 2
    assert "methods['LQG']: its summary's total_cost_mean" in capsys.readouterr().err


def test_a_ratio_over_different_seeds_is_not_shown(tmp_path):
    from torchclf.report.tables import table_markdown
    from torchclf.runs.store import load_results

    config = config_from_dict(tomllib.loads(RUN), "run.toml")
    calls = []

    def interrupt_in_the_second_method(label):
        def progress(done, steps, stops):
            if label.startswith("DiscreteCLF s1"):
                raise KeyboardInterrupt
        return progress
    with pytest.raises(KeyboardInterrupt):
        run_experiment(config, tmp_path / "out", progress=interrupt_in_the_second_method)
    table = table_markdown(load_results(tmp_path / "out" / "results.json"))
    head = next(line for line in table.splitlines() if line.startswith("| method |")).split("|")
    row = next(line for line in table.splitlines() if line.startswith("| LQG |")).split("|")
    column = next(i for i, name in enumerate(head) if name.strip().startswith("ratio to"))
    assert row[column].strip() == "-"  # LQG over seeds 0, 1 against DiscreteCLF over seed 0 alone
    assert "Paired differences: none" in table and "| a | b | mean |" not in table
    assert calls == []


def test_table_on_a_file_says_it_is_not_a_folder(tmp_path, capsys):
    path = tmp_path / "run.toml"
    path.write_text(RUN)
    assert main(["table", str(path)]) == 2
    assert "is a file, not a results folder" in capsys.readouterr().err



def test_resume_says_which_seed_files_it_leaves_out(tmp_path, caplog):
    zero = config_from_dict(tomllib.loads(RUN), "run.toml", overrides={"seed": 0})
    run_experiment(zero, tmp_path / "out", progress=None)
    (tmp_path / "out" / "results.json").write_text("{")  # the record of which seeds were asked is lost
    one = config_from_dict(tomllib.loads(RUN), "run.toml", overrides={"seed": 1})
    with caplog.at_level("WARNING"):
        run_experiment(one, tmp_path / "out", resume=True, progress=None)
    assert "holds seed-0.json of seeds this run does not ask for (seeds 1); they are kept, not pooled" in caplog.text
    assert (tmp_path / "out" / "methods" / "LQG" / "seed-0.json").exists()


def test_results_from_before_seals_are_never_overwritten_and_an_inconsistent_results_json_is_rebuilt(
        sweep_folder, tmp_path, caplog):
    from torchclf.runs.provenance import SEAL_KEY
    from torchclf.runs.store import load_results

    config = config_from_dict(tomllib.loads(RUN), "run.toml")
    out = tmp_path / "run"
    finished = run_experiment(config, out, progress=None)
    with caplog.at_level("WARNING"):
        load_results(out / "results.json")
    assert "carries no seal" not in caplog.text  # a sealed file is not reported as unsealed
    # an inconsistent results.json: the advice it gives (resume) rebuilds it
    results = json.loads((out / "results.json").read_text())
    results["methods"]["LQG"]["summary"]["total_cost_mean"] += 5.0
    (out / "results.json").write_text(json.dumps(seal(results)))
    rebuilt = run_experiment(config, out, resume=True, progress=None)
    assert rebuilt["methods"]["LQG"]["total_costs"] == finished["methods"]["LQG"]["total_costs"]
    # a finished seed file from before seals, of another config: refused, not rerun
    seed_file = out / "methods" / "LQG" / "seed-0.json"
    record = json.loads(seed_file.read_text())
    record.pop(SEAL_KEY)
    seed_file.write_text(json.dumps(record))
    (out / "results.json").write_text("{")
    longer = config_from_dict(tomllib.loads(RUN), "run.toml", overrides={"steps": 5})
    with pytest.raises(ConfigError, match="is the finished result of another"):
        run_experiment(longer, out, resume=True, progress=None)
    # a sweep folder whose sweep.json has no seal: refused
    _, sweep_out = sweep_folder
    copy = copy_of(sweep_out, tmp_path)
    summary = json.loads((copy / "sweep.json").read_text())
    summary.pop(SEAL_KEY)
    (copy / "sweep.json").write_text(json.dumps(summary))
    before = files(copy)
    other = tmp_path / "other.toml"
    other.write_text(SWEEP.replace("seeds = [0, 1]", '"system.measurement_noise" = [0.6]\nseeds = [0, 1]'))
    with pytest.raises(ConfigError, match="carries no seal"):
        run_sweep(load_sweep(other), copy, resume=True, progress=False)
    assert files(copy) == before


def test_the_behaviour_fingerprint_holds_the_scenario_numbers_and_not_its_words():
    import dataclasses

    import torchclf as tc
    from torchclf.runs.provenance import behaviour, digest

    system = tc.systems.unknown_gain()
    reworded = dataclasses.replace(system.scenario, cost_description="other words", notes=("a note",),
                                   state_label="position")
    moved = dataclasses.replace(system.scenario, safety_limits=(-9.0, 9.0))
    fingerprint = digest(behaviour(system))
    assert digest(behaviour(dataclasses.replace(system, scenario=reworded))) == fingerprint
    assert digest(behaviour(dataclasses.replace(system, scenario=moved))) != fingerprint
