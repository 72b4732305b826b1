"""One runner for every simulator whose analyses are processes of their own (OpenSees keeps one
global model per process): a local process pool with a watchdog, or a Dask distributed cluster.

The simulator gives an *analysis*, a module-level (picklable) function run in a worker process:

    analysis(ground_acceleration [T] m/s², dt s, structure {input: float}, **options)
        -> (responses [T, R] (or [T] for one response), status, reason)

with its own time limit per step and, where it has one, its own retry ladder (the OpenSees
models' `mcgru.simulate._opensees.RETRY_LADDER`): the runner sees only the outcome. `run`
submits one analysis per row of ``structure`` ({input: [n]}) and yields (row, responses, status,
reason) as each completes, exactly once per row, in any order, so the dataset build saves its
resumable parts as they come.

* Local pool (``ProcessPoolExecutor``, "spawn" context: a calling script needs
  ``if __name__ == "__main__":``), one analysis per task; ``init()`` runs once in each worker
  process (e.g. importing OpenSees and silencing its log).
* Watchdog: a worker still busy with one analysis `WATCHDOG_GRACE_S` after its ``time_limit_s``
  (a hang inside native code that the analysis' own clock check cannot see) is killed and the
  analysis reported "timeout". A dead worker takes the whole pool down: analyses that were
  running are run once more (the dead worker may have been a neighbour's) and "failed" if a pool
  dies under them a second time; queued ones simply rerun.
* ``scheduler``: a Dask distributed scheduler's address or a `distributed.Client`; the same
  contract, watchdog and statuses on that cluster's workers (`mcgru.simulate._dask`).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import signal
import time
from collections.abc import Callable, Iterator, Mapping

import numpy as np

from mcgru.platform.cores import usable_cores

WATCHDOG_GRACE_S = 30.0
"""A worker still busy with one analysis this long after its time limit is killed; the analysis
is reported as "timeout"."""

_started = None  # per worker: SimpleQueue announcing (pid, index, monotonic start time)


def run(analysis: Callable, ground_acceleration: np.ndarray, dt: float, structure: Mapping[str, np.ndarray],
        options: dict, *, time_limit_s: float, workers: int | None = None, scheduler=None,
        init: Callable | None = None) -> Iterator[tuple[int, np.ndarray, str, str]]:
    """Run ``analysis`` on every row in worker processes (or on ``scheduler``'s cluster).

    Args:
        analysis: see the module docstring; ``options`` are passed to it as keywords.
        ground_acceleration: [n, T] m/s², checked by the simulator.
        dt: the records' sample interval (s), passed to every analysis.
        structure: {input name: [n]}, one structure per row.
        options: the analysis' keyword arguments, the same for every row.
        time_limit_s: the analysis' own wall-clock limit (s); the watchdog acts
            `WATCHDOG_GRACE_S` after it.
        workers: local worker processes (default the cores this process may use, `mcgru.platform.cores`;
            at most n); unused with a scheduler.
        scheduler: None (the local pool), or a Dask distributed scheduler's address (``tcp://host:8786``) or a
            `distributed.Client` (`mcgru.simulate._dask`).
        init: run once in every worker process before its first analysis.

    Returns:
        An iterator of (row, responses, status, reason), exactly once per row.
    """
    deadline_s = time_limit_s + WATCHDOG_GRACE_S
    if scheduler is not None:
        from mcgru.simulate import _dask

        rows = [row(structure, index) for index in range(ground_acceleration.shape[0])]
        return _dask.iterate(analysis, ground_acceleration, dt, rows, options, scheduler,
                             deadline_s=deadline_s, init=init)
    n_workers = min(int(workers or usable_cores()), ground_acceleration.shape[0])
    return _iterate(analysis, ground_acceleration, dt, structure, options, n_workers, deadline_s, init)


def row(structure: Mapping[str, np.ndarray], index: int) -> dict[str, float]:
    """The structure of one row: {input: float}."""
    return {name: float(values[index]) for name, values in structure.items()}


# --- worker side -------------------------------------------------------------------------------

def _init_worker(started, init) -> None:
    global _started
    _started = started
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is handled by the parent
    if init is not None:
        init()


def _run_one(analysis, index: int, ag: np.ndarray, dt: float, structure: dict, options: dict):
    _started.put((os.getpid(), index, time.monotonic()))
    return (index, *analysis(ag, dt, structure, **options))


# --- parent side -------------------------------------------------------------------------------

def _iterate(analysis, ag, dt, structure, options, n_workers, deadline_s, init):
    """Pool rounds: a round ends when all its analyses are done or a worker process dies."""
    context = multiprocessing.get_context("spawn")
    pending = set(range(ag.shape[0]))
    in_flight_at_break: dict[int, int] = {}  # index -> pool breaks it was running during
    while pending:
        n_pending_at_start = len(pending)
        started = context.SimpleQueue()
        pool = cf.ProcessPoolExecutor(n_workers, mp_context=context, initializer=_init_worker,
                                      initargs=(started, init))
        futures = [pool.submit(_run_one, analysis, i, ag[i], dt, row(structure, i), options)
                   for i in sorted(pending)]
        running: dict[int, tuple[int, float]] = {}  # index -> (worker pid, start time)
        killed: set[int] = set()
        broken = False
        try:
            not_done = set(futures)
            while not_done and not broken:
                done, not_done = cf.wait(not_done, timeout=1.0, return_when=cf.FIRST_COMPLETED)
                while not started.empty():
                    pid, index, t0 = started.get()
                    running[index] = (pid, t0)
                for future in done:
                    try:
                        index, responses, status, reason = future.result()
                    except cf.process.BrokenProcessPool:
                        broken = True
                        continue
                    pending.discard(index)
                    running.pop(index, None)
                    yield index, responses, status, reason
                now = time.monotonic()
                for index, (pid, t0) in running.items():
                    if index not in killed and now - t0 > deadline_s:
                        killed.add(index)
                        os.kill(pid, signal.SIGKILL)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        while not started.empty():
            pid, index, t0 = started.get()
            running[index] = (pid, t0)
        started.close()
        if not broken:
            continue
        if not running and len(pending) == n_pending_at_start:
            setup = "" if init is None else (
                f"the worker setup {init.__module__}.{init.__qualname__}() fails in a fresh process (try "
                f"`python -c 'import {init.__module__} as m; m.{init.__qualname__}()'`), or ")
            raise RuntimeError(
                f"the analysis worker processes died before starting any analysis: either {setup}the "
                "calling script lacks an `if __name__ == \"__main__\":` guard (spawn start method) or "
                "comes through stdin")
        for index in sorted(set(running) & pending):
            in_flight_at_break[index] = in_flight_at_break.get(index, 0) + 1
            if index in killed:
                status, reason = "timeout", f"killed: still running {deadline_s:g} s after its start"
            elif in_flight_at_break[index] >= 2:
                status, reason = "failed", "a worker process died twice while this analysis ran"
            else:
                continue
            pending.discard(index)
            yield index, np.full(ag.shape[1], np.nan), status, reason
