"""Analyses as tasks on a Dask distributed cluster: the executor behind ``scheduler=`` of
`mcgru.simulate.runner.run` (the simulators that run one analysis per process, e.g. the column).

Same contract as the local pool of `mcgru.simulate.runner`: an iterator of (row, responses,
status, reason), exactly once per row, in completion order, so the dataset build saves its parts
(and resumes) exactly as it does with the local pool.

* One task per analysis, run by `_task` in a Dask worker process. OpenSees keeps one model per
  process, so a process runs one analysis at a time (a process-wide lock: a worker started
  with several threads runs its analyses one after the other; start workers with
  ``--nthreads 1`` and as many processes as cores, ``--nworkers N``).
* Time limits: the analysis's own per-step wall-clock limit (``time_limit_s`` -> "timeout") runs
  inside the task as it does in a pool worker. The watchdog of the local pool has its twin
  here: each task announces its start (a worker event, after taking the lock); a task still
  running ``deadline_s`` after its start (a hang inside OpenSees that the per-step check cannot
  see) is reported "timeout", cancelled, and its worker restarted by its nanny.
* A worker process that dies takes its running task with it: the scheduler runs that task again
  on another worker (Dask's ``distributed.scheduler.allowed-failures``, 3 by default); a task
  whose workers died more often than that is reported "failed".
* Interrupted (Ctrl-C, an exception in the consumer, the iterator closed): the remaining tasks
  are cancelled; the finished ones were yielded and are saved by the build.

Workers need mcgru installed (the same version): tasks refer to its functions by name.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence

import numpy as np

_log = logging.getLogger("mcgru.simulate")
STARTED_TOPIC = "mcgru-analysis-started"
_ONE_MODEL = threading.Lock()  # per worker process: OpenSees holds one model
_configured = False


def _task(run: Callable, init: Callable | None, token: str, index: int, args: tuple, options: dict):
    """In a Dask worker: run one analysis under the process's lock, announcing its start;
    ``init()`` first, once per process (as the local pool's worker initializer)."""
    from distributed import get_worker

    global _configured
    with _ONE_MODEL:
        if not _configured and init is not None:
            init()
        _configured = True
        worker = get_worker()
        worker.log_event(STARTED_TOPIC, {"token": token, "index": index, "worker": worker.address})
        return run(*args, **options)


def connect(scheduler):
    """(client, whether we opened it) for a scheduler address or an existing Client."""
    try:
        from distributed import Client
    except ImportError:
        raise ValueError("running analyses on a Dask scheduler needs dask[distributed]: "
                         "pip install 'mcgru[cluster]'") from None
    if isinstance(scheduler, Client):
        return scheduler, False
    try:
        return Client(str(scheduler), timeout=30), True
    except (OSError, TimeoutError) as err:
        raise ValueError(f"cannot reach the Dask scheduler {scheduler!r}: {err}") from None


def iterate(run: Callable, ag: np.ndarray, dt: float, structures: Sequence[dict[str, float]],
            options: dict, scheduler, *, deadline_s: float, init: Callable | None = None,
            ) -> Iterator[tuple[int, np.ndarray, str, str]]:
    """Submit ``run(ag[i], dt, structures[i], **options)`` for every row to the
    cluster of ``scheduler`` (an address or a `distributed.Client`); yield (row, responses,
    status, reason) as the tasks finish. ``init()`` runs once in each worker process before its
    first analysis. The client is connected here (ValueError if it cannot be), so a bad address
    fails before any work."""
    client, opened = connect(scheduler)
    return _results(client, opened, run, init, ag, dt, structures, options, deadline_s)


def _results(client, opened, run, init, ag, dt, structures, options, deadline_s):
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    token = uuid.uuid4().hex[:12]
    futures = {
        client.submit(_task, run, init, token, index,
                      (ag[index], dt, structures[index]), options,
                      key=f"mcgru-analysis-{token}-{index}", pure=False): index
        for index in range(ag.shape[0])
    }
    pending = as_completed(futures)
    started: dict[int, tuple[float, str]] = {}  # index -> (monotonic time seen, worker address)
    seen_events = 0
    done: set[int] = set()
    try:
        while len(done) < len(futures):
            finished = pending.next_batch(block=False) if pending.has_ready() else []
            for future in finished:
                index = futures[future]
                if index in done:
                    continue
                done.add(index)
                if future.status == "finished":
                    responses, status, reason = future.result()
                    yield index, responses, status, reason
                else:
                    error = future.exception() if future.status == "error" else None
                    if not isinstance(error, KilledWorker):
                        raise error or RuntimeError(f"analysis {index} was {future.status} on the cluster")
                    yield index, np.full(ag.shape[1], np.nan), "failed", (
                        "the Dask worker processes running it died (more often than the "
                        "scheduler's distributed.scheduler.allowed-failures)")
            if finished:
                continue
            events = client.get_events(STARTED_TOPIC)
            for _, message in events[seen_events:]:
                if message.get("token") == token and message["index"] not in started:
                    started[message["index"]] = (time.monotonic(), message["worker"])
            seen_events = len(events)
            now = time.monotonic()
            for index, (since, worker) in list(started.items()):
                if index not in done and now - since > deadline_s:
                    done.add(index)
                    future = next(f for f, i in futures.items() if i == index)
                    future.cancel()
                    _restart(client, worker)
                    yield index, np.full(ag.shape[1], np.nan), "timeout", (
                        f"killed: still running {deadline_s:g} s after its start")
            time.sleep(0.25)
    finally:
        remaining = [f for f, i in futures.items() if i not in done]
        if remaining:
            client.cancel(remaining)
        if opened:
            client.close()


def _restart(client, worker: str) -> None:
    """Restart the worker process stuck in an analysis (its nanny starts a fresh one)."""
    try:
        client.restart_workers([worker], timeout=60, raise_for_error=False)
    except Exception as err:  # no nanny, or gone already: its analyses wait for another worker
        _log.warning("could not restart the Dask worker %s stuck in an analysis: %s", worker, err)
