"""One trial: one configuration trained at one rung of the ladder by `mcgru.training.train`, its
run tagged.

A trial is one training: trial 0 is the default at rung 0; a trial the sampler makes is a new
configuration at rung 0 (user attributes ``rung`` 0, ``config`` its own number); a promoted
configuration is a new, enqueued trial at the next rung (``rung``, ``config`` the number of its
rung-0 trial). Every rung trains from scratch with ``trainer.max_epochs`` set to the rung's
epochs, so each rung's value is that of a training a user can run as it is.
"""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass
from typing import Any

import numpy as np
import optuna
import yaml

from mcgru import training
from mcgru.config import apply_overrides
from mcgru.tuning.runs import tag_child_run, trial_run_name
from mcgru.tuning.space import SearchSpace, suggest


@dataclass(frozen=True)
class Job:
    """What a worker process needs (plain, picklable values)."""

    case: str
    model: str
    preset: str
    overrides: tuple[str, ...]
    search_space: str
    study_name: str
    storage: str
    config: dict[str, Any]  # the trials' base config (`Config.to_dict` of load_config with `overrides`)
    parent_run_id: str
    threads: int  # torch threads per worker
    rung_epochs: tuple[int, ...]  # each rung's epochs, lowest first; the last: the target's max_epochs
    rung_configs: tuple[int, ...]  # each rung's configurations (the default's among them)
    n_trials: int  # trials the storage creates from the sampler: the default's rungs + rung 0's others
    deadline: float | None  # the study's time budget's end (Unix time, s); None: no limit
    min_trial_s: float  # no trial starts with less than this left before `deadline` (s)
    heartbeat_s: int  # heartbeat interval of running trials (s)
    storage_wait_s: float  # how long a storage call waits for a PostgreSQL server that went away (s)


def worker_name() -> str:
    """`host:pid`, the trial user attribute `worker` (who ran a trial, who stopped beating)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def config_value(value: Any) -> str:
    """`value` as the text of a `key=value` override (YAML, so floats stay floats)."""
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


class Objective:
    """Train one trial's config and return the study's metric; tag its MLflow child run."""

    def __init__(self, job: Job, space: SearchSpace):
        self.job = job
        self.space = space

    def __call__(self, trial: optuna.Trial) -> float:
        job, space = self.job, self.space
        run_name = trial_run_name(job.study_name, trial.number)
        trial.set_user_attr("worker", worker_name())
        if "rung" not in trial.user_attrs:  # made by the sampler: a new configuration at rung 0
            trial.set_user_attr("rung", 0)
            trial.set_user_attr("config", trial.number)
        rung = trial.user_attrs["rung"]
        params = {key: suggest(trial, key, dist) for key, dist in space.parameters.items()}
        state, error, value = "FAIL", None, None
        try:
            settings = [f"{k}={config_value(v)}" for k, v in params.items()]
            settings.append(f"trainer.max_epochs={job.rung_epochs[rung]}")  # the rung's schedule
            config = apply_overrides(job.config, settings)
            metrics = training.train(config, parent_run_id=job.parent_run_id, run_name=run_name)
            if space.metric not in metrics:
                raise ValueError(
                    f"train() returned no metric {space.metric!r}; it returned {sorted(metrics)}"
                )
            value = float(metrics[space.metric])
            if not np.isfinite(value):
                raise ValueError(f"{space.metric} is {value}")
            state = "COMPLETE"
            return value
        except Exception as err:
            error = f"{type(err).__name__}: {err}"
            trial.set_user_attr("error", error)
            raise
        finally:
            run_id = tag_child_run(job, trial.number, params, state, error, value,
                                   rung=rung, epochs=job.rung_epochs[rung])
            trial.set_user_attr("mlflow_run_id", run_id)
