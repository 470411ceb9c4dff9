"""Running a sweep: every task one simulation, on the serial backend (in-process) or on Ray.

The output folder::

    sweep.json                              the sweep's definition, and the results pooled per cell and method
    tasks/cell-<i>/<method>/seed-<s>.json   one task's record, written atomically as soon as it returns
    tasks/cell-<i>/<method>/seed-<s>.failed.json   or its error and traceback
    timing.json                             backend, workers, wall times (kept apart: they differ per run)
    sweep.md, sweep.png                     the report (``report.py``)

A task is a pure function of its ``Task`` (document, method, seed) run with one torch thread, and
its record holds no timing, so its file is the same bit for bit whichever backend ran it and in
whatever order the tasks finished. Workers return records; only the driver writes files, so a Ray
cluster needs no shared file system.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
import traceback
from pathlib import Path
from typing import Iterator

from ..config import ConfigError, config_from_dict
from ..experiment import method_record, methods_of, run_method
from ..progress import ProgressBar
from ..provenance import SEAL_KEY, check_seal, seal, seal_problem
from ..store import SCHEMA_VERSION, check_writable, environment, folder_contents, write_json_atomic
from .spec import Sweep, Task, task_key

log = logging.getLogger(__name__)

BACKENDS = ("serial", "ray")
VERSION_KEYS = ("torchclf", "torch", "numpy", "python", "torch_threads")
"""What a task's record keeps of ``results.environment()``: the same on every machine of a consistent cluster."""
LOCATION_KEYS = ("path", "base")
"""Entries of a sweep's definition that say where its files lie, not what it runs (``--resume`` ignores them)."""


def run_task(task: Task) -> dict:
    """Simulate one task with one torch thread -> {"record": ..., "timing": ...}, or {"error", "traceback"}
    if it raised (an interrupt is not caught)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        started = time.perf_counter()
        config = config_from_dict(task.document, task.source, {"seed": task.seed, "methods": (task.method,)})
        system = config.make_system()
        method = methods_of(config)[0]
        planner = method.build(system.model)
        result = run_method(config, method, task.seed, system=system, planner=planner)
        if not result.complete:  # simulate returned on an interrupt: the task is not finished, the sweep stops
            raise KeyboardInterrupt(f"interrupted during {task.method}, cell {task.cell}, seed {task.seed}")
        wall = time.perf_counter() - started
        record = method_record(method, planner, [result], wall, system)
        record.pop("trajectories")  # the figures of a sweep are its axes, not runs
        timing = {"wall_time_s": record.pop("wall_time_s"),
                  "median_planning_time_s": record["summary"].pop("median_planning_time_s")}
        for seed_summary in record["per_seed"]:
            seed_summary.pop("median_planning_time_s", None)
        machine = environment()  # the library versions go into the record; the machine facts into timing.json
        versions = {key: machine.pop(key) for key in VERSION_KEYS}
        return {"record": {"schema": SCHEMA_VERSION, "task": task_header(task), "provenance": task.provenance(),
                           "config": config.to_dict(), "environment": versions, **record},
                "timing": {**timing, "machine": machine}}
    except Exception as error:  # noqa: BLE001 - a failing task is recorded, the sweep goes on
        return failure(task, error)
    finally:
        torch.set_num_threads(threads)


def failure(task: Task, error: Exception) -> dict:
    """The outcome of a task that raised ``error`` (call it in the ``except`` block: it keeps the traceback)."""
    return {"error": f"{type(error).__name__}: {error}", "traceback": traceback.format_exc(),
            "task": task_header(task), "provenance": task.provenance()}


def import_ray():
    """The ``ray`` module, or a ConfigError that says how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install -e \".[ray]\"") from None
    return ray


def task_header(task: Task) -> dict:
    return {"cell": task.cell, "values": task.values, "method": task.method, "seed": task.seed}


def finished(out: Path, task: Task) -> bool:
    """True if the task's result file is there, readable, complete, from exactly this task and intact (its seal
    matches). ConfigError, naming the file, where a file of this task was edited or damaged, and where an intact
    finished file of *another* task, sweep or code lies there: resume never overwrites a finished result."""
    path = out / task.relative_path()
    try:
        record = json.loads(path.read_text())
        found = record.get("provenance") if isinstance(record, dict) else None
    except (OSError, ValueError):
        return False
    if found == json.loads(json.dumps(task.provenance())):
        check_seal(record, path, ConfigError)
        return record.get("complete", True) is True
    if isinstance(found, dict) and (SEAL_KEY not in record or seal_problem(record) is None):  # intact or older
        raise ConfigError(f"--resume {out}: {path.relative_to(out)} is the finished result of another task, sweep "
                          f"or code ({_what_differs(path, task)}); resuming would overwrite it. Nothing was "
                          "changed; run this sweep into a new --out folder")
    return False


def _what_differs(path: Path, task: Task) -> str:
    """The provenance keys in which the file at ``path`` differs from ``task`` (or why it cannot say)."""
    try:
        found = json.loads(path.read_text()).get("provenance") or {}
    except (OSError, ValueError, AttributeError):
        return "its task file is not there to compare"
    expected = json.loads(json.dumps(task.provenance()))
    keys = []
    for key, value in expected.items():
        if isinstance(value, dict) and isinstance(found.get(key), dict):
            keys += [f"{key}.{k}" for k in value if found[key].get(k) != value[k]]
        elif found.get(key) != value:
            keys.append(key)
    return "differing: " + ", ".join(keys) if keys else "the same provenance"


# ------------------------------------------------------------------ backends
def serial_outcomes(tasks: list[Task], **_) -> Iterator[tuple[Task, dict]]:
    """Run the tasks one after the other in this process."""
    for task in tasks:
        yield task, run_task(task)


RAY_CONNECT_TIMEOUT = 10.0
"""Seconds ``connect_ray`` waits for an explicit --address host:port to answer."""


def connect_ray(address: str | None, workers: int | None) -> float:
    """Start a local Ray instance with ``workers`` CPUs (default: all), or connect to the cluster at ``address``;
    returns the seconds it took. A cluster that does not answer is a ConfigError, before anything is written."""
    ray = import_ray()
    tick = time.perf_counter()
    if address:
        host_port = address.split("://", 1)[-1]
        host, _, port = host_port.rpartition(":")
        if address != "auto" and host and port.isdigit():  # fail fast instead of Ray's minutes of retries
            try:
                socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT).close()
            except OSError as error:
                raise ConfigError(f"--address {address}: nothing answers at {host}:{port} "
                                  f"({error.strerror or error}); start the cluster or fix the address") from None
        try:
            ray.init(address=address, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as error:
            raise ConfigError(f"--address {address}: cannot connect to a Ray cluster ({type(error).__name__}: "
                              f"{str(error).splitlines()[0] if str(error) else ''}); start one (ray start --head) or "
                              "leave --address out for a local instance") from None
    else:
        ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False, log_to_driver=False)
    return time.perf_counter() - tick


def ray_outcomes(tasks: list[Task]) -> Iterator[tuple[Task, dict]]:
    """Run every task as a Ray task (``num_cpus=1``) on the Ray instance ``connect_ray`` started, yielding them as
    they finish (``run_sweep`` shuts Ray down)."""
    ray = import_ray()
    pending = {}
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_task)
        pending = {remote.remote(task): task for task in tasks}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                task = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as error:  # noqa: BLE001 - a worker that died: recorded like a raising task
                    outcome = failure(task, error)
                yield task, outcome
    finally:
        for ref in pending:  # interrupted: the tasks in flight are lost, the finished ones are written
            ray.cancel(ref, force=True)


# ------------------------------------------------------------------ driver
class SweepProgress:
    """A progress line on stderr: tasks done, failed and running, and the elapsed time."""

    def __init__(self, total: int, running: int, stream=None):
        self.total, self.running, self.bar = total, running, ProgressBar(stream)
        self.done = self.failed = 0

    def __call__(self, task: Task, failed: bool) -> None:
        self.done += not failed
        self.failed += failed
        finished = self.done + self.failed
        running = min(self.running, self.total - finished)
        self.bar(finished, self.total, f"tasks  {self.done} done  {self.failed} failed  "
                 f"{running} running  {self.bar.elapsed:7.1f}s  (last: {task.method}, cell {task.cell}, seed "
                 f"{task.seed}{', FAILED' if failed else ''})", prefix="sweep ")


def _prepare(out: Path, sweep: Sweep, resume: bool) -> None:
    """Refuse a non-empty --out (that is --resume's job) and a --resume folder of another sweep."""
    contents = folder_contents(out)
    if not resume and contents:
        raise ConfigError(f"--out {out}: the folder is not empty; continue it with --resume {out}, or choose a new folder")
    if resume:
        try:
            recorded = json.loads((out / "sweep.json").read_text())
            if isinstance(recorded, dict) and SEAL_KEY not in recorded and isinstance(recorded.get("sweep"), dict):
                raise ConfigError(f"--resume {out}: its sweep.json carries no seal (written by an older torchclf), "
                                  "so its task files cannot be checked; run the sweep into a new --out folder")
            if seal_problem(recorded):
                raise ValueError(seal_problem(recorded))
            previous = recorded["sweep"]
        except ConfigError:
            raise
        except (OSError, ValueError, KeyError, TypeError):
            if not (out / "tasks").is_dir():
                raise ConfigError(f"--resume {out}: no readable sweep.json there; it is not a torchclf sweep "
                                  "folder") from None
            # a damaged sweep.json: the sweep file given now defines the tasks, and each task file is checked
            # against its task's provenance before it counts as finished
            log.warning("resume: %s is damaged; it is rebuilt from the task files that belong to this sweep",
                        out / "sweep.json")
            previous = json.loads(json.dumps(sweep.to_dict()))
        now = json.loads(json.dumps(sweep.to_dict()))
        differing = sorted(k for k, v in now.items() if k not in LOCATION_KEYS and previous.get(k) != v)
        if differing == ["task_provenance"]:  # the same files, resolved differently by this code
            before = previous.get("task_provenance") or {}
            changed = [k for k, v in now["task_provenance"].items() if before.get(k) != v]
            example = next(t for t in sweep.tasks() if task_key(t.cell, t.method, t.seed) == changed[0])
            raise ConfigError(
                f"--resume {out}: {len(changed)} of {len(now['task_provenance'])} tasks resolve differently now "
                f"({_what_differs(out / example.relative_path(), example)}; e.g. cell {example.cell}, {example.method}, "
                f"seed {example.seed}): their finished results would not pool with new ones. Nothing was changed "
                "there; run the sweep into a new --out folder")
        if differing:  # where the files lie may differ (another spelling of the path); their content may not
            raise ConfigError(f"--resume {out}: that sweep differs from this one in {', '.join(differing)}")
    check_writable(out)


def run_sweep(sweep: Sweep, out: str | Path, backend: str = "serial", workers: int | None = None,
              address: str | None = None, resume: bool = False, progress: bool = True) -> dict:
    """Run every task of ``sweep`` not already finished in ``out`` and write the report; returns sweep.json's
    content. An interrupt keeps every finished task (rerun with ``resume=True``)."""
    if backend not in BACKENDS:
        raise ConfigError(f"--backend: expected one of {BACKENDS}, got {backend!r}")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {workers}")
    out = Path(out)
    if backend == "serial":
        return _run(sweep, out, backend, workers, address, resume, progress, None)
    folder_contents(out)  # a bad --out is found before a cluster is started
    startup = connect_ray(address, workers)  # before anything is written
    ray = import_ray()
    try:
        return _run(sweep, out, backend, workers, address, resume, progress, startup)
    finally:
        if ray.is_initialized():  # also where the sweep stopped before its first task
            ray.shutdown()


def _run(sweep: Sweep, out: Path, backend: str, workers: int | None, address: str | None, resume: bool,
         progress: bool, startup: float | None) -> dict:
    """``run_sweep`` once its backend is up."""
    from .report import write_sweep_report

    _prepare(out, sweep, resume)
    tasks = sweep.tasks()
    # a file that is not this task's finished result is replaced only when its rerun is written (the report never
    # pools it: it checks every file against the task's provenance)
    todo = [task for task in tasks if not (resume and finished(out, task))]
    if resume:
        log.info("resume: %d of %d tasks already finished", len(tasks) - len(todo), len(tasks))
    write_json_atomic(out / "sweep.json", seal({"schema": SCHEMA_VERSION, "kind": "sweep", "sweep": sweep.to_dict()}))
    timing_path = out / "timing.json"
    timing = {"runs": [], "tasks": {}}
    if resume and timing_path.exists():  # wall times only: a damaged file is started afresh, never a reason to stop
        try:
            timing = json.loads(timing_path.read_text())
            if not isinstance(timing, dict) or not isinstance(timing.get("runs"), list) or \
                    not isinstance(timing.get("tasks"), dict):
                raise ValueError("not a timing record")
        except (OSError, ValueError) as error:
            log.warning("resume: %s is not readable (%s); its earlier wall times are dropped", timing_path, error)
            timing = {"runs": [], "tasks": {}}
    run = {"backend": backend, "workers": workers, "address": address, "tasks": len(todo), "startup_s": startup}
    timing["runs"].append(run)
    capacity = 1 if backend == "serial" else (workers or os.cpu_count() or 1)
    bar = SweepProgress(len(todo), capacity) if progress and todo else None
    started = time.perf_counter()
    outcomes = serial_outcomes(todo) if backend == "serial" else ray_outcomes(todo)
    try:
        for task, outcome in outcomes:
            failed = "error" in outcome
            result, failure = out / task.relative_path(), out / task.relative_path(".failed.json")
            if failed:
                write_json_atomic(failure, outcome)
            else:
                write_json_atomic(result, seal(outcome["record"]))
                failure.unlink(missing_ok=True)
                timing["tasks"]["/".join(map(str, task.key))] = outcome["timing"]
            run["wall_time_s"] = time.perf_counter() - started
            write_json_atomic(timing_path, timing)
            if bar:
                bar(task, failed)
    except KeyboardInterrupt:
        write_sweep_report(out)  # the report of what finished; the tasks in flight are lost
        raise KeyboardInterrupt(f"sweep interrupted; {out} keeps every finished task") from None
    except OSError as error:  # e.g. a full disk: every task file written before is whole (atomic writes)
        where = f" at {error.filename}" if getattr(error, "filename", None) else ""
        raise ConfigError(f"{out}: cannot write there any more ({error.strerror or error}{where}); every task "
                          f"finished before is kept: fix that and continue with --resume {out}") from None
    finally:
        run["wall_time_s"] = time.perf_counter() - started
        try:
            write_json_atomic(timing_path, timing)
        except OSError:
            pass  # wall times only; the error that matters is raised above
        outcomes.close()
    try:
        return write_sweep_report(out)
    except OSError as error:
        raise ConfigError(f"{out}: cannot write the report there ({error.strerror or error}); every task file is "
                          f"kept: make room and rebuild it with `torchclf table {out}`") from None
