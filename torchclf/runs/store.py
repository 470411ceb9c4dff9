"""Result files and their folders: what produced them (versions, machine), reading them back, atomic writes, and
the checks of an output folder before anything is computed."""

from __future__ import annotations

import json
import logging
import os
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from ..report.tables import ResultsError
from .provenance import SEAL_KEY, check_seal, summary_inconsistency
from .config import ConfigError

log = logging.getLogger(__name__)


def environment() -> dict:
    """Library versions and machine facts recorded with every result file."""
    from .. import __version__

    return {
        "torchclf": __version__, "torch": torch.__version__, "numpy": np.__version__,
        "python": sys.version.split()[0], "platform": platform.platform(), "machine": platform.machine(),
        "processor": platform.processor(), "cpu_model": _cpu_model(), "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
    }


def _cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo; elsewhere what ``platform.processor`` says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


SCHEMA_VERSION = 4
"""Version of the results.json / simulation-file layout (2: per-(method, seed) files, pooled summaries; 3: settings
with the optimizer and the chance constraint as tables, no branching group; 4: the stop-adjusted cost per run,
paired differences with bootstrap intervals and Holm marks)."""

_REQUIRED_METHOD_KEYS = ("label", "settings", "complete", "summary", "total_costs", "stop_adjusted_costs", "stop_steps",
                         "trajectories")
_REQUIRED_SUMMARY_KEYS = ("runs", "total_cost_mean", "total_cost_ci95", "mean_cost_per_step", "safety_stops",
                          "mean_det_cov_per_step", "mean_abs_estimate_per_step", "median_planning_time_s")


class DamagedResults(ResultsError):
    """A results file cut, edited or inconsistent after it was written: ``--resume`` rebuilds it from its simulation
    files."""


def load_results(path: str | Path) -> dict:
    """Read and check a results.json: valid JSON, this schema version, the keys the tables and figures read."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ResultsError(f"{path}: no such file") from None
    except (NotADirectoryError, IsADirectoryError):
        raise ResultsError(f"{path}: not a results file (a file where a folder belongs, or a folder)") from None
    except PermissionError as error:
        raise ResultsError(f"{path}: cannot be read ({error})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise DamagedResults(f"{path}: not valid JSON ({error})") from None
    except RecursionError:
        raise ResultsError(f"{path}: nested too deeply to be a results file") from None
    problem = _schema_problem(data)
    if problem:
        raise ResultsError(f"{path}: not a torchclf results file: {problem}")
    if SEAL_KEY in data:
        check_seal(data, path, DamagedResults)
    else:
        log.warning("%s carries no seal (written by an older torchclf): its numbers cannot be checked", path)
    for label, record in data["methods"].items():
        problem = summary_inconsistency(record)
        if problem:
            raise DamagedResults(f"{path}: methods[{label!r}]: {problem}; rebuild it from its simulation files with "
                                 f"`torchclf run CONFIG --resume {path.parent}`")
    return data


def _schema_problem(data) -> str | None:
    if not isinstance(data, dict):
        return f"expected a JSON object, got {type(data).__name__}"
    if data.get("schema") != SCHEMA_VERSION:
        return (f"schema version {data.get('schema')!r}, this torchclf reads {SCHEMA_VERSION} (run the experiment "
                "again into a new --out folder)")
    for key in ("config", "methods", "seeds", "scenario"):
        if key not in data:
            return f"missing key {key!r}"
    if not isinstance(data["methods"], dict) or not isinstance(data["config"], dict):
        return "'methods' and 'config' must be objects"
    experiment = data["config"].get("experiment")
    if not isinstance(experiment, dict) or not {"runs", "steps"} <= set(experiment):
        return "config.experiment needs 'runs' and 'steps'"
    for label, record in data["methods"].items():
        if not isinstance(record, dict):
            return f"methods[{label!r}] is not an object"
        missing = [key for key in _REQUIRED_METHOD_KEYS if key not in record]
        if missing:
            return f"methods[{label!r}] misses {missing[0]!r}"
        if not isinstance(record["summary"], dict) or not isinstance(record["settings"], dict):
            return f"methods[{label!r}]: 'summary' and 'settings' must be objects"
        missing = [key for key in _REQUIRED_SUMMARY_KEYS if key not in record["summary"]]
        if missing:
            return f"methods[{label!r}].summary misses {missing[0]!r}"
    return None


def _umask() -> int:
    """The process's file-creation mask."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_json_atomic(path: str | Path, data, indent: int | None = 2) -> Path:
    """Write ``data`` as JSON via a temporary file and a rename, so a reader never sees half a file.
    NaN and inf are written as null (valid JSON for every reader). ``indent=None`` writes compactly (large records)."""
    from ..sim.closed_loop import json_ready

    data = json_ready(data)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "w") as handle:
            json.dump(data, handle, indent=indent, sort_keys=False, allow_nan=False)
            handle.write("\n")
        os.chmod(temporary, 0o666 & ~_umask())  # as an ordinary file would be (mkstemp makes it private)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return path


def folder_contents(out: Path) -> list[str]:
    """The names in an output folder ([] if it does not exist yet); ConfigError for a file, a dangling link or a
    folder that cannot be read."""
    if out.is_symlink() and not out.exists():
        raise ConfigError(f"--out {out}: is a symbolic link to {out.readlink()}, which does not exist")
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: is a file, not a folder")
    try:
        return sorted(p.name for p in out.iterdir()) if out.exists() else []
    except OSError as error:
        raise ConfigError(f"--out {out}: cannot read the folder ({error.strerror or error})") from None


def check_writable(out: Path) -> None:
    """Create ``out`` if needed and prove it is writable (ConfigError naming it), before anything is computed."""
    probe = out / ".write-probe"
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe.write_text("ok")
        probe.unlink()
    except OSError as error:
        raise ConfigError(f"--out {out}: cannot write there ({error.strerror or error})") from None


def check_new_output(out: Path, names: tuple[str, ...]) -> None:
    """Before a timing job measures anything: ``out`` is a writable folder that holds none of the files it will
    write (a finished result is never overwritten); ConfigError naming the folder otherwise."""
    held = [name for name in names if name in folder_contents(out)]
    if held:
        raise ConfigError(f"--out {out}: holds {held[0]} of an earlier job; choose a new folder")
    check_writable(out)
