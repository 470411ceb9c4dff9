"""scripts/benchmark.py --check: rerun a results folder's recorded configuration and compare."""

import json
import sys
from pathlib import Path

import pytest

from torchclf.filters.gaussian_sum import GaussianSumSettings
from torchclf.runs.check import check_results, compare, config_from_record, passed
from torchclf.runs.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
import benchmark  # noqa: E402

SMALL = """
[experiment]
runs = 4
steps = 30
seeds = [0, 1]
methods = ["LQG", "LQG-GM", "Oracle"]
[estimator]
preset = "isas"
[system]
name = "tunnel"
[planners.LQG]
[planners.LQG-GM]
type = "LQG"
[planners.LQG-GM.estimator]
type = "gaussian-sum"
planning_components = 2
[planners.Oracle]
"""


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_scenario_reads_back_from_its_record(path):
    config = load_config(path)
    record = json.loads(json.dumps(config.to_dict()))
    again = config_from_record(record, "results.json")
    assert json.loads(json.dumps(again.to_dict()))["planners"] == record["planners"]


def test_a_record_that_cannot_be_rerun_exactly_is_refused():
    config = load_config(ROOT / "configs" / "unknown_gain.toml")
    record = json.loads(json.dumps(config.to_dict()))
    unknown = json.loads(json.dumps(record))
    unknown["planners"]["LQG"]["iterations"] = 7  # a key LQG does not have
    with pytest.raises(ConfigError, match="cannot be read back"):
        config_from_record(unknown, "results.json")
    record["planners"]["ApproxCLF"]["candidates"] = None  # read back as its default, 5: not what the record says
    with pytest.raises(ConfigError, match="reads back differently at planners.ApproxCLF.candidates"):
        config_from_record(record, "results.json")


def test_check_reruns_and_finds_every_method_identical_on_this_machine(tmp_path, capsys):
    (tmp_path / "small.toml").write_text(SMALL)
    from torchclf.runs import cli
    assert cli.main(["run", str(tmp_path / "small.toml"), "--out", str(tmp_path / "a")]) == 0
    stored = (tmp_path / "a" / "results.json").read_text()
    assert benchmark.main(["--check", str(tmp_path / "a"), "--out", str(tmp_path / "b")]) == 0
    report = json.loads((tmp_path / "b" / "check.json").read_text())
    assert report["same_platform"] and [row["verdict"] for row in report["methods"]] == ["identical"] * 3
    assert "Passed." in (tmp_path / "b" / "check.md").read_text()
    assert (tmp_path / "a" / "results.json").read_text() == stored  # only read
    assert benchmark.main(["--check", str(tmp_path / "a"), "--out", str(tmp_path / "a" / "again")]) == 2
    assert "outside" in capsys.readouterr().err
    assert benchmark.main(["--check", str(tmp_path / "a"), "--runs", "3"]) == 2
    assert benchmark.main(["--check", str(tmp_path / "a"), "--kernel"]) == 2
    assert "--kernel would change it" in capsys.readouterr().err
    assert benchmark.main(["--check", str(tmp_path / "a"), "--workers", "2"]) == 2
    assert "--check takes no --workers" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse's usage error: --kernel times plans in this process
        benchmark.main(["--kernel", "--workers", "2"])
    assert "--workers: --kernel and --planners time plans in this process" in capsys.readouterr().err


def _record(costs, stops=0):
    return {"label": "A", "seeds": [0], "complete": True, "total_costs": costs, "stop_adjusted_costs": costs,
            "stop_steps": [-1] * len(costs), "summary": {"safety_stops": stops}}


def test_compare_names_a_difference_on_the_same_platform_and_uses_the_interval_elsewhere():
    stored = {"methods": {"A": _record([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])}}
    nudged = {"methods": {"A": _record([1.0, 2.0, 3.0, 4.0, 5.0, 6.0 + 1e-12])}}
    far = {"methods": {"A": _record([10.0, 12.0, 13.0, 14.0, 15.0, 16.0])}}
    assert compare(stored, stored, True)[0]["verdict"] == "identical"
    row = compare(stored, nudged, True)[0]
    assert row["verdict"] == "differs" and row["largest_run_difference"] == pytest.approx(1e-12, rel=1e-3)
    assert compare(stored, nudged, False)[0]["verdict"] == "within interval"
    assert compare(stored, far, False)[0]["verdict"] == "outside interval"
    shifted = {"methods": {"A": _record([1.5, 2.5, 3.5, 4.5, 5.5, 6.5])}}  # inside the interval, but every run moved
    assert compare(stored, shifted, False)[0]["verdict"] == "outside interval"
    assert not passed({"methods": compare(stored, nudged, True)})
    assert passed({"methods": compare(stored, nudged, False)})
    assert compare(stored, {"methods": {}}, True)[0]["verdict"] == "missing"
    assert not passed({"methods": compare(stored, {"methods": {}}, True)})
    incomplete = {"methods": {"A": {**_record([1.0, 2.0]), "complete": False}}}
    assert compare(incomplete, stored, True)[0]["verdict"] == "not compared"
    assert not passed({"methods": compare(incomplete, stored, True)})  # nothing compared is no pass
    single = {"methods": {"A": _record([1.0])}}
    assert compare(single, {"methods": {"A": _record([1.5])}}, False)[0]["verdict"] == "not compared"


def test_an_environment_entry_the_stored_results_lack_is_not_the_same_platform():
    from torchclf.runs.check import PLATFORM_KEYS, _same_platform

    here = {key: f"value of {key}" for key in PLATFORM_KEYS}
    assert _same_platform(dict(here), here, "cpu")
    assert not _same_platform({k: v for k, v in here.items() if k != "cpu_model"}, here, "cpu")
    assert not _same_platform({**here, "torch_threads": 2}, here, None)
    assert not _same_platform(dict(here), here, "cuda")


def test_a_record_written_before_a_filter_key_existed_reads_back_as_the_older_filter(tmp_path):
    """Results written before ``split_check`` and ``split_library`` existed lack them; they read back (check, audit)
    as the values that reproduce that filter, and only a record that lacks the key reads so."""
    from torchclf.runs import cli
    from torchclf.runs.config import FILTER_KEYS_ADDED

    (tmp_path / "small.toml").write_text(SMALL.replace('"LQG", "LQG-GM", "Oracle"', '"LQG-GM"'))
    assert cli.main(["run", str(tmp_path / "small.toml"), "--out", str(tmp_path / "a"), "--runs", "2",
                     "--steps", "3", "--seeds", "0"]) == 0
    results = tmp_path / "a" / "results.json"
    data = json.loads(results.read_text())
    added = FILTER_KEYS_ADDED["gaussian-sum"]
    recorded = data["config"]["planners"]["LQG-GM"]["estimator"]["filter"]
    today = {key: getattr(GaussianSumSettings(), key) for key in added}
    assert {key: recorded[key] for key in added} == today != added  # resolved: today's defaults, not the older filter
    old = json.loads(json.dumps(data["config"]))
    for key in added:
        del old["planners"]["LQG-GM"]["estimator"]["filter"][key]
    def filter_of(record):
        return config_from_record(record, "results.json").to_dict()["planners"]["LQG-GM"]["estimator"]["filter"]
    assert {key: filter_of(old)[key] for key in added} == added
    assert {key: filter_of(data["config"])[key] for key in added} == today  # a recorded value is never replaced


def test_a_record_written_before_floor_at_and_prediction_existed_reads_back_as_before():
    """Chance tables recorded before ``floor_at`` and ``prediction`` existed lack them; they read back as "node" and
    "tree", what they ran with, and a recorded "root" stays "root"."""
    from torchclf.runs.config import CHANCE_KEYS_ADDED
    config = load_config(ROOT / "configs" / "tunnel_zero_stops.toml")
    record = json.loads(json.dumps(config.to_dict()))
    node, root = record["planners"]["per-hypothesis N=15"], record["planners"]["root-held N=15 posterior split"]
    assert node["chance"]["floor_at"] == "node" and root["chance"]["floor_at"] == "root"
    old = json.loads(json.dumps(record))
    del old["planners"]["per-hypothesis N=15"]["chance"]["floor_at"]
    del old["planners"]["per-hypothesis N=15"]["chance"]["prediction"]
    again = config_from_record(old, "results.json").to_dict()["planners"]
    assert again["per-hypothesis N=15"]["chance"]["floor_at"] == CHANCE_KEYS_ADDED["floor_at"] == "node"
    assert again["per-hypothesis N=15"]["chance"]["prediction"] == CHANCE_KEYS_ADDED["prediction"] == "tree"
    assert again["root-held N=15 posterior split"]["chance"]["floor_at"] == "root"  # never replaced
    del old["planners"]["root-held N=15 posterior split"]["chance"]["floor_at"]
    assert config_from_record(old, "results.json").to_dict()["planners"][
        "root-held N=15 posterior split"]["chance"]["floor_at"] == "node"  # a record without the key is the older one


def test_a_chance_record_without_a_floor_written_before_prediction_existed_reads_back_as_the_tree():
    config = load_config(ROOT / "configs" / "tunnel_chance.toml")
    record = json.loads(json.dumps(config.to_dict()))
    tree_planner, lqg = record["planners"]["ApproxCLF eps=0.05"], record["planners"]["LQG eps=0.05"]
    assert tree_planner["chance"]["prediction"] == "tree" and "prediction" not in lqg["chance"]
    del tree_planner["chance"]["prediction"]
    again = config_from_record(record, "results.json").to_dict()["planners"]
    assert again["ApproxCLF eps=0.05"]["chance"]["prediction"] == "tree"
    assert "prediction" not in again["LQG eps=0.05"]["chance"]  # back-off never records it


def test_check_of_a_file_or_a_missing_folder_is_a_usage_error_not_a_failed_check(tmp_path, capsys):
    """Exit 2 (usage) with one line, never 1 (numbers not reproduced) or a traceback; nothing is written."""
    results = tmp_path / "results.json"
    results.write_text("{}")
    for wrong, says in ((results, "a file; give the results folder"), (tmp_path / "missing", "no such folder")):
        assert benchmark.main(["--check", str(wrong), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert says in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("")
    (tmp_path / "r").mkdir()
    assert benchmark.main(["--check", str(tmp_path / "r"), "--out", str(tmp_path / "busy")]) == 2
    assert "--check reruns into a new one (it never resumes)" in capsys.readouterr().err
    from torchclf.runs.store import ResultsError, load_results
    with pytest.raises(ResultsError, match="not a results file"):
        load_results(results / "results.json")
