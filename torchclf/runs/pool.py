"""A run's (method, seed) simulations in worker processes, one torch thread each, every core busy.

A simulation is a pure function of its config, method and seed (common random numbers from the seed, CPU
arithmetic on one thread), so a worker returns exactly the ``SimulationResult`` that the driver would have
computed itself; only the driver writes files, each as soon as its simulation returns. Workers are spawned
(not forked): nothing of the driver's torch state (threads, compiled code, generators) leaks into them.

What can go wrong, and what is kept:

- a simulation raises: the other running ones finish and are handed over, the pending ones are cancelled,
  and the error is raised;
- an interrupt (Ctrl-C, or SIGINT to the driver): the running workers are interrupted too and hand over
  what they have (an incomplete simulation, as in-process), the pending ones are cancelled;
- a worker dies (killed, out of memory): the pool cannot go on; ``WorkerLost`` names the simulations that
  did not finish, and everything that finished before is on disk for ``--resume``.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import signal
import threading
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Callable

WORKER_THREADS = 1
"""Torch threads per worker process: the cores are shared out by processes, not threads."""


class WorkerLost(RuntimeError):
    """A worker process died mid-task; the simulations that finished are written, ``--resume`` finishes the rest."""


WORKERS_VARIABLE = "TORCHCLF_WORKERS"
"""The environment variable that sets the default of ``--workers`` (e.g. 1 inside a job that is itself one of many)."""


def default_workers() -> int:
    """``TORCHCLF_WORKERS`` where it is set, else the cores this process may run on."""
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


def check_workers(workers) -> int:
    """``workers`` as a positive int, or ValueError naming the problem."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"--workers: must be a whole number >= 1, got {workers!r}")
    return workers


_progress: "multiprocessing.Queue | None" = None


def _start_worker(progress) -> None:
    """A worker's set-up: one torch thread, and where to send its progress."""
    global _progress
    import torch

    torch.set_num_threads(WORKER_THREADS)
    _progress = progress


def _simulate(config, label: str, seed: int):
    """One simulation in a worker -> (SimulationResult, seconds)."""
    import time

    from .experiment import methods_of, run_method

    system = config.make_system()
    method = next(m for m in methods_of(config) if m.label == label)
    planner = method.build(system.model)

    def report(done: int, steps: int, stops: int) -> None:
        if _progress is not None:
            _progress.put((label, seed, done, steps, stops))

    started = time.perf_counter()
    result = run_method(config, method, seed, system=system, planner=planner, progress=report)
    return result, time.perf_counter() - started


def run_in_workers(config, tasks: list[tuple[str, int]], workers: int,
                   finish: Callable[[str, int, object, float], None],
                   progress: Callable[[str, int], Callable] | None = None) -> None:
    """Simulate ``tasks`` [(method label, seed)] of ``config`` on ``workers`` processes, in the given order (put
    the longest first), calling ``finish(label, seed, result, seconds)`` in the driver as each returns.
    ``progress(label, seed)`` gives each task's progress callback ``(done, steps, stops)`` in the driver."""
    context = multiprocessing.get_context("spawn")
    updates = context.Queue()
    bars: dict = {}
    relaying = threading.Event()

    def relay() -> None:  # the workers' progress, drawn by the driver
        while not relaying.is_set() or not updates.empty():
            try:
                label, seed, done, steps, stops = updates.get(timeout=0.1)
            except (queue.Empty, EOFError, OSError):
                continue
            if progress is not None:
                bars.setdefault((label, seed), progress(label, seed))(done, steps, stops)

    thread = threading.Thread(target=relay, daemon=True)
    thread.start()
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=context,
                               initializer=_start_worker, initargs=(updates,))
    futures = {pool.submit(_simulate, config, label, seed): (label, seed) for label, seed in tasks}
    pending = set(futures)
    try:
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                label, seed = futures[future]
                result, seconds = _outcome(future, futures, pending)
                finish(label, seed, result, seconds)
    except BaseException as error:
        for future in pending:
            future.cancel()
        if isinstance(error, KeyboardInterrupt):
            _interrupt(pool)
        _hand_over(futures, pending, finish)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        relaying.set()
        thread.join(timeout=5)


def _outcome(future, futures: dict, pending: set):
    try:
        return future.result()
    except BrokenProcessPool:
        lost = sorted({futures[f] for f in (future, *pending)})
        raise WorkerLost("a worker process died (killed, or out of memory) while simulating; not finished: "
                         + ", ".join(f"{label} seed {seed}" for label, seed in lost)
                         + "; every simulation that finished is written") from None


def _interrupt(pool: ProcessPoolExecutor) -> None:
    """SIGINT to the running workers: each simulation returns what it has, as it does in-process."""
    for process in list(getattr(pool, "_processes", {}).values()):
        if process.is_alive():
            try:
                os.kill(process.pid, signal.SIGINT)
            except OSError:
                pass


def _hand_over(futures: dict, pending: set, finish) -> None:
    """After a failure: ``finish`` every simulation still running that returns a result (no finished work is lost)."""
    for future in pending:
        if future.cancelled():
            continue
        try:
            result, seconds = future.result()
        except BaseException:  # noqa: BLE001 - the first error is the one raised
            continue
        label, seed = futures[future]
        try:
            finish(label, seed, result, seconds)
        except BaseException:  # noqa: BLE001 - e.g. an interrupted simulation: written, and the first error raised
            continue
