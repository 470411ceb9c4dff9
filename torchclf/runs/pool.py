"""A run's (method, seed) simulations in worker processes, one torch thread each, every core busy.

A simulation is a pure function of its config, method and seed (common random numbers from the seed, CPU
arithmetic on one thread), so a worker returns exactly the ``SimulationResult`` that the driver would have
computed itself, as plain lists (``SimulationResult.to_dict``, lossless). Only the driver writes files, each as
soon as its simulation returns. Workers are spawned (not forked): nothing of the driver's torch state (threads,
compiled code, generators) leaks into them, and each exits when the driver does.

What can go wrong, and what is kept:

- a simulation raises: the simulations still running finish and are written, the others do not start, and the
  error is raised;
- an interrupt (Ctrl-C, or SIGINT to the driver): the running simulations are interrupted and hand over what
  they have (an incomplete simulation, as in-process), the others do not start; a second interrupt stops
  waiting for them;
- a worker dies (killed, out of memory): the pool cannot go on; ``WorkerLost`` names every simulation that did
  not finish, and every one that finished is written, for ``--resume``.
"""

from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.connection
import os
import queue
import signal
import threading
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Callable

log = logging.getLogger(__name__)

WORKER_THREADS = 1
"""Torch threads per worker process: the cores are shared out by processes, not threads."""
WORKERS_VARIABLE = "TORCHCLF_WORKERS"
"""The environment variable that sets the default of ``--workers`` (e.g. 1 inside a job that is itself one of many)."""


class WorkerLost(RuntimeError):
    """A worker process died mid-task; the simulations that finished are written, ``--resume`` finishes the rest."""


def check_workers(workers) -> int:
    """``workers`` as a positive int, or ValueError naming the problem."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"--workers: must be a whole number >= 1, got {workers!r}")
    return workers


def default_workers(device: str = "cpu") -> int:
    """1 for a run on an accelerator (one process plans on it); else ``TORCHCLF_WORKERS`` where it is set, else the
    cores this process may run on."""
    if device != "cpu":
        return 1
    given = os.environ.get(WORKERS_VARIABLE)
    if given is not None:
        try:
            return check_workers(int(given))
        except ValueError:
            raise ValueError(f"{WORKERS_VARIABLE}={given!r}: must be a whole number >= 1") from None
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # not Linux
        return max(os.cpu_count() or 1, 1)


_progress = None  # the worker's end of the progress queue
_stop = None  # set by the driver: a simulation not started yet does not start


def _start_worker(progress, stop, level: int) -> None:
    """A worker's set-up: one torch thread; Ctrl-C reaches only a running simulation (``_simulate``); the driver's
    log level; and an exit as soon as the driver is gone (killed or not), so that no worker outlives it."""
    global _progress, _stop
    import torch

    torch.set_num_threads(WORKER_THREADS)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=level, format="%(message)s")
    progress.cancel_join_thread()  # a worker's exit never waits on progress lines the driver no longer reads
    _progress, _stop = progress, stop
    parent = multiprocessing.parent_process()
    if parent is not None:
        def leave_with_the_driver() -> None:
            multiprocessing.connection.wait([parent.sentinel])
            os._exit(1)
        threading.Thread(target=leave_with_the_driver, daemon=True).start()


def _simulate(config, label: str, seed: int):
    """One simulation in a worker -> (``SimulationResult.to_dict()``, seconds), or None if the driver stopped the
    run before it started."""
    import time

    from .experiment import methods_of, run_method

    if _stop is not None and _stop.is_set():
        return None
    system = config.make_system()
    method = next(m for m in methods_of(config) if m.label == label)
    planner = method.build(system.model)

    def report(done: int, steps: int, stops: int) -> None:
        if _progress is not None:
            _progress.put((label, seed, done, steps, stops))

    started = time.perf_counter()
    signal.signal(signal.SIGINT, signal.default_int_handler)  # simulate returns what it has on an interrupt
    try:
        result = run_method(config, method, seed, system=system, planner=planner, progress=report)
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    return result.to_dict(), time.perf_counter() - started


Finish = Callable[[str, int, object, float], bool]
"""(method label, seed, SimulationResult, seconds) -> whether the simulation is complete (False: interrupted)."""


def run_in_workers(config, tasks: list[tuple[str, int]], workers: int, finish: Finish,
                   progress: Callable[[str, int], Callable] | None = None) -> None:
    """Simulate ``tasks`` [(method label, seed)] of ``config`` on ``workers`` processes, started in the given order
    (put the longest first), calling ``finish(label, seed, result, seconds)`` in the driver as each returns.
    ``progress(label, seed)`` makes each task's progress callback ``(done, steps, stops)``, once per task, in the
    driver. An incomplete simulation (``finish`` returns False) stops the run as an interrupt does."""
    from ..sim.closed_loop import SimulationResult

    context = multiprocessing.get_context("spawn")
    updates, stop = context.Queue(), context.Event()
    relaying = threading.Event()

    def relay() -> None:  # the workers' progress, drawn by the driver; a failing bar never stops the draining
        bars: dict = {}
        while not relaying.is_set() or not updates.empty():
            try:
                label, seed, done, steps, stops = updates.get(timeout=0.1)
            except (queue.Empty, EOFError, OSError):
                continue
            if progress is None:
                continue
            try:
                if (label, seed) not in bars:
                    bars[label, seed] = progress(label, seed)
                bars[label, seed](done, steps, stops)
            except Exception as error:  # noqa: BLE001 - progress is cosmetic
                log.debug("progress line failed: %s", error)

    thread = threading.Thread(target=relay, daemon=True)
    thread.start()
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=context, initializer=_start_worker,
                               initargs=(updates, stop, logging.getLogger().getEffectiveLevel()))
    futures: dict = {}
    handled: set = set()
    cut: list[str] = []  # the simulations that returned interrupted

    def take(future) -> None:
        """Hand a successful future's result to ``finish`` (the future's error if it failed)."""
        handled.add(future)
        outcome = future.result()
        if outcome is None:  # stopped before it started
            return
        label, seed = futures[future]
        record, seconds = outcome
        if not finish(label, seed, SimulationResult.from_dict(record), seconds):
            cut.append(f"{label} seed {seed}")

    def interrupted() -> KeyboardInterrupt:
        return KeyboardInterrupt("interrupted" + (f" during {', '.join(cut)}" if cut else ""))

    try:
        for label, seed in tasks:
            futures[pool.submit(_simulate, config, label, seed)] = (label, seed)
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            error, lost = None, False
            for future in sorted(done, key=lambda f: tasks.index(futures[f])):  # the whole batch, then its error
                try:
                    take(future)
                except BrokenProcessPool:
                    lost = True
                except BaseException as raised:  # noqa: BLE001 - the first error of the batch is raised below
                    error = error or raised
            if lost:
                raise WorkerLost("a worker process died (killed, or out of memory) while simulating; not finished: "
                                 + ", ".join(f"{label} seed {seed}" for f, (label, seed) in futures.items()
                                             if f not in handled or f.exception() is not None)
                                 + "; every simulation that finished is written")
            if error is not None:
                raise error
            if cut:
                raise interrupted()
    except BaseException as error:
        processes = list((getattr(pool, "_processes", None) or {}).values())  # shutdown forgets them
        stop.set()
        pool.shutdown(wait=False, cancel_futures=True)
        if isinstance(error, KeyboardInterrupt):
            _interrupt(processes)
        for future in sorted(set(futures) - handled, key=lambda f: tasks.index(futures[f])):
            if future.cancelled():
                continue
            try:  # a second interrupt stops the waiting; whatever else fails, the first error is the one raised
                take(future)
            except Exception:  # noqa: BLE001
                continue
            except KeyboardInterrupt:
                if future.done():  # the worker's own interrupt, outside its simulation: nothing to write
                    continue
                raise interrupted() from None
        if isinstance(error, KeyboardInterrupt):
            raise interrupted() from None
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        relaying.set()
        thread.join(timeout=5)


def _interrupt(processes) -> None:
    """SIGINT to the worker processes: a running simulation returns what it has, as it does in-process; an idle
    worker ignores it."""
    for process in processes:
        if process.is_alive():
            try:
                os.kill(process.pid, signal.SIGINT)
            except OSError:
                pass
