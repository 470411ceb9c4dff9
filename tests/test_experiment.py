"""The main job: results files, resume after a hard kill, the CLI, the report."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchclf.runs import cli
from torchclf.runs.config import config_from_dict, tomllib
from torchclf.runs.experiment import information_accounting, run_experiment

ROOT = Path(__file__).resolve().parents[1]
SMALL = """
[experiment]
runs = 3
steps = 6
seed = 11
methods = ["LQG", "ApproxCLF", "DiscreteCLF"]
[planners.ApproxCLF]
horizon = 3
continuation_steps = 1
[planners.DiscreteCLF]
horizon = 2
"""


def comparable(results):
    """What must not depend on interruption: per-run costs, stops and trajectories of every method."""
    return {label: (r["total_costs"], r["stop_steps"], r["trajectories"], r["complete"]) for label, r in results["methods"].items()}


def benchmark(*args, env=None):
    return subprocess.Popen([sys.executable, str(ROOT / "scripts" / "benchmark.py"), *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)


@pytest.mark.xdist_group("processes")  # starts Ray, worker pools or kills processes: one at a time
@pytest.mark.slow
def test_kill_midway_then_resume_gives_the_uninterrupted_results(tmp_path):
    config = tmp_path / "small.toml"
    config.write_text(SMALL)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    full = benchmark("--config", str(config), "--out", str(tmp_path / "full"), env=env)
    assert full.wait(timeout=300) == 0, full.stdout.read().decode()

    killed = benchmark("--config", str(config), "--out", str(tmp_path / "killed"), env=env)
    first = tmp_path / "killed" / "methods" / "LQG" / "seed-11.json"
    deadline = time.time() + 120
    while not first.exists() and time.time() < deadline and killed.poll() is None:
        time.sleep(0.05)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    assert first.exists()
    # results.json is whole (atomic writes) and holds at most LQG: the kill may land before or after its update
    partial = json.loads((tmp_path / "killed" / "results.json").read_text())
    assert set(partial["methods"]) <= {"LQG"} and not (tmp_path / "killed" / "methods" / "DiscreteCLF" / "seed-11.json").exists()

    resumed = benchmark("--config", str(config), "--resume", str(tmp_path / "killed"), env=env)
    output = resumed.communicate(timeout=300)[0].decode()
    assert resumed.returncode == 0, output
    assert "already complete" in output
    a = json.loads((tmp_path / "full" / "results.json").read_text())
    b = json.loads((tmp_path / "killed" / "results.json").read_text())
    assert comparable(a) == comparable(b)
    for name in ("table.md", "fig3_runs.png", "fig4_trajectories.png", "fig5_covariance.png"):
        assert (tmp_path / "killed" / name).exists()


@pytest.mark.slow
def test_the_branching_comparison_is_a_sweep_that_the_main_job_runs(tmp_path):
    config = tmp_path / "small.toml"
    # the branching sweep's system and filter (the tunnel, the ISAS UKF), at the main job's runs, steps and seed
    config.write_text(SMALL.replace("runs = 3", "runs = 2").replace("steps = 6", "steps = 3") + '[estimator]\npreset = "isas"\n')
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    job = benchmark("--config", str(config), "--branching", "--out", str(tmp_path / "out"), env=env)
    output = job.communicate(timeout=600)[0].decode()
    assert job.returncode == 0, output
    folder = tmp_path / "out" / "branching"
    summary = json.loads((folder / "sweep.json").read_text())
    # at the main job's runs, steps and seed; the rules of configs/branching.toml and OLF, paired against OLF
    assert summary["sweep"]["seeds"] == [11] and summary["status"]["done"] == 6
    rows = summary["cells"][0]["methods"]
    assert rows["ApproxCLF gauss-hermite-2"]["tree_nodes_per_root"] == 1 + 2 + 4 + 8 + 16 and rows["ApproxCLF gauss-hermite-2"]["runs"] == 2
    assert rows["OLF (no anticipation)"]["branches"] is None and "paired_vs_reference" in rows["ApproxCLF expected"]
    assert "## What each method plans over" in (folder / "sweep.md").read_text()
    assert " ms |" in (folder / "timing.md").read_text()
    assert (folder / "sweep.png").exists() and "law of total variance" in (folder / "information.md").read_text()
    assert "| gauss-hermite-5 | 5 |" in (folder / "information.md").read_text()
    from torchclf.runs.provenance import seal_problem
    information = json.loads((folder / "information.json").read_text())
    assert seal_problem(information) is None and information["rules"][0] == "expected" and information["environment"]
    # a scenario with another system or filter is refused before its main job runs
    other = benchmark("--config", str(ROOT / "configs" / "tunnel_beliefs.toml"), "--branching", "--runs", "1",
                      "--steps", "1", "--out", str(tmp_path / "other"), env=env)
    output = other.communicate(timeout=300)[0].decode()
    assert other.returncode != 0 and "--branching runs configs/sweeps/branching.toml on the [estimator]" in output
    assert not (tmp_path / "other").exists()


def test_results_record_config_seed_versions_and_the_information_accounting(tmp_path):
    config = config_from_dict(tomllib.loads(SMALL), "small.toml")
    results = run_experiment(config, tmp_path, progress=None)
    assert results["seed"] == 11 and results["config"]["experiment"]["runs"] == 3
    assert {"torch", "numpy", "torchclf", "python", "machine"} <= set(results["environment"])
    method_file = json.loads((tmp_path / "methods" / "LQG" / "seed-11.json").read_text())
    assert method_file["seed"] == 11 and method_file["environment"]["torch"] and method_file["config"]["experiment"]
    assert list(results["methods"]) == ["LQG", "ApproxCLF", "DiscreteCLF"]
    tree = results["methods"]["ApproxCLF"]
    assert tree["branches"] == 1 and tree["tree_nodes_per_root"] == 4  # depths 0..N
    assert len(tree["total_costs"]) == 3 and len(tree["stop_steps"]) == 3
    expected, hermite = information_accounting(config, ("expected", "gauss-hermite-2"))
    assert hermite["total"] == pytest.approx(hermite["no_measurement"], rel=1e-10)  # the law of total variance
    assert expected["spread"] == pytest.approx(0.0, abs=1e-12) and expected["total"] <= expected["no_measurement"]
    written = cli.write_report(tmp_path)
    assert "Paired differences" in (tmp_path / "table.md").read_text()
    assert len(written) == 4


def test_cli_run_plot_table_and_errors(tmp_path, capsys):
    config = tmp_path / "small.toml"
    config.write_text(SMALL.replace('methods = ["LQG", "ApproxCLF", "DiscreteCLF"]', 'methods = ["LQG"]'))
    assert cli.main(["run", str(config), "--out", str(tmp_path / "r"), "--steps", "4"]) == 0
    assert json.loads((tmp_path / "r" / "results.json").read_text())["config"]["experiment"]["steps"] == 4
    (tmp_path / "r" / "fig5_covariance.png").unlink()
    assert cli.main(["plot", str(tmp_path / "r")]) == 0 and (tmp_path / "r" / "fig5_covariance.png").exists()
    assert cli.main(["table", str(tmp_path / "r")]) == 0
    assert "Table I" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text("[experiment]\nrunz = 1\n")
    assert cli.main(["run", str(bad)]) == 2
    assert "unknown key 'runz'" in capsys.readouterr().err
    assert cli.main(["table", str(tmp_path / "nowhere")]) == 2
    assert cli.main(["run", str(config), "--resume", str(tmp_path / "r"), "--seed", "99"]) == 2  # config differs


def test_urdf_walker_reports_footprint_and_centre_based_stops(tmp_path):
    config = config_from_dict(tomllib.loads(SMALL.replace('methods = ["LQG", "ApproxCLF", "DiscreteCLF"]',
                                                          'methods = ["LQG"]')), "small.toml",
                              overrides={"system": {"robot": "urdf"}, "runs": 12, "steps": 30})
    assert config.make_system().name == "tunnel-urdf" and config.make_model_system().name == "tunnel"
    results = run_experiment(config, tmp_path, progress=None)
    record = results["methods"]["LQG"]
    assert record["limit_stops"] <= record["summary"]["safety_stops"]  # the footprint stops first
    cli.write_report(tmp_path)
    assert "centre-based stops" in (tmp_path / "table.md").read_text()


def test_progress_lines_redraw_on_a_terminal_and_thin_out_in_a_log():
    import io

    from torchclf.runs.experiment import ProgressLine
    from torchclf.runs.sweeps.run import SweepProgress

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    log, terminal = io.StringIO(), Terminal()
    for stream in (log, terminal):
        line = ProgressLine("LQG", stream)
        for done in range(1, 11):
            line(done, 10, done // 5)
    assert log.getvalue().count("\n") == 5 and "10/10 steps  stops so far 2" in log.getvalue()  # every fifth
    assert "\r" not in log.getvalue()
    drawn = terminal.getvalue()  # a tqdm bar, redrawn in place and ended with the last step
    assert drawn.count("\r") >= 10 and drawn.endswith("\n") and "10/10" in drawn and "stops so far 2" in drawn
    sweep = io.StringIO()
    bar = SweepProgress(2, 1, sweep)
    task = type("T", (), {"method": "LQG", "cell": 0, "seed": 1})()
    bar(task, False)
    bar(task, True)
    assert sweep.getvalue().splitlines()[-1].startswith("sweep 2/2 tasks  1 done  1 failed")


@pytest.mark.parametrize("command", ["run", "sweep", "table", "plot", "audit", "compile", "check"])
def test_every_command_says_a_wrong_path_in_one_line_and_exits_2(command, tmp_path, capsys):
    """A missing path, a file where a folder belongs and a folder where a file belongs are usage errors: exit 2 with
    one line naming the path; exit 1 is kept for a command that ran and found a difference or a failure."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import benchmark  # --check is the main job's option

    (tmp_path / "a-file.toml").write_text("x = 1\n")
    (tmp_path / "a-folder").mkdir()
    wants_folder = command in ("table", "plot", "audit", "check")
    for wrong in ("missing", "a-file.toml" if wants_folder else "a-folder"):
        path = str(tmp_path / wrong)
        argv = {"audit": ["audit", path, "--method", "LQG"], "check": ["--check", path]}.get(command, [command, path])
        code = benchmark.main(argv) if command == "check" else cli.main(argv)
        err = capsys.readouterr().err
        assert code == 2, (command, wrong, err)
        assert path in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, (command, wrong, err)


def test_resume_of_a_folder_that_does_not_exist_is_a_usage_error(tmp_path, capsys):
    (tmp_path / "small.toml").write_text(SMALL)
    assert cli.main(["run", str(tmp_path / "small.toml"), "--resume", str(tmp_path / "nowhere")]) == 2
    assert "no such folder to continue; to start a run there, give --out" in capsys.readouterr().err
    assert not (tmp_path / "nowhere").exists()
