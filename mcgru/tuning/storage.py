"""Optuna storages: the default SQLite file, any SQLAlchemy URL (PostgreSQL) shared by workers."""

from __future__ import annotations

import contextlib
import logging
import warnings
from pathlib import Path
from typing import Any

import optuna
from sqlalchemy.engine import make_url

from mcgru import locking

DEFAULT_STORAGE = "sqlite:///mlruns/optuna.db"


def open_storage(url: str) -> optuna.storages.RDBStorage:
    """Optuna RDB storage for `url`; SQLite files wait up to 30 s for a lock held by a worker.

    A SQLite file is opened (its tables created when new) under the lock `<db>.lock`, so
    processes started together against a new storage do not race creating its tables.
    Trials send a heartbeat, so one whose process died is marked FAIL by the next worker.
    """
    engine_kwargs: dict[str, Any] = {}
    lock = contextlib.nullcontext()
    if url.startswith("sqlite:///"):
        db = Path(url.removeprefix("sqlite:///"))
        db.parent.mkdir(parents=True, exist_ok=True)
        engine_kwargs = {"connect_args": {"timeout": 30}}
        lock = locking.exclusive(
            db.with_name(db.name + ".lock"), f"the creation of the Optuna storage {db}",
            level=logging.INFO,
        )
    with lock, warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.storages.RDBStorage(
            url, engine_kwargs=engine_kwargs, heartbeat_interval=60, grace_period=180
        )


def public_url(url: str) -> str:
    """`url` with any password masked (it goes into MLflow tags and printouts)."""
    return make_url(url).render_as_string(hide_password=True)


def default_study_name(case: str, model: str, preset: str) -> str:
    return f"{case}-{model}-{preset}"


def load_study(study_name: str, storage: str = DEFAULT_STORAGE) -> optuna.Study:
    """An existing study; `ValueError` listing the storage's studies when there is none."""
    backend = open_storage(storage)
    names = optuna.get_all_study_names(backend)
    if study_name not in names:
        raise ValueError(
            f"no study {study_name!r} in storage {public_url(storage)!r}; existing: {names}"
        )
    return optuna.load_study(study_name=study_name, storage=backend)
