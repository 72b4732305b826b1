"""What a run has not logged yet: its MLflow writes while the store is away, and the file that
keeps them when a training ends before the store takes them (`mcgru sync` logs them later).

A tracking server restarts (a deploy, a crash) and a disk fills up; neither may cost a training
its results. Each request first gets MLflow's own retries (``MLFLOW_HTTP_REQUEST_MAX_RETRIES``,
``MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR``, ``MLFLOW_HTTP_REQUEST_TIMEOUT``: about 4 minutes by
default, a connection refused included). Then:

* during the fit, `BufferedLogger` (the run's Lightning logger) keeps the epoch metrics that did
  not go through and sends them with the next ones, from a thread of its own: the fit never
  waits for the server;
* `retrying` repeats a whole step (opening the run, each of its final writes) with backoff while
  a tracking server does not answer, for up to ``tracking.server_wait_s`` seconds; a local store
  (SQLite, a file) and an error of the request itself (HTTP 4xx, a full local disk) fail at once;
* what is still not logged then (metrics by key and step, the remaining steps) is `Outbox`,
  ``<run checkpoint folder>/outbox.json``, named by `Outbox.report` with the command that logs
  it (`sync_command`).

Re-sending is safe: a metric keeps its timestamp, and MLflow's SQL stores drop a metric that is
already there (same key, step, timestamp and value).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from lightning.pytorch.loggers.logger import Logger
from lightning.pytorch.utilities import rank_zero_only

from mcgru.platform import masking
from mcgru.tracking.store import TAG_PENDING, is_server

OUTBOX_FILE = "outbox.json"
"""The pending writes of a run, in its checkpoint folder."""
FIRST_BACKOFF_S, MAX_BACKOFF_S = 1.0, 10.0
"""`retrying` and `BufferedLogger` wait 1, 2, 4 ... s, at most 10 s, between attempts."""
MAX_BATCH = 1000
"""Metrics per `log_batch` request (MLflow's limit)."""


def store_unreachable(err: BaseException) -> bool:
    """Whether ``err`` says the tracking server did not answer or failed on its side (a refused
    connection, a timeout, HTTP 5xx), so that the same request may succeed later; an error of the
    request itself (HTTP 4xx) or of a local file write is not."""
    import requests
    from mlflow.exceptions import MlflowException

    if isinstance(err, requests.RequestException):  # before OSError, which it subclasses
        response = getattr(err, "response", None)
        return response is None or response.status_code >= 500
    if isinstance(err, MlflowException):
        return err.get_http_status_code() >= 500
    return False


def retrying(step: Callable[[], object], *, tracking_uri: str, wait_s: float, what: str):
    """``step()``, called again with backoff (`FIRST_BACKOFF_S` ... `MAX_BACKOFF_S`) while it
    fails because the tracking server ``tracking_uri`` does not answer (`store_unreachable`),
    for up to ``wait_s`` seconds; its result.

    Raises:
        StoreUnavailable: the server still did not answer after ``wait_s`` s (naming ``what``).
        Any other error of ``step`` at once.
    """
    deadline, backoff = time.monotonic() + wait_s, FIRST_BACKOFF_S
    while True:
        try:
            return step()
        except Exception as err:
            if not (is_server(tracking_uri) and store_unreachable(err)):
                raise
            left = deadline - time.monotonic()
            if left <= 0:
                raise StoreUnavailable(masking.masked(
                    f"the MLflow server {tracking_uri} did not answer {what} within "
                    f"{wait_s:g} s (tracking.server_wait_s): {first_line(err)}")) from err
            time.sleep(min(backoff, left))
            backoff = min(2 * backoff, MAX_BACKOFF_S)


class StoreUnavailable(ConnectionError):
    """A tracking server that did not answer within ``tracking.server_wait_s`` (`retrying`)."""


def first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def metric_entry(key: str, value: float, step: int = 0, timestamp_ms: int | None = None) -> list:
    """``[key, value, timestamp ms, step]``: one metric as `Outbox` keeps it."""
    timestamp_ms = int(time.time() * 1000) if timestamp_ms is None else timestamp_ms
    return [key, float(value), timestamp_ms, int(step)]


def mlflow_metrics(entries: Iterable[list]) -> list:
    from mlflow.entities import Metric

    return [Metric(key, value, timestamp, step) for key, value, timestamp, step in entries]


@dataclasses.dataclass
class Outbox:
    """What run ``run_id`` of ``tracking_uri`` has not logged yet: ``metrics`` (`metric_entry`
    lists), ``tags`` and the names of the final ``steps`` not done (`mcgru.training.publish`'s
    `FINAL_STEPS`), in order; ``predictions``: the test step includes the predictions."""

    run_id: str
    tracking_uri: str
    metrics: list[list] = dataclasses.field(default_factory=list)
    tags: dict[str, str] = dataclasses.field(default_factory=dict)
    steps: list[str] = dataclasses.field(default_factory=list)
    predictions: bool = False

    @property
    def empty(self) -> bool:
        return not (self.metrics or self.tags or self.steps)

    @staticmethod
    def path(folder: str | Path) -> Path:
        return Path(folder) / OUTBOX_FILE

    @classmethod
    def load(cls, folder: str | Path) -> Outbox | None:
        """The outbox of a run's checkpoint folder, None if it has none."""
        path = cls.path(folder)
        if not path.is_file():
            return None
        try:
            return cls(**json.loads(path.read_text()))
        except (ValueError, TypeError) as err:
            raise ValueError(f"{path} is not an mcgru outbox ({first_line(err)})") from None

    def save(self, folder: str | Path) -> None:
        """Write it, the store's credentials masked (temporary file, then rename: a failed
        write leaves the previous one), or remove the file when nothing is pending."""
        path = self.path(folder)
        if self.empty:
            path.unlink(missing_ok=True)
            return
        temporary = path.with_name(path.name + ".tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            temporary.write_text(json.dumps(dataclasses.asdict(self)
                                            | {"tracking_uri": masking.masked(self.tracking_uri)}))
            os.replace(temporary, path)
        except OSError as err:
            temporary.unlink(missing_ok=True)
            raise OSError(err.errno, err.strerror, str(path)) from None

    def report(self, folder: str | Path, reason: str, command: str) -> str:
        """Lines that say exactly what is not logged (metrics by key and steps, the steps left),
        why, where it is kept and the command that logs it."""
        steps: dict[str, list[int]] = {}
        for key, _, _, step in self.metrics:
            steps.setdefault(key, []).append(step)
        lines = [f"run {self.run_id} is not complete in {self.tracking_uri}: {reason}"]
        if steps:
            lines.append("  metrics not logged: " + "; ".join(
                f"{key} at step{'s' if len(set(s)) > 1 else ''} {', '.join(map(str, sorted(set(s))))}"
                for key, s in steps.items()))
        if self.tags:
            lines.append(f"  tags not logged: {', '.join(self.tags)}")
        if self.steps:
            lines.append(f"  not done: {', '.join(self.steps)}")
        lines += [f"  kept in {Path(folder)} ({OUTBOX_FILE}, the checkpoints)",
                  f"  log them once the store is back: {command}"]
        return masking.masked("\n".join(lines))


def sync_command(run_id: str, checkpoint_root: str | Path) -> str:
    """The command that logs a run's outbox (`mcgru sync`)."""
    import shlex

    return shlex.join(["mcgru", "sync", run_id, "--checkpoint-dir", str(checkpoint_root)])


def publish(client, pending: Outbox, folder: str | Path, steps: dict[str, Callable[[], object]], *,
            tracking_uri: str, wait_s: float) -> bool:
    """Log ``pending`` to its run: its metrics and tags, then its ``steps`` in order (each named
    step of ``pending.steps`` made by its callable of ``steps``), each retried for up to
    ``wait_s`` s while the tracking server does not answer (`retrying`). Whatever fails then (or
    at once, a local store or a local file) stays in ``folder``'s outbox; the run is marked FAILED
    with tag `mcgru.tracking.TAG_PENDING` where the store still answers, and a message says what
    is not logged and how to log it. Whether everything is logged."""
    from mlflow.entities import RunTag
    from mlflow.exceptions import MlflowException

    folder, run_id = Path(folder), pending.run_id
    again = functools.partial(retrying, tracking_uri=tracking_uri, wait_s=wait_s)
    try:
        for start in range(0, len(pending.metrics), MAX_BATCH):
            chunk = pending.metrics[start:start + MAX_BATCH]
            again(lambda: client.log_batch(run_id, metrics=mlflow_metrics(chunk)), what="the run's metrics")
        if pending.tags:
            tags = [RunTag(k, v) for k, v in pending.tags.items()]
            again(lambda: client.log_batch(run_id, tags=tags), what="the run's tags")
        pending.metrics, pending.tags = [], {}
        while pending.steps:
            again(steps[pending.steps[0]], what=pending.steps[0])
            pending.steps.pop(0)
    except (OSError, MlflowException) as err:
        command = sync_command(run_id, folder.parent)
        try:
            pending.save(folder)
        except OSError as kept:
            command = f"(nothing could be kept: {kept}) --resume {run_id} once there is space"
        message = pending.report(folder, first_line(err), command)
        if not isinstance(err, StoreUnavailable):  # the store answers: say so in the run itself
            try:
                client.set_tag(run_id, TAG_PENDING, message[:5000])
                client.set_terminated(run_id, "FAILED")
            except (OSError, MlflowException):
                pass
        print(message, file=sys.stderr)
        return False
    pending.save(folder)  # nothing pending: the file goes
    return True


QUIETED_LOGGERS = ("mlflow.store.db.utils",)
"""MLflow loggers that log a failed database write with its traceback before raising it: not
shown for the sender's writes, which it keeps and sends again."""
SENDER_PREFIX = "mcgru-sender-"


class _SenderErrors(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.threadName.startswith(SENDER_PREFIX)


class BufferedLogger(Logger):
    """The run's Lightning logger: epoch metrics (and tags) go to run ``run_id`` from a thread of
    its own, in order, each batch with MLflow's own retries; a batch that fails stays queued
    (and is kept in the run's `Outbox` file) and is sent again with the next ones after a backoff.

    `finalize` (end of the fit) waits for the queue to be sent, or for the first attempt that
    fails after it, and leaves what is unsent in the outbox (`mcgru.training` sends it then, with
    the test results). Params are not logged here: `mcgru.tracking.open_run` logs the config once.
    A queue left in the run's outbox by an earlier attempt (a resumed run) is sent first.
    """

    def __init__(self, tracking_uri: str, run_id: str, folder: str | Path):
        super().__init__()
        self.tracking_uri, self.run_id, self.folder = tracking_uri, run_id, Path(folder)
        self._start()

    def _start(self) -> None:
        earlier = Outbox.load(self.folder)
        self._metrics: list[list] = earlier.metrics if earlier else []
        self._tags: dict[str, str] = earlier.tags if earlier else {}
        self._wake = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._failed = False  # the last attempt failed

    def __getstate__(self) -> dict:  # ddp_spawn pickles the trainer: no thread, lock or queue
        return {key: value for key, value in self.__dict__.items() if not key.startswith("_")}

    def __setstate__(self, state: dict) -> None:
        super().__init__()
        self.__dict__.update(state)
        self._start()

    @property
    def name(self) -> str:
        return "mlflow"

    @property
    def version(self) -> str:
        return self.run_id

    @rank_zero_only
    def log_hyperparams(self, params, *args, **kwargs) -> None:
        pass

    @rank_zero_only
    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        timestamp = int(time.time() * 1000)
        self._queue([metric_entry(k, v, step or 0, timestamp) for k, v in metrics.items()], {})

    @rank_zero_only
    def set_tag(self, key: str, value: str) -> None:
        """Queue a run tag; `flush` waits for it (e.g. before raising in a spawned process)."""
        self._queue([], {key: value})

    def _queue(self, metrics: list[list], tags: dict[str, str]) -> None:
        with self._wake:
            self._metrics += metrics
            self._tags.update(tags)
            self._failed = False  # `flush` waits for the attempt that includes these
            if self._thread is None:
                self._thread = threading.Thread(target=self._send, name=SENDER_PREFIX + self.run_id, daemon=True)
                self._thread.start()
            self._wake.notify_all()

    @rank_zero_only
    def flush(self) -> None:
        """Wait until the queue is sent or an attempt to send it has failed (the queue is then in
        the outbox file)."""
        with self._wake:
            while (self._metrics or self._tags) and not self._failed and self._thread is not None \
                    and self._thread.is_alive():
                self._wake.wait(1.0)

    @rank_zero_only
    def finalize(self, status: str) -> None:
        """Stop the sender (see the class) and leave what is unsent in the outbox (and in
        `pending`, where the file cannot be written)."""
        with self._wake:
            self._stopping = True
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join()
        with self._wake:
            self._keep()

    def pending(self) -> tuple[list[list], dict[str, str]]:
        """The metrics and tags not sent yet."""
        with self._wake:
            return list(self._metrics), dict(self._tags)

    def _keep(self) -> None:
        """The unsent queue into the outbox file (the caller holds the lock); a file that cannot
        be written leaves the queue in memory only (`pending`)."""
        outbox = Outbox.load(self.folder) or Outbox(self.run_id, self.tracking_uri)
        outbox.metrics, outbox.tags = list(self._metrics), dict(self._tags)
        try:
            outbox.save(self.folder)
        except OSError:
            pass  # a full disk: the queue stays in memory, for this process to send (`pending`)

    def _send(self) -> None:
        from mlflow.entities import RunTag
        from mlflow.tracking import MlflowClient

        for name in QUIETED_LOGGERS:
            if not any(isinstance(f, _SenderErrors) for f in logging.getLogger(name).filters):
                logging.getLogger(name).addFilter(_SenderErrors())
        client = MlflowClient(self.tracking_uri)
        backoff = FIRST_BACKOFF_S
        while True:
            with self._wake:
                while not (self._metrics or self._tags or self._stopping):
                    self._wake.wait()
                if not (self._metrics or self._tags):
                    return
                metrics, tags = self._metrics[:MAX_BATCH], dict(self._tags)
            try:
                client.log_batch(self.run_id, metrics=mlflow_metrics(metrics),
                                 tags=[RunTag(k, v) for k, v in tags.items()])
            except Exception:  # the server away, a full disk of a local store ...
                with self._wake:
                    self._failed = True
                    self._wake.notify_all()
                    if self._stopping:
                        return
                    self._keep()
                    self._wake.wait(backoff)
                backoff = min(2 * backoff, MAX_BACKOFF_S)
                continue
            with self._wake:
                del self._metrics[:len(metrics)]
                for key, value in tags.items():
                    if self._tags.get(key) == value:
                        del self._tags[key]
                self._failed = False
                if not (self._metrics or self._tags):
                    self._keep()  # nothing pending any more: no outbox file left behind
                self._wake.notify_all()
            backoff = FIRST_BACKOFF_S

