"""Optuna storages: the default SQLite file, or a PostgreSQL server that processes on several
machines share; a study-wide trial budget and time budget enforced by the storage itself.

`budget` is the number of trials the study may create from its sampler: the default's queued
trials and rung 0's other configurations (`mcgru.tuning.study`), over every process of every
machine, all states (COMPLETE, FAIL, and the RUNNING and WAITING ones that will end in one of
those). A trial is created only under a lock that the storage's users share, after counting the study's trials
there (`StudyStorage._create_new_trial`), so no two processes can both take the last slot:

* SQLite (one machine): the file lock ``<db>.trials.lock`` next to the database;
* PostgreSQL (any number of machines): the advisory lock ``pg_advisory_lock(TRIALS_KEY,
  study_id)``, held on its own connection while counting and creating; the server releases it
  when the holder's connection ends, so a killed process cannot leave it taken.

Other databases are refused: their lock is not implemented (nor tested) here.

`--timeout S` is the study's wall-clock budget: its deadline is a study user attribute
(`DEADLINE_ATTR`, set by `share_deadline` under the same lock), so every process of every
machine stops at one deadline; under that lock no trial is created once less than
`min_trial_s` is left before it.

Trials send a heartbeat every `heartbeat_s` seconds; one whose heartbeat is older than
``3 * heartbeat_s`` (its process was killed, or its machine lost) is marked FAIL by the next
process that starts a trial or a `tune` call, and its MLflow run FAILED (`on_stale`).

A PostgreSQL server that goes away (a restart, a crash, a network blip) stops nothing: every
storage call that finds it unreachable is retried with backoff (0.5 s doubling to 5 s) for up
to `wait_s` seconds (`STORAGE_WAIT_S`), on a fresh connection, so running trials wait and go
on (their reports, heartbeats and final states included) and no process marks another's trial
FAIL for a heartbeat the server could not receive: a trial's heartbeat counts as fresh for
``3 * heartbeat_s`` after the server (re)started (`pg_postmaster_start_time`). Only a server
away longer than `wait_s` fails the call (one line naming the storage).
"""

from __future__ import annotations

import contextlib
import datetime
import functools
import itertools
import logging
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy
from sqlalchemy.engine import make_url

from mcgru.platform import files, home, locking, masking

HEARTBEAT_S = 60
"""Default heartbeat interval of a running trial (s); a trial silent for 3 x this is FAIL."""
GRACE_FACTOR = 3
TRIALS_KEY = 0x6D637431  # "mct1": PostgreSQL advisory lock class of a study's trial creation
PARENT_KEY = 0x6D637432  # "mct2": ... of a study's MLflow parent run
CREATE_KEY = 0x6D637433  # "mct3": ... of the creation of Optuna's tables in a new database
_KEYS = {"trials": TRIALS_KEY, "parent": PARENT_KEY}
DIALECTS = ("sqlite", "postgresql")
MIN_TRIAL_S = 60.0
"""Default least time left before the deadline for a trial to start (s)."""
STORAGE_WAIT_S = 300.0
"""Default time (s) a storage call waits for an unreachable PostgreSQL server before it fails."""
RETRY_DELAYS_S = (0.5, 1.0, 2.0, 4.0, 5.0)
"""Waits (s) between the tries of a storage call while its server is away; the last repeats."""
DEADLINE_ATTR = "deadline"  # study user attr: the time budget's end, ISO 8601 UTC
TIMEOUT_ATTR = "timeout_s"  # study user attr: the length of that budget (s)

_log = logging.getLogger("mcgru.tuning")


class TrialBudgetSpent(Exception):
    """The study holds its budget of trials (its rung 0 is full), or its time budget is spent:
    this process creates no more."""


def time_budget_spent(deadline: float, min_trial_s: float) -> bool:
    """Whether less than `min_trial_s` (s) is left before `deadline` (Unix time, s): no trial
    may start then."""
    return deadline - time.time() < min_trial_s


def utc_text(when: float) -> str:
    """Unix time `when` (s) as ISO 8601 UTC text."""
    return datetime.datetime.fromtimestamp(when, datetime.timezone.utc).isoformat()


class StorageUnreachable(ConnectionError):
    """The storage's database server stayed unreachable for longer than the call could wait."""


def _server_away(err: BaseException) -> bool:
    """Whether `err` (raised by a storage call) says the database server cannot be reached:
    SQLAlchemy's OperationalError / InterfaceError (refused, closed or reset connections, a
    server shutting down), also as the cause of Optuna's StorageInternalError."""
    if isinstance(err, optuna.exceptions.StorageInternalError):
        err = err.__cause__
    return isinstance(err, (sqlalchemy.exc.OperationalError, sqlalchemy.exc.InterfaceError)) or (
        isinstance(err, sqlalchemy.exc.DBAPIError) and err.connection_invalidated)


def _retried(method: Callable) -> Callable:
    """`method` of a `StudyStorage`, retried while the PostgreSQL server is away (the outermost
    storage call of a thread retries; the calls it makes go through once each)."""

    @functools.wraps(method)
    def call(self, *args, **kwargs):
        if self.engine.name != "postgresql" or getattr(self._retrying, "active", False):
            return method(self, *args, **kwargs)
        self._retrying.active = True
        try:
            return self._with_retries(method, args, kwargs)
        finally:
            self._retrying.active = False

    return call


class StudyStorage(optuna.storages.RDBStorage):
    """An `RDBStorage` that creates a study's new trials only while the study holds fewer
    than `budget` trials (None: no limit) and at least `min_trial_s` (s) are left before
    `deadline` (Unix time, s; None: no limit), checked and done under `lock(study_id, "trials")`;
    on PostgreSQL it waits up to `wait_s` (s) for a server that went away (module docstring).

    Trials taken from the queue (WAITING, e.g. `study.enqueue_trial`) were counted when they
    were enqueued and run without a new check of either budget.
    """

    def __init__(self, url: str, *, budget: int | None = None, deadline: float | None = None,
                 min_trial_s: float = MIN_TRIAL_S, wait_s: float = STORAGE_WAIT_S, **kwargs: Any):
        self.budget = budget
        self.deadline = deadline
        self.min_trial_s = min_trial_s
        self.wait_s = wait_s
        self._retrying = threading.local()
        super().__init__(url, **kwargs)

    def __getstate__(self) -> dict[Any, Any]:
        state = super().__getstate__()
        del state["_retrying"]  # thread-local: made anew where the storage is unpickled
        return state

    def __setstate__(self, state: dict[Any, Any]) -> None:
        super().__setstate__(state)
        self._retrying = threading.local()

    def _with_retries(self, method: Callable, args: tuple, kwargs: dict):
        """`method(self, *args, **kwargs)`, tried again on a fresh session while the server is
        away, for up to `wait_s` seconds."""
        def call(attempt: int):
            self._retrying.attempt = attempt
            return method(self, *args, **kwargs)

        return _while_server_away(call, self.engine.url.render_as_string(hide_password=True), self.wait_s,
                                  before_retry=self.scoped_session.remove)  # a fresh connection next

    def set_trial_state_values(self, trial_id: int, state: optuna.trial.TrialState,
                               values=None) -> bool:
        try:
            return super().set_trial_state_values(trial_id, state, values)
        except optuna.exceptions.UpdateFinishedTrialError:
            # a retry whose first try did commit, its answer lost with the server
            if getattr(self._retrying, "attempt", 0) and self.get_trial(trial_id).state == state:
                return True
            raise

    def _get_stale_trial_ids(self, study_id: int) -> list[int]:
        # No heartbeat reached a server that was down: within the grace period after it
        # (re)started, no trial is stale (their heartbeats resume within one interval).
        if self.engine.name == "postgresql":
            with self.engine.connect() as connection:
                up_s = connection.execute(sqlalchemy.text(
                    "SELECT EXTRACT(EPOCH FROM now() - pg_postmaster_start_time())")).scalar_one()
            if float(up_s) <= (self.grace_period or 2 * self.heartbeat_interval):
                return []
        return super()._get_stale_trial_ids(study_id)

    def _create_new_trial(self, study_id: int, template_trial=None):
        # Every trial creation comes here: RDBStorage.create_new_trial and Optuna's cache in
        # front of it (_CachedStorage, which `optuna.load_study` adds) both call this method.
        # tests/test_cluster_optuna.py checks that the budget holds, should Optuna rename it.
        if (self.budget is None and self.deadline is None) or template_trial is not None:
            return super()._create_new_trial(study_id, template_trial)
        with self.lock(study_id, "trials"):
            held = self.get_n_trials(study_id)
            if self.budget is not None and held >= self.budget:
                raise TrialBudgetSpent(f"the study holds {held} of its {self.budget} trials")
            if self.deadline is not None and time_budget_spent(self.deadline, self.min_trial_s):
                raise TrialBudgetSpent(
                    f"the time budget is spent: less than {self.min_trial_s:g} s left before "
                    f"the deadline {utc_text(self.deadline)}")
            return super()._create_new_trial(study_id)

    @contextlib.contextmanager
    def lock(self, study_id: int, purpose: str) -> Iterator[None]:
        """Hold the study's inter-process lock for `purpose` ("trials" or "parent")."""
        if self.engine.name == "sqlite":
            db = Path(self.engine.url.database)
            with locking.exclusive(db.with_name(f"{db.name}.{purpose}.lock"),
                                   f"the {purpose} lock of study {study_id} in {db}",
                                   level=logging.DEBUG):
                yield
            return
        key = _KEYS[purpose]
        connection = self._lock_connection(key, study_id)  # waits for a server that is away
        try:
            yield
        finally:
            _unlock(connection, key, study_id)

    def _lock_connection(self, key: int, sub_key: int) -> sqlalchemy.Connection:
        return _locked_connection(self.engine, key, sub_key)


RETRIED_METHODS = (
    "create_new_study", "delete_study", "set_study_user_attr", "set_study_system_attr",
    "get_study_id_from_name", "get_study_name_from_id", "get_study_directions", "get_study_user_attrs",
    "get_study_system_attrs", "get_all_studies", "_create_new_trial", "_set_trial_param", "get_trial_param",
    "get_trial_id_from_study_id_trial_number", "_get_best_trial_id", "set_trial_state_values",
    "set_trial_intermediate_value", "set_trial_user_attr", "set_trial_system_attr", "get_trial_user_attrs",
    "get_trial_system_attrs", "get_trial", "_get_trials", "record_heartbeat", "_get_stale_trial_ids",
    "_lock_connection",
)
"""The storage calls that wait for a server that went away: every one that Optuna's study,
its cache (`_CachedStorage`) and its heartbeat thread make, those mcgru makes itself and the
taking of a study's locks (`lock`)."""
for _name in RETRIED_METHODS:
    setattr(StudyStorage, _name, _retried(getattr(StudyStorage, _name)))
del _name


def _while_server_away(call: Callable[[int], Any], where: str, wait_s: float,
                       before_retry: Callable[[], None] = lambda: None) -> Any:
    """``call(attempt)`` for attempt 0, 1, ... while it fails because the database server of
    the storage `where` (a URL, password masked) is away, waiting `RETRY_DELAYS_S` between
    tries for up to `wait_s` seconds in all; then `StorageUnreachable`."""
    give_up = time.monotonic() + wait_s
    for attempt in itertools.count():
        try:
            result = call(attempt)
        except Exception as err:
            if not _server_away(err):
                raise
            delay = RETRY_DELAYS_S[min(attempt, len(RETRY_DELAYS_S) - 1)]
            if time.monotonic() + delay > give_up:
                raise StorageUnreachable(
                    f"the Optuna storage {where} stayed unreachable for {wait_s:g} s ({_first_line(err)}); "
                    "the study goes on when the same command is run again with the server back") from err
            if attempt == 0:
                _log.warning("the Optuna storage %s is unreachable (%s): retrying for up to %g s",
                             where, _first_line(err), wait_s)
            before_retry()
            time.sleep(delay)
        else:
            if attempt:
                _log.warning("the Optuna storage %s is back after %d retries", where, attempt)
            return result


def _first_line(err: BaseException) -> str:
    text = str(getattr(err, "orig", None) or err.__cause__ or err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def _locked_connection(engine: sqlalchemy.Engine, key: int, sub_key: int) -> sqlalchemy.Connection:
    """A connection of its own holding the PostgreSQL session advisory lock (`key`, `sub_key`)."""
    connection = engine.connect()
    try:
        connection.execute(sqlalchemy.text("SELECT pg_advisory_lock(:k, :s)"), {"k": key, "s": sub_key})
        connection.commit()
    except BaseException:
        connection.close()
        raise
    return connection


def _unlock(connection: sqlalchemy.Connection, key: int, sub_key: int) -> None:
    """Release the lock of `_locked_connection` and close it (a lock whose connection the
    server lost is released by the server: nothing to undo)."""
    try:
        connection.execute(sqlalchemy.text("SELECT pg_advisory_unlock(:k, :s)"), {"k": key, "s": sub_key})
        connection.commit()
    except Exception as err:
        if not _server_away(err):
            raise
    finally:
        connection.close()


@contextlib.contextmanager
def _advisory_lock(engine: sqlalchemy.Engine, key: int, sub_key: int) -> Iterator[None]:
    """PostgreSQL session advisory lock (`key`, `sub_key`), held on a connection of its own."""
    connection = _locked_connection(engine, key, sub_key)
    try:
        yield
    finally:
        _unlock(connection, key, sub_key)


@dataclass(frozen=True)
class TimeBudget:
    """A study's time budget as one command finds it."""

    timeout_s: float  # the budget's length (s), as the command that set it gave it
    deadline: float  # Unix time (s)
    joined: bool  # set by an earlier command, its deadline still ahead


def share_deadline(storage: StudyStorage, study_id: int, timeout_s: float,
                   min_trial_s: float = MIN_TRIAL_S) -> TimeBudget:
    """The study's time budget for a command given `timeout_s` (s): the stored one while at
    least `min_trial_s` (s) are left before its deadline, else a new one ending `timeout_s`
    from now, stored. Under the study's "trials" lock, so commands starting together share one.
    """
    with storage.lock(study_id, "trials"):
        attrs = storage.get_study_user_attrs(study_id)
        if DEADLINE_ATTR in attrs:
            deadline = datetime.datetime.fromisoformat(attrs[DEADLINE_ATTR]).timestamp()
            if not time_budget_spent(deadline, min_trial_s):
                return TimeBudget(float(attrs[TIMEOUT_ATTR]), deadline, joined=True)
        text = utc_text(time.time() + timeout_s)
        storage.set_study_user_attr(study_id, TIMEOUT_ATTR, float(timeout_s))
        storage.set_study_user_attr(study_id, DEADLINE_ATTR, text)
        return TimeBudget(float(timeout_s), datetime.datetime.fromisoformat(text).timestamp(), joined=False)


def open_storage(url: str, *, budget: int | None = None, deadline: float | None = None,
                 min_trial_s: float = MIN_TRIAL_S, heartbeat_s: int = HEARTBEAT_S,
                 on_stale: Callable | None = None, wait_s: float = STORAGE_WAIT_S) -> StudyStorage:
    """The Optuna storage of `url` (a `StudyStorage`), its tables created when new.

    A new database's tables are created by one process at a time: under the lock `<db>.lock`
    (SQLite) or an advisory lock (PostgreSQL), so processes started together against a new
    storage do not race creating them. SQLite files wait up to 30 s for a lock held by a worker;
    a PostgreSQL server that is away is waited for, up to `wait_s`.

    Args:
        url: the storage's SQLAlchemy URL, SQLite (``sqlite:///<file>``) or PostgreSQL (``postgresql://...``).
        budget: the study's total number of trials (see the module docstring); None: no limit.
        deadline: the study's time budget's end (Unix time, s; `share_deadline`); None: no limit.
        min_trial_s: no trial starts with less than this left before `deadline` (s).
        heartbeat_s: heartbeat interval of running trials (s); grace ``3 * heartbeat_s``.
        on_stale: called as ``on_stale(study, frozen_trial)`` for each trial this process marks
            FAIL because its heartbeat stopped.
        wait_s: how long a storage call waits for a PostgreSQL server that went away (s).

    Raises:
        ValueError: a database other than SQLite or PostgreSQL.
    """
    dialect = make_url(url).get_backend_name()
    if dialect not in DIALECTS:
        raise ValueError(f"storage {masking.masked(url)!r}: {dialect} is not supported; the study-wide "
                         f"trial budget needs a lock that {' or '.join(DIALECTS)} provide here")
    if int(heartbeat_s) < 1:
        raise ValueError(f"heartbeat must be a whole number of seconds >= 1, got {heartbeat_s!r}")
    if not wait_s >= 0:
        raise ValueError(f"the storage wait must be a number of seconds >= 0, got {wait_s!r}")
    if dialect == "sqlite":
        db = Path(make_url(url).database)
        db.parent.mkdir(parents=True, exist_ok=True)
        engine_kwargs: dict[str, Any] = {"connect_args": {"timeout": 30}}
    else:
        engine_kwargs = {"pool_pre_ping": True}

    def create(attempt: int = 0) -> StudyStorage:
        lock = (locking.exclusive(db.with_name(db.name + ".lock"), f"the creation of the Optuna storage {db}",
                                  level=logging.INFO) if dialect == "sqlite" else _creation_lock(url))
        with lock, warnings.catch_warnings():
            if dialect == "sqlite":
                files.create_private(db)  # the study's trials and attributes: its owner's only
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return StudyStorage(
                url, budget=budget, deadline=deadline, min_trial_s=min_trial_s, wait_s=float(wait_s),
                engine_kwargs=engine_kwargs, heartbeat_interval=int(heartbeat_s),
                grace_period=GRACE_FACTOR * int(heartbeat_s), heartbeat_stale_trial_callback=on_stale,
            )

    if dialect == "sqlite":
        return create()
    return _while_server_away(create, masking.masked(url), float(wait_s))  # a server away waits here too


@contextlib.contextmanager
def _creation_lock(url: str) -> Iterator[None]:
    engine = sqlalchemy.create_engine(url, poolclass=sqlalchemy.pool.NullPool)
    try:
        with _advisory_lock(engine, CREATE_KEY, 0):
            yield
    finally:
        engine.dispose()


def default_study_name(case: str, model: str, preset: str) -> str:
    return f"{case}-{model}-{preset}"


def default_storage(storage: str | None = None) -> str:
    """``storage``, else the home's SQLite file, ``sqlite:///<home>/mlruns/optuna.db`` (`mcgru.platform.home`)."""
    return storage or home.optuna_storage_uri()


def load_study(study_name: str, storage: str | None = None) -> optuna.Study:
    """An existing study of ``storage`` (None: `default_storage`); `ValueError` listing the
    storage's studies when there is none."""
    storage = default_storage(storage)
    backend = open_storage(storage)
    names = optuna.get_all_study_names(backend)
    if study_name not in names:
        raise ValueError(
            f"no study {study_name!r} in storage {masking.masked(storage)!r}; existing: {names}"
        )
    return optuna.load_study(study_name=study_name, storage=backend)
