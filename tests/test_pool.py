"""A run's simulations in worker processes: the same records as in-process, bit for bit; a killed worker loses
nothing that finished, and --resume finishes the job."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchclf.runs.cli import main
from torchclf.runs.config import config_from_dict, tomllib
from torchclf.runs.experiment import run_experiment
from torchclf.runs.pool import check_workers, default_workers
from torchclf.runs.provenance import SEAL_KEY, seal_problem

THREE = """
[experiment]
runs = 2
steps = 5
seeds = [0, 1]
methods = ["ApproxCLF", "DiscreteCLF", "LQG"]
[planners.ApproxCLF]
horizon = 2
[planners.DiscreteCLF]
horizon = 1
"""

TIMING = {"wall_time_s", "median_planning_time_s", "planning_time", "environment"}


def without_timing(value):
    """A record without what differs from run to run (wall and planning times, the machine)."""
    if isinstance(value, dict):
        return {key: without_timing(item) for key, item in value.items() if key not in TIMING and key != SEAL_KEY}
    if isinstance(value, list):
        return [without_timing(item) for item in value]
    return value


def records(folder: Path) -> dict:
    return {str(path.relative_to(folder)): without_timing(json.loads(path.read_text()))
            for path in sorted(folder.rglob("*.json"))}


@pytest.mark.xdist_group("processes")  # starts Ray, worker pools or kills processes: one at a time
@pytest.mark.slow
def test_workers_give_the_records_of_a_serial_run_bit_for_bit(tmp_path):
    config = config_from_dict(tomllib.loads(THREE), "three.toml")
    serial = run_experiment(config, tmp_path / "serial", progress=None)
    bars, lines = [], []

    def progress(label):  # one progress line per task, updated as its worker reports
        bars.append(label)
        return lambda done, steps, stops: lines.append((label, done))

    pooled = run_experiment(config, tmp_path / "pooled", workers=2, progress=progress)
    assert records(tmp_path / "serial") == records(tmp_path / "pooled")
    assert len(records(tmp_path / "pooled")) == 1 + 3 * 2  # results.json and every (method, seed)
    assert list(pooled["methods"]) == list(serial["methods"]) == ["ApproxCLF", "DiscreteCLF", "LQG"]
    tasks = {f"{m} s{s}" for m in ("ApproxCLF", "DiscreteCLF", "LQG") for s in (0, 1)}
    assert sorted(bars) == sorted(tasks) and {label for label, _ in lines} == tasks
    assert all((label, 5) in lines for label in tasks)  # every task's bar reached its last step
    assert pooled["environment"]["torch_threads"] == 1


def test_a_bad_worker_count_is_refused_before_anything_is_written(tmp_path, capsys, monkeypatch):
    path = tmp_path / "three.toml"
    path.write_text(THREE)
    for bad in (0, -2):
        assert main(["run", str(path), "--workers", str(bad), "--out", str(tmp_path / "out")]) == 2
        assert f"--workers: must be a whole number >= 1, got {bad}" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="--workers"):
        check_workers(True)
    monkeypatch.setenv("TORCHCLF_WORKERS", "many")
    with pytest.raises(ValueError, match="TORCHCLF_WORKERS='many'"):
        default_workers()
    monkeypatch.setenv("TORCHCLF_WORKERS", "3")
    assert default_workers() == 3
    assert default_workers("cuda") == 1  # one process plans on an accelerator
    monkeypatch.delenv("TORCHCLF_WORKERS")
    assert default_workers() == len(os.sched_getaffinity(0))


SLOW_AND_QUICK = """
[experiment]
runs = 2
steps = 30
seeds = [0]
methods = ["OLF", "LQG"]
[planners.OLF]
horizon = 6
"""


def _workers_of(pid: int) -> list[int]:
    """The pool's worker processes among the children of ``pid`` (not multiprocessing's resource tracker)."""
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    return [int(c) for c in children if b"resource_tracker" not in Path(f"/proc/{c}/cmdline").read_bytes()]


def _driver_with_a_finished_and_a_running_task(tmp_path):
    """``torchclf run --workers 2`` in a subprocess, returned once LQG's file is written while OLF still runs."""
    config_path = tmp_path / "run.toml"
    config_path.write_text(SLOW_AND_QUICK)
    out = tmp_path / "out"
    command = [sys.executable, "-m", "torchclf.runs.cli", "run", str(config_path), "--workers", "2"]
    driver = subprocess.Popen(command + ["--out", str(out)], env={**os.environ, "OMP_NUM_THREADS": "1"},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    quick = out / "methods" / "LQG" / "seed-0.json"
    deadline = time.monotonic() + 120
    while not quick.exists() and driver.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert quick.exists() and driver.poll() is None, "LQG should finish while OLF is still simulating"
    return driver, config_path, out, quick


def _resume_gives_the_serial_records(config_path, out, quick, before, tmp_path):
    assert main(["run", str(config_path), "--resume", str(out), "--workers", "1"]) == 0
    assert quick.read_bytes() == before  # resume used it, it did not rewrite it
    assert main(["run", str(config_path), "--out", str(tmp_path / "serial"), "--workers", "1"]) == 0
    assert records(out) == records(tmp_path / "serial")


@pytest.mark.xdist_group("processes")  # starts Ray, worker pools or kills processes: one at a time
@pytest.mark.slow
def test_a_killed_worker_keeps_the_finished_files_and_resume_finishes_the_job(tmp_path):
    driver, config_path, out, quick = _driver_with_a_finished_and_a_running_task(tmp_path)
    before = quick.read_bytes()
    for worker in _workers_of(driver.pid):
        os.kill(worker, signal.SIGKILL)
    _, err = driver.communicate(timeout=60)
    assert driver.returncode == 1
    assert "a worker process died" in err and "not finished: OLF seed 0;" in err and "--resume" in err
    assert quick.read_bytes() == before and seal_problem(json.loads(before)) is None
    assert json.loads(before)["complete"] is True
    assert not (out / "methods" / "OLF" / "seed-0.json").exists()
    assert list(json.loads((out / "results.json").read_text())["methods"]) == ["LQG"]
    _resume_gives_the_serial_records(config_path, out, quick, before, tmp_path)


@pytest.mark.xdist_group("processes")  # starts Ray, worker pools or kills processes: one at a time
@pytest.mark.slow
def test_an_interrupted_pooled_run_writes_what_its_workers_had_and_resume_finishes_it(tmp_path):
    driver, config_path, out, quick = _driver_with_a_finished_and_a_running_task(tmp_path)
    before = quick.read_bytes()
    driver.send_signal(signal.SIGINT)  # to the driver alone: it interrupts its workers
    _, err = driver.communicate(timeout=60)
    assert driver.returncode == 130 and "interrupted during OLF seed 0" in err, err
    cut = json.loads((out / "methods" / "OLF" / "seed-0.json").read_text())
    assert cut["complete"] is False and seal_problem(cut) is None  # what the worker had, as in-process
    assert quick.read_bytes() == before
    _resume_gives_the_serial_records(config_path, out, quick, before, tmp_path)
